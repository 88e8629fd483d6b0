"""MetaVLA model: an OpenVLA-style vision-language-action model written from scratch, with the hook for MAR.

Read top to bottom:
  1. configuration (`ViTConfig`, `LlamaConfig`, `MetaVLAConfig` with the `tiny()` / `openvla_7b()` presets)
  2. tokenizers: text (byte-level for tiny models, SentencePiece for real weights) and OpenVLA's
     `ActionTokenizer` (256 bins over [-1, 1] mapped onto the last 256 ids of the vocabulary)
  3. the vision tower (`ViT`: DINOv2-with-registers, SigLIP and the tiny tower) and the fused projector
  4. the Llama decoder (RMSNorm, rotate-half RoPE, SwiGLU, grouped-query attention, KV cache)
  5. LoRA
  6. `MetaVLA`: vision -> projector -> [BOS, patches, prompt, actions, EOS] -> Llama -> [h ; m] -> LM head,
     with the loss and metrics of OpenVLA's fine-tuning script and batched `predict_action`
  7. checkpoints: our directory format and transformers-Llama directories through explicit key
     tables (`loading.py` holds the streaming safetensors reader and the crash-safe directories)
  8. the OpenVLA HF directory (`openvla/openvla-7b` and its LIBERO fine-tunes): config mapping, the timm-id
     table and the key table, beside the Llama one

What it leaves out: training (train.py), data and the image pipeline (data.py), MAR itself (anp.py),
FlashAttention (we call `F.scaled_dot_product_attention`, which picks a fused kernel when it can).

References: MetaVLA paper sec. 3.2.1 (MAR fused before the LM head); OpenVLA (Kim et al. 2024)
`prismatic/vla/action_tokenizer.py`, `prismatic/extern/hf/modeling_prismatic.py`,
`vla-scripts/finetune.py`; Llama-2 (Touvron et al. 2023) in transformers' `modeling_llama.py` layout;
timm `vision_transformer.py`. The OpenVLA facts each line relies on are named at the line.

Shape legend: B batch, T tokens, S cached key slots, C width, nh heads, nkv key/value heads, hs head
size, P patches, A action dims, V vocabulary, dm MAR vector width.
"""
from __future__ import annotations

import re
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import anp
import loading

IGNORE_INDEX = -100  # label value that cross-entropy skips (PyTorch / HF convention)


# ----------------------------------------------------------------------------------------------------
# 1. Configuration


@dataclass
class ViTConfig:
    """One vision tower. `feature_layer` is the block whose output we return (negative counts from the
    end): OpenVLA takes the second-to-last block (-2), without the final norm (OpenVLA's
    `featurizer.get_intermediate_layers(n={len(blocks) - 2})`, prismatic/models/backbones/vision/dinosiglip_vit.py)."""

    image_size: int = 224
    patch_size: int = 14
    dim: int = 1024
    depth: int = 24
    heads: int = 16
    mlp_dim: int = 4096
    class_token: bool = True
    registers: int = 0
    layer_scale: bool = False  # DINOv2 multiplies each residual branch by a learned per-channel scale
    gelu: str = "exact"  # "exact" (erf) or "tanh"
    feature_layer: int = -2
    ln_eps: float = 1e-6
    mean: tuple = (0.485, 0.456, 0.406)  # per-channel normalisation applied by data.preprocess_images
    std: tuple = (0.229, 0.224, 0.225)

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(f"ViTConfig: image_size {self.image_size} must be a multiple of patch_size {self.patch_size}")
        if self.dim % self.heads:
            raise ValueError(f"ViTConfig: dim {self.dim} must be divisible by heads {self.heads}")
        if not -self.depth <= self.feature_layer < self.depth:
            raise ValueError(f"ViTConfig: feature_layer {self.feature_layer} is outside a {self.depth}-block tower")
        if self.gelu not in ("exact", "tanh"):
            raise ValueError(f"ViTConfig: gelu must be 'exact' or 'tanh', got {self.gelu!r}")
        self.mean, self.std = tuple(self.mean), tuple(self.std)

    @property
    def n_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def n_blocks_used(self) -> int:
        """Blocks we build and run: everything after the feature layer would never be used."""
        return self.feature_layer % self.depth + 1


@dataclass
class LlamaConfig:
    vocab_size: int = 32064  # padded vocabulary (embedding rows)
    hidden: int = 4096
    layers: int = 32
    heads: int = 32
    kv_heads: int = 32  # < heads means grouped-query attention
    intermediate: int = 11008
    rope_theta: float = 10000.0
    rms_eps: float = 1e-6
    tie_embeddings: bool = False

    def __post_init__(self):
        if self.hidden % self.heads:
            raise ValueError(f"LlamaConfig: hidden {self.hidden} must be divisible by heads {self.heads}")
        if self.heads % self.kv_heads:
            raise ValueError(f"LlamaConfig: heads {self.heads} must be a multiple of kv_heads {self.kv_heads}")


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
            raise ValueError("MetaVLAConfig: fused towers must share image_size and patch_size (their patches are concatenated)")
        if self.tokenizer not in ("byte", "sentencepiece"):
            raise ValueError(f"MetaVLAConfig: tokenizer must be 'byte' or 'sentencepiece', got {self.tokenizer!r}")
        if self.base_vocab > self.llm.vocab_size:
            raise ValueError(f"MetaVLAConfig: base_vocab {self.base_vocab} exceeds the embedding rows {self.llm.vocab_size}")
        if self.n_bins >= self.base_vocab:
            raise ValueError(f"MetaVLAConfig: {self.n_bins} action bins do not fit below base_vocab {self.base_vocab}")
        if self.mar_y_width < self.action_dim:
            raise ValueError(f"MetaVLAConfig: mar_y_width {self.mar_y_width} is smaller than action_dim {self.action_dim}")
        if self.plan_tokens < 0:
            raise ValueError(f"MetaVLAConfig: plan_tokens must be 0 (none) or more, got {self.plan_tokens}")
        if self.mar_reading not in MAR_READINGS:
            raise ValueError(f"MetaVLAConfig: mar_reading must be one of {', '.join(MAR_READINGS)}, got {self.mar_reading!r}")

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
            text = dict(tokenizer="sentencepiece", base_vocab=text_vocab + 256, bos_id=1, eos_id=2, pad_id=text_vocab + 256)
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
# 2. Tokenizers


class ByteTokenizer:
    """UTF-8 bytes as ids 3..258 after three specials; ids 259..514 are the 256 action ids, which are the
    *last* 256 ids of the vocabulary, exactly where OpenVLA puts them for Llama (base vocab - bin)."""

    pad_id, bos_id, eos_id = 0, 1, 2
    n_special = 3
    vocab_size = n_special + 256 + 256
    space_id = None  # no SentencePiece lone-space token: the prompt itself ends with a space byte

    def encode(self, text: str) -> list[int]:
        return [b + self.n_special for b in text.encode("utf-8")]

    def decode(self, ids) -> str:
        return bytes(i - self.n_special for i in ids if self.n_special <= i < self.n_special + 256).decode("utf-8", "replace")


class SentencePieceTokenizer:
    """A SentencePiece model: the Llama-2 tokenizer (`tokenizer.model`, whose lone "▁" space piece is
    token 29871) or a small one from `train_sentencepiece`. `model` is a file path or the model's bytes."""

    def __init__(self, model):
        try:
            import sentencepiece
        except ImportError as e:
            raise ImportError("reading tokenizer.model needs sentencepiece: pip install sentencepiece") from e
        self.model_proto = model if isinstance(model, bytes) else Path(model).read_bytes()  # saved with checkpoints
        self.sp = sentencepiece.SentencePieceProcessor(model_proto=self.model_proto)
        self.bos_id, self.eos_id = self.sp.bos_id(), self.sp.eos_id()
        self.space_id = self.sp.piece_to_id("\u2581")  # 29871 in Llama-2
        self.vocab_size = self.sp.get_piece_size()

    def encode(self, text: str) -> list[int]:
        return self.sp.encode(text)

    def decode(self, ids) -> str:
        return self.sp.decode([int(i) for i in ids if i < self.vocab_size])


