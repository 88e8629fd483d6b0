"""MetaVLA: OpenVLA's vision-language-action model (backbone.py) with MAR (anp.py) fused before its LM head.

Read top to bottom:
  1. `MetaVLAConfig`, with the `tiny()` / `openvla_7b()` presets
  2. `MetaVLA`: vision -> projector -> [BOS, patches, prompt, actions, EOS] -> Llama -> [h ; m] -> LM head, with
     the loss and metrics of OpenVLA's fine-tuning script, the context memory and batched `predict_action`
  3. tokenising a batch: OpenVLA's prompt, the plan, the action bins and EOS, and the labels
  4. MAR's memory of the context pairs, and the per-position reading: the decoded positions' hidden states and
     each position's W_m m
  5. the loss's pieces and OpenVLA's metrics
  6. acting: greedy decoding with the KV cache, and the statistics an action is un-normalised with
  7. taking the context apart (evaluate.py --mar off, --context shuffled)
  8. checkpoints: our directory format, and OpenVLA's HF directory through openvla_hf.py (`loading.py` holds the
     streaming safetensors reader and the crash-safe directories)

What it leaves out: the backbone's modules (backbone.py), training (train.py), data and the image pipeline
(data.py), MAR itself (anp.py).

References: MetaVLA paper sec. 3.2.1 (MAR fused before the LM head); OpenVLA (Kim et al. 2024)
`prismatic/extern/hf/modeling_prismatic.py`, `prismatic/vla/datasets/datasets.py`, `vla-scripts/finetune.py`.

Shape legend: B batch, T tokens, C width, P patches, A action dims, V vocabulary, J decoded positions, dm MAR
vector width, Nc context pairs.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import anp
import loading
import openvla_hf
# OpenVLA's modules, which MetaVLA assembles; callers also find them here (metavla.Llama, metavla.ActionTokenizer)
from backbone import (PROMPT, ActionTokenizer, ByteTokenizer, KVCache, Llama, LlamaConfig, Projector,  # noqa: F401
                      SentencePieceTokenizer, ViT, ViTConfig, apply_lora, merge_lora, prompt_ids, train_sentencepiece)

IGNORE_INDEX = -100  # label value that cross-entropy skips (PyTorch / HF convention)


# ----------------------------------------------------------------------------------------------------
# 1. Configuration


MAR_READINGS = ("once", "per-position")


@dataclass
class MetaVLAConfig:
    towers: tuple = (ViTConfig(),)
    llm: LlamaConfig = field(default_factory=LlamaConfig)
    tokenizer: str = "sentencepiece"  # "byte" (tiny models) or "sentencepiece" (tokenizer.model in the checkpoint)
    base_vocab: int = 32000  # OpenVLA's ActionTokenizer counts bins down from here (Llama-2: 32000, not 32064)
    bos_id: int = 1
    eos_id: int = 2
    pad_id: int = 32000
    action_dim: int = 7
    n_bins: int = 256
    center_crop: bool = True  # evaluation takes the 0.9-area centre crop (models trained with crop augmentation)
    # MAR (anp.MAR), fused before the LM head; the paper's default is the deterministic path only.
    mar: bool = False
    mar_stochastic: bool = False
    mar_hidden: int = 2048  # paper appendix, "MAR Latent Dimension 2048"
    mar_latent: int = 2048
    mar_heads: int = 8
    mar_y_width: int = anp.Y_WIDTH  # context actions padded to the widest action in the bank
    # Where MAR reads (MAR_READINGS; docs/design.md, "MAR's reading"): "once", one query per sample, the hidden
    # state before the first decoded token (plan or action), whose W_m m is added at every position;
    # "per-position", a query at every decoded position (plan and action tokens), reading the context frames'
    # hidden states at that position. "once" is the default: it costs one MAR query per action rather than one
    # per decoded token, and table 1 found the other reading no better (docs/table1.md).
    mar_reading: str = "once"
    # False: a Neural Process's mean over the context in place of MAR's attention (anp.MAR, attentive), the
    # baseline that shows what selecting pairs is worth
    mar_attentive: bool = True
    # LoRA adapters on the backbone's linear layers (0 = none); stored so a LoRA checkpoint reloads as is.
    lora_rank: int = 0
    lora_alpha: float = 0.0  # 0 = OpenVLA's min(rank, 16)
    # Plan tokens (the tiny run's, toy world only; 0 = OpenVLA, which emits the action tokens alone): before
    # the action the decoder writes this many tokens, whose labels the caller supplies (toy_curriculum.py,
    # "Plans": where the gripper is, the kind of object it heads for as a word piece, where that is, positions as
    # action bins), in the manner of embodied chain-of-thought (Zawalski et al. 2024, who add the gripper's
    # position and the objects' boxes as text); the action tokens then attend to that answer.
    plan_tokens: int = 0

    def __post_init__(self):
        self.towers = tuple(ViTConfig(**t) if isinstance(t, dict) else t for t in self.towers)
        if isinstance(self.llm, dict):
            self.llm = LlamaConfig(**self.llm)
        if not self.towers:
            raise ValueError("MetaVLAConfig: at least one vision tower is needed")
        if len({(t.image_size, t.patch_size) for t in self.towers}) != 1:
            raise ValueError("MetaVLAConfig: fused towers must share image_size and patch_size (their patches are "
                             "concatenated)")
        if self.tokenizer not in ("byte", "sentencepiece"):
            raise ValueError(f"MetaVLAConfig: tokenizer must be 'byte' or 'sentencepiece', got {self.tokenizer!r}")
        if self.base_vocab > self.llm.vocab_size:
            raise ValueError(f"MetaVLAConfig: base_vocab {self.base_vocab} exceeds the embedding rows "
                             f"{self.llm.vocab_size}")
        if self.n_bins >= self.base_vocab:
            raise ValueError(f"MetaVLAConfig: {self.n_bins} action bins do not fit below base_vocab {self.base_vocab}")
        if self.mar_y_width < self.action_dim:
            raise ValueError(f"MetaVLAConfig: mar_y_width {self.mar_y_width} is smaller than action_dim "
                             f"{self.action_dim}")
        if self.plan_tokens < 0:
            raise ValueError(f"MetaVLAConfig: plan_tokens must be 0 (none) or more, got {self.plan_tokens}")
        if self.mar_reading not in MAR_READINGS:
            raise ValueError(f"MetaVLAConfig: mar_reading must be one of {', '.join(MAR_READINGS)}, got "
                             f"{self.mar_reading!r}")

    @property
    def decoded_tokens(self) -> int:
        """The tokens predict_action decodes: the plan, then one per action dimension."""
        return self.plan_tokens + self.action_dim

    @property
    def mar_sets(self) -> int:
        """MAR's context sets: one, or one per decoded position (the per-position reading)."""
        return self.decoded_tokens if self.mar_reading == "per-position" else 1

    @property
    def image_size(self) -> int:
        return self.towers[0].image_size

    @property
    def n_patches(self) -> int:
        return self.towers[0].n_patches

    @classmethod
    def tiny(cls, text_vocab: int | None = None, **overrides) -> MetaVLAConfig:
        """A CPU-sized model for the toy world: 64 px images, 16 patches, width 128. Parameters: 1.24M as
        tiny() builds it (byte tokenizer, no MAR), 1.35M with MAR; the tiny run's model (its SentencePiece
        vocabulary, deterministic MAR) has 1.39M, 0.50M of them in the vision tower that stage 0 trains.

        Text: byte-level by default (no tokenizer file; the unit tests' models). `text_vocab` = the size of a
        small SentencePiece model instead (the tiny run's, trained on its instructions by
        toy_curriculum.text_tokenizer): a toy prompt is 11 pieces rather than about 90 bytes, and a shorter
        sequence is a cheaper training step (docs/tiny_run.md). The 256 action ids follow the text ids, as the
        byte tokenizer's do, so no text piece is overwritten; one more id pads.
        """
        # 64 px toy images in 16 px patches: 16 patches keep the sequence, and so a CPU training step, short.
        tower = ViTConfig(image_size=64, patch_size=16, dim=128, depth=2, heads=4, mlp_dim=512,
                          class_token=False, feature_layer=-1, mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5))
        if text_vocab is None:  # 3 specials + 256 bytes + 256 action ids = 515 ids
            text = dict(tokenizer="byte", base_vocab=ByteTokenizer.vocab_size, bos_id=ByteTokenizer.bos_id,
                        eos_id=ByteTokenizer.eos_id, pad_id=ByteTokenizer.pad_id)
        else:  # Llama-2's special ids (train_sentencepiece)
            text = dict(tokenizer="sentencepiece", base_vocab=text_vocab + 256, bos_id=1, eos_id=2,
                        pad_id=text_vocab + 256)
        rows = -(-(text["base_vocab"] + 1) // 64) * 64  # embedding rows padded to a multiple of 64, as OpenVLA pads
        # 8 heads of 16 rather than 4 of 32: the lower L1 of the two at toy scale (docs/tiny_run.md).
        llm = LlamaConfig(vocab_size=rows, hidden=128, layers=3, heads=8, kv_heads=4, intermediate=256, rms_eps=1e-5)
        base = dict(towers=(tower,), llm=llm, **text, center_crop=True, mar_hidden=64, mar_latent=32, mar_heads=4)
        return cls(**{**base, **overrides})

    @classmethod
    def openvla_7b(cls, **overrides) -> MetaVLAConfig:
        """openvla/openvla-7b ("prism-dinosiglip-224px+7b"), as its config.json and modeling_prismatic.py."""
        dino = ViTConfig(dim=1024, depth=24, heads=16, mlp_dim=4096, class_token=True, registers=4,
                         layer_scale=True, mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225))
        siglip = ViTConfig(dim=1152, depth=27, heads=16, mlp_dim=4304, class_token=False,
                           mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5))
        return cls(**{**dict(towers=(dino, siglip), llm=LlamaConfig()), **overrides})

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MetaVLAConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config.json: unknown MetaVLAConfig fields {sorted(unknown)}")
        return cls(**d)


