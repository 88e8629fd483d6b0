"""A small OpenVLA-7B checkpoint in the exact Hugging Face layout, and the reference composition.

Nothing can be downloaded here, so the path from a released OpenVLA checkpoint into our own model code
(`metavla.py`) is proven on a checkpoint built locally from the *reference pieces*:

  - the two timm towers of openvla-7b, built by `timm.create_model` from their real ids
    (`vit_large_patch14_reg4_dinov2.lvd142m`, `vit_so400m_patch14_siglip_224`) with only the sizes
    overridden, so every structural choice (registers, `no_embed_class`, LayerScale, eps 1e-6, qkv bias,
    erf GELU, SigLIP's attention pool) is timm's own;
  - OpenVLA's fused "gelu-mlp" projector (fc1 -> GELU -> fc2 -> GELU -> fc3);
  - a small transformers `LlamaForCausalLM` with OpenVLA's 32064-token vocabulary;
  - random weights, saved as bf16 safetensors shards + `model.safetensors.index.json`, under OpenVLA's key
    names (LayerScale `gamma` renamed `scale_factor`, as OpenVLA's converter does), next to an
    OpenVLA-style `config.json`, `preprocessor_config.json`, `dataset_statistics.json`, a SentencePiece
    `tokenizer.model` and the tokenizer side files.

`reference_forward` / `reference_generate` rebuild the OpenVLA composition from those files with timm and
transformers only (openvla-7b's modeling_prismatic.py): both towers stop at block L-2 with no final norm, DINO's 5
prefix tokens are dropped, features are concatenated per patch (DINO first), projected, and fed to Llama as
`[embed(BOS), patches, embed(rest of the prompt)]`. The tests compare `metavla.MetaVLA` against them.

What it leaves out: the remote-code files of the hub repo (`modeling_prismatic.py`, ...; `auto_map` points
at them, as in the real repo, but no loader here may need them), `tokenizer.json` (the fast-tokenizer
export) and the model card. The SentencePiece model is trained here on a few thousand LIBERO-like
sentences (1000-piece BPE, Llama-2's trainer settings); the real one has 32000 pieces. Prompt token ids
therefore differ from Llama-2's, but every id that matters is read from the model (`<s>` 1, `</s>` 2,
`<unk>` 0, bytes 3..258, the lone "▁" piece); action ids use the base vocabulary 32000 from config.json,
not the SentencePiece size. Tower head counts cannot be read from weights: the small towers keep the real
16 heads (head size = width / 16), so a loader can take heads from its table of the two timm ids.

Sources (public): openvla/openvla `prismatic/extern/hf/{configuration,modeling,processing}_prismatic.py`
and `vla-scripts/extern/convert_openvla_weights_to_hf.py`; timm `models/vision_transformer.py`;
transformers `LlamaConfig` / `LlamaForCausalLM`; OpenVLA's action_tokenizer.py.

Usage: `python openvla_fixture.py OUT_DIR [--seed N] [--pretrained]` writes one and prints its summary.

Shape legend: B batch, T tokens, C width, P patches, S image side, V vocabulary, A action dims.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import re
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import metavla  # train_sentencepiece: Llama-2's trainer settings, shared with the tiny run's tokenizer

# ------------------------------------------------------------------------------------------------------
# Facts of openvla/openvla-7b (names with their source)
# ------------------------------------------------------------------------------------------------------

# configuration_prismatic.py: VISION_BACKBONE_TO_TIMM_ID["dinosiglip-vit-so-224px"], TIMM_OVERRIDE_ACT_LAYER.
TIMM_MODEL_IDS = ("vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224")
TIMM_OVERRIDE_ACT_LAYERS = (None, None)
VIT_HEADS = 16  # both real towers have 16 heads (timm model_args); heads are not recoverable from weights
PATCH_SIZE = 14  # both towers: patch 14 (timm model_args)
DINO_PREFIX_TOKENS = 5  # [cls] + 4 registers, prepended after pos_embed (timm no_embed_class=True)

# Llama-2 tokenizer + OpenVLA's added <PAD> (convert_openvla_weights_to_hf.py: add_special_tokens <PAD>,
# text_config.vocab_size += pad_to_multiple_of). modeling_prismatic.py: vocab_size = 32064 - 64 = 32000.
BASE_VOCAB = 32000
PAD_TOKEN_ID = 32000
PAD_TO_MULTIPLE_OF = 64
LLM_VOCAB = BASE_VOCAB + PAD_TO_MULTIPLE_OF  # 32064
N_ACTION_BINS = 256  # OpenVLAConfig default
ACTION_TOKEN_IDS = range(BASE_VOCAB - N_ACTION_BINS, BASE_VOCAB)  # 31744..31999 (OpenVLA action_tokenizer.py)

# Facts about the *real* Llama-2 `tokenizer.model` (sentencepiece BPE, 32000 pieces, byte_fallback,
# identity normaliser, add_dummy_prefix). Ours reproduces every id below except the lone "▁" piece.
LLAMA2_TOKENIZER = {"<unk>": 0, "<s>": 1, "</s>": 2, "<0x00>": 3, "<0x0A>": 13, "<0xFF>": 258, "▁": 29871,
                    "vocab_size": 32000}

# timm pretrained cfgs (mean/std/interpolation) -> PrismaticImageProcessor(means, stds, interpolations).
# The converter ran under torch.set_default_dtype(torch.bfloat16), so the Normalize tensors timm built were
# bf16 and `tvf_normalize_params` (what the HF processor applies) holds the bf16-rounded values
# (0.484375, ...), while `means` / `stds` keep the exact ones.
TOWER_MEANS = ((0.485, 0.456, 0.406), (0.5, 0.5, 0.5))
TOWER_STDS = ((0.229, 0.224, 0.225), (0.5, 0.5, 0.5))
PIL_BICUBIC = 3  # torchvision pil_modes_mapping[BICUBIC], stored in tvf_resize_params["interpolation"]

PROMPT = "In: What action should the robot take to {}?\nOut:"  # OpenVLA's predict_action, inference form

# Every tensor name of an OpenVLA HF checkpoint ({i} = block / layer index). 982 tensors for openvla-7b.
KEY_TEMPLATES = (
    "vision_backbone.featurizer.cls_token",
    "vision_backbone.featurizer.reg_token",
    "vision_backbone.featurizer.pos_embed",
    "vision_backbone.featurizer.patch_embed.proj.{weight,bias}",
    "vision_backbone.featurizer.blocks.{i}.norm1.{weight,bias}",
    "vision_backbone.featurizer.blocks.{i}.attn.qkv.{weight,bias}",
    "vision_backbone.featurizer.blocks.{i}.attn.proj.{weight,bias}",
    "vision_backbone.featurizer.blocks.{i}.ls1.scale_factor",
    "vision_backbone.featurizer.blocks.{i}.norm2.{weight,bias}",
    "vision_backbone.featurizer.blocks.{i}.mlp.fc1.{weight,bias}",
    "vision_backbone.featurizer.blocks.{i}.mlp.fc2.{weight,bias}",
    "vision_backbone.featurizer.blocks.{i}.ls2.scale_factor",
    "vision_backbone.featurizer.norm.{weight,bias}",  # unused: features are taken before it
    "vision_backbone.fused_featurizer.pos_embed",
    "vision_backbone.fused_featurizer.patch_embed.proj.{weight,bias}",
    "vision_backbone.fused_featurizer.blocks.{i}.norm1.{weight,bias}",
    "vision_backbone.fused_featurizer.blocks.{i}.attn.qkv.{weight,bias}",
    "vision_backbone.fused_featurizer.blocks.{i}.attn.proj.{weight,bias}",
    "vision_backbone.fused_featurizer.blocks.{i}.norm2.{weight,bias}",
    "vision_backbone.fused_featurizer.blocks.{i}.mlp.fc1.{weight,bias}",
    "vision_backbone.fused_featurizer.blocks.{i}.mlp.fc2.{weight,bias}",
    "vision_backbone.fused_featurizer.norm.{weight,bias}",  # unused
    "vision_backbone.fused_featurizer.attn_pool.latent",  # attn_pool.*: unused (SigLIP's 'map' head)
    "vision_backbone.fused_featurizer.attn_pool.q.{weight,bias}",
    "vision_backbone.fused_featurizer.attn_pool.kv.{weight,bias}",
    "vision_backbone.fused_featurizer.attn_pool.proj.{weight,bias}",
    "vision_backbone.fused_featurizer.attn_pool.norm.{weight,bias}",
    "vision_backbone.fused_featurizer.attn_pool.mlp.fc1.{weight,bias}",
    "vision_backbone.fused_featurizer.attn_pool.mlp.fc2.{weight,bias}",
    "projector.fc1.{weight,bias}",
    "projector.fc2.{weight,bias}",
    "projector.fc3.{weight,bias}",
    "language_model.model.embed_tokens.weight",
    "language_model.model.layers.{i}.self_attn.{q,k,v,o}_proj.weight",
    "language_model.model.layers.{i}.mlp.{gate,up,down}_proj.weight",
    "language_model.model.layers.{i}.{input_layernorm,post_attention_layernorm}.weight",
    "language_model.model.norm.weight",
    "language_model.lm_head.weight",
)


def key_template(key: str) -> str | None:
    """The KEY_TEMPLATES entry a checkpoint key instantiates (None when it matches none)."""
    for t in KEY_TEMPLATES:
        pattern = re.escape(t).replace(r"\{i\}", r"\d+")
        pattern = re.sub(r"\\\{([^}]*)\\\}", lambda m: "(" + m.group(1).replace(",", "|") + ")", pattern)
        if re.fullmatch(pattern, key):
            return t
    return None


# Illustrative statistics in OpenVLA's dataset_statistics.json layout.
# The libero_object q01/q99 are those of openvla-7b-finetuned-libero-object; the rest are made up.
def _stats(q01, q99, mean, std, n_transitions, n_trajectories) -> dict:
    dims = len(q01)
    return {
        "action": {
            "mean": list(mean), "std": list(std),
            "max": [max(1.0, q) if i == dims - 1 else q * 1.3 for i, q in enumerate(q99)],
            "min": [0.0 if i == dims - 1 else q * 1.3 for i, q in enumerate(q01)],
            "q01": list(q01), "q99": list(q99),
            "mask": [True] * (dims - 1) + [False],  # the gripper is never normalised
        },
        "proprio": {k: [0.0] * dims for k in ("mean", "std", "max", "min", "q01", "q99")},
        "num_transitions": n_transitions,
        "num_trajectories": n_trajectories,
    }


PRETRAINING_NORM_STATS = {  # 2 of openvla-7b's 27 mixture keys (values illustrative)
    "bridge_orig": _stats(
        q01=[-0.0287, -0.0417, -0.0261, -0.0809, -0.0929, -0.2072, 0.0],
        q99=[0.0283, 0.0409, 0.0402, 0.0819, 0.0779, 0.2038, 1.0],
        mean=[0.0002, 0.0001, -0.0001, 0.0002, -0.0003, 0.0001, 0.5764],
        std=[0.0097, 0.0139, 0.0127, 0.0286, 0.0306, 0.0775, 0.4971],
        n_transitions=2135463, n_trajectories=60064),
    "fractal20220817_data": _stats(
        q01=[-0.2228, -0.1486, -0.2313, -0.3526, -0.4193, -0.4369, 0.0],
        q99=[0.1765, 0.1791, 0.2587, 0.3535, 0.4400, 0.4478, 1.0],
        mean=[0.0069, 0.0063, -0.0126, 0.0432, -0.0057, 0.0009, 0.5355],
        std=[0.0692, 0.0597, 0.0735, 0.1521, 0.1311, 0.1468, 0.4973],
        n_transitions=3786400, n_trajectories=87212),
}
FINETUNE_KEY = "libero_object_no_noops"  # fine-tuned runs key dataset_statistics.json by dataset name
FINETUNE_NORM_STATS = {
    FINETUNE_KEY: _stats(
        q01=[-0.5384, -0.8759, -0.9375, -0.0696, -0.1168, -0.1596, 0.0],
        q99=[0.8464, 0.8438, 0.9375, 0.0814, 0.1489, 0.0868, 1.0],
        mean=[0.0708, 0.1352, -0.0450, 0.0039, 0.0088, -0.0068, 0.4728],
        std=[0.2677, 0.4327, 0.5043, 0.0273, 0.0402, 0.0346, 0.4988],
        n_transitions=66984, n_trajectories=454),
}

LIBERO_WORDS = dict(  # corpus for the small SentencePiece model (LIBERO-like instructions)
    objects=["alphabet soup", "cream cheese", "salad dressing", "bbq sauce", "ketchup", "tomato sauce",
             "butter", "milk", "chocolate pudding", "orange juice", "black bowl", "white mug", "red mug",
             "plate", "wine bottle", "book", "frying pan", "moka pot", "yellow and white mug", "bowl"],
    places=["basket", "plate", "top drawer of the cabinet", "stove", "wooden cabinet", "microwave",
            "caddy", "wine rack", "cookie box", "ramekin", "table center", "flat stove", "tray"],
    verbs=["pick up the {} and place it in the {}", "put the {} on the {}", "push the {} to the front of the {}",
           "put the {} in the {} and close it", "open the {} and put the {} inside", "stack the {} on the {}",
           "turn on the {} and put the {} on it", "pick up the {} next to the {} and place it on the plate"],
)

# ------------------------------------------------------------------------------------------------------
# Building the pieces
# ------------------------------------------------------------------------------------------------------


def make_tower(timm_id: str, *, image_size: int, width: int, depth: int, heads: int = VIT_HEADS,
               mlp_hidden: int | None = None, device=None):
    """One of OpenVLA's towers, as modeling_prismatic.py builds it, with only the sizes overridden.

    OpenVLA: `timm.create_model(id, pretrained=False, num_classes=0, img_size=..., act_layer=None)`.
    Everything else (registers, LayerScale init, no_embed_class, class_token, global_pool='map', eps,
    qkv bias, GELU) comes from timm's own model_args for that id. `mlp_hidden` None keeps the id's
    mlp_ratio (DINOv2 4.0, SigLIP 3.7362 -> int(width * ratio)).
    """
    import timm

    sizes = dict(embed_dim=width, depth=depth, num_heads=heads)
    if mlp_hidden is not None:
        sizes["mlp_ratio"] = (mlp_hidden + 0.5) / width  # timm takes int(width * mlp_ratio)
    kwargs = dict(pretrained=False, num_classes=0, img_size=image_size, act_layer=None, **sizes)
    if device is not None:
        with torch.device(device):
            return timm.create_model(timm_id, **kwargs)
    return timm.create_model(timm_id, **kwargs)


def tower_structure(model) -> list[tuple]:
    """Every structural choice of a timm ViT, sizes left out, for comparing a small tower with the real one.

    Block indices are folded into `blocks.*` so towers of different depth compare equal.
    """
    top = ("num_prefix_tokens", "num_reg_tokens", "has_class_token", "no_embed_class", "global_pool",
           "dynamic_img_size", "pool_include_prefix")
    out = [("model", type(model).__name__) + tuple((a, getattr(model, a, None)) for a in top)]
    seen = set()
    for name, m in model.named_modules():
        name = re.sub(r"^blocks\.\d+", "blocks.*", name)
        row = [name, type(m).__name__]
        if isinstance(m, nn.LayerNorm):
            row += [("eps", m.eps), ("affine", m.elementwise_affine), ("bias", m.bias is not None)]
        elif isinstance(m, (nn.Linear, nn.Conv2d)):
            row += [("bias", m.bias is not None)]
            if isinstance(m, nn.Conv2d):
                row += [("kernel", m.kernel_size), ("stride", m.stride)]
        elif isinstance(m, nn.GELU):
            row += [("approximate", m.approximate)]
        for a in ("num_heads", "fused_attn", "inplace", "latent_len", "pool"):
            if isinstance(getattr(m, a, None), (bool, int, float, str)):
                row += [(a, getattr(m, a))]
        if hasattr(m, "num_heads") and hasattr(m, "head_dim") and hasattr(m, "scale"):
            row += [("scale==head_dim**-0.5", math.isclose(m.scale, m.head_dim ** -0.5))]
        row = tuple(row)
        if row not in seen:
            seen.add(row)
            out.append(row)
    return out


class FusedGeluMLPProjector(nn.Module):
    """OpenVLA's "no-align+fused-gelu-mlp" projector (modeling_prismatic.py PrismaticProjector, fused)."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x):  # (B, P, Cv) -> (B, P, C)
        return self.fc3(F.gelu(self.fc2(F.gelu(self.fc1(x)))))  # exact (erf) GELU, nn.GELU() default