def train_sentencepiece(lines, vocab_size: int, symbols=()) -> bytes:
    """A BPE model with Llama-2's trainer settings (byte fallback, so any text encodes; identity normaliser;
    dummy prefix; split digits; <unk> 0, <s> 1, </s> 2, no pad piece) on `lines` -> the model's bytes.
    `hard_vocab_limit=False`: a small corpus stops the trainer before `vocab_size` pieces. Deterministic.
    `symbols`: strings that always come out as one piece, spaces written as U+2581 ("\u2581red\u2581box")."""
    import io

    import sentencepiece as spm

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(lines), model_writer=buf, model_type="bpe", vocab_size=vocab_size,
        hard_vocab_limit=False, byte_fallback=True, split_digits=True, normalization_rule_name="identity",
        add_dummy_prefix=True, remove_extra_whitespaces=False, allow_whitespace_only_pieces=True,
        character_coverage=1.0, unk_id=0, bos_id=1, eos_id=2, pad_id=-1, num_threads=1, seed_sentencepiece_size=100000,
        minloglevel=2, user_defined_symbols=list(symbols))
    return buf.getvalue()


PROMPT = "In: What action should the robot take to {}?\nOut:"  # OpenVLA's prompt (PurePromptBuilder, prismatic/models/backbones/llm/prompting)


def prompt_ids(tokenizer, instruction: str, template: str = PROMPT) -> list[int]:
    """[BOS] + "In: What action should the robot take to {instruction}?\\nOut: " as ids (OpenVLA's predict_action, modeling_prismatic.py).

    OpenVLA trains on the text "...\\nOut: " + action tokens; SentencePiece turns that trailing space into
    the lone-space token 29871 in front of the action ids. At inference OpenVLA's prompt ends at "Out:"
    and `predict_action` appends 29871 so that inference sees exactly the training prefix; we build the
    ids the same way for both. The byte tokenizer simply keeps the space byte. (`template`: another
    question in the same form, e.g. the tiny run's grounding stage.)
    """
    text = template.format(instruction.lower())
    if tokenizer.space_id is None:
        return [tokenizer.bos_id] + tokenizer.encode(text + " ")
    return [tokenizer.bos_id] + tokenizer.encode(text) + [tokenizer.space_id]


class ActionTokenizer:
    """OpenVLA's action discretisation (prismatic/vla/action_tokenizer.py), numpy in and out, any shape.

    edges  = linspace(-1, 1, n_bins)                       (256 edges, 255 bins)
    encode: d = digitize(clip(a, -1, 1), edges) in 1..256;  id = V - d
    decode: centres[clip(V - id - 1, 0, n_bins - 2)]        (so ids V-256 and V-255 both give +0.996)
    with V the *base* vocabulary (32000 for Llama-2).
    """

    def __init__(self, vocab_size: int, n_bins: int = 256):
        self.vocab_size, self.n_bins = vocab_size, n_bins
        self.edges = np.linspace(-1.0, 1.0, n_bins)
        self.centres = (self.edges[:-1] + self.edges[1:]) / 2.0
        # Ids strictly above this are action tokens (OpenVLA's `action_token_begin_idx`).
        self.begin_id = vocab_size - (n_bins + 1)

    def encode(self, actions) -> np.ndarray:
        d = np.digitize(np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0), self.edges)
        return (self.vocab_size - d).astype(np.int64)

    def decode(self, token_ids) -> np.ndarray:
        idx = np.clip(self.vocab_size - np.asarray(token_ids, dtype=np.int64) - 1, 0, self.n_bins - 2)
        return self.centres[idx]

    def decode_torch(self, token_ids: torch.Tensor) -> torch.Tensor:
        """The same decode on tensors (used for the L1 metric inside `forward`)."""
        centres = torch.as_tensor(self.centres, dtype=torch.float32, device=token_ids.device)
        return centres[(self.vocab_size - token_ids - 1).clamp(0, self.n_bins - 2)]


# ----------------------------------------------------------------------------------------------------
# 3. Vision: ViT towers and the fused projector (module names mirror timm's so the key tables stay short)


class LayerScale(nn.Module):
    """DINOv2's per-channel residual scale. OpenVLA's converter renamed timm's `gamma` to `scale_factor`."""

    def __init__(self, dim: int):
        super().__init__()
        self.scale_factor = nn.Parameter(torch.full((dim,), 1e-5))  # timm init_values for DINOv2

    def forward(self, x):
        return x * self.scale_factor


class ViTAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x):  # (B, N, C)
        B, N, C = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)  # 3 x (B, nh, N, hs)
        y = F.scaled_dot_product_attention(q, k, v)  # softmax(q k^T / sqrt(hs)) v, as timm
        return self.proj(y.transpose(1, 2).reshape(B, N, C))


class ViTMLP(nn.Module):
    def __init__(self, dim: int, hidden: int, gelu: str):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)
        self.approximate = "none" if gelu == "exact" else "tanh"

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate=self.approximate))


class ViTBlock(nn.Module):
    def __init__(self, c: ViTConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(c.dim, eps=c.ln_eps)
        self.attn = ViTAttention(c.dim, c.heads)
        self.ls1 = LayerScale(c.dim) if c.layer_scale else nn.Identity()
        self.norm2 = nn.LayerNorm(c.dim, eps=c.ln_eps)
        self.mlp = ViTMLP(c.dim, c.mlp_dim, c.gelu)
        self.ls2 = LayerScale(c.dim) if c.layer_scale else nn.Identity()

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, c: ViTConfig):
        super().__init__()
        self.proj = nn.Conv2d(3, c.dim, kernel_size=c.patch_size, stride=c.patch_size)

    def forward(self, x):  # (B, 3, H, W) -> (B, P, C)
        return self.proj(x).flatten(2).transpose(1, 2)


class ViT(nn.Module):
    """A timm-style ViT that returns the patch features of block `feature_layer`.

    The position embedding is added to the patches only, then [class, registers] are prepended (timm's
    `no_embed_class`, as DINOv2-reg4 and SigLIP use); the output drops those prefix tokens and applies
    no final norm, as OpenVLA's `get_intermediate_layers(n={depth - 2})` does.
    """

    def __init__(self, c: ViTConfig):
        super().__init__()
        self.config = c
        self.patch_embed = PatchEmbed(c)
        self.pos_embed = nn.Parameter(nn.init.trunc_normal_(torch.empty(1, c.n_patches, c.dim), std=0.02))  # timm's init
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.dim)) if c.class_token else None
        self.reg_token = nn.Parameter(torch.zeros(1, c.registers, c.dim)) if c.registers else None
        self.n_prefix = int(c.class_token) + c.registers
        self.blocks = nn.ModuleList(ViTBlock(c) for _ in range(c.n_blocks_used))

    def forward(self, pixels):  # (B, 3, H, W) -> (B, P, C)
        x = self.patch_embed(pixels) + self.pos_embed
        prefix = [t.expand(x.shape[0], -1, -1) for t in (self.cls_token, self.reg_token) if t is not None]
        x = torch.cat(prefix + [x], dim=1)  # (B, n_prefix + P, C)
        for block in self.blocks:
            x = block(x)
        return x[:, self.n_prefix:]


class Projector(nn.Module):
    """OpenVLA's "fused-gelu-mlp": fc1 (Dv -> 4 Dv), GELU, fc2 (4 Dv -> C), GELU, fc3 (C -> C)."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x):
        return self.fc3(F.gelu(self.fc2(F.gelu(self.fc1(x)))))


# ----------------------------------------------------------------------------------------------------
# 4. The Llama decoder (transformers' module names, so a checkpoint's keys map one to one)


class RMSNorm(nn.Module):
    """y = w * x / sqrt(mean(x^2) + eps), computed in fp32 and cast back (as transformers does)."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(x.dtype)