# ----------------------------------------------------------------------------------------------------
# 2. MetaVLA


@dataclass
class VLAOutput:
    logits: torch.Tensor  # (B, 1 + P + T - 1, V) over [BOS, patches, rest of the prompt (+ actions)]
    loss: torch.Tensor | None = None  # ce (+ plan_ce with plan tokens) (+ kl with the stochastic path)
    ce: torch.Tensor | None = None  # "imitation loss": mean CE over action tokens + EOS (the plan's apart)
    plan_ce: torch.Tensor | None = None  # mean CE over the plan tokens (config.plan_tokens), part of `loss`
    kl: torch.Tensor | None = None  # KL(q(z|s̄_T) || q(z|s̄_C)) of the batch, summed over dz (stochastic path)
    action_accuracy: torch.Tensor | None = None
    l1_loss: torch.Tensor | None = None  # L1 of decoded bin centres, normalised [-1, 1] space
    x_T: torch.Tensor | None = None  # (B, C) hidden state at the position predicting the first label


class MetaVLA(nn.Module):
    """OpenVLA's towers, projector and Llama; with `config.mar`, MAR and the LM head [W | W_m] applied to [h ; m]."""

    def __init__(self, config: MetaVLAConfig, tokenizer=None):
        super().__init__()
        self.config = config
        self.towers = nn.ModuleList(ViT(t) for t in config.towers)
        self.projector = Projector(sum(t.dim for t in config.towers), config.llm.hidden)
        self.llm = Llama(config.llm)
        self.action_tokenizer = ActionTokenizer(config.base_vocab, config.n_bins)
        if tokenizer is None:
            if config.tokenizer != "byte":
                raise ValueError("MetaVLA: a SentencePiece model needs its tokenizer (MetaVLA.from_pretrained reads "
                                 "tokenizer.model)")
            tokenizer = ByteTokenizer()
        self.tokenizer = tokenizer
        self.dataset_statistics: dict = {}
        self.mar, self.mar_head = None, None
        self.context = None  # (x_C, y_C, y_mask): the context memory's inputs, saved with the checkpoint
        self._memory = None  # MAR's encoding of `context`, kept for inference (context_memory)
        if config.mar:
            self._build_mar()
        if config.lora_rank:
            self._wrap_lora(config.lora_rank, config.lora_alpha or None)

    def _wrap_lora(self, rank, alpha, dropout=0.0):
        # The backbone's linear layers; MAR and the LM heads stay as they are (they are trained in full).
        for part in (self.towers, self.projector, self.llm.layers):
            apply_lora(part, rank, alpha, dropout)

    def enable_lora(self, rank: int, alpha: float | None = None, dropout: float = 0.0) -> MetaVLA:
        """Freeze the backbone and add LoRA adapters; MAR and its LM-head columns stay trainable."""
        for p in self.parameters():
            p.requires_grad_(False)
        self._wrap_lora(rank, alpha, dropout)
        self.config = replace(self.config, lora_rank=rank, lora_alpha=alpha or 0.0)
        for part in (self.mar, self.mar_head):
            if part is not None:
                part.requires_grad_(True)
        return self

    def merge_lora(self) -> MetaVLA:
        """Fold the adapters into the base weights: a plain checkpoint (`--merge-lora`)."""
        merge_lora(self)
        self.config = replace(self.config, lora_rank=0, lora_alpha=0.0)
        return self

    def _build_mar(self):
        c = self.config
        kind = anp.PerPositionMAR if c.mar_reading == "per-position" else anp.MAR
        self.mar = kind(c.llm.hidden, y_dim=c.mar_y_width, hidden=c.mar_hidden, latent_dim=c.mar_latent,
                        n_heads=c.mar_heads, stochastic=c.mar_stochastic, attentive=c.mar_attentive)
        # The widened LM head [W | W_m] applied to [h ; m]: W_m starts at zero, so at step 0 MetaVLA
        # computes exactly its backbone's logits (docs/design.md, "MAR's head").
        self.mar_head = nn.Linear(self.mar.out_dim, c.llm.vocab_size, bias=False)
        nn.init.zeros_(self.mar_head.weight)

    def enable_mar(self, stochastic: bool = False, **sizes) -> MetaVLA:
        """Add MAR and the widened LM head to a backbone (e.g. converted OpenVLA weights)."""
        if self.mar is not None:
            raise ValueError("enable_mar: this model already has MAR")
        self.config = replace(self.config, mar=True, mar_stochastic=stochastic, **sizes)
        self._build_mar()
        w = self.llm.lm_head.weight
        self.mar.to(device=w.device, dtype=w.dtype)
        self.mar_head.to(device=w.device, dtype=w.dtype)
        return self

    # -- inputs ------------------------------------------------------------------------------------------

    def preprocess(self, images, train=False, generator=None) -> torch.Tensor:
        """uint8 images (B, H, W, 3), upright -> pixel_values (B, 3 * towers, S, S) on the model's device."""
        import data

        c = self.config
        px = data.preprocess_images(images, c.image_size, [t.mean for t in c.towers], [t.std for t in c.towers],
                                    train=train, center_crop=c.center_crop and not train, generator=generator)
        w = self.llm.lm_head.weight
        return px.to(device=w.device, dtype=w.dtype)

    def tokenize(self, instructions, actions=None, action_mask=None, template: str = PROMPT, plans=None):
        """Prompts (+ plans, + normalised actions, + EOS) -> input_ids, attention_mask, labels (B, T) (`token_rows`)."""
        return token_rows(self.tokenizer, self.action_tokenizer, self.config, instructions, actions, action_mask,
                          template, plans, device=self.llm.lm_head.weight.device)

    def patch_features(self, pixel_values):
        """The towers' patch features side by side: (B, 3 * towers, S, S) -> (B, P, sum Dv)."""
        # 6 channels for the fused backbone, DINO first (OpenVLA's DinoSigLIPViTBackbone)
        per_tower = pixel_values.split(3, dim=1)
        return torch.cat([tower(px) for tower, px in zip(self.towers, per_tower)], dim=-1)

    def embed(self, pixel_values, input_ids):
        """[BOS, patches, rest of the prompt] embeddings (OpenVLA's layout): (B, 1 + P + T - 1, C)."""
        tok = self.llm.embed_tokens(input_ids)  # (B, T, C)
        return torch.cat([tok[:, :1], self.projector(self.patch_features(pixel_values)), tok[:, 1:]], dim=1)

    def expand_mask(self, mask, fill):
        """A per-token (B, T) tensor -> (B, 1 + P + T - 1) with `fill` at the patch positions."""
        P = self.config.n_patches
        return torch.cat([mask[:, :1], mask.new_full((mask.shape[0], P), fill), mask[:, 1:]], dim=1)

    # -- the context memory (x_C, y_C) and MAR's reading of it ---------------------------------------------

    @torch.no_grad()
    def query_features(self, images, instructions) -> torch.Tensor:
        """x (B, C): the backbone's final hidden state at the last prompt token, i.e. the position that
        predicts the first decoded token (the first plan token with config.plan_tokens, else the first action
        token). Causal attention makes it independent of the plan and action that follow, so one definition
        serves the target query x_T and the context features x_C."""
        input_ids, attention_mask, _ = self.tokenize(instructions)
        mask = self.expand_mask(attention_mask, 1)
        h = self.llm.hidden(self.embed(self.preprocess(images), input_ids), mask)
        return hidden_at(h, mask.sum(1) - 1)

    @torch.no_grad()
    def context_features(self, images, instructions, actions, action_mask, plans=None) -> torch.Tensor:
        """x_C of context frames: (B, C) as query_features when MAR reads once; with the per-position reading
        (B, J, C), the hidden states at the J decoded positions with the frame's own plan and action tokens as
        input (the targets' in training are theirs, too)."""
        if self.config.mar_reading == "once":
            return self.query_features(images, instructions)
        input_ids, attention_mask, labels = self.tokenize(instructions, actions, action_mask, plans=plans)
        mask = self.expand_mask(attention_mask, 1)
        h = self.llm.hidden(self.embed(self.preprocess(images), input_ids), mask)  # (B, T', C)
        first = first_label(self.expand_mask(labels, IGNORE_INDEX)) - 1
        return decoded_hidden(h, first, self.config.mar_sets)  # (B, J, C)

    def set_context(self, x_C, y_C, y_mask):
        """Install the context memory: x_C (Nc, C) backbone features (per-position reading: (Nc, J, C)), y_C
        (Nc, mar_y_width) normalised actions zero-padded, y_mask (Nc, mar_y_width) bool. Computed without
        gradient (docs/design.md, "The context memory")."""
        c = self.config
        want = (c.llm.hidden,) if c.mar_reading == "once" else (c.mar_sets, c.llm.hidden)
        if tuple(x_C.shape[1:]) != want:
            raise ValueError(f"set_context: x_C of shape {tuple(x_C.shape)}, expected (Nc, "
                             f"{', '.join(map(str, want))}) for MAR's {c.mar_reading} reading")
        w = self.llm.lm_head.weight
        self.context = (x_C.detach().to(w.device, w.dtype), y_C.detach().to(w.device, w.dtype),
                        y_mask.to(w.device).bool())
        self._memory = None

    def context_memory(self) -> anp.MARMemory:
        """MAR's encoding of the installed context pairs (anp.MAR.encode_context)."""
        if self.context is None:
            raise RuntimeError("MetaVLA: MAR needs a context memory; call set_context(x_C, y_C, y_mask) first")
        # Wherever a gradient is recorded (training), the pairs are encoded again at each call, so that it reaches
        # MAR's context encoders, and nothing is kept: the weights are about to change. At inference (eval mode,
        # no gradient) the memory is encoded once and kept until set_context installs other pairs.
        if self.training or torch.is_grad_enabled():
            self._memory = None
            return encode_memory(self)
        if self._memory is None:
            self._memory = encode_memory(self)
        return self._memory

    def mar_vector(self, x_T, y_T=None, y_T_mask=None):
        """m = MAR(x_T; context memory), (B, dm) or per position (B, J, dm), and the KL (stochastic, training)."""
        return self.mar(x_T, self.context_memory(), y_T=y_T, y_T_mask=y_T_mask)

    # -- the forward pass ---------------------------------------------------------------------------------

    def forward(self, pixel_values, input_ids, attention_mask=None, labels=None, mar_vector=None,
                all_logits: bool = True) -> VLAOutput:
        """Logits over the multimodal sequence; with labels also the loss and OpenVLA's metrics.

        `mar_vector` (B, dm) overrides MAR's output (the hook): logits = W h + W_m m at every position.
        `all_logits=False` (training, with labels): the LM head runs only at the positions that predict a
        label (13 of the tiny run's ~45) and `logits` is None; the loss and metrics are the same numbers, and
        the step is cheaper by the head's work at the other positions (docs/tiny_run.md).
        """
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        mask = self.expand_mask(attention_mask, 1)
        h = self.llm.hidden(self.embed(pixel_values, input_ids), mask)  # (B, 1 + P + T - 1, C)
        full_labels = None if labels is None else self.expand_mask(labels, IGNORE_INDEX)
        # x_T: the hidden state at the position that predicts the first label, the first plan token or, without a
        # plan, the first action token (docs/design.md, "The context memory"): one before the first label, or the
        # last real token when there are no labels (inference).
        query = mask.sum(1) - 1 if full_labels is None else first_label(full_labels) - 1  # (B,)
        x_T = hidden_at(h, query)  # (B, C)
        kl, bias = None, None  # bias: W_m m, (B, 1, V) the same at every position, or (B, J, V) at the J decoded ones
        if mar_vector is not None:
            bias = self.mar_head(mar_vector)[:, None]
        elif self.mar is not None:
            y_T, y_T_mask = (None, None) if full_labels is None else label_actions(full_labels, self)
            if self.config.mar_reading == "per-position":
                m, kl = self.mar_vector(decoded_hidden(h, query, self.config.mar_sets), y_T, y_T_mask)  # (B, J, dm)
            else:
                m, kl = self.mar_vector(x_T, y_T, y_T_mask)
                m = m[:, None]  # (B, 1, dm)
            bias = self.mar_head(m)
        out = VLAOutput(logits=None, kl=kl, x_T=x_T)
        if all_logits or full_labels is None:
            out.logits = self.llm.lm_head(h)  # (B, T', V)
            if bias is not None:
                grid = torch.arange(len(h), device=h.device)[:, None], torch.arange(h.shape[1], device=h.device)[None]
                out.logits = out.logits + mar_bias_at(bias, query, *grid)  # (B, 1) rows by (1, T') positions
        if full_labels is None:
            return out
        metrics = vla_metrics(self, h, out.logits, full_labels, bias, query)
        out.ce, out.action_accuracy, out.l1_loss, out.plan_ce = metrics
        # eq. (2) per token: -ELBO / N_y = (sum of -log p(y_T | x_T, r_T, z) + KL) / N_y, N_y the batch's action
        # labels (B x 7 actions and EOS): one KL for the batch (one target set, one z), divided as the NLL is.
        # The plan tokens' CE is the toy curriculum's own term (toy_curriculum.py, "Plans"), beside eq. (2).
        nll = out.ce  # mean over the action labels
        n_y = ((full_labels != IGNORE_INDEX) & ~plan_positions(full_labels, self.config.plan_tokens)).sum()
        kl_term = 0.0 if kl is None else kl / n_y
        plan_term = 0.0 if out.plan_ce is None else out.plan_ce
        out.loss = nll + kl_term + plan_term
        return out

    # -- acting -------------------------------------------------------------------------------------------

    # inference_mode, not no_grad: it spares every op autograd's bookkeeping (docs/benchmarks.md), and no tensor
    # of it is saved for a backward (context_memory reuses its kept memory only where no gradient is recorded).
    @torch.inference_mode()
    def predict_action(self, images, instructions, unnorm_key=None, return_plan=False):
        """Greedy actions for a batch of observations: images uint8 (B, H, W, 3) upright (or one (H, W, 3))
        and instructions (a list, or one string), any size: the pixels are OpenVLA's for that frame (the centre
        crop when config.center_crop, see from_pretrained, then the HF processor's resize). Returns
        un-normalised actions (B, A) (or (A,)) in the dataset's convention (LIBERO: gripper 1 = open, 0 = close;
        the environment adapter maps it back). With plan tokens (config.plan_tokens = n) the plan is decoded
        first; `return_plan` also returns its token ids, (B, n) (or (n,)).

        Prefill [BOS, patches, prompt] once, MAR once on x_T, then the tokens with the KV cache (`greedy_tokens`).
        """
        single = isinstance(instructions, str)
        images, instructions = as_batch(images, instructions)
        key = resolve_unnorm_key(self.dataset_statistics, unnorm_key)
        stats = self.dataset_statistics[key]["action"]
        A, n_plan = len(stats["q01"]), self.config.plan_tokens
        check_decoded_positions(self, key, A)
        was_training = self.training
        if was_training:  # eval() walks every module (docs/benchmarks.md): only when needed
            self.eval()
        ids = greedy_tokens(self, images, instructions, n_plan + A)  # (B, n_plan + A)
        if was_training:
            self.train()
        actions = unnormalize(self.action_tokenizer.decode(ids[:, n_plan:]), stats)
        if not return_plan:
            return actions[0] if single else actions
        plans = ids[:, :n_plan]  # (B, n_plan)
        return (actions[0], plans[0]) if single else (actions, plans)

    # -- checkpoints ---------------------------------------------------------------------------------------

    def save_pretrained(self, path, max_shard_bytes: int = 5 * 1024**3, extra_files: dict | None = None):
        """Write the checkpoint directory atomically (temporary directory, then rename; `save_metavla`)."""
        save_metavla(self, path, max_shard_bytes, extra_files)

    @classmethod
    def from_pretrained(cls, path, dtype=None, device="cpu", **overrides) -> MetaVLA:
        """Load our checkpoint directory, or an OpenVLA HF directory unchanged, or `hf:org/name` (downloaded
        into the hub cache when huggingface_hub is installed and online). `overrides` change config
        fields that do not touch stored weights (e.g. center_crop; checkpoint_center_crop says which it loads
        with)."""
        path = loading.resolve_path(path)
        config_json = loading.read_json(path / "config.json")
        if "metavla" in config_json:
            return load_metavla(cls, path, config_json["metavla"], dtype, device, overrides)
        return load_openvla(cls, path, config_json, dtype, device, overrides)