# transformers 4.40.1 (the converter's) writes only the text_config fields that differ from LlamaConfig()'s
# defaults; openvla-7b's config.json keeps exactly these four.
OPENVLA_TEXT_CONFIG = {"model_type": "llama", "pad_token_id": PAD_TOKEN_ID, "torch_dtype": "bfloat16",
                       "vocab_size": LLM_VOCAB}


def text_config_dict(*, hidden: int, layers: int, heads: int, kv_heads: int, intermediate: int,
                     full: bool = False) -> dict:
    """`text_config` as openvla-7b's config.json stores it: the four fields of OPENVLA_TEXT_CONFIG, every
    size left to LlamaConfig's defaults (hidden 4096, 32 layers, 32 heads, MLP 11008, rms_norm_eps 1e-6,
    rope_theta 10000). A small checkpoint written this way keeps the defaults that no tensor shape shows
    (32 heads, kv heads = heads); a loader reads the rest from the weights. `full=True` writes every field
    out instead (a config written by a later transformers), which also allows grouped-query attention.
    """
    if not full:
        if (heads, kv_heads) != (32, 32):
            raise ValueError(f"a minimal text_config implies LlamaConfig's 32 heads (kv heads = heads), got {heads} / "
                             f"{kv_heads}")
        return dict(OPENVLA_TEXT_CONFIG)
    return {**OPENVLA_TEXT_CONFIG, "hidden_size": hidden, "intermediate_size": intermediate,
            "num_hidden_layers": layers, "num_attention_heads": heads, "num_key_value_heads": kv_heads,
            "rms_norm_eps": 1e-6, "rope_theta": 10000.0, "max_position_embeddings": 2048, "hidden_act": "silu",
            "bos_token_id": 1, "eos_token_id": 2, "tie_word_embeddings": False, "attention_bias": False}