def rope_cos_sin(position_ids, head_size: int, theta: float, dtype):
    """Rotary embedding tables for the given positions (B, T) -> cos, sin (B, 1, T, hs).

    HF's "rotate-half" layout: the head is split in two halves [x1, x2] that rotate together, i.e. the
    frequency of channel i and channel i + hs/2 is theta^(-2i/hs). (Meta's original code interleaves
    pairs instead; transformers' converter permutes q/k weights so that this layout is equivalent.)
    """
    inv_freq = 1.0 / theta ** (torch.arange(0, head_size, 2, device=position_ids.device).float() / head_size)
    angles = position_ids.float()[..., None] * inv_freq  # (B, T, hs/2)
    emb = torch.cat([angles, angles], dim=-1)[:, None]  # (B, 1, T, hs)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def apply_rope(x, cos, sin):  # x (B, nh, T, hs)
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-x2, x1], dim=-1) * sin


class KVCache:
    """Keys and values of every layer for the slots decoded so far, created on the first write (so on the
    input's device and dtype) and grown by concatenation: we decode only a handful of action tokens."""

    def __init__(self):
        self.k, self.v = {}, {}
        self.valid = None  # (B, S) bool: which slots hold real tokens (right padding is masked out)
        self.full = True  # every slot real: a decoded token then attends to all of them, without a mask

    @property
    def length(self) -> int:
        return 0 if self.valid is None else self.valid.shape[1]

    def update(self, layer: int, k, v):  # (B, nkv, T, hs) each -> all slots so far
        if layer in self.k:
            k, v = torch.cat([self.k[layer], k], dim=2), torch.cat([self.v[layer], v], dim=2)
        self.k[layer], self.v[layer] = k, v
        return k, v


CAUSAL = "causal"  # Llama.hidden's mask when it is the plain causal one (no padding, nothing cached before)


class LlamaAttention(nn.Module):
    def __init__(self, c: LlamaConfig, layer: int):
        super().__init__()
        self.c, self.layer = c, layer
        hs = c.hidden // c.heads
        self.q_proj = nn.Linear(c.hidden, c.heads * hs, bias=False)
        self.k_proj = nn.Linear(c.hidden, c.kv_heads * hs, bias=False)
        self.v_proj = nn.Linear(c.hidden, c.kv_heads * hs, bias=False)
        self.o_proj = nn.Linear(c.heads * hs, c.hidden, bias=False)

    def forward(self, x, cos, sin, mask, cache):  # x (B, T, C); mask (B, 1, T, S) bool, True = attend, or CAUSAL or None
        B, T, C = x.shape
        hs = C // self.c.heads
        q = self.q_proj(x).view(B, T, self.c.heads, hs).transpose(1, 2)  # (B, nh, T, hs)
        k = self.k_proj(x).view(B, T, self.c.kv_heads, hs).transpose(1, 2)  # (B, nkv, T, hs)
        v = self.v_proj(x).view(B, T, self.c.kv_heads, hs).transpose(1, 2)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if cache is not None:
            k, v = cache.update(self.layer, k, v)  # (B, nkv, S, hs)
        # softmax(q k^T / sqrt(hs) + causal and padding mask) v; grouped-query attention: each group of nh / nkv
        # query heads shares one key/value head.
        causal = mask is CAUSAL
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=None if causal else mask, is_causal=causal,
                                           enable_gqa=self.c.kv_heads != self.c.heads)
        return self.o_proj(y.transpose(1, 2).reshape(B, T, C))


class LlamaMLP(nn.Module):
    """SwiGLU: down(silu(gate(x)) * up(x))."""

    def __init__(self, c: LlamaConfig):
        super().__init__()
        self.gate_proj = nn.Linear(c.hidden, c.intermediate, bias=False)
        self.up_proj = nn.Linear(c.hidden, c.intermediate, bias=False)
        self.down_proj = nn.Linear(c.intermediate, c.hidden, bias=False)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class LlamaLayer(nn.Module):
    def __init__(self, c: LlamaConfig, layer: int):
        super().__init__()
        self.input_layernorm = RMSNorm(c.hidden, c.rms_eps)
        self.self_attn = LlamaAttention(c, layer)
        self.post_attention_layernorm = RMSNorm(c.hidden, c.rms_eps)
        self.mlp = LlamaMLP(c)

    def forward(self, x, cos, sin, mask, cache):
        x = x + self.self_attn(self.input_layernorm(x), cos, sin, mask, cache)
        return x + self.mlp(self.post_attention_layernorm(x))


class Llama(nn.Module):
    """Llama-2 decoder. `Llama(c)(input_ids)` returns logits (B, T, V); `hidden()` is the trunk MetaVLA uses."""

    def __init__(self, c: LlamaConfig):
        super().__init__()
        self.config = c
        self.embed_tokens = nn.Embedding(c.vocab_size, c.hidden)
        self.layers = nn.ModuleList(LlamaLayer(c, i) for i in range(c.layers))
        self.norm = RMSNorm(c.hidden, c.rms_eps)
        self.lm_head = nn.Linear(c.hidden, c.vocab_size, bias=False)
        if c.tie_embeddings:
            self.lm_head.weight = self.embed_tokens.weight

    def hidden(self, embeds, attention_mask=None, cache: KVCache | None = None):
        """Final-norm hidden states (B, T, C) for input embeddings (B, T, C).

        attention_mask (B, T): 1 for real tokens, 0 for padding (right padding). Positions count real
        tokens only, so a padded sample sees exactly the positions it would see alone.
        """
        B, T, _ = embeds.shape
        valid = torch.ones(B, T, dtype=torch.bool, device=embeds.device) if attention_mask is None else attention_mask.bool()
        past = cache.valid if cache is not None and cache.valid is not None else valid[:, :0]
        all_valid = torch.cat([past, valid], dim=1)  # (B, S)
        position_ids = (all_valid.long().cumsum(1) - 1).clamp(min=0)[:, past.shape[1]:]  # (B, T)
        S = all_valid.shape[1]
        # Without padding the mask is SDPA's own: is_causal for a fresh sequence, none for one new token after the
        # cache (it sees every slot). Neither reads a (B, 1, T, S) mask; the numbers are the same (docs/benchmarks.md).
        full = (cache is None or cache.full) and (attention_mask is None or bool(valid.all()))
        if full and S == T:
            mask = CAUSAL
        elif full and T == 1:
            mask = None
        else:
            causal = torch.ones(T, S, dtype=torch.bool, device=embeds.device).tril(S - T)  # slot s <= query slot
            mask = (causal[None] & all_valid[:, None, :])[:, None]  # (B, 1, T, S)
        if cache is not None:
            cache.valid, cache.full = all_valid, full
        cos, sin = rope_cos_sin(position_ids, self.config.hidden // self.config.heads, self.config.rope_theta, embeds.dtype)
        x = embeds
        for layer in self.layers:
            x = layer(x, cos, sin, mask, cache)
        return self.norm(x)

    def forward(self, input_ids, attention_mask=None, cache=None):  # (B, T) -> (B, T, V)
        return self.lm_head(self.hidden(self.embed_tokens(input_ids), attention_mask, cache))

    @classmethod
    def from_pretrained(cls, path, dtype=torch.float32, device="cpu") -> Llama:
        """Load a transformers `LlamaForCausalLM` directory (config.json + safetensors, sharded or not)."""
        path = Path(path)
        hf = loading.read_json(path / "config.json")
        config = llama_config_from_hf(hf, path / "config.json")
        return loading.load_into(lambda: cls(config), loading.checkpoint_files(path), llama_key_table(""), dtype, device)


def llama_config_from_hf(hf: dict, where) -> LlamaConfig:
    """transformers' LlamaConfig fields -> ours. Missing fields fall back to transformers' defaults."""
    for key in ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "vocab_size"):
        if key not in hf:
            raise loading.CheckpointError(f"{where}: missing '{key}' (expected a transformers Llama config)")
    rope = hf.get("rope_parameters") or hf.get("rope_scaling") or {}
    if rope.get("rope_type", "default") not in ("default", None):
        raise loading.CheckpointError(f"{where}: rope scaling {rope.get('rope_type')!r} is not supported (plain RoPE only)")
    unsupported = {"attention_bias": True, "mlp_bias": True}
    for key, bad in unsupported.items():
        if hf.get(key) == bad:
            raise loading.CheckpointError(f"{where}: '{key}': {bad} is not supported (Llama-2 has no biases)")
    if hf.get("hidden_act", "silu") != "silu":
        raise loading.CheckpointError(f"{where}: 'hidden_act' {hf['hidden_act']!r}, expected 'silu' (SwiGLU)")
    if hf.get("head_dim") not in (None, hf["hidden_size"] // hf["num_attention_heads"]):
        raise loading.CheckpointError(f"{where}: 'head_dim' {hf['head_dim']} must equal hidden_size / num_attention_heads")
    return LlamaConfig(
        vocab_size=hf["vocab_size"], hidden=hf["hidden_size"], layers=hf["num_hidden_layers"],
        heads=hf["num_attention_heads"], kv_heads=hf.get("num_key_value_heads") or hf["num_attention_heads"],
        intermediate=hf["intermediate_size"], rope_theta=float(hf.get("rope_theta", rope.get("rope_theta", 10000.0))),
        rms_eps=float(hf.get("rms_norm_eps", 1e-6)), tie_embeddings=bool(hf.get("tie_word_embeddings", False)))


def llama_key_table(prefix: str) -> list[tuple[str, str | None]]:
    """transformers Llama key (under `prefix`) -> our name (`None` = dropped on purpose); `{}` is a layer index."""
    layer = [f"self_attn.{p}_proj.weight" for p in "qkvo"] + [f"mlp.{p}_proj.weight" for p in ("gate", "up", "down")] + \
            ["input_layernorm.weight", "post_attention_layernorm.weight"]
    table = [(f"{prefix}model.embed_tokens.weight", "embed_tokens.weight"),
             (f"{prefix}model.norm.weight", "norm.weight"),
             (f"{prefix}lm_head.weight", "lm_head.weight"),
             (f"{prefix}model.layers.{{}}.self_attn.rotary_emb.inv_freq", None)]  # old checkpoints store RoPE tables
    return table + [(f"{prefix}model.layers.{{}}.{k}", f"layers.{{}}.{k}") for k in layer]


# ----------------------------------------------------------------------------------------------------
# 5. LoRA (Hu et al. 2021): W x + (alpha / r) * B A x, with A ~ N(0, 1/r) and B = 0 (OpenVLA / peft "gaussian")


class LoRALinear(nn.Module):
    def __init__(self, base: nn.Linear, rank: int, alpha: float, dropout: float = 0.0):
        super().__init__()
        self.base = base
        self.scale = alpha / rank
        w = base.weight
        self.lora_A = nn.Parameter(nn.init.normal_(torch.empty(rank, base.in_features, device=w.device, dtype=w.dtype), std=1 / rank))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, rank, device=w.device, dtype=w.dtype))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return self.base(x) + (self.dropout(x) @ self.lora_A.T @ self.lora_B.T) * self.scale

    def merged(self) -> nn.Linear:
        self.base.weight.data += (self.lora_B @ self.lora_A) * self.scale
        return self.base


