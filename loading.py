"""Checkpoint files: a streaming safetensors reader, strict key tables, atomic writes, the OpenVLA layout.

What lives here (metavla.py calls it; it holds no model code):
  1. reading and writing safetensors (single file or shards + `model.safetensors.index.json`), reading
     tensor by tensor straight into freshly allocated memory, so loading 15 GB of bf16 weights needs
     about 15 GB of RAM and no more (a memory map would add the mapped shard on top);
  2. `load_into`: build a model on the meta device, then fill every parameter from the files through an
     explicit key table: each checkpoint key is consumed or skipped *by name*; a key that is unexpected,
     missing or of the wrong shape is an error naming it (STYLE.md, principle 5);
  3. crash-safe checkpoint directories (write beside, then a swap of renames that a crash at any point
     leaves recoverable) and `hf:` hub ids;
  4. the OpenVLA HF directory (`openvla/openvla-7b` and its LIBERO fine-tunes, REFERENCE s.3): config
     mapping, the timm-id table and the key table.

Key tables are lists of (checkpoint key template, our parameter name template or None). In templates
`{}` stands for a block/layer index and a trailing `*` matches any suffix; None means "skipped on
purpose" and the table says why next to it.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import struct
import tempfile
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn as nn


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated or does not match the model; the message names the file/key."""


# ----------------------------------------------------------------------------------------------------
# 1. safetensors, read and written by hand (format: u64 header length, JSON header, raw little-endian data)

_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
           "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
           "BOOL": torch.bool}
INDEX_FILE = "model.safetensors.index.json"


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None


def write_json(path: Path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=2) + "\n")