# ----------------------------------------------------------------------------------------------------
# 3. Tokenising a batch (OpenVLA's prismatic/vla/datasets/datasets.py, RLDSBatchTransform)


def token_rows(tokenizer, action_tokenizer: ActionTokenizer, config: MetaVLAConfig, instructions, actions=None,
               action_mask=None, template: str = PROMPT, plans=None, device=None):
    """Prompts (+ normalised actions, + EOS) -> input_ids, attention_mask, labels (B, T), right-padded, on `device`.

    Labels cover exactly the action tokens and EOS, as OpenVLA's RLDSBatchTransform sets them; `action_mask`
    (B, A) marks the real dimensions of zero-padded actions (a 7-DoF sample in a batch that also holds 14-DoF
    ones). With `config.plan_tokens` = n, the plan's token ids `plans` (B, n) come first: [plan, action, EOS].
    """
    n_plan = config.plan_tokens
    if actions is not None and n_plan and (plans is None or np.shape(plans) != (len(instructions), n_plan)):
        raise ValueError(f"tokenize: this model names a plan before its action (plan_tokens {n_plan}); expected "
                         f"plans of shape ({len(instructions)}, {n_plan}), got "
                         f"{None if plans is None else np.shape(plans)}")
    rows, label_rows = [], []
    for i, instruction in enumerate(instructions):
        ids = prompt_ids(tokenizer, instruction, template)
        if actions is None:
            rows.append(ids)
            continue
        a = np.asarray(actions[i])
        if action_mask is not None:
            a = a[np.asarray(action_mask[i], dtype=bool)]
        plan = [int(t) for t in plans[i]] if n_plan else []
        tail = plan + action_tokenizer.encode(a).tolist() + [config.eos_id]
        rows.append(ids + tail)
        label_rows.append([IGNORE_INDEX] * len(ids) + tail)
    T = max(map(len, rows))
    input_ids = torch.full((len(rows), T), config.pad_id, dtype=torch.long)
    attention_mask = torch.zeros(len(rows), T, dtype=torch.long)
    labels = torch.full((len(rows), T), IGNORE_INDEX, dtype=torch.long) if actions is not None else None
    for i, ids in enumerate(rows):
        input_ids[i, :len(ids)] = torch.tensor(ids)
        attention_mask[i, :len(ids)] = 1
        if labels is not None:
            labels[i, :len(ids)] = torch.tensor(label_rows[i])
    return input_ids.to(device), attention_mask.to(device), None if labels is None else labels.to(device)