def apply_lora(module: nn.Module, rank: int, alpha: float | None = None, dropout: float = 0.0) -> nn.Module:
    """Wrap every nn.Linear of `module` in LoRA (alpha defaults to OpenVLA's min(rank, 16)), in place.

    OpenVLA's "all-linear" under peft 0.11.1 also wrapped lm_head and the patch-embedding convolutions;
    we wrap linear layers only (the LM head stays trainable or frozen as the caller decides).
    """
    alpha = min(rank, 16) if alpha is None else alpha
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Linear):
            setattr(module, name, LoRALinear(child, rank, alpha, dropout))
        elif not isinstance(child, LoRALinear):
            apply_lora(child, rank, alpha, dropout)
    return module


def merge_lora(module: nn.Module) -> nn.Module:
    """Fold every LoRA adapter into its base weight (W += scale * B A) and drop the adapter."""
    for name, child in list(module.named_children()):
        if isinstance(child, LoRALinear):
            setattr(module, name, child.merged())
        else:
            merge_lora(child)
    return module


# ----------------------------------------------------------------------------------------------------
# 6. MetaVLA


@dataclass
class VLAOutput:
    logits: torch.Tensor  # (B, 1 + P + T - 1, V) over [BOS, patches, rest of the prompt (+ actions)]
    loss: torch.Tensor | None = None  # ce (+ plan_ce with plan tokens) (+ kl with the stochastic path)
    ce: torch.Tensor | None = None  # "imitation loss": mean CE over action tokens + EOS (the plan's apart)
    plan_ce: torch.Tensor | None = None  # mean CE over the plan tokens (config.plan_tokens), part of `loss`
    kl: torch.Tensor | None = None  # KL(q(z|s̄_T) || q(z|s̄_C)) of the batch, summed over dz (stochastic path)
    action_accuracy: torch.Tensor | None = None
    l1_loss: torch.Tensor | None = None  # L1 of decoded bin centres, normalised [-1, 1] space
    x_T: torch.Tensor | None = None  # (B, C) hidden state at the position predicting the first label (plan or action)


# MetaVLA.ordinal_action_rows: 4 frequencies, rows of norm 1 (the default Linear rows here: about 0.6).
ORDINAL_FREQUENCIES, ORDINAL_SCALE = 4, 0.5