def llama_sizes(text_config: dict, hidden: int, layers: int, intermediate: int) -> dict:
    """The transformers LlamaConfig a checkpoint's Llama was built with: its text_config plus the sizes."""
    return {"hidden_size": hidden, "num_hidden_layers": layers, "intermediate_size": intermediate, **text_config}


def _randomize_(named_params, gen: torch.Generator) -> None:
    """Random weights that make every tensor matter (default inits would hide mistakes).

    timm's LayerScale init (1e-5) and its 1e-6 cls/register tokens would make DINO's blocks and prefix
    tokens numerically invisible in a 1e-3 parity test; unit norm weights would hide a skipped norm.
    """
    for name, p in named_params:
        shape = p.shape
        if name.endswith(".gamma"):  # LayerScale
            v = 0.2 + 0.8 * torch.rand(shape, generator=gen)
        elif name.endswith("bias"):
            v = 0.1 * torch.randn(shape, generator=gen)
        elif p.ndim == 1:  # LayerNorm / RMSNorm weights
            v = 1.0 + 0.2 * torch.randn(shape, generator=gen)
        elif name.split(".")[-1] in ("cls_token", "reg_token", "pos_embed", "latent"):
            v = 0.5 * torch.randn(shape, generator=gen)
        elif name.endswith("embed_tokens.weight"):
            v = torch.randn(shape, generator=gen)
        else:  # Linear / Conv weights: keep activations O(1)
            v = torch.randn(shape, generator=gen) / math.sqrt(math.prod(shape[1:]))
        with torch.no_grad():
            p.copy_(v)