# ----------------------------------------------------------------------------------------------------
# 4. MAR's memory, and the per-position reading (docs/design.md, "MAR's reading"): PerPositionMAR's inputs, W_m m


def encode_memory(model: MetaVLA) -> anp.MARMemory:
    """MAR's memory of `model.context`: one context set, or with the per-position reading one per decoded position
    (position_sets)."""
    x_C, y_C, y_mask = model.context
    if model.config.mar_reading == "once":
        return model.mar.encode_context(x_C, y_C, y_mask)
    x_sets, set_mask = position_sets(x_C, y_mask, model.config.plan_tokens)
    return model.mar.encode_context(x_sets, y_C, y_mask, set_mask)


def position_sets(x_C, y_mask, n_plan: int):
    """The context frames' features per decoded position, x_C (Nc, J, C) -> MAR's J sets (J, Nc, C), set j every
    frame's hidden state at its j-th decoded position; and which frames have a j-th position, (J, Nc): a frame
    with a shorter action (7 of 14 dims) decodes fewer tokens."""
    x_C = x_C.transpose(0, 1)  # (J, Nc, C)
    decoded = n_plan + y_mask.sum(1)  # (Nc,)
    return x_C, torch.arange(len(x_C), device=x_C.device)[:, None] < decoded[None]  # (J, Nc)


