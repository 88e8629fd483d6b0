"""The OpenVLA backbone, written from scratch: the parts of MetaVLA that are OpenVLA's (metavla.py adds MAR).

Read top to bottom:
  1. configuration (`ViTConfig`, `LlamaConfig`)
  2. tokenizers: text (byte-level for tiny models, SentencePiece for real weights) and OpenVLA's
     `ActionTokenizer` (256 bins over [-1, 1] mapped onto the last 256 ids of the vocabulary)
  3. the vision tower (`ViT`: DINOv2-with-registers, SigLIP and the tiny tower) and the fused projector
  4. the Llama decoder (RMSNorm, rotate-half RoPE, SwiGLU, grouped-query attention, KV cache), and
     transformers-Llama directories through an explicit key table
  5. LoRA

What it leaves out: the VLA that joins them (metavla.py), OpenVLA's HF directory (openvla_hf.py), FlashAttention
(we call `F.scaled_dot_product_attention`, which picks a fused kernel when it can).

References: OpenVLA (Kim et al. 2024) `prismatic/vla/action_tokenizer.py`, `prismatic/extern/hf/modeling_prismatic.py`;
Llama-2 (Touvron et al. 2023) in transformers' `modeling_llama.py` layout; timm `vision_transformer.py`; LoRA (Hu
et al. 2021). The OpenVLA facts each line relies on are named at the line.

Shape legend: B batch, T tokens, S cached key slots, C width, nh heads, nkv key/value heads, hs head size,
P patches.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import loading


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
            raise ValueError(f"ViTConfig: image_size {self.image_size} must be a multiple of patch_size "
                             f"{self.patch_size}")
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
        text = bytes(i - self.n_special for i in ids if self.n_special <= i < self.n_special + 256)
        return text.decode("utf-8", "replace")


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


# OpenVLA's prompt (PurePromptBuilder, prismatic/models/backbones/llm/prompting)
PROMPT = "In: What action should the robot take to {}?\nOut:"


def prompt_ids(tokenizer, instruction: str, template: str = PROMPT) -> list[int]:
    """[BOS] + "In: What action should the robot take to {instruction}?\\nOut: " as ids (OpenVLA's predict_action,
    modeling_prismatic.py).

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
        pos_embed = torch.empty(1, c.n_patches, c.dim)
        self.pos_embed = nn.Parameter(nn.init.trunc_normal_(pos_embed, std=0.02))  # timm's init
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

    def forward(self, x, cos, sin, mask, cache):  # x (B, T, C); mask (B, 1, T, S) bool (True = attend), CAUSAL, None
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
        how = dict(attn_mask=None if causal else mask, is_causal=causal, enable_gqa=self.c.kv_heads != self.c.heads)
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # train.py --cpu-bf16: torch's bf16 attention backward on the CPU is several times slower than its
            # fp32 one (docs/benchmarks.md), so the attention alone stays in fp32; o_proj casts back
            with torch.autocast("cpu", enabled=False):
                y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), **how)
        else:
            y = F.scaled_dot_product_attention(q, k, v, **how)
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
        if attention_mask is None:
            valid = torch.ones(B, T, dtype=torch.bool, device=embeds.device)
        else:
            valid = attention_mask.bool()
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
        c = self.config
        cos, sin = rope_cos_sin(position_ids, c.hidden // c.heads, c.rope_theta, embeds.dtype)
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
        files = loading.checkpoint_files(path)
        return loading.load_into(lambda: cls(config), files, llama_key_table(""), dtype, device)


def llama_config_from_hf(hf: dict, where) -> LlamaConfig:
    """transformers' LlamaConfig fields -> ours. Missing fields fall back to transformers' defaults."""
    for key in ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "vocab_size"):
        if key not in hf:
            raise loading.CheckpointError(f"{where}: missing '{key}' (expected a transformers Llama config)")
    rope = hf.get("rope_parameters") or hf.get("rope_scaling") or {}
    if rope.get("rope_type", "default") not in ("default", None):
        raise loading.CheckpointError(f"{where}: rope scaling {rope.get('rope_type')!r} is not supported (plain RoPE "
                                      "only)")
    unsupported = {"attention_bias": True, "mlp_bias": True}
    for key, bad in unsupported.items():
        if hf.get(key) == bad:
            raise loading.CheckpointError(f"{where}: '{key}': {bad} is not supported (Llama-2 has no biases)")
    if hf.get("hidden_act", "silu") != "silu":
        raise loading.CheckpointError(f"{where}: 'hidden_act' {hf['hidden_act']!r}, expected 'silu' (SwiGLU)")
    if hf.get("head_dim") not in (None, hf["hidden_size"] // hf["num_attention_heads"]):
        raise loading.CheckpointError(f"{where}: 'head_dim' {hf['head_dim']} must equal hidden_size / "
                                      "num_attention_heads")
    return LlamaConfig(
        vocab_size=hf["vocab_size"], hidden=hf["hidden_size"], layers=hf["num_hidden_layers"],
        heads=hf["num_attention_heads"], kv_heads=hf.get("num_key_value_heads") or hf["num_attention_heads"],
        intermediate=hf["intermediate_size"], rope_theta=float(hf.get("rope_theta", rope.get("rope_theta", 10000.0))),
        rms_eps=float(hf.get("rms_norm_eps", 1e-6)), tie_embeddings=bool(hf.get("tie_word_embeddings", False)))


def llama_key_table(prefix: str) -> list[tuple[str, str | None]]:
    """transformers Llama key (under `prefix`) -> our name (`None` = dropped on purpose); `{}` is a layer index."""
    layer = ([f"self_attn.{p}_proj.weight" for p in "qkvo"] + [f"mlp.{p}_proj.weight" for p in ("gate", "up", "down")]
             + ["input_layernorm.weight", "post_attention_layernorm.weight"])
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
        A = torch.empty(rank, base.in_features, device=w.device, dtype=w.dtype)
        self.lora_A = nn.Parameter(nn.init.normal_(A, std=1 / rank))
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
