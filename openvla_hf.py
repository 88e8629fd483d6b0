"""OpenVLA's Hugging Face directory (`openvla/openvla-7b` and its LIBERO fine-tunes), read as it is released.

OpenVLA writes its checkpoints as a transformers model (`OpenVLAForActionPrediction`): config.json with the
timm ids of its towers and a `text_config`, safetensors shards under OpenVLA's key names, tokenizer.model, and
for a fine-tune dataset_statistics.json. `MetaVLA.from_pretrained` reads such a directory through this file:
  * `config_fields`: config.json (and preprocessor_config.json) -> the fields of a MetaVLAConfig: the towers from
    the timm-id table and the tensors' shapes, the Llama from `text_config` filled as OpenVLAConfig fills it
    (docs/design.md, "OpenVLA's config.json");
  * `openvla_key_table`: every key of the shards consumed or skipped by name, beside backbone.py's Llama table;
  * `openvla_crops`, `tokenizer`, `dataset_statistics`: the centre crop, the text and the statistics it acts with.

References: OpenVLA `prismatic/extern/hf/configuration_prismatic.py`, `modeling_prismatic.py`,
`processing_prismatic.py`, `vla-scripts/extern/convert_openvla_weights_to_hf.py`, `experiments/robot/libero/
run_libero_eval.py`; timm `vision_transformer.py`; transformers `configuration_llama.py`.
"""
from __future__ import annotations

import re
import warnings
from dataclasses import replace
from pathlib import Path

import loading
from backbone import SentencePieceTokenizer, ViTConfig, llama_config_from_hf, llama_key_table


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
        raise loading.CheckpointError(f"{where}: timm_model_ids entry {timm_id!r} is unknown; known: "
                                      f"{sorted(TIMM_FAMILIES)}")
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
    OpenVLA's converter renamed it `scale_factor` (vla-scripts/extern/convert_openvla_weights_to_hf.py), which is
    also our name."""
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
                      f"{cfg['llm_backbone_id']!r} has {heads}; using text_config's, as OpenVLAConfig does",
                      stacklevel=2)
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


def config_fields(path: Path, cfg: dict) -> tuple[dict, list]:
    """An OpenVLA directory's config.json `cfg` -> (MetaVLAConfig's fields, the checkpoint's files)."""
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
    fields = dict(
        towers=towers, llm=llm, tokenizer="sentencepiece",
        base_vocab=pad,  # OpenVLA's ActionTokenizer uses tokenizer.vocab_size = 32000, where <PAD> was appended
        bos_id=text.get("bos_token_id", 1), eos_id=text.get("eos_token_id", 2), pad_id=pad,
        n_bins=cfg.get("n_action_bins", 256), center_crop=openvla_crops(path)[0])
    return fields, files


def tokenizer(path: Path) -> SentencePieceTokenizer:
    """The directory's tokenizer.model (OpenVLA checkpoints ship the Llama-2 SentencePiece model)."""
    if not (path / "tokenizer.model").exists():
        raise loading.CheckpointError(f"{path / 'tokenizer.model'}: missing (OpenVLA checkpoints ship the Llama-2 "
                                      "SentencePiece model)")
    return SentencePieceTokenizer(path / "tokenizer.model")


def dataset_statistics(path: Path, cfg: dict) -> dict:
    """The statistics a policy un-normalises with: a fine-tuned run's dataset_statistics.json replaces config.json's
    norm_stats (run_libero_eval.py)."""
    stats_file = path / "dataset_statistics.json"
    return loading.read_json(stats_file) if stats_file.exists() else dict(cfg.get("norm_stats") or {})