def decoded_hidden(h, query, J: int):
    """h (B, T', C) at the J decoded positions from `query` (B,), the position before the first decoded token,
    on -> (B, J, C). A position past the sequence (without labels only the first is real) takes the last one; MAR
    masks it, or its bias lands on padding."""
    reads = query[:, None] + torch.arange(J, device=query.device)  # (B, J)
    return hidden_at(h, reads.clamp(max=h.shape[1] - 1))


def mar_bias_at(bias, query, rows, positions):
    """W_m m for the logits at (rows, positions), two index tensors of one (broadcast) shape -> (..., V). bias
    (B, 1, V) applies at every position; (B, J, V) at the J positions after `query` (B,), and 0 elsewhere."""
    if bias.shape[1] == 1:
        return bias[rows, 0]
    j = positions - query[rows]  # the decoded position each logit row predicts from
    inside = (j >= 0) & (j < bias.shape[1])
    return bias[rows, j.clamp(0, bias.shape[1] - 1)] * inside[..., None]


# ----------------------------------------------------------------------------------------------------
# 5. The loss's pieces and OpenVLA's metrics (vla-scripts/finetune.py)


def hidden_at(h, positions):
    """h (B, T, C) at one position per sample, positions (B,) -> (B, C): x_T, or a context pair's x_C; or at
    several, positions (B, J) -> (B, J, C)."""
    rows = torch.arange(len(h), device=h.device)
    return h[rows.view(-1, *[1] * (positions.dim() - 1)), positions]