def train_sentencepiece(vocab_size: int = 1000, seed: int = 0) -> bytes:
    """A small SentencePiece BPE model with Llama-2's trainer settings (byte_fallback, identity normaliser,
    dummy prefix, split digits, <unk> 0 / <s> 1 / </s> 2, no pad piece), trained on LIBERO-like text.

    32000 pieces cannot be learnt from a few thousand sentences; `hard_vocab_limit=False` lets the trainer
    stop at what the corpus supports (841 pieces). Ids 0..258 match Llama-2 exactly.
    """
    rng = random.Random(seed)
    w = LIBERO_WORDS
    lines = []
    for _ in range(3000):
        verb = rng.choice(w["verbs"])
        a, b = rng.choice(w["objects"]), rng.choice(w["places"])
        instruction = verb.format(a, b)
        lines += [PROMPT.format(instruction).split("\n")[0],
                  "Out: " + " ".join(rng.choice("0123456789") for _ in range(3)),
                  instruction.capitalize() + ". The gripper closes, then the arm moves up."]
    return metavla.train_sentencepiece(lines, vocab_size)


# ------------------------------------------------------------------------------------------------------
# Writing the checkpoint directory
# ------------------------------------------------------------------------------------------------------


def _shard(tensors: dict, max_shard_bytes: int) -> list[dict]:
    """Greedy sharding in state-dict order, as transformers' save_pretrained does (a tensor larger than the
    limit gets a shard of its own)."""
    shards, current, size = [], {}, 0
    for k, t in tensors.items():
        n = t.numel() * t.element_size()
        if current and size + n > max_shard_bytes:
            shards.append(current)
            current, size = {}, 0
        current[k] = t
        size += n
    if current:
        shards.append(current)
    return shards


def save_sharded(tensors: dict, out_dir: Path, max_shard_bytes: int) -> list[str]:
    """bf16 safetensors shards `model-0000i-of-0000n.safetensors` + `model.safetensors.index.json`."""
    from safetensors.torch import save_file

    shards = _shard(tensors, max_shard_bytes)
    names, weight_map = [], {}
    for i, shard in enumerate(shards, 1):
        name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        save_file(shard, str(out_dir / name), metadata={"format": "pt"})
        names.append(name)
        weight_map.update({k: name for k in shard})
    total = sum(t.numel() * t.element_size() for t in tensors.values())
    index = {"metadata": {"total_size": total}, "weight_map": weight_map}
    (out_dir / "model.safetensors.index.json").write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
    return names


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def openvla_config(*, image_size: int, text_config: dict, norm_stats: dict, llm_backbone_id: str) -> dict:
    """config.json of openvla-7b (OpenVLAConfig serialised by transformers 4.40.1), small text_config."""
    return {
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                     "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [image_size, image_size],
        "llm_backbone_id": llm_backbone_id,
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": N_ACTION_BINS,
        "norm_stats": norm_stats,
        "output_projector_states": False,
        "pad_to_multiple_of": PAD_TO_MULTIPLE_OF,
        "pad_token_id": PAD_TOKEN_ID,
        "text_config": text_config,
        "timm_model_ids": list(TIMM_MODEL_IDS),
        "timm_override_act_layers": list(TIMM_OVERRIDE_ACT_LAYERS),
        "torch_dtype": "bfloat16",
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


def preprocessor_config(image_size: int) -> dict:
    """preprocessor_config.json: PrismaticImageProcessor's attributes (processing_prismatic.py) as built by
    the converter from the two timm data configs, "resize-naive" strategy."""
    s = image_size
    bf16 = lambda xs: torch.tensor(xs, dtype=torch.bfloat16).float().tolist()  # noqa: E731 (see TOWER_MEANS)
    return {
        "auto_map": {"AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
                     "AutoProcessor": "processing_prismatic.PrismaticProcessor"},
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, s, s], [3, s, s]],
        "interpolations": ["bicubic", "bicubic"],
        "means": [list(m) for m in TOWER_MEANS],
        "stds": [list(sd) for sd in TOWER_STDS],
        "processor_class": "PrismaticProcessor",
        "tvf_crop_params": [{"output_size": [s, s]}, {"output_size": [s, s]}],
        "tvf_do_letterbox": False,
        "tvf_letterbox_fill": None,
        "tvf_normalize_params": [{"inplace": False, "mean": bf16(m), "std": bf16(sd)}
                                 for m, sd in zip(TOWER_MEANS, TOWER_STDS)],
        "tvf_resize_params": [{"antialias": True, "interpolation": PIL_BICUBIC, "max_size": None, "size": [s, s]}] * 2,
        "use_fused_vision_backbone": True,
    }