def read_header(path: Path) -> tuple[dict, int]:
    """The tensor table of one safetensors file and the byte offset where its data starts."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        raw = f.read(8)
        n = struct.unpack("<Q", raw)[0] if len(raw) == 8 else -1
        if n < 0 or 8 + n > size:
            raise CheckpointError(f"{path}: truncated or not a safetensors file (header of {n} bytes, file of {size})")
        try:
            header = json.loads(f.read(n))
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise CheckpointError(f"{path}: corrupt safetensors header") from None
    header.pop("__metadata__", None)
    end = max((info["data_offsets"][1] for info in header.values()), default=0)
    if 8 + n + end > size:
        raise CheckpointError(f"{path}: truncated: its header promises {8 + n + end} bytes, the file has {size}")
    return header, 8 + n


def read_tensor(f, info: dict, data_start: int) -> torch.Tensor:
    """Read one tensor from an open file into a new CPU tensor of the stored dtype."""
    t = torch.empty(info["shape"], dtype=_DTYPES[info["dtype"]])
    begin, end = info["data_offsets"]
    if t.numel():
        f.seek(data_start + begin)
        f.readinto(t.view(-1).view(torch.uint8).numpy()[: end - begin])
    return t


def checkpoint_files(path: Path) -> list[Path]:
    """The weight files of a checkpoint directory: the shards its index names, or model.safetensors."""
    path = Path(path)
    weight_map = read_weight_map(path)
    files = [path / name for name in dict.fromkeys(weight_map.values())] if weight_map else [path / "model.safetensors"]
    for file in files:
        if not file.exists():
            raise CheckpointError(f"{file}: missing (expected a safetensors weight file)")
    return files


def read_weight_map(path: Path) -> dict | None:
    """{key: shard file name} from model.safetensors.index.json, or None for a single-file checkpoint."""
    if not (path / INDEX_FILE).exists():
        return None
    index = read_json(path / INDEX_FILE)
    if not isinstance(index.get("weight_map"), dict):
        raise CheckpointError(f"{path / INDEX_FILE}: no 'weight_map' object")
    return index["weight_map"]


def stored_dtype(files: list[Path]) -> torch.dtype:
    header, _ = read_header(files[0])
    floats = [_DTYPES[i["dtype"]] for i in header.values() if _DTYPES[i["dtype"]].is_floating_point]
    return floats[0] if floats else torch.float32


def save_tensors(tensors: dict, path: Path) -> None:
    from safetensors.torch import save_file

    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(path))


def load_tensors(path: Path, names=None) -> dict:
    """The tensors `names` of one safetensors file (None: all of them), each checked to be finite."""
    header, start = read_header(path)
    names = list(header) if names is None else names
    missing = [n for n in names if n not in header]
    if missing:
        raise CheckpointError(f"{path}: missing tensors {missing}")
    with open(path, "rb") as f:
        return {n: check_finite(read_tensor(f, header[n], start), path, n) for n in names}


FINITE_CHUNK = 1 << 24  # elements per slice of check_finite's mask: 16 MB, small beside the weights (section 1)


def check_finite(t: torch.Tensor, file, key: str) -> torch.Tensor:
    """`t`, refused by file and key when it holds a NaN or an infinity: such a model still acts, and its
    evaluation reads as a quiet 0 % rather than an error. Checked in slices, so the mask stays small."""
    if t.is_floating_point() and not all(bool(torch.isfinite(part).all()) for part in t.reshape(-1).split(FINITE_CHUNK)):
        raise CheckpointError(f"{file}: key '{key}' holds NaN or infinite values, expected finite numbers")
    return t


def save_sharded(state: dict, path: Path, max_shard_bytes: int) -> None:
    """model.safetensors, or model-0000i-of-0000n.safetensors + the index when over `max_shard_bytes`."""
    seen, shards, size = set(), [[]], 0
    for name, t in state.items():
        nbytes = t.numel() * t.element_size()
        if shards[-1] and size + nbytes > max_shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append(name)
        size += nbytes
    # safetensors refuses tensors that share memory (tied weights): those get their own copy.
    def own(t):
        key = (t.data_ptr(), t.shape)
        fresh = key in seen
        seen.add(key)
        return t.clone() if fresh else t
    if len(shards) == 1:
        save_tensors({n: own(state[n]) for n in shards[0]}, path / "model.safetensors")
        return
    weight_map = {}
    for i, names in enumerate(shards):
        file = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        save_tensors({n: own(state[n]) for n in names}, path / file)
        weight_map.update({n: file for n in names})
    total = sum(t.numel() * t.element_size() for t in state.values())
    write_json(path / INDEX_FILE, {"metadata": {"total_size": total}, "weight_map": weight_map})


# ----------------------------------------------------------------------------------------------------
# 2. Strict loading through a key table


def _compile(table):
    rules = []
    for src, dst in table:
        pattern = re.escape(src).replace(r"\{\}", r"(\d+)")
        pattern = pattern[:-2] + "(.*)" if src.endswith("*") else pattern
        rules.append((re.compile(pattern + "$"), dst))
    return rules


def map_key(rules, key: str):
    """-> (our name or None when skipped on purpose, matched?)."""
    for pattern, dst in rules:
        m = pattern.match(key)
        if m:
            if dst is None:
                return None, True
            name = dst
            for g in m.groups():
                name = name.replace("{}", g, 1) if "{}" in name else name + g
            return name, True
    return None, False


@contextlib.contextmanager
def skip_init():
    """Construction without random initialisation: every tensor is about to be overwritten, and on the
    meta device torch.nn.init's decompositions would import torch._dynamo (about 180 MB, 1.7 s)."""
    names = [n for n in dir(nn.init) if n.endswith("_") and not n.startswith("_")]
    saved = {n: getattr(nn.init, n) for n in names}
    for n in names:
        setattr(nn.init, n, lambda tensor, *args, **kwargs: tensor)
    try:
        yield
    finally:
        for n, f in saved.items():
            setattr(nn.init, n, f)