def first_label(labels):
    """labels (B, T) -> (B,): each row's first labelled position (the first token it is asked to predict)."""
    return (labels != IGNORE_INDEX).long().argmax(1)


def plan_positions(labels, n_plan: int):
    """(B, T) bool: the first `n_plan` labelled tokens of each row, the plan that precedes the action."""
    labelled = labels != IGNORE_INDEX
    return labelled & (labelled.long().cumsum(1) <= n_plan)


def action_positions(labels, action_tokenizer: ActionTokenizer, n_plan: int = 0):
    """(B, T) bool: the labelled action tokens (ids above `begin_id`; not EOS, not the plan)."""
    return (labels > action_tokenizer.begin_id) & ~plan_positions(labels, n_plan)


def label_actions(full_labels, model: MetaVLA):
    """Normalised target actions y_T (B, mar_y_width) decoded from the labels (bin centres), + mask."""
    B, W = full_labels.shape[0], model.config.mar_y_width
    is_action = action_positions(full_labels, model.action_tokenizer, model.config.plan_tokens)
    counts = is_action.sum(1)
    y = torch.zeros(B, W, device=full_labels.device, dtype=model.llm.lm_head.weight.dtype)
    y_mask = torch.arange(W, device=full_labels.device)[None] < counts[:, None]
    y[y_mask] = model.action_tokenizer.decode_torch(full_labels[is_action]).to(y.dtype)
    return y, y_mask


def vla_metrics(model: MetaVLA, h, logits, full_labels, bias, query):
    """MetaVLA.forward's metrics: from all its `logits` (imitation_metrics) or, when it computed none, from the LM
    head at the labelled positions only, W h + W_m m there (labelled_metrics) -> (ce, accuracy, l1, plan_ce)."""
    if logits is not None:
        return imitation_metrics(logits, full_labels, model.action_tokenizer, model.config.plan_tokens)
    target = full_labels[:, 1:]  # position t predicts token t + 1
    labelled = target != IGNORE_INDEX  # (B, T' - 1)
    rows = model.llm.lm_head(h[:, :-1][labelled])  # (N, V)
    if bias is not None:
        where = labelled.nonzero()  # (N, 2): sample, position
        rows = rows + mar_bias_at(bias, query, where[:, 0], where[:, 1])
    return labelled_metrics(rows, target, model.action_tokenizer, model.config.plan_tokens)