def tokenizer_files() -> dict:
    """tokenizer_config.json, special_tokens_map.json, added_tokens.json of openvla-7b (LlamaTokenizer + <PAD>)."""
    special = lambda c: {"content": c, "lstrip": False, "normalized": False, "rstrip": False,  # noqa: E731
                         "single_word": False}
    return {
        "tokenizer_config.json": {
            "add_bos_token": True, "add_eos_token": False,
            "added_tokens_decoder": {str(i): dict(special(c), special=True)
                                     for i, c in ((0, "<unk>"), (1, "<s>"), (2, "</s>"), (PAD_TOKEN_ID, "<PAD>"))},
            "auto_map": {"AutoProcessor": "processing_prismatic.PrismaticProcessor"},
            "bos_token": "<s>", "clean_up_tokenization_spaces": False, "eos_token": "</s>", "legacy": False,
            "model_max_length": 2048, "pad_token": "<PAD>", "padding_side": "right",
            "processor_class": "PrismaticProcessor", "sp_model_kwargs": {}, "tokenizer_class": "LlamaTokenizer",
            "unk_token": "<unk>", "use_default_system_prompt": False,
        },
        "special_tokens_map.json": {"bos_token": special("<s>"), "eos_token": special("</s>"),
                                    "pad_token": special("<PAD>"), "unk_token": special("<unk>")},
        "added_tokens.json": {"<PAD>": PAD_TOKEN_ID},
    }