class MetaVLA(nn.Module):
    def __init__(self, config: MetaVLAConfig, tokenizer=None):
        super().__init__()
        self.config = config
        self.towers = nn.ModuleList(ViT(t) for t in config.towers)
        self.projector = Projector(sum(t.dim for t in config.towers), config.llm.hidden)
        self.llm = Llama(config.llm)
        self.action_tokenizer = ActionTokenizer(config.base_vocab, config.n_bins)
        if tokenizer is None:
            if config.tokenizer != "byte":
                raise ValueError("MetaVLA: a SentencePiece model needs its tokenizer (MetaVLA.from_pretrained reads tokenizer.model)")
            tokenizer = ByteTokenizer()
        self.tokenizer = tokenizer
        self.dataset_statistics: dict = {}
        self.mar, self.mar_head = None, None
        self.context = None  # (x_C, y_C, y_mask): the context memory's inputs, saved with the checkpoint
        self._memory = None  # MAR's encoding of `context`, cached for inference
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

    @torch.no_grad()
    def ordinal_action_rows(self, scale: float = ORDINAL_SCALE, seed: int = 0) -> MetaVLA:
        """Give the 256 action ids' rows of the LM head and of the input embedding an ordinal code, for a
        decoder trained from scratch (the tiny run; OpenVLA's rows come from Llama-2's last 256 pieces):

            row(v) = scale * sum_j [cos(w_j v) u_j + sin(w_j v) u'_j],   w_j = (pi / 2) 2^j,  j < 4,

        v the bin's centre in [-1, 1], u_j, u'_j fixed random orthonormal directions (C,). A hidden state
        h = a row(v*) then scores bin b with a scale^2 sum_j cos(w_j (v_b - v*)): highest at the bin of v*,
        lower the farther a bin lies from it. With random rows, a decoder must learn from data alone that
        bin 130 lies between bins 129 and 131, for each of the 256 bins; it learnt slowly (docs/design.md, "Action embeddings").
        """
        at, C = self.action_tokenizer, self.config.llm.hidden
        generator = torch.Generator().manual_seed(seed)
        basis, _ = torch.linalg.qr(torch.randn(C, 2 * ORDINAL_FREQUENCIES, generator=generator))  # (C, 2J)
        ids = torch.arange(at.begin_id + 1, self.config.base_vocab)  # (256,) the action ids
        v = torch.as_tensor(at.decode(ids.numpy()), dtype=torch.float32)  # (256,) their bins' centres
        w = torch.pi / 2 * 2.0 ** torch.arange(ORDINAL_FREQUENCIES)  # (J,)
        code = torch.cat([torch.cos(v[:, None] * w), torch.sin(v[:, None] * w)], dim=1)  # (256, 2J)
        rows = scale * code @ basis.T  # (256, C), each of norm scale * sqrt(J)
        for table in (self.llm.lm_head.weight, self.llm.embed_tokens.weight):
            table[ids] = rows.to(table)
        return self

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

    # -- taking MAR's context apart (evaluate.py --mar off, --context shuffled) ------------------------------

    def without_mar(self) -> MetaVLA:
        """The same weights with MAR removed: logits = W h, without W_m m. If the context mattered, the
        policy acts differently now."""
        self.mar, self.mar_head, self.context, self._memory = None, None, None, None
        self.config = replace(self.config, mar=False, mar_stochastic=False)
        return self

    def shuffle_context(self, seed: int) -> MetaVLA:
        """The context memory with its actions permuted across its pairs (a seeded permutation): each x_C
        keeps its place, its y_C (and mask) come from another pair. A MAR that reads which actions go with
        which observations now reads noise; one that ignores them acts as before."""
        if self.context is None:
            raise ValueError("shuffle_context: this model has no context memory")
        x_C, y_C, y_mask = self.context
        perm = torch.randperm(len(x_C), generator=torch.Generator().manual_seed(seed)).to(y_C.device)
        self.set_context(x_C, y_C[perm], y_mask[perm])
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
        """Prompts (+ normalised actions, + EOS) -> input_ids, attention_mask, labels (B, T), right-padded.

        Labels cover exactly the action tokens and EOS (OpenVLA prismatic/vla/datasets/datasets.py, RLDSBatchTransform); `action_mask` (B, A) marks the
        real dimensions of zero-padded actions (a 7-DoF sample in a batch that also holds 14-DoF ones).
        With `config.plan_tokens` = n, the plan's token ids `plans` (B, n) come first: [plan, action, EOS].
        """
        n_plan = self.config.plan_tokens
        if actions is not None and n_plan and (plans is None or np.shape(plans) != (len(instructions), n_plan)):
            raise ValueError(f"tokenize: this model names a plan before its action (plan_tokens {n_plan}); expected "
                             f"plans of shape ({len(instructions)}, {n_plan}), got {None if plans is None else np.shape(plans)}")
        rows, label_rows = [], []
        for i, instruction in enumerate(instructions):
            ids = prompt_ids(self.tokenizer, instruction, template)
            if actions is None:
                rows.append(ids)
                continue
            a = np.asarray(actions[i])
            if action_mask is not None:
                a = a[np.asarray(action_mask[i], dtype=bool)]
            plan = [int(t) for t in plans[i]] if n_plan else []
            tail = plan + self.action_tokenizer.encode(a).tolist() + [self.config.eos_id]
            rows.append(ids + tail)
            label_rows.append([IGNORE_INDEX] * len(ids) + tail)
        T = max(map(len, rows))
        input_ids = torch.full((len(rows), T), self.config.pad_id, dtype=torch.long)
        attention_mask = torch.zeros(len(rows), T, dtype=torch.long)
        labels = torch.full((len(rows), T), IGNORE_INDEX, dtype=torch.long) if actions is not None else None
        for i, ids in enumerate(rows):
            input_ids[i, :len(ids)] = torch.tensor(ids)
            attention_mask[i, :len(ids)] = 1
            if labels is not None:
                labels[i, :len(ids)] = torch.tensor(label_rows[i])
        dev = self.llm.lm_head.weight.device
        return input_ids.to(dev), attention_mask.to(dev), None if labels is None else labels.to(dev)

    # -- the forward pass ---------------------------------------------------------------------------------

    def patch_features(self, pixel_values):
        """The towers' patch features side by side: (B, 3 * towers, S, S) -> (B, P, sum Dv)."""
        per_tower = pixel_values.split(3, dim=1)  # 6 channels for the fused backbone, DINO first (OpenVLA's DinoSigLIPViTBackbone)
        return torch.cat([tower(px) for tower, px in zip(self.towers, per_tower)], dim=-1)

    def embed(self, pixel_values, input_ids):
        """[BOS, patches, rest of the prompt] embeddings (OpenVLA's layout): (B, 1 + P + T - 1, C)."""
        tok = self.llm.embed_tokens(input_ids)  # (B, T, C)
        return torch.cat([tok[:, :1], self.projector(self.patch_features(pixel_values)), tok[:, 1:]], dim=1)

    def expand_mask(self, mask, fill):
        """A per-token (B, T) tensor -> (B, 1 + P + T - 1) with `fill` at the patch positions."""
        P = self.config.n_patches
        return torch.cat([mask[:, :1], mask.new_full((mask.shape[0], P), fill), mask[:, 1:]], dim=1)

    def context_memory(self) -> anp.MARMemory:
        """MAR's encoding of the installed context pairs (anp.MAR.encode_context)."""
        if self.context is None:
            raise RuntimeError("MetaVLA: MAR needs a context memory; call set_context(x_C, y_C, y_mask) first")
        # Wherever a gradient is recorded (training), the pairs are encoded again at each call, so that it reaches
        # MAR's context encoders, and nothing is kept: the weights are about to change. At inference (eval mode,
        # no gradient) the memory is encoded once and kept until set_context installs other pairs.
        if self.training or torch.is_grad_enabled():
            self._memory = None
            return self._encode_context()
        if self._memory is None:
            self._memory = self._encode_context()
        return self._memory

    def _encode_context(self) -> anp.MARMemory:
        x_C, y_C, y_mask = self.context
        if self.config.mar_reading == "once":
            return self.mar.encode_context(x_C, y_C, y_mask)
        x_C = x_C.transpose(0, 1)  # (J, Nc, C): set j, every frame's hidden state at its j-th decoded position
        decoded = self.config.plan_tokens + y_mask.sum(1)  # (Nc,) a frame with a shorter action has fewer
        set_mask = torch.arange(len(x_C), device=x_C.device)[:, None] < decoded[None]  # (J, Nc)
        return self.mar.encode_context(x_C, y_C, y_mask, set_mask)

    def mar_vector(self, x_T, y_T=None, y_T_mask=None):
        """m = MAR(x_T; context memory), (B, dm) or per position (B, J, dm), and the KL term (stochastic
        path, training only)."""
        return self.mar(x_T, self.context_memory(), y_T=y_T, y_T_mask=y_T_mask)

    def read_hidden(self, h, query):
        """The per-position reading's inputs: h (B, T', C) at the mar_sets positions from `query` (B,), the position
        before the first decoded token, on -> (B, J, C). A position past the sequence (without labels only the
        first is real) takes the last one; MAR masks it, or its bias lands on padding."""
        reads = query[:, None] + torch.arange(self.config.mar_sets, device=query.device)  # (B, J)
        return hidden_at(h, reads.clamp(max=h.shape[1] - 1))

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
        return self.read_hidden(h, first_label(self.expand_mask(labels, IGNORE_INDEX)) - 1)  # (B, J, C)

    def set_context(self, x_C, y_C, y_mask):
        """Install the context memory: x_C (Nc, C) backbone features (per-position reading: (Nc, J, C)), y_C
        (Nc, mar_y_width) normalised actions zero-padded, y_mask (Nc, mar_y_width) bool. Computed without
        gradient (docs/design.md, "The context memory")."""
        c = self.config
        want = (c.llm.hidden,) if c.mar_reading == "once" else (c.mar_sets, c.llm.hidden)
        if tuple(x_C.shape[1:]) != want:
            raise ValueError(f"set_context: x_C of shape {tuple(x_C.shape)}, expected (Nc, {', '.join(map(str, want))}) "
                             f"for MAR's {c.mar_reading} reading")
        w = self.llm.lm_head.weight
        self.context = (x_C.detach().to(w.device, w.dtype), y_C.detach().to(w.device, w.dtype), y_mask.to(w.device).bool())
        self._memory = None

    def forward(self, pixel_values, input_ids, attention_mask=None, labels=None, mar_vector=None,
                all_logits: bool = True) -> VLAOutput:
        """Logits over the multimodal sequence; with labels also the loss and OpenVLA's metrics.

        `mar_vector` (B, dm) overrides MAR's output (the hook): logits = W h + W_m m at every position.
        `all_logits=False` (training, with labels): the LM head runs only at the positions that predict a
        label (13 of the tiny run's ~45) and `logits` is None; the loss and metrics are the same numbers, and
        the step is cheaper by the head's work at the other positions (docs/tiny_run.md).
        """
        B, T = input_ids.shape
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        mask = self.expand_mask(attention_mask, 1)
        h = self.llm.hidden(self.embed(pixel_values, input_ids), mask)  # (B, 1 + P + T - 1, C)
        full_labels = None if labels is None else self.expand_mask(labels, IGNORE_INDEX)
        # x_T: the hidden state at the position that predicts the first label, the first plan token or, without a
        # plan, the first action token (docs/design.md, "The context memory"): one before the first label, or the
        # last real token when there are no labels (inference).
        if full_labels is not None:
            query = first_label(full_labels) - 1
        else:
            query = mask.sum(1) - 1
        x_T = hidden_at(h, query)  # (B, C)
        kl, bias = None, None  # bias: W_m m, (B, 1, V) the same at every position, or (B, J, V) at the J decoded ones
        if mar_vector is not None:
            bias = self.mar_head(mar_vector)[:, None]
        elif self.mar is not None:
            y_T, y_T_mask = (self.label_actions(full_labels) if full_labels is not None else (None, None))
            if self.config.mar_reading == "per-position":
                m, kl = self.mar_vector(self.read_hidden(h, query), y_T, y_T_mask)  # (B, J, dm)
            else:
                m, kl = self.mar_vector(x_T, y_T, y_T_mask)
                m = m[:, None]  # (B, 1, dm)
            bias = self.mar_head(m)
        logits = None
        if all_logits or full_labels is None:
            logits = self.llm.lm_head(h)  # (B, T', V)
            if bias is not None:
                logits = logits + mar_bias_at(bias, query, torch.arange(B, device=h.device)[:, None],
                                              torch.arange(h.shape[1], device=h.device)[None])
        out = VLAOutput(logits=logits, kl=kl, x_T=x_T)
        if full_labels is not None:
            if logits is not None:
                metrics = imitation_metrics(logits, full_labels, self.action_tokenizer, self.config.plan_tokens)
            else:  # the LM head at the labelled positions only
                target = full_labels[:, 1:]  # position t predicts token t + 1
                labelled = target != IGNORE_INDEX  # (B, T' - 1)
                rows = self.llm.lm_head(h[:, :-1][labelled])  # (N, V)
                if bias is not None:
                    where = labelled.nonzero()  # (N, 2): sample, position
                    rows = rows + mar_bias_at(bias, query, where[:, 0], where[:, 1])
                metrics = labelled_metrics(rows, target, self.action_tokenizer, self.config.plan_tokens)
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

    def label_actions(self, full_labels):
        """Normalised target actions y_T (B, mar_y_width) decoded from the labels (bin centres), + mask."""
        B, W = full_labels.shape[0], self.config.mar_y_width
        is_action = action_positions(full_labels, self.action_tokenizer, self.config.plan_tokens)
        counts = is_action.sum(1)
        y = torch.zeros(B, W, device=full_labels.device, dtype=self.llm.lm_head.weight.dtype)
        y_mask = torch.arange(W, device=full_labels.device)[None] < counts[:, None]
        y[y_mask] = self.action_tokenizer.decode_torch(full_labels[is_action]).to(y.dtype)
        return y, y_mask

    # -- acting -------------------------------------------------------------------------------------------

    # inference_mode, not no_grad: it spares every op autograd's bookkeeping (version counters, view tracking;
    # docs/benchmarks.md). Its tensors cannot be saved for a backward, and none is: the actions leave as numpy
    # arrays, and context_memory reuses its kept memory only where no gradient is recorded.
    @torch.inference_mode()
    def predict_action(self, images, instructions, unnorm_key=None, return_plan=False):
        """Greedy actions for a batch of observations: images uint8 (B, H, W, 3) upright (or one (H, W, 3))
        and instructions (a list, or one string), any size: the pixels are OpenVLA's for that frame (the centre
        crop when config.center_crop, see from_pretrained, then the HF processor's resize). Returns
        un-normalised actions (B, A) (or (A,)) in the
        dataset's convention (LIBERO: gripper 1 = open, 0 = close; the environment adapter maps it back).
        With plan tokens (config.plan_tokens = n) the plan is decoded first; `return_plan` also returns its
        token ids, (B, n) (or (n,)).

        Prefill [BOS, patches, prompt] once, run MAR once on x_T, then decode the tokens with the KV cache.
        """
        single = isinstance(instructions, str)
        images = np.asarray(images)
        if single:
            images, instructions = images[None], [instructions]
        if images.ndim != 4 or images.shape[-1] != 3 or len(images) != len(instructions):
            raise ValueError(f"predict_action: expected images (B, H, W, 3) for {len(instructions)} instructions, got {images.shape}")
        key = self.resolve_unnorm_key(unnorm_key)
        stats = self.dataset_statistics[key]["action"]
        A, n_plan = len(stats["q01"]), self.config.plan_tokens
        was_training = self.training
        if was_training:  # eval() walks every module (docs/benchmarks.md): only when needed
            self.eval()
        input_ids, attention_mask, _ = self.tokenize(instructions)
        mask = self.expand_mask(attention_mask, 1)
        cache = KVCache()
        h = self.llm.hidden(self.embed(self.preprocess(images), input_ids), mask, cache)  # (B, T', C)
        last = mask.sum(1) - 1
        x_T = hidden_at(h, last)  # (B, C)
        per_position = self.mar is not None and self.config.mar_reading == "per-position"
        if per_position and n_plan + A > self.config.mar_sets:
            raise ValueError(f"predict_action: {key}'s actions have {A} dimensions; this model's MAR reads at "
                             f"{self.config.mar_sets} decoded positions ({n_plan} plan + {self.config.action_dim} action tokens)")
        memory = self.context_memory() if self.mar is not None else None
        # W_m m (B, V): once per action, or at each decoded position from its own set of the memory
        bias = 0.0 if memory is None else self.mar_head(self.mar.at_position(x_T, memory, 0) if per_position
                                                        else self.mar(x_T, memory)[0])
        logits = self.llm.lm_head(x_T) + bias
        tokens = []
        for step in range(n_plan + A):
            # Only the base vocabulary's last n_bins ids are actions; OpenVLA takes a plain argmax too.
            next_id = logits.argmax(-1)  # (B,)
            tokens.append(next_id)
            if step + 1 < n_plan + A:
                h = self.llm.hidden(self.llm.embed_tokens(next_id[:, None]), torch.ones_like(next_id[:, None]), cache)
                x = h[:, -1]  # (B, C)
                if per_position:
                    bias = self.mar_head(self.mar.at_position(x, memory, step + 1))
                logits = self.llm.lm_head(x) + bias
        if was_training:
            self.train()
        ids = torch.stack(tokens, dim=1).cpu().numpy()  # (B, n_plan + A)
        actions = unnormalize(self.action_tokenizer.decode(ids[:, n_plan:]), stats)
        if not return_plan:
            return actions[0] if single else actions
        plans = ids[:, :n_plan]  # (B, n_plan)
        return (actions[0], plans[0]) if single else (actions, plans)

    def resolve_unnorm_key(self, unnorm_key=None) -> str:
        """OpenVLA's rule: no key is fine when there is one dataset; a suite name also matches its
        `<suite>_no_noops` statistics (run_libero_eval.py); anything else lists the available keys."""
        keys = sorted(self.dataset_statistics)
        if unnorm_key is None:
            if len(keys) == 1:
                return keys[0]
            raise KeyError(f"unnorm_key: this checkpoint has statistics for {keys}; pass one of them" if keys else
                           "unnorm_key: this checkpoint has no dataset statistics (dataset_statistics.json)")
        for candidate in (unnorm_key, f"{unnorm_key}_no_noops"):
            if candidate in self.dataset_statistics:
                return candidate
        raise KeyError(f"unnorm_key {unnorm_key!r} is not in the checkpoint's statistics; available: {keys}")

    # -- checkpoints ---------------------------------------------------------------------------------------

    def save_pretrained(self, path, max_shard_bytes: int = 5 * 1024**3, extra_files: dict | None = None):
        """Write the checkpoint directory atomically (temporary directory, then rename)."""
        def write(tmp: Path):
            loading.write_json(tmp / "config.json", {"metavla": self.config.to_dict()})
            loading.save_sharded({k: v for k, v in self.state_dict().items()}, tmp, max_shard_bytes)
            loading.write_json(tmp / "dataset_statistics.json", self.dataset_statistics)
            if self.context is not None:
                x_C, y_C, y_mask = self.context
                loading.save_tensors({"x_C": x_C, "y_C": y_C, "y_mask": y_mask}, tmp / "context_memory.safetensors")
            if isinstance(self.tokenizer, SentencePieceTokenizer):
                (tmp / "tokenizer.model").write_bytes(self.tokenizer.model_proto)
            for name, write_file in (extra_files or {}).items():
                write_file(tmp / name)
        loading.atomic_directory(path, write)

    @classmethod
    def from_pretrained(cls, path, dtype=None, device="cpu", **overrides) -> MetaVLA:
        """Load our checkpoint directory, or an OpenVLA HF directory unchanged, or `hf:org/name` (downloaded
        into the hub cache when huggingface_hub is installed and online). `overrides` change config
        fields that do not touch stored weights (e.g. center_crop).

        The centre crop of 0.9 area: on for OpenVLA's LIBERO fine-tunes (a dataset_statistics.json beside the
        weights; run_libero_eval.py's center_crop=True) and for our own runs trained with crops; off for the
        base openvla-7b, whose predict_action sees the whole frame. checkpoint_center_crop(path) tells which."""
        path = loading.resolve_path(path)
        config_json = loading.read_json(path / "config.json")
        if "metavla" in config_json:
            return cls._from_metavla_dir(path, config_json["metavla"], dtype, device, overrides)
        return load_openvla(path, config_json, dtype, device, overrides)

    @classmethod
    def _from_metavla_dir(cls, path: Path, cfg: dict, dtype, device, overrides):
        config = replace(MetaVLAConfig.from_dict(cfg), **overrides)
        tokenizer = SentencePieceTokenizer(path / "tokenizer.model") if config.tokenizer == "sentencepiece" else None
        files = loading.checkpoint_files(path)
        stored = loading.stored_dtype(files)
        model = loading.load_into(lambda: cls(config, tokenizer), files, None, dtype or stored, device)
        model.dataset_statistics = loading.read_json(path / "dataset_statistics.json")
        memory = path / "context_memory.safetensors"
        if config.mar:
            if not memory.exists():
                raise loading.CheckpointError(f"{memory}: missing (a MetaVLA checkpoint with MAR stores its context memory)")
            t = loading.load_tensors(memory, ("x_C", "y_C", "y_mask"))
            model.set_context(t["x_C"], t["y_C"], t["y_mask"])
        return model


