"""Checkpoint files: a streaming safetensors reader, strict key tables, crash-safe directories, hub ids.

What lives here (metavla.py calls it; it holds no model code):
  1. reading and writing safetensors (single file or shards + `model.safetensors.index.json`), reading
     tensor by tensor straight into freshly allocated memory, so loading 15 GB of bf16 weights needs
     about 15 GB of RAM and no more (a memory map would add the mapped shard on top);
  2. `load_into`: build a model on the meta device, then fill every parameter from the files through an
     explicit key table: each checkpoint key is consumed or skipped *by name*; a key that is unexpected,
     missing or of the wrong shape is an error naming it;
  3. crash-safe checkpoint directories (write beside, then a swap of renames that a crash at any point
     leaves recoverable) and `hf:` hub ids;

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


def read_json(path: Path, error=None) -> dict:
    """A JSON file; a missing or broken one raises `error` (default CheckpointError) naming the file."""
    error = error or CheckpointError
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        # json's messages that point at a place end in "at" ("Unterminated string starting at"): one "at" here
        where = f"at line {e.lineno}, column {e.colno}"
        raise error(f"{path}: not valid JSON ({e.msg.removesuffix(' at')} {where})") from None


def read_jsonl(path: Path, error=None) -> list:
    """A JSON-lines file (metrics, results, LeRobot's episode tables) -> its rows; blank lines skipped. A line
    that is not JSON raises `error` (default CheckpointError) naming the file and the line."""
    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                raise (error or CheckpointError)(f"{path}: line {n} is not JSON (expected one JSON object per "
                                                 "line)") from None
    return rows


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
    """Written beside and renamed: a reader never sees half a file, and a crash leaves the old one."""
    from safetensors.torch import save_file

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp))
    tmp.replace(path)


def load_tensors(path: Path, names=None) -> dict:
    """The tensors `names` of one safetensors file (None: all of them), each checked to be finite."""
    header, start = read_header(path)
    names = list(header) if names is None else names
    missing = [n for n in names if n not in header]
    if missing:
        raise CheckpointError(f"{path}: missing tensors {missing}")
    with open(path, "rb") as f:
        return {n: check_finite(read_tensor(f, header[n], start), path, n) for n in names}


def checkpoint_tensors(path: Path) -> dict:
    """Every tensor of a checkpoint directory (all its shards), each checked to be finite."""
    return {k: t for file in checkpoint_files(path) for k, t in load_tensors(file).items()}


def check_finite(t: torch.Tensor, file, key: str) -> torch.Tensor:
    """`t`, refused by file and key when it holds a NaN or an infinity: such a model still acts, and its
    evaluation reads as a quiet 0 % rather than an error. The smallest and largest value say it without a copy:
    a NaN makes both NaN, an infinity is one of them (torch.isfinite builds masks and |t|, a transient of twice
    the tensor's size in bf16)."""
    if t.is_floating_point() and t.numel() and not bool(torch.isfinite(torch.stack(torch.aminmax(t))).all()):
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
    meta device torch.nn.init's decompositions would import torch._dynamo, which costs memory and seconds
    (docs/benchmarks.md)."""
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
                    raise CheckpointError(f"{file.name}: holds key '{key}', which {INDEX_FILE} puts in "
                                          f"{weight_map.get(key)}")
                seen.add(key)
                name, matched = (key, key in params) if rules is None else map_key(rules, key)
                if name is None and matched:
                    continue  # skipped on purpose by the table
                if name not in params:
                    raise CheckpointError(f"{file.name}: unexpected key '{key}' (no such parameter in the model)")
                want = tuple(params[name].shape)
                if tuple(info["shape"]) != want:
                    raise CheckpointError(f"{file.name}: key '{key}' has shape {tuple(info['shape'])}, the model "
                                          f"expects {want}")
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
    hint = f" (a hub model is written hf:{text})" if looks_like_hub else ""
    raise CheckpointError(f"{p}: no such directory{hint}")


def run_directory_hint(path) -> str:
    """For an error about a directory given where a checkpoint is expected: train.py's run directory holds its
    checkpoint in checkpoint/, and this says so ('' for any other directory)."""
    ckpt = Path(path) / "checkpoint"
    return f"; this looks like a run directory; its weights are in {ckpt}" if (ckpt / "config.json").is_file() else ""