def make_openvla_checkpoint(out_dir, *, seed: int = 0, image_size: int = 56,
                            dino_width: int = 64, dino_depth: int = 4,
                            siglip_width: int = 96, siglip_depth: int = 5,
                            llm_hidden: int = 128, llm_layers: int = 2, llm_heads: int = 32, llm_kv_heads: int = 32,
                            llm_intermediate: int = 172, max_shard_bytes: int = 4_000_000,
                            finetuned: bool = True, action_head_damping: float = 0.1,
                            full_text_config: bool = False, llm_backbone_id: str = "llama2-7b-pure") -> dict:
    """Write a small checkpoint directory in the exact openvla/openvla-7b layout; return a summary.

    image_size 56 -> (56 / 14)^2 = 16 patches per tower (openvla-7b: 224 -> 256). The towers have
    different depths (real: 24 / 27) and widths so a loader that mixes them up fails. `llm_kv_heads` <
    `llm_heads` exercises grouped-query attention (Llama-2-7B has none; a loader must not assume that).
    `finetuned` adds `dataset_statistics.json` (the layout of the openvla-7b-finetuned-libero-* runs).
    `action_head_damping` scales the lm_head rows outside the 256 action ids, so greedy decoding of random
    weights lands on action tokens and exercises the bin arithmetic (0 < damping <= 1; 1 = plain random).
    """
    from transformers import LlamaConfig, LlamaForCausalLM

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(seed)  # every stored tensor is drawn from it (_randomize_)

    dino = make_tower(TIMM_MODEL_IDS[0], image_size=image_size, width=dino_width, depth=dino_depth)
    siglip = make_tower(TIMM_MODEL_IDS[1], image_size=image_size, width=siglip_width, depth=siglip_depth)
    projector = FusedGeluMLPProjector(dino_width + siglip_width, llm_hidden)
    text_config = text_config_dict(hidden=llm_hidden, layers=llm_layers, heads=llm_heads, kv_heads=llm_kv_heads,
                                   intermediate=llm_intermediate, full=full_text_config)
    llm = LlamaForCausalLM(LlamaConfig(**llama_sizes(text_config, llm_hidden, llm_layers, llm_intermediate)))
    for module in (dino, siglip, projector, llm):
        _randomize_(module.named_parameters(), gen)
    with torch.no_grad():  # favour the action ids: greedy decoding then lands on them
        w = llm.lm_head.weight
        keep = torch.zeros(w.shape[0], dtype=torch.bool)
        keep[ACTION_TOKEN_IDS.start:ACTION_TOKEN_IDS.stop] = True
        w[~keep] *= action_head_damping

    # OpenVLA's key names, in the HF module order (vision_backbone, projector, language_model).
    tensors = {}
    for prefix, module in (("vision_backbone.featurizer.", dino), ("vision_backbone.fused_featurizer.", siglip),
                           ("projector.", projector), ("language_model.", llm)):
        for k, v in module.state_dict().items():
            if k.endswith(".gamma"):  # convert_openvla_weights_to_hf.py: LayerScale gamma -> scale_factor
                k = k[: -len("gamma")] + "scale_factor"
            tensors[prefix + k] = v.detach().to(torch.bfloat16).contiguous().clone()
    shards = save_sharded(tensors, out_dir, max_shard_bytes)

    norm_stats = dict(PRETRAINING_NORM_STATS)
    _write_json(out_dir / "config.json", openvla_config(image_size=image_size, text_config=text_config,
                                                        norm_stats=norm_stats, llm_backbone_id=llm_backbone_id))
    if finetuned:  # finetune.py save_dataset_statistics(): the fine-tuned dataset's statistics only
        _write_json(out_dir / "dataset_statistics.json", FINETUNE_NORM_STATS)
    _write_json(out_dir / "preprocessor_config.json", preprocessor_config(image_size))
    _write_json(out_dir / "generation_config.json", {"_from_model_config": True, "bos_token_id": 1, "eos_token_id": 2,
                                                     "pad_token_id": PAD_TOKEN_ID, "transformers_version": "4.40.1"})
    for name, obj in tokenizer_files().items():
        _write_json(out_dir / name, obj)
    sp_model = train_sentencepiece(seed=seed)
    (out_dir / "tokenizer.model").write_bytes(sp_model)
    sp = _sentencepiece(out_dir)
    lone_space = sp.piece_to_id("\u2581")
    assert sp.id_to_piece(lone_space) == "\u2581", "the SentencePiece model lacks the lone '▁' piece"

    return {
        "dir": str(out_dir),
        "files": sorted(p.name for p in out_dir.iterdir()),
        "shards": shards,
        "n_tensors": len(tensors),
        "total_size": sum(t.numel() * t.element_size() for t in tensors.values()),
        "n_params": sum(t.numel() for t in tensors.values()),
        "image_size": image_size,
        "n_patches": (image_size // PATCH_SIZE) ** 2,
        "dino": {"width": dino_width, "depth": dino_depth, "heads": VIT_HEADS, "feature_block": dino_depth - 2},
        "siglip": {"width": siglip_width, "depth": siglip_depth, "heads": VIT_HEADS, "feature_block": siglip_depth - 2,
                   "mlp_hidden": siglip.blocks[0].mlp.fc1.out_features},
        "llm": llama_sizes(text_config, llm_hidden, llm_layers, llm_intermediate),
        "unnorm_keys": sorted(norm_stats) + ([FINETUNE_KEY] if finetuned else []),
        "sentencepiece": {"pieces": sp.get_piece_size(), "lone_space_id": lone_space,
                          "bos": sp.bos_id(), "eos": sp.eos_id(), "unk": sp.unk_id()},
        "seconds": round(time.perf_counter() - t0, 2),
    }


def edit_checkpoint(src, dst, *, rename: dict | None = None, drop=(), replace: dict | None = None,
                    add: dict | None = None) -> Path:
    """Copy a checkpoint directory and damage it: rename / drop / replace / add tensors (index kept in sync).

    For the loader's bad-input tests: `rename={"old": "new"}`, `drop=["key"]`, `replace={"key": tensor}`,
    `add={"key": tensor}` (added to the first shard).
    """
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    src, dst = Path(src), Path(dst)
    shutil.copytree(src, dst)
    index_path = dst / "model.safetensors.index.json"
    index = json.loads(index_path.read_text())
    wmap = index["weight_map"]
    rename, replace, add = rename or {}, replace or {}, add or {}
    for key in [*rename, *drop, *replace]:
        if key not in wmap:
            raise KeyError(f"edit_checkpoint: {key!r} is not in {src}")
    first_shard = sorted(set(wmap.values()))[0]
    touched = {wmap[k] for k in [*rename, *drop, *replace]} | ({first_shard} if add else set())
    for shard in sorted(touched):
        tensors = load_file(str(dst / shard))
        for old, new in rename.items():
            if wmap[old] == shard:
                tensors[new] = tensors.pop(old)
        for key in drop:
            if wmap[key] == shard:
                del tensors[key]
        for key, t in replace.items():
            if wmap[key] == shard:
                tensors[key] = t.to(torch.bfloat16).contiguous()
        if shard == first_shard:
            tensors.update({k: t.to(torch.bfloat16).contiguous() for k, t in add.items()})
        save_file(tensors, str(dst / shard), metadata={"format": "pt"})
    for old, new in rename.items():
        wmap[new] = wmap.pop(old)
    for key in drop:
        del wmap[key]
    wmap.update({k: first_shard for k in add})
    total = 0
    for shard in sorted(set(wmap.values())):
        with safe_open(str(dst / shard), framework="pt") as f:
            total += sum(math.prod(f.get_slice(k).get_shape()) * 2 for k in f.keys())  # bf16: 2 bytes
    index["metadata"]["total_size"] = total
    index_path.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
    return dst


# ------------------------------------------------------------------------------------------------------
# The reference composition (timm + transformers only), rebuilt from the files
# ------------------------------------------------------------------------------------------------------


def _sentencepiece(ckpt_dir):
    import sentencepiece as spm

    return spm.SentencePieceProcessor(model_file=str(Path(ckpt_dir) / "tokenizer.model"))


def read_checkpoint_tensors(ckpt_dir) -> dict:
    """Every tensor of the checkpoint, via model.safetensors.index.json (bf16, as stored)."""
    from safetensors.torch import load_file

    ckpt_dir = Path(ckpt_dir)
    index = json.loads((ckpt_dir / "model.safetensors.index.json").read_text())
    tensors = {}
    for shard in sorted(set(index["weight_map"].values())):
        tensors.update(load_file(str(ckpt_dir / shard)))
    return tensors


def _tower_from_state(timm_id: str, state: dict, image_size: int):
    """A timm tower sized from its tensors (heads: the real 16), strictly loaded."""
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    width = state["patch_embed.proj.weight"].shape[0]
    mlp_hidden = state["blocks.0.mlp.fc1.weight"].shape[0]
    tower = make_tower(timm_id, image_size=image_size, width=width, depth=depth, mlp_hidden=mlp_hidden)
    state = {(k[: -len("scale_factor")] + "gamma" if k.endswith(".scale_factor") else k): v for k, v in state.items()}
    tower.load_state_dict(state, strict=True)  # every tensor of the tower, attn_pool and norm included
    return tower


class ReferenceOpenVLA(nn.Module):
    """OpenVLA's forward (modeling_prismatic.py, multimodal branch) from timm + transformers pieces."""

    def __init__(self, featurizer, fused_featurizer, projector, llm):
        super().__init__()
        self.featurizer, self.fused_featurizer = featurizer, fused_featurizer
        self.projector, self.llm = projector, llm

    def patch_features(self, pixel_values):  # (B, 6, S, S) -> (B, P, C_dino + C_siglip)
        img, img_fused = torch.split(pixel_values, [3, 3], dim=1)  # DINO's 3 channels first
        # OpenVLA: get_intermediate_layers(n={len(blocks) - 2}): second-to-last block, no norm, no prefix tokens
        f = self.featurizer.get_intermediate_layers(img, n={len(self.featurizer.blocks) - 2})[0]
        g = self.fused_featurizer.get_intermediate_layers(img_fused, n={len(self.fused_featurizer.blocks) - 2})[0]
        return torch.cat([f, g], dim=2)

    def embeds(self, pixel_values, input_ids):  # -> (B, 1 + P + T - 1, C)
        patches = self.projector(self.patch_features(pixel_values))
        tok = self.llm.get_input_embeddings()(input_ids)
        return torch.cat([tok[:, :1], patches, tok[:, 1:]], dim=1)  # patches go right after <s>

    def forward(self, pixel_values, input_ids):  # -> logits (B, 1 + P + T - 1, V) float32
        x = self.embeds(pixel_values, input_ids)
        mask = torch.ones(x.shape[:2], dtype=torch.long)
        return self.llm(inputs_embeds=x, attention_mask=mask, use_cache=False).logits.float()


def load_reference(ckpt_dir) -> ReferenceOpenVLA:
    """Rebuild the reference model (fp32) from a checkpoint directory; every tensor must be consumed."""
    from transformers import LlamaConfig, LlamaForCausalLM

    ckpt_dir = Path(ckpt_dir)
    config = json.loads((ckpt_dir / "config.json").read_text())
    if list(config["timm_model_ids"]) != list(TIMM_MODEL_IDS):
        raise ValueError(f"{ckpt_dir}/config.json: timm_model_ids {config['timm_model_ids']} != {list(TIMM_MODEL_IDS)}")
    tensors = {k: v.float() for k, v in read_checkpoint_tensors(ckpt_dir).items()}
    groups = {p: {k[len(p):]: v for k, v in tensors.items() if k.startswith(p)}
              for p in ("vision_backbone.featurizer.", "vision_backbone.fused_featurizer.", "projector.",
                        "language_model.")}
    stray = set(tensors) - {p + k for p, g in groups.items() for k in g}
    if stray:
        raise KeyError(f"{ckpt_dir}: tensors outside the four OpenVLA modules: {sorted(stray)}")
    dino = _tower_from_state(TIMM_MODEL_IDS[0], groups["vision_backbone.featurizer."], config["image_sizes"][0])
    siglip = _tower_from_state(TIMM_MODEL_IDS[1], groups["vision_backbone.fused_featurizer."], config["image_sizes"][1])
    proj = groups["projector."]
    projector = FusedGeluMLPProjector(proj["fc1.weight"].shape[1], proj["fc3.weight"].shape[0])
    projector.load_state_dict(proj, strict=True)
    # OpenVLAConfig: text_config = CONFIG_MAPPING["llama"](**text_config): LlamaConfig defaults fill the rest.
    # A small checkpoint's sizes are not the defaults: they come from its tensors, the heads stay LlamaConfig's.
    lm = groups["language_model."]
    n_layers = 1 + max(int(k.split(".")[2]) for k in lm if k.startswith("model.layers."))
    sizes = llama_sizes(config["text_config"], lm["model.embed_tokens.weight"].shape[1], n_layers,
                        lm["model.layers.0.mlp.gate_proj.weight"].shape[0])
    llm = LlamaForCausalLM(LlamaConfig(**sizes, attn_implementation="eager"))
    llm.load_state_dict(groups["language_model."], strict=True)
    return ReferenceOpenVLA(dino, siglip, projector, llm).float().eval()


def _as_reference(ref_or_dir) -> ReferenceOpenVLA:
    return ref_or_dir if isinstance(ref_or_dir, ReferenceOpenVLA) else load_reference(ref_or_dir)


@torch.no_grad()
def reference_forward(ckpt_dir, pixel_values, input_ids) -> torch.Tensor:
    """Logits (B, 1 + P + T - 1, V) of the OpenVLA composition; `ckpt_dir` may be a loaded ReferenceOpenVLA."""
    return _as_reference(ckpt_dir)(pixel_values.float(), input_ids)


@torch.no_grad()
def reference_generate(ckpt_dir, pixel_values, input_ids, max_new_tokens: int = 7,
                       use_cache: bool = True) -> torch.Tensor:
    """Greedy decoding of `max_new_tokens` ids (B, n) with transformers' Llama, as OpenVLA's generate does:
    the image enters on the first step only; later steps feed one token with the KV cache.
    `use_cache=False` recomputes the whole sequence each step (an independent check of the cache)."""
    ref = _as_reference(ckpt_dir)
    pixel_values = pixel_values.float()
    if not use_cache:
        ids = input_ids
        for _ in range(max_new_tokens):
            nxt = ref(pixel_values, ids)[:, -1].argmax(-1, keepdim=True)
            ids = torch.cat([ids, nxt], dim=1)
        return ids[:, input_ids.shape[1]:]
    import inspect

    # recent transformers name the KV cache `cache`; older ones (OpenVLA's 4.40.1) `past_key_values`
    cache_kw = "cache" if "cache" in inspect.signature(ref.llm.forward).parameters else "past_key_values"
    x = ref.embeds(pixel_values, input_ids)
    mask = torch.ones(x.shape[:2], dtype=torch.long)
    out = ref.llm(inputs_embeds=x, attention_mask=mask, use_cache=True)
    new = []
    for step in range(max_new_tokens):
        nxt = out.logits[:, -1].argmax(-1, keepdim=True)  # (B, 1)
        new.append(nxt)
        if step + 1 == max_new_tokens:
            break
        mask = torch.cat([mask, torch.ones_like(nxt)], dim=1)
        out = ref.llm(input_ids=nxt, attention_mask=mask, use_cache=True, **{cache_kw: getattr(out, cache_kw)})
    return torch.cat(new, dim=1)


def reference_prompt_ids(ckpt_dir, instruction: str) -> list[int]:
    """`<s>` + the inference prompt + the lone "▁" piece (OpenVLA predict_action appends 29871 when the
    prompt does not end with it; ours is `piece_to_id("▁")`)."""
    sp = _sentencepiece(ckpt_dir)
    ids = [sp.bos_id()] + sp.encode(PROMPT.format(instruction.lower()))
    lone_space = sp.piece_to_id("\u2581")
    return ids if ids[-1] == lone_space else ids + [lone_space]


def tf_crop_and_resize(image: np.ndarray, box, out_hw) -> np.ndarray:
    """tf.image.crop_and_resize's bilinear CPU kernel (crop_and_resize_op.cc), one image (H, W, C) float32 and
    one box (y1, x1, y2, x2), transcribed loop for loop in float32."""
    f32 = np.float32
    H, W, _ = image.shape
    h, w = out_hw
    y1, x1, y2, x2 = (f32(v) for v in box)
    height_scale = (y2 - y1) * f32(H - 1) / f32(h - 1)
    width_scale = (x2 - x1) * f32(W - 1) / f32(w - 1)
    out = np.zeros((h, w, image.shape[2]), f32)
    for y in range(h):
        in_y = y1 * f32(H - 1) + f32(y) * height_scale
        top, bottom = int(np.floor(in_y)), int(np.ceil(in_y))
        y_lerp = f32(in_y - f32(top))
        for x in range(w):
            in_x = x1 * f32(W - 1) + f32(x) * width_scale
            left, right = int(np.floor(in_x)), int(np.ceil(in_x))
            x_lerp = f32(in_x - f32(left))
            top_v = image[top, left] + (image[top, right] - image[top, left]) * x_lerp
            bottom_v = image[bottom, left] + (image[bottom, right] - image[bottom, left]) * x_lerp
            out[y, x] = top_v + (bottom_v - top_v) * y_lerp
    return out


def openvla_center_crop(img: np.ndarray) -> np.ndarray:
    """get_vla_action(center_crop=True) in NumPy: convert_image_dtype to float32, the centred box of 0.9 area
    (openvla_utils.crop_and_resize, its float32 arithmetic), crop_and_resize back to the frame's size, clip,
    convert_image_dtype back to uint8 with saturate=True (x * 255.5, clipped, truncated)."""
    x = img.astype(np.float32) * np.float32(1 / 255)
    side = np.sqrt(np.float32(0.9))
    offset = (np.float32(1) - side) / np.float32(2)
    crop = tf_crop_and_resize(x, (offset, offset, offset + side, offset + side), img.shape[:2])
    return np.clip(np.clip(crop, 0, 1) * np.float32(255.5), 0, 255).astype(np.uint8)


def prismatic_processor(images: np.ndarray, size: int, means, stds) -> torch.Tensor:  # -> (B, 3 * towers, S, S)
    """PrismaticImageProcessor ("resize-naive"): per tower TVF.resize of the PIL image to (size, size), bicubic,
    then TVF.to_tensor and TVF.normalize; the towers' channels concatenated, DINO's first."""
    import torchvision.transforms.functional as TVF
    from PIL import Image

    out = []
    for img in images:
        pil = Image.fromarray(img)
        towers = [TVF.normalize(TVF.to_tensor(TVF.resize(pil, [size, size], interpolation=TVF.InterpolationMode.BICUBIC,
                                                         antialias=True)), m, sd) for m, sd in zip(means, stds)]
        out.append(torch.cat(towers, 0))
    return torch.stack(out)


def reference_pixel_values(ckpt_dir, images, center_crop: bool) -> torch.Tensor:
    """OpenVLA's pixels for uint8 upright images (B, H, W, 3) or (H, W, 3): get_vla_action's centre crop when
    asked (the LIBERO fine-tunes), then PrismaticImageProcessor with the checkpoint's `tvf_normalize_params`."""
    pre = json.loads((Path(ckpt_dir) / "preprocessor_config.json").read_text())
    images = np.asarray(images)
    images = images[None] if images.ndim == 3 else images
    if center_crop:
        images = np.stack([openvla_center_crop(img) for img in images])
    size = pre["input_sizes"][0][1]
    norms = pre["tvf_normalize_params"]
    return prismatic_processor(images, size, [n["mean"] for n in norms], [n["std"] for n in norms])


def reference_unnormalize(token_ids, action_stats: dict, vocab_size: int = BASE_VOCAB,
                          n_bins: int = N_ACTION_BINS) -> np.ndarray:
    """OpenVLAForActionPrediction.predict_action's arithmetic: ids -> bin centres -> BOUNDS_Q99 inverse
    where mask (no epsilon); masked-out dims (the gripper) are returned normalised."""
    bins = np.linspace(-1, 1, n_bins)
    centres = (bins[:-1] + bins[1:]) / 2.0
    d = np.clip(vocab_size - np.asarray(token_ids) - 1, 0, centres.shape[0] - 1)
    a = centres[d]
    q01, q99 = np.asarray(action_stats["q01"]), np.asarray(action_stats["q99"])
    mask = np.asarray(action_stats.get("mask", np.ones_like(q01, dtype=bool)), dtype=bool)
    return np.where(mask, 0.5 * (a + 1) * (q99 - q01) + q01, a)


# ------------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------------

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Write a small checkpoint in the exact openvla/openvla-7b layout.")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pretrained", action="store_true",
                        help="openvla-7b layout (no dataset_statistics.json) instead of a fine-tuned run's")
    args = parser.parse_args()
    info = make_openvla_checkpoint(args.out_dir, seed=args.seed, finetuned=not args.pretrained)
    print(json.dumps(info, indent=2))