def imitation_metrics(logits, labels, action_tokenizer: ActionTokenizer, n_plan: int = 0):
    """OpenVLA's `vla-scripts/finetune.py`: the CE over labelled tokens (actions + EOS), and accuracy and
    L1 over action tokens only (ids above `begin_id`, EOS excluded), L1 between decoded bin centres.
    logits (B, T, V) and labels (B, T) are aligned with the input: position t predicts token t + 1.
    With `n_plan` plan tokens before the action: their CE apart (else None), and no plan token in the others."""
    target = labels[:, 1:]
    return labelled_metrics(logits[:, :-1][target != IGNORE_INDEX], target, action_tokenizer, n_plan)


def labelled_metrics(rows, target, action_tokenizer: ActionTokenizer, n_plan: int = 0):
    """`imitation_metrics` from the logits of the labelled positions only: rows (N, V), one per
    labelled entry of target (B, T) in row-major order (`logits[target != IGNORE_INDEX]`)."""
    labelled = target != IGNORE_INDEX
    goal = target[labelled]  # (N,)
    nll = F.cross_entropy(rows.float(), goal, reduction="none")  # (N,) per labelled token
    plan = plan_positions(target, n_plan)[labelled]  # (N,)
    ce = nll[~plan].mean()
    plan_ce = nll[plan].mean() if n_plan else None
    with torch.no_grad():
        is_action = action_positions(target, action_tokenizer, n_plan)[labelled]  # (N,)
        pred, want = rows[is_action].argmax(-1), goal[is_action]
        accuracy = (pred == want).float().mean()
        decode = action_tokenizer.decode_torch
        l1 = (decode(pred) - decode(want)).abs().mean()
    return ce, accuracy, l1, plan_ce


# ----------------------------------------------------------------------------------------------------
# 6. Acting: greedy decoding with the KV cache, then the dataset's statistics


def as_batch(images, instructions) -> tuple[np.ndarray, list]:
    """predict_action's input as a batch: images (B, H, W, 3) and B instructions, or one (H, W, 3) and a string."""
    images = np.asarray(images)
    if isinstance(instructions, str):
        images, instructions = images[None], [instructions]
    if images.ndim != 4 or images.shape[-1] != 3 or len(images) != len(instructions):
        raise ValueError(f"predict_action: expected images (B, H, W, 3) for {len(instructions)} instructions, "
                         f"got {images.shape}")
    return images, instructions


def check_decoded_positions(model: MetaVLA, key: str, A: int) -> None:
    """Read per position, MAR has a set for each of the model's decoded positions and no more: actions of `key`'s
    A dimensions must fit them."""
    n_plan = model.config.plan_tokens
    if isinstance(model.mar, anp.PerPositionMAR) and n_plan + A > model.config.mar_sets:
        raise ValueError(f"predict_action: {key}'s actions have {A} dimensions; this model's MAR reads at "
                         f"{model.config.mar_sets} decoded positions ({n_plan} plan + {model.config.action_dim} "
                         "action tokens)")


def greedy_tokens(model: MetaVLA, images, instructions, n_tokens: int) -> np.ndarray:
    """Prefill [BOS, patches, prompt] once into a KVCache, then decode `n_tokens` greedily, each a step of the
    cache with W_m m added to its logits: m = MAR(x_T) once, or with the per-position reading MAR at each decoded
    position from its own set of the memory -> token ids (B, n_tokens)."""
    input_ids, attention_mask, _ = model.tokenize(instructions)
    mask = model.expand_mask(attention_mask, 1)
    cache = KVCache()
    h = model.llm.hidden(model.embed(model.preprocess(images), input_ids), mask, cache)  # (B, T', C)
    x_T = hidden_at(h, mask.sum(1) - 1)  # (B, C)
    per_position = isinstance(model.mar, anp.PerPositionMAR)
    memory = model.context_memory() if model.mar is not None else None
    # W_m m (B, V): once per action, or at each decoded position from its own set of the memory
    if memory is None:
        bias = 0.0
    else:
        bias = model.mar_head(model.mar.at_position(x_T, memory, 0) if per_position else model.mar(x_T, memory)[0])
    logits = model.llm.lm_head(x_T) + bias
    tokens = []
    for step in range(n_tokens):
        # Only the base vocabulary's last n_bins ids are actions; OpenVLA takes a plain argmax too.
        next_id = logits.argmax(-1)  # (B,)
        tokens.append(next_id)
        if step + 1 < n_tokens:
            h = model.llm.hidden(model.llm.embed_tokens(next_id[:, None]), torch.ones_like(next_id[:, None]), cache)
            x = h[:, -1]  # (B, C)
            if per_position:
                bias = model.mar_head(model.mar.at_position(x, memory, step + 1))
            logits = model.llm.lm_head(x) + bias
    return torch.stack(tokens, dim=1).cpu().numpy()  # (B, n_tokens)


def resolve_unnorm_key(statistics: dict, unnorm_key=None) -> str:
    """The key of a checkpoint's `statistics` (MetaVLA.dataset_statistics) that un-normalises, by OpenVLA's rule: no
    key is fine when there is one dataset; a suite name also matches its `<suite>_no_noops` statistics
    (run_libero_eval.py); anything else lists the available keys."""
    keys = sorted(statistics)
    if unnorm_key is None:
        if len(keys) == 1:
            return keys[0]
        raise KeyError(f"unnorm_key: this checkpoint has statistics for {keys}; pass one of them" if keys else
                       "unnorm_key: this checkpoint has no dataset statistics (dataset_statistics.json)")
    for candidate in (unnorm_key, f"{unnorm_key}_no_noops"):
        if candidate in statistics:
            return candidate
    raise KeyError(f"unnorm_key {unnorm_key!r} is not in the checkpoint's statistics; available: {keys}")


def unnormalize(actions, stats) -> np.ndarray:
    """BOUNDS_Q99 inverse (OpenVLA's predict_action), via data.py where normalisation lives."""
    import data

    return data.unnormalize_actions(actions, stats)