def mar_bias_at(bias, query, rows, positions):
    """W_m m for the logits at (rows, positions), two index tensors of one (broadcast) shape -> (..., V). bias
    (B, 1, V) applies at every position; (B, J, V) at the J positions after `query` (B,), and 0 elsewhere."""
    if bias.shape[1] == 1:
        return bias[rows, 0]
    j = positions - query[rows]  # the decoded position each logit row predicts from
    inside = (j >= 0) & (j < bias.shape[1])
    return bias[rows, j.clamp(0, bias.shape[1] - 1)] * inside[..., None]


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


def unnormalize(actions, stats) -> np.ndarray:
    """BOUNDS_Q99 inverse (OpenVLA's predict_action), via data.py where normalisation lives."""
    import data

    return data.unnormalize_actions(actions, stats)


# ----------------------------------------------------------------------------------------------------
# 8. OpenVLA HF directories (openvla-7b's configuration_prismatic.py and modeling_prismatic.py)

# timm ids used by OpenVLA -> the architecture facts that cannot be read off tensor shapes (timm's
# `num_heads` stays 16 when only the width is changed). Widths, depth, patch size, registers and MLP size
# are read from the checkpoint, so other sizes load too.
TIMM_FAMILIES = {
    "vit_large_patch14_reg4_dinov2.lvd142m": dict(heads=16, layer_scale=True, gelu="exact",
                                                  mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225)),
    "vit_so400m_patch14_siglip_224": dict(heads=16, layer_scale=False, gelu="exact",
                                          mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5)),
}
TOWER_PREFIXES = ("vision_backbone.featurizer.", "vision_backbone.fused_featurizer.")
VIT_BLOCK_KEYS = ["norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight",
                  "attn.proj.bias", "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias",
                  "mlp.fc2.weight", "mlp.fc2.bias", "ls1.scale_factor", "ls2.scale_factor"]