def load_into(build, files: list[Path], table, dtype, device) -> nn.Module:
    """Build the model on the meta device and fill it tensor by tensor; `table` None = identity names."""
    with torch.device("meta"), skip_init():
        model = build()
    params = dict(model.named_parameters(remove_duplicate=False))
    rules = None if table is None else _compile(table)
    weight_map = read_weight_map(files[0].parent)
    filled, seen = set(), set()
    for file in files:
        header, start = read_header(file)
        with open(file, "rb") as f:
            for key, info in header.items():
                if weight_map is not None and weight_map.get(key) != file.name:
                    raise CheckpointError(f"{file.name}: holds key '{key}', which {INDEX_FILE} puts in {weight_map.get(key)}")
                seen.add(key)
                name, matched = (key, key in params) if rules is None else map_key(rules, key)
                if name is None and matched:
                    continue  # skipped on purpose by the table
                if name not in params:
                    raise CheckpointError(f"{file.name}: unexpected key '{key}' (no such parameter in the model)")
                want = tuple(params[name].shape)
                if tuple(info["shape"]) != want:
                    raise CheckpointError(f"{file.name}: key '{key}' has shape {tuple(info['shape'])}, the model expects {want}")
                t = check_finite(read_tensor(f, info, start), file, key)
                t = t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)
                _assign(model, name, t)
                filled.add(name)
    if weight_map is not None and set(weight_map) - seen:
        raise CheckpointError(f"{INDEX_FILE}: lists key '{sorted(set(weight_map) - seen)[0]}', which no shard holds")
    _tie_shared(model, params, filled)
    missing = [_source_key(table, n) for n in params if n not in filled]
    if missing:
        shown = ", ".join(f"'{k}'" for k in missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise CheckpointError(f"{files[0].parent}: missing key {shown}")
    return model


def _source_key(table, name: str) -> str:
    """The checkpoint key that a table maps onto our parameter `name` (for error messages)."""
    for src, dst in table or []:
        if dst is None:
            continue
        m = re.fullmatch(re.escape(dst).replace(r"\{\}", r"(\d+)"), name)
        if m:
            for g in m.groups():
                src = src.replace("{}", g, 1)
            return src
    return name


def _assign(model: nn.Module, name: str, t: torch.Tensor) -> None:
    module_name, _, leaf = name.rpartition(".")
    module = model.get_submodule(module_name)
    setattr(module, leaf, nn.Parameter(t, requires_grad=getattr(module, leaf).requires_grad))


def _tie_shared(model, params, filled):
    """Parameters that were one tensor at construction (tied embeddings) are one tensor again."""
    groups = {}
    for name, p in params.items():
        groups.setdefault(id(p), []).append(name)
    for names in groups.values():
        source = next((n for n in names if n in filled), None)
        for n in names:
            if source and n != source:
                module_name, _, leaf = n.rpartition(".")
                setattr(model.get_submodule(module_name), leaf, model.get_parameter(source))
                filled.add(n)


# ----------------------------------------------------------------------------------------------------
# 3. Crash-safe checkpoint directories and hub ids
#
# A checkpoint directory PATH = DIR/NAME (say runs/tiny/checkpoint) is replaced in five steps. Each step that
# moves a directory is one rename, atomic on one file system: a crash leaves it done or not done.
#   1. `write` fills a fresh DIR/.NAME.tmp-XXXX. Until `write` returns it may be half written: never read.
#   2. the finished tmp is renamed .NAME.new: a complete checkpoint from this instant on (the rename is the
#      marker that says "complete"; a marker file would say the same, and then stay in the checkpoint);
#   3. PATH, if there is one, is renamed .NAME.old;
#   4. .NAME.new is renamed PATH;
#   5. .NAME.old is removed.
# Why this is safe: a rename only ever puts a complete directory at PATH or at .NAME.new, and PATH is missing
# only between steps 3 and 4, when .NAME.new exists. So whichever step a crash interrupts, PATH or .NAME.new holds a
# complete checkpoint (once one was ever saved), and `recover_directory` finishes an interrupted swap by
# renaming .NAME.new (else .NAME.old, the previous good copy) to PATH. Readers call it before they read; the
# next save calls it too, then removes what a crash left beside PATH. Only the saving process (train.py's
# rank 0) removes anything, as a reader may run while a save is still writing its tmp.


def _beside(path: Path, kind: str) -> Path:
    """.NAME.new or .NAME.old, in PATH's parent."""
    return path.parent / f".{path.name}.{kind}"


def recover_directory(path) -> Path:
    """Finish a swap that a crash interrupted (PATH missing): .NAME.new, else .NAME.old, becomes PATH."""
    path = Path(path)
    if path.exists():
        return path
    for spare in (_beside(path, "new"), _beside(path, "old")):
        if spare.is_dir():
            with contextlib.suppress(FileNotFoundError):  # another reader moved it first: PATH is there now
                os.rename(spare, path)
            break
    return path


def atomic_directory(path, write) -> Path:
    """Run `write(tmp)` on a fresh temporary directory beside `path`, then swap it into place (the five steps
    above). Leftovers of an earlier crash (tmp directories, a .new or .old beside a complete PATH) go first."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover_directory(path)
    new, old = _beside(path, "new"), _beside(path, "old")
    for leftover in [*path.parent.glob(f".{path.name}.tmp-*"), new, old]:
        shutil.rmtree(leftover, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        write(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.rename(tmp, new)
    if path.exists():
        os.rename(path, old)
    os.rename(new, path)
    shutil.rmtree(old, ignore_errors=True)
    return path


HUB_PREFIX = "hf:"  # hf:org/name downloads from the Hugging Face hub; nothing else does
HUB_ID = r"[\w.-]+/[\w.-]+"


def resolve_path(path) -> Path:
    """A local checkpoint directory as is (after `recover_directory`); `hf:org/name` downloaded through
    huggingface_hub. Only the prefix downloads: a mistyped local path such as runs/tny looks like org/name
    too, and must not fetch a stranger's model."""
    text = str(path)
    if text.startswith(HUB_PREFIX):
        repo = text[len(HUB_PREFIX):]
        if not re.fullmatch(HUB_ID, repo) or repo.startswith("."):
            raise CheckpointError(f"{text}: expected hf:org/name, a model id on the Hugging Face hub")
        try:
            from huggingface_hub import snapshot_download
        except ImportError:
            raise CheckpointError(f"{text}: downloading needs huggingface_hub (pip install huggingface_hub)") from None
        try:
            return Path(snapshot_download(repo))
        except Exception as e:  # offline, no such repository, no access
            first = (str(e).strip().splitlines() or [""])[0]
            raise CheckpointError(f"{text}: download failed ({type(e).__name__}: {first})") from None
    p = recover_directory(path)
    if p.is_dir():
        return p
    if p.exists():
        raise CheckpointError(f"{p}: expected a checkpoint directory, found a file")
    looks_like_hub = re.fullmatch(HUB_ID, text) and not text.startswith(".")
    raise CheckpointError(f"{p}: no such directory" + (f" (a hub model is written hf:{text})" if looks_like_hub else ""))


# ----------------------------------------------------------------------------------------------------
# 4. OpenVLA HF directories (REFERENCE s.3)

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
        header, _ = read_header(file)
        shapes.update({k: tuple(v["shape"]) for k, v in header.items()})
    return shapes


def _tower_config(timm_id: str, prefix: str, shapes: dict, image_size: int, where):
    import metavla

    if timm_id not in TIMM_FAMILIES:
        raise CheckpointError(f"{where}: timm_model_ids entry {timm_id!r} is unknown; known: {sorted(TIMM_FAMILIES)}")
    fam = TIMM_FAMILIES[timm_id]
    need = [f"{prefix}pos_embed", f"{prefix}patch_embed.proj.weight", f"{prefix}blocks.0.mlp.fc1.weight"]
    for key in need:
        if key not in shapes:
            raise CheckpointError(f"{where}: missing key '{key}'")
    _, n_patches, dim = shapes[f"{prefix}pos_embed"]
    depth = 1 + max(int(m.group(1)) for k in shapes if (m := re.match(re.escape(prefix) + r"blocks\.(\d+)\.", k)))
    return metavla.ViTConfig(
        image_size=image_size, patch_size=shapes[f"{prefix}patch_embed.proj.weight"][-1], dim=dim, depth=depth,
        heads=fam["heads"], mlp_dim=shapes[f"{prefix}blocks.0.mlp.fc1.weight"][0],
        class_token=f"{prefix}cls_token" in shapes,
        registers=shapes[f"{prefix}reg_token"][1] if f"{prefix}reg_token" in shapes else 0,
        layer_scale=fam["layer_scale"], gelu=fam["gelu"], feature_layer=-2, mean=fam["mean"], std=fam["std"])


def vit_key_table(src: str, dst: str, tower, layer_scale: str = "scale_factor") -> list:
    """A timm ViT's keys under `src` -> our tower under `dst`. timm names LayerScale's parameter `gamma`;
    OpenVLA's converter renamed it `scale_factor` (REFERENCE s.3), which is also our name."""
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
    import metavla

    table = [("projector.fc{}.weight", "projector.fc{}.weight"), ("projector.fc{}.bias", "projector.fc{}.bias")]
    for i, (prefix, tower) in enumerate(zip(TOWER_PREFIXES, config.towers)):
        table += vit_key_table(prefix, f"towers.{i}.", tower)
    return table + [(s, d and f"llm.{d}") for s, d in metavla.llama_key_table("language_model.")]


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

    Sizes the weights fix (vocabulary, width, MLP width, depth) are read from the tensors when absent; a
    present one must agree with them. The heads come from `llm_backbone_id`'s backbone where it names one
    we know, else from LlamaConfig's default (32) as OpenVLAConfig would; the norm eps and RoPE base from
    LlamaConfig's defaults. A wrong head count then fails in the key table, naming the k_proj key.
    """
    text = dict(cfg["text_config"])
    for key in (f"{LLM_PREFIX}embed_tokens.weight", f"{LLM_PREFIX}layers.0.mlp.gate_proj.weight"):
        if key not in shapes:
            raise CheckpointError(f"{where.parent}: missing key '{key}'")
    layers = {int(m.group(1)) for k in shapes if (m := re.match(re.escape(LLM_PREFIX) + r"layers\.(\d+)\.", k))}
    vocab, width = shapes[f"{LLM_PREFIX}embed_tokens.weight"]
    measured = {"vocab_size": (vocab, "embed_tokens.weight rows"), "hidden_size": (width, "embed_tokens.weight width"),
                "intermediate_size": (shapes[f"{LLM_PREFIX}layers.0.mlp.gate_proj.weight"][0], "gate_proj.weight rows"),
                "num_hidden_layers": (max(layers) + 1, "layers in the weights")}
    for field_name, (value, what) in measured.items():
        if field_name in text and text[field_name] != value:
            raise CheckpointError(f"{where}: text_config '{field_name}' is {text[field_name]}, but the weights have "
                                  f"{value} ({what})")
        text[field_name] = value
    heads = LLM_BACKBONE_HEADS.get(cfg.get("llm_backbone_id"))
    if heads is not None and text.get("num_attention_heads", heads) != heads:
        raise CheckpointError(f"{where}: text_config 'num_attention_heads' is {text['num_attention_heads']}, but "
                              f"llm_backbone_id {cfg['llm_backbone_id']!r} has {heads}")
    if heads is not None:
        text.setdefault("num_attention_heads", heads)
    return {**LLAMA_CONFIG_DEFAULTS, **text}


def load_openvla(path: Path, cfg: dict, dtype, device, overrides):
    """Build MetaVLA from an OpenVLA HF checkpoint directory (config.json, shards, tokenizer.model, ...)."""
    import metavla

    where = path / "config.json"
    for key in ("timm_model_ids", "text_config"):
        if key not in cfg:
            raise CheckpointError(f"{where}: missing '{key}' (expected an OpenVLA or MetaVLA config.json)")
    files = checkpoint_files(path)
    shapes = _all_shapes(files)
    image_size = (cfg.get("image_sizes") or [224])[0]
    ids = cfg["timm_model_ids"] if cfg.get("use_fused_vision_backbone", True) else cfg["timm_model_ids"][:1]
    towers = tuple(_tower_config(tid, prefix, shapes, image_size, where) for tid, prefix in zip(ids, TOWER_PREFIXES))
    pre = path / "preprocessor_config.json"
    if pre.exists():
        # The HF processor normalises with `tvf_normalize_params`: the converter ran under bf16, so DINO's
        # constants are bf16-rounded there (0.484375, ...), while `means` / `stds` keep the exact values.
        p = read_json(pre)
        norms = p.get("tvf_normalize_params") or [{"mean": m, "std": s} for m, s in zip(p["means"], p["stds"])]
        towers = tuple(replace(t, mean=tuple(n["mean"]), std=tuple(n["std"])) for t, n in zip(towers, norms))
    text = openvla_text_config(cfg, shapes, where)
    try:
        llm = metavla.llama_config_from_hf(text, where)
    except CheckpointError:
        raise
    except ValueError as e:  # LlamaConfig's own checks, e.g. a head count that does not divide the width
        raise CheckpointError(f"{where}: text_config: {e}") from None
    pad = cfg.get("pad_token_id", text.get("pad_token_id", 32000))
    config = metavla.MetaVLAConfig(
        towers=towers, llm=llm, tokenizer="sentencepiece",
        base_vocab=pad,  # OpenVLA's ActionTokenizer uses tokenizer.vocab_size = 32000, where <PAD> was appended
        bos_id=text.get("bos_token_id", 1), eos_id=text.get("eos_token_id", 2), pad_id=pad,
        n_bins=cfg.get("n_action_bins", 256),
        # The LIBERO fine-tunes were trained with random crops, and run_libero_eval.py acts with center_crop=True;
        # the base model was not, and its own predict_action crops nothing. A fine-tune ships its statistics.
        center_crop=(path / "dataset_statistics.json").exists())
    config = replace(config, **overrides)
    tokenizer = metavla.SentencePieceTokenizer(path / "tokenizer.model") if (path / "tokenizer.model").exists() else None
    if tokenizer is None:
        raise CheckpointError(f"{path / 'tokenizer.model'}: missing (OpenVLA checkpoints ship the Llama-2 SentencePiece model)")
    model = load_into(lambda: metavla.MetaVLA(config, tokenizer), files, openvla_key_table(config),
                      dtype or stored_dtype(files), device)
    # A fine-tuned run's dataset_statistics.json replaces config.json's norm_stats (run_libero_eval.py).
    stats_file = path / "dataset_statistics.json"
    model.dataset_statistics = read_json(stats_file) if stats_file.exists() else dict(cfg.get("norm_stats") or {})
    return model