# ----------------------------------------------------------------------------------------------------
# 7. Taking MAR's context apart (evaluate.py --mar off, --context shuffled; docs/design.md, "Taking the context
#    apart")


def without_mar(model: MetaVLA) -> MetaVLA:
    """The same weights with MAR removed: logits = W h, without W_m m. If the context mattered, the policy acts
    differently now."""
    model.mar, model.mar_head, model.context, model._memory = None, None, None, None
    model.config = replace(model.config, mar=False, mar_stochastic=False)
    return model


def shuffle_context(model: MetaVLA, seed: int) -> MetaVLA:
    """The context memory with its actions permuted across its pairs (a seeded permutation): each x_C keeps its
    place, its y_C (and mask) come from another pair. A MAR that reads which actions go with which observations
    now reads noise; one that ignores them acts as before."""
    if model.context is None:
        raise ValueError("shuffle_context: this model has no context memory")
    x_C, y_C, y_mask = model.context
    perm = torch.randperm(len(x_C), generator=torch.Generator().manual_seed(seed)).to(y_C.device)
    model.set_context(x_C, y_C[perm], y_mask[perm])
    return model


# ----------------------------------------------------------------------------------------------------
# 8. Checkpoints: our directory (docs/design.md, "Checkpoints") and OpenVLA's HF directory (openvla_hf.py)


def save_metavla(model: MetaVLA, path, max_shard_bytes: int, extra_files: dict | None = None) -> None:
    """config.json, the weights in shards of at most `max_shard_bytes`, dataset_statistics.json, the context memory
    (with MAR), the tokenizer, and `extra_files` ({name: write(path)}), swapped into `path` at once
    (loading.atomic_directory)."""
    def write(tmp: Path):
        loading.write_json(tmp / "config.json", {"metavla": model.config.to_dict()})
        loading.save_sharded({k: v for k, v in model.state_dict().items()}, tmp, max_shard_bytes)
        loading.write_json(tmp / "dataset_statistics.json", model.dataset_statistics)
        if model.context is not None:
            x_C, y_C, y_mask = model.context
            loading.save_tensors({"x_C": x_C, "y_C": y_C, "y_mask": y_mask}, tmp / "context_memory.safetensors")
        if isinstance(model.tokenizer, SentencePieceTokenizer):
            (tmp / "tokenizer.model").write_bytes(model.tokenizer.model_proto)
        for name, write_file in (extra_files or {}).items():
            write_file(tmp / name)
    loading.atomic_directory(path, write)


def load_metavla(cls, path: Path, cfg: dict, dtype, device, overrides) -> MetaVLA:
    """Our checkpoint directory, its config.json's "metavla" fields `cfg`, as `cls` (MetaVLA.from_pretrained)."""
    config = replace(MetaVLAConfig.from_dict(cfg), **overrides)
    tokenizer = SentencePieceTokenizer(path / "tokenizer.model") if config.tokenizer == "sentencepiece" else None
    files = loading.checkpoint_files(path)
    stored = loading.stored_dtype(files)
    model = loading.load_into(lambda: cls(config, tokenizer), files, None, dtype or stored, device)
    model.dataset_statistics = loading.read_json(path / "dataset_statistics.json")
    memory = path / "context_memory.safetensors"
    if config.mar:
        if not memory.exists():
            raise loading.CheckpointError(f"{memory}: missing (a MetaVLA checkpoint with MAR stores its context "
                                          "memory)")
        t = loading.load_tensors(memory, ("x_C", "y_C", "y_mask"))
        model.set_context(t["x_C"], t["y_C"], t["y_mask"])
    return model


def load_openvla(cls, path: Path, cfg: dict, dtype, device, overrides) -> MetaVLA:
    """An OpenVLA HF checkpoint directory (config.json, shards, tokenizer.model, ...), its config.json `cfg`, as
    `cls`: every key consumed or skipped by name (openvla_hf.openvla_key_table)."""
    fields_, files = openvla_hf.config_fields(path, cfg)
    config = replace(MetaVLAConfig(**fields_), **overrides)
    tokenizer = openvla_hf.tokenizer(path)
    model = loading.load_into(lambda: cls(config, tokenizer), files, openvla_hf.openvla_key_table(config),
                              dtype or loading.stored_dtype(files), device)
    model.dataset_statistics = openvla_hf.dataset_statistics(path, cfg)
    return model


def checkpoint_center_crop(path) -> tuple[bool, str]:
    """MetaVLA.from_pretrained(path)'s centre crop without overrides, and why, read from config.json alone (no
    weights): ours store the setting, an OpenVLA directory goes by openvla_crops. The centre crop of 0.9 area is on
    for OpenVLA's LIBERO fine-tunes (a dataset_statistics.json beside the weights; run_libero_eval.py's
    center_crop=True) and for our own runs trained with crops; off for the base openvla-7b, whose predict_action
    sees the whole frame."""
    path = Path(path)
    cfg = loading.read_json(path / "config.json")
    if "metavla" in cfg:
        on = MetaVLAConfig.from_dict(cfg["metavla"]).center_crop
        return on, f"config.json says center_crop {str(on).lower()} (the checkpoint's own setting)"
    return openvla_hf.openvla_crops(path)


def torch_device(name: str | None) -> torch.device:
    """A device name from the command line -> torch.device: cpu, cuda or cuda:N, CUDA only where torch finds
    it; None = cuda if available, else cpu. A ValueError names what was wrong, before any weights load."""
    if not name:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:  # torch's own message lists every device type it knows
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name}: expected cpu, cuda or cuda:N")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{name}: torch finds no CUDA device (torch.cuda.is_available() is False); use cpu")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise ValueError(f"{name}: torch finds {torch.cuda.device_count()} CUDA device(s)")
    return device