def _all_shapes(files) -> dict:
    shapes = {}
    for file in files:
        header, _ = loading.read_header(file)
        shapes.update({k: tuple(v["shape"]) for k, v in header.items()})
    return shapes


def _tower_config(timm_id: str, prefix: str, shapes: dict, image_size: int, where):
    if timm_id not in TIMM_FAMILIES:
        raise loading.CheckpointError(f"{where}: timm_model_ids entry {timm_id!r} is unknown; known: {sorted(TIMM_FAMILIES)}")
    fam = TIMM_FAMILIES[timm_id]
    need = [f"{prefix}pos_embed", f"{prefix}patch_embed.proj.weight", f"{prefix}blocks.0.mlp.fc1.weight"]
    for key in need:
        if key not in shapes:
            raise loading.CheckpointError(f"{where}: missing key '{key}'")
    _, n_patches, dim = shapes[f"{prefix}pos_embed"]
    depth = 1 + max(int(m.group(1)) for k in shapes if (m := re.match(re.escape(prefix) + r"blocks\.(\d+)\.", k)))
    return ViTConfig(
        image_size=image_size, patch_size=shapes[f"{prefix}patch_embed.proj.weight"][-1], dim=dim, depth=depth,
        heads=fam["heads"], mlp_dim=shapes[f"{prefix}blocks.0.mlp.fc1.weight"][0],
        class_token=f"{prefix}cls_token" in shapes,
        registers=shapes[f"{prefix}reg_token"][1] if f"{prefix}reg_token" in shapes else 0,
        layer_scale=fam["layer_scale"], gelu=fam["gelu"], feature_layer=-2, mean=fam["mean"], std=fam["std"])


def vit_key_table(src: str, dst: str, tower, layer_scale: str = "scale_factor") -> list:
    """A timm ViT's keys under `src` -> our tower under `dst`. timm names LayerScale's parameter `gamma`;
    OpenVLA's converter renamed it `scale_factor` (vla-scripts/extern/convert_openvla_weights_to_hf.py), which is also our name."""
    block = [k.replace("scale_factor", layer_scale) for k in VIT_BLOCK_KEYS]
    table = [(f"{src}{k}", f"{dst}{k}") for k in ("cls_token", "reg_token", "pos_embed",
                                                  "patch_embed.proj.weight", "patch_embed.proj.bias")]
    table += [(f"{src}blocks.{n}.{k}", f"{dst}blocks.{n}.{k.replace(layer_scale, 'scale_factor')}")
              for n in range(tower.n_blocks_used) for k in block]
    # Features come from block `feature_layer` (OpenVLA: depth - 2, get_intermediate_layers): later blocks never run.
    table += [(f"{src}blocks.{n}.*", None) for n in range(tower.n_blocks_used, tower.depth)]
    table += [(f"{src}norm.*", None),  # final norm: OpenVLA reads the block output un-normed
              (f"{src}attn_pool.*", None),  # SigLIP's pooling head: OpenVLA uses the patch tokens
              (f"{src}fc_norm.*", None), (f"{src}head.*", None)]  # timm classifier parts, absent at num_classes=0
    return table


def openvla_key_table(config) -> list:
    """OpenVLA checkpoint key -> our parameter name; None = in the file but unused by OpenVLA itself."""
    table = [("projector.fc{}.weight", "projector.fc{}.weight"), ("projector.fc{}.bias", "projector.fc{}.bias")]
    for i, (prefix, tower) in enumerate(zip(TOWER_PREFIXES, config.towers)):
        table += vit_key_table(prefix, f"towers.{i}.", tower)
    return table + [(s, d and f"llm.{d}") for s, d in llama_key_table("language_model.")]


# transformers' `LlamaConfig()` defaults (configuration_llama.py), which are Llama-2-7B's. transformers 4.40.1,
# under which OpenVLA's converter wrote the released config.json files, leaves out every field equal to its
# default: openvla-7b's text_config holds only model_type, pad_token_id, torch_dtype and vocab_size, and
# OpenVLAConfig rebuilds the rest with `LlamaConfig(**text_config)`.
LLAMA_CONFIG_DEFAULTS = {"hidden_size": 4096, "intermediate_size": 11008, "num_hidden_layers": 32,
                         "num_attention_heads": 32, "rms_norm_eps": 1e-6, "rope_theta": 10000.0, "hidden_act": "silu"}
# The heads of prismatic's Llama-2 backbones (prismatic/models/backbones/llm/llama2.py, vicuna.py: the
# meta-llama / lmsys hub configs): the one size no tensor shape fixes. Keyed by config.json's llm_backbone_id.
LLM_BACKBONE_HEADS = {"llama2-7b-pure": 32, "llama2-7b-chat": 32, "vicuna-v15-7b": 32,
                      "llama2-13b-pure": 40, "llama2-13b-chat": 40, "vicuna-v15-13b": 40}
LLM_PREFIX = "language_model.model."


def openvla_text_config(cfg: dict, shapes: dict, where) -> dict:
    """config.json's `text_config` with its absent fields filled, as transformers' LlamaConfig fields.

    OpenVLAConfig builds its text config as `LlamaConfig(**text_config)` (prismatic/extern/hf/
    configuration_prismatic.py): a value present in `text_config` wins, and `llm_backbone_id` sets no size. So
    here too: sizes the weights fix (vocabulary, width, MLP width, depth) are read from the tensors when absent,
    and a present one must agree with them; absent heads come from `llm_backbone_id`'s backbone where it names one
    we know, else from LlamaConfig's default (32); a present head count that differs from the backbone's is used,
    with a warning. The norm eps and RoPE base come from LlamaConfig's defaults. A wrong head count then fails in
    the key table, naming the k_proj key.
    """
    text = dict(cfg["text_config"])
    for key in (f"{LLM_PREFIX}embed_tokens.weight", f"{LLM_PREFIX}layers.0.mlp.gate_proj.weight"):
        if key not in shapes:
            raise loading.CheckpointError(f"{where.parent}: missing key '{key}'")
    layers = {int(m.group(1)) for k in shapes if (m := re.match(re.escape(LLM_PREFIX) + r"layers\.(\d+)\.", k))}
    vocab, width = shapes[f"{LLM_PREFIX}embed_tokens.weight"]
    measured = {"vocab_size": (vocab, "embed_tokens.weight rows"), "hidden_size": (width, "embed_tokens.weight width"),
                "intermediate_size": (shapes[f"{LLM_PREFIX}layers.0.mlp.gate_proj.weight"][0], "gate_proj.weight rows"),
                "num_hidden_layers": (max(layers) + 1, "layers in the weights")}
    for field_name, (value, what) in measured.items():
        if field_name in text and text[field_name] != value:
            raise loading.CheckpointError(f"{where}: text_config '{field_name}' is {text[field_name]}, but the weights "
                                          f"have {value} ({what})")
        text[field_name] = value
    heads = LLM_BACKBONE_HEADS.get(cfg.get("llm_backbone_id"))
    if heads is not None and text.get("num_attention_heads", heads) != heads:
        warnings.warn(f"{where}: text_config 'num_attention_heads' is {text['num_attention_heads']}, llm_backbone_id "
                      f"{cfg['llm_backbone_id']!r} has {heads}; using text_config's, as OpenVLAConfig does", stacklevel=2)
    if heads is not None:
        text.setdefault("num_attention_heads", heads)
    return {**LLAMA_CONFIG_DEFAULTS, **text}


def openvla_crops(path: Path) -> tuple[bool, str]:
    """Whether an OpenVLA directory loads with the centre crop, and why. The LIBERO fine-tunes were trained with
    random crops, and run_libero_eval.py acts with center_crop=True; the base model was not, and its own
    predict_action crops nothing. A fine-tune ships its statistics (finetune.py's dataset_statistics.json)."""
    if (path / "dataset_statistics.json").exists():
        return True, "an OpenVLA directory with dataset_statistics.json, as a LIBERO fine-tune (trained with crops)"
    return False, "an OpenVLA directory without dataset_statistics.json, as the base openvla-7b (trained without crops)"


def checkpoint_center_crop(path) -> tuple[bool, str]:
    """MetaVLA.from_pretrained(path)'s centre crop without overrides, and why, read from config.json alone (no
    weights): ours store the setting, an OpenVLA directory goes by openvla_crops."""
    path = Path(path)
    cfg = loading.read_json(path / "config.json")
    if "metavla" in cfg:
        on = MetaVLAConfig.from_dict(cfg["metavla"]).center_crop
        return on, f"config.json says center_crop {str(on).lower()} (the checkpoint's own setting)"
    return openvla_crops(path)


def load_openvla(path: Path, cfg: dict, dtype, device, overrides):
    """Build MetaVLA from an OpenVLA HF checkpoint directory (config.json, shards, tokenizer.model, ...)."""
    where = path / "config.json"
    for key in ("timm_model_ids", "text_config"):
        if key not in cfg:
            raise loading.CheckpointError(f"{where}: missing '{key}' (expected an OpenVLA or MetaVLA config.json)")
    files = loading.checkpoint_files(path)
    shapes = _all_shapes(files)
    image_size = (cfg.get("image_sizes") or [224])[0]
    ids = cfg["timm_model_ids"] if cfg.get("use_fused_vision_backbone", True) else cfg["timm_model_ids"][:1]
    towers = tuple(_tower_config(tid, prefix, shapes, image_size, where) for tid, prefix in zip(ids, TOWER_PREFIXES))
    pre = path / "preprocessor_config.json"
    if pre.exists():
        # The HF processor normalises with `tvf_normalize_params`: the converter ran under bf16, so DINO's
        # constants are bf16-rounded there (0.484375, ...), while `means` / `stds` keep the exact values.
        p = loading.read_json(pre)
        norms = p.get("tvf_normalize_params") or [{"mean": m, "std": s} for m, s in zip(p["means"], p["stds"])]
        towers = tuple(replace(t, mean=tuple(n["mean"]), std=tuple(n["std"])) for t, n in zip(towers, norms))
    text = openvla_text_config(cfg, shapes, where)
    try:
        llm = llama_config_from_hf(text, where)
    except loading.CheckpointError:
        raise
    except ValueError as e:  # LlamaConfig's own checks, e.g. a head count that does not divide the width
        raise loading.CheckpointError(f"{where}: text_config: {e}") from None
    pad = cfg.get("pad_token_id", text.get("pad_token_id", 32000))
    config = MetaVLAConfig(
        towers=towers, llm=llm, tokenizer="sentencepiece",
        base_vocab=pad,  # OpenVLA's ActionTokenizer uses tokenizer.vocab_size = 32000, where <PAD> was appended
        bos_id=text.get("bos_token_id", 1), eos_id=text.get("eos_token_id", 2), pad_id=pad,
        n_bins=cfg.get("n_action_bins", 256), center_crop=openvla_crops(path)[0])
    config = replace(config, **overrides)
    tokenizer = SentencePieceTokenizer(path / "tokenizer.model") if (path / "tokenizer.model").exists() else None
    if tokenizer is None:
        raise loading.CheckpointError(f"{path / 'tokenizer.model'}: missing (OpenVLA checkpoints ship the Llama-2 SentencePiece model)")
    model = loading.load_into(lambda: MetaVLA(config, tokenizer), files, openvla_key_table(config),
                      dtype or loading.stored_dtype(files), device)
    # A fine-tuned run's dataset_statistics.json replaces config.json's norm_stats (run_libero_eval.py).
    stats_file = path / "dataset_statistics.json"
    model.dataset_statistics = loading.read_json(stats_file) if stats_file.exists() else dict(cfg.get("norm_stats") or {})
    return model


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
