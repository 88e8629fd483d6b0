"""Context-aware meta co-training (MetaVLA paper, sec. 3.2.2-3.2.3), and the SFT baselines of table 1.

    python train.py --tiny                                # the laptop run: toy world, tiny MetaVLA, CPU
    python train.py --tiny --recipe sft --aux 3single     # a baseline row of table 1, in miniature
    torchrun --nproc_per_node=8 train.py --init DIR --data DIR --lora-rank 32 ...   # the paper's run

One step (docs/design.md, "One training step"):
  1. every K steps the ContextBank draws b_C frames from *each* context task; the current backbone
     (no gradient) turns them into context pairs (x_C, y_C) and MAR's memory is rebuilt from them;
  2. the TargetBank yields a batch from all target suites at once (one model for every suite);
  3. images through the shared pipeline (train-time augmentation; the tiny run, without it, takes the centre
     crop), prompts, plans (--plan-tokens) and actions into tokens;
  4. MetaVLA.forward: loss = CE over action tokens + EOS (+ the plan's CE, a mean of its own, with --plan-tokens;
     + KL / the batch's labelled tokens with the stochastic path);
  5. AdamW, no clipping (OpenVLA's finetune.py), at OpenVLA's constant learning rate; `--cooldown c` takes the
     lr linearly to 0 over the last c of the steps, of stages 0 and 1 as of the VLA loop (the tiny run: lr 1e-3,
     c = 0.25).
The loop is loop.run, the skeleton that the toy curriculum's stages 0 and 1 share.

Recipes: `sft` (no MAR; auxiliary tasks, when named, become extra *targets*), `metavla` (deterministic MAR,
the paper's default; auxiliary tasks enter the *context bank* only), `metavla-stochastic` (+ latent path).
A tiny run needs what a released model brings along, its toy curriculum (toy_curriculum.py): it reads text in
word pieces (each object kind's name one piece); before step 1, stage 0 pre-trains the vision tower on the toy
world's state (which patch each thing is in, where it is) and freezes it (`--vision-steps`, `--freeze-vision`),
the stand-in for OpenVLA's pre-trained towers; at every step the decoder first names its plan, where the gripper
is, the kind of object it heads for and where that is, then the action (`--plan-tokens 5`). Stage 1
(`--ground-steps`, for models without plan tokens) asks where to go before the VLA steps instead. The step
computes the LM head only where a label is (`MetaVLA.forward(all_logits=False)`), and the tiny run's closed
loop steps a suite's episodes together.

Left out: gradient accumulation, FlashAttention, the RLDS shuffle buffer (we sample uniformly over frames).
Checkpoints are the directory of docs/design.md ("Checkpoints"), swapped into place so that a crash at any point
leaves one (loading.atomic_directory); `--resume` restores optimiser, step, RNG and bank state, so a resumed CPU
run ends with exactly the weights of an uninterrupted one. A run never writes over another: a non-empty --out needs
--resume or --overwrite, and a directory that a live run holds (RunLock) is refused. Bad input (flags, data,
checkpoints) is refused in one line before anything trains, and a non-finite loss or weight ends the run without
saving.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import json
import math
import os
import random
import shutil
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

import data
import evaluate
import loading
import loop
import metavla as mv
import toy_controls
import toy_curriculum
import toy_world
from run_data import (RECIPES, TOY_DATA_DIR, TrainConfig, TrainError, curriculum_suites, load_suites, make_banks,
                      refresh_context, run_plans, statistics, stored_config, target_suites)

# Model fields that may be set from the command line (MAR sizes, image pipeline); the architecture
# itself comes from `--tiny` or from the checkpoint given by `--init`.
MODEL_FLAGS = ("mar_hidden", "mar_latent", "mar_heads", "mar_reading", "mar_attentive", "center_crop")
# Fields that may differ between a run and its `--resume` (everything else must match the checkpoint).
RESUMABLE = {"max_steps", "save_every", "log_every", "eval_trials", "eval_every", "curve_trials", "out", "merge_lora"}


# train.py's own errors, each printed as one line by `main`: this file's, the toy curriculum's, the data's, a
# checkpoint's, and the closing evaluation's
ERRORS = (TrainError, toy_curriculum.CurriculumError, data.DataError, loading.CheckpointError, evaluate.EvalError,
          toy_controls.ControlError)


@contextlib.contextmanager
def input_checks():
    """The checks of the input before training: a ValueError or RuntimeError raised in them (a bad model flag
    that torch or MAR refuses, a device string) is bad input too, and becomes one line. Later, in the training
    loop, such an error is a bug and keeps its traceback."""
    try:
        yield
    except ERRORS:
        raise
    except (ValueError, RuntimeError) as e:
        raise TrainError((str(e).strip().splitlines() or [type(e).__name__])[0]) from None


# ----------------------------------------------------------------------------------------------------
# Command line: flags generated from the dataclass fields


def build_parser() -> argparse.ArgumentParser:
    p = evaluate.OneLineParser(prog="train.py", description=__doc__.split("\n")[0],
                               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="the laptop run: toy world, tiny model, CPU-sized defaults")
    p.add_argument("--resume", default="", help="continue the run in this output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="train afresh in a non-empty --out: the old run's files there (checkpoint/, metrics.jsonl, "
                        "curves.png, ...) are removed at the start, when this run first writes to --out (after its "
                        "input checks and stages 0 and 1); a run refused before that leaves them")
    p.add_argument("--device", default="", help="cpu | cuda | cuda:N (default: cuda when available)")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (default: torch's choice); 1 helps on a busy machine")
    helps = flag_help()
    for f in fields(TrainConfig):
        _add_flag(p, f.name, f.type, helps[f.name], f.default, TINY_DEFAULTS.get(f.name))
    model_fields = {f.name: f for f in fields(mv.MetaVLAConfig)}
    for name in MODEL_FLAGS:  # default: the architecture's (--tiny's or --init's)
        _add_flag(p, name, model_fields[name].type, helps[name], None)
    return p


def flag_help() -> dict:
    """One line per flag of TrainConfig and MODEL_FLAGS: what it does, and its choices where it has them."""
    return {
        "recipe": f"what is trained: {', '.join(RECIPES)} (sft: the backbone alone; metavla: + deterministic MAR; "
                  "metavla-stochastic: + the latent path)",
        "aux": f"toy auxiliary tasks: {', '.join(toy_world.AUX_SETTINGS)} (SFT: extra targets; MetaVLA: context only)",
        "each": f"one target suite alone, the paper's EACH ablation, e.g. {toy_world.TOY_SUITES[0]} (\"\" = all)",
        "data": "a directory of LIBERO-layout suites, one sub-directory of *_demo.hdf5 per suite",
        "aux_data": "real auxiliary tasks: every LeRobot v2 folder and *_demo.hdf5 in this directory (not with --aux)",
        "init": "start from this checkpoint directory (ours, or OpenVLA's HF layout), or hf:org/name to download it "
                "from the Hugging Face hub (only the hf: prefix downloads)",
        "out": "the run's directory: new or empty (--resume continues the run in it, --overwrite replaces it)",
        "max_steps": "VLA training steps (paper: 75K)",
        "batch_size": "samples per step and device (paper: 16 x 8 GPUs)",
        "lr": "AdamW learning rate, constant unless --cooldown (paper and OpenVLA: 5e-4)",
        "cooldown": "the share of each loop's last steps over which the lr falls linearly to 0 (0 = constant)",
        "weight_decay": "AdamW weight decay",
        "lora_rank": "LoRA rank on the backbone's linear layers, which then stay frozen (0 = train every weight; "
                     "paper: 32)",
        "lora_alpha": "LoRA alpha (0 = OpenVLA's min(rank, 16))",
        "lora_dropout": "dropout on LoRA's input",
        "K": "refresh the context memory every K steps (paper: 200)",
        "b_C": "samples drawn from each context task at a refresh (paper: 32)",
        "context_fraction": "share of each target suite's demos held out as its context split",
        "full_data": "SFT only: imitate every target demo, not the target split that MetaVLA imitates",
        "target_sampling": f"{' or '.join(data.TARGET_SAMPLING)} alike in a batch (\"\" = tasks for SFT with "
                           "auxiliary targets, frames otherwise)",
        "image_aug": "random 0.9-area crop and colour jitter during training (OpenVLA's LIBERO fine-tunes)",
        "cpu_bf16": "on CPU, the VLA's steps and context refreshes under bf16 autocast, as CUDA always trains (its "
                    "speed: docs/benchmarks.md; the weights and AdamW's state stay fp32): faster where the CPU has "
                    "bf16 units, e.g. AVX512-BF16 or AMX, slower where it has none",
        "vision_steps": "stage 0 (toy world only): steps pre-training the tower on the demos' states (0 = none)",
        "vision_batch_size": "stage 0's batch size",
        "vision_from": "read stage 0's tower from an earlier run's vision_tower.safetensors (the file, or that run's "
                       "directory) instead of training it",
        "freeze_vision": "keep the vision towers fixed while the VLA trains",
        "ground_steps": "stage 1 (toy world only): steps of 'where should the gripper go?' questions (0 = none)",
        "plan_tokens": "toy world only: tokens of a plan named before each action: 0 (none), "
                       + ", ".join(f"{n} ({what})" for n, what in toy_curriculum.PLAN_LAYOUTS.items()),
        "filter_noops": "drop OpenVLA's no-op actions while reading the target suites",
        "world": f"{' | '.join(toy_controls.WORLDS)}: a toy world where only the context tells the right action "
                 "(toy_controls.py); its targets are the varied toy_goal",
        "tokenizer_text": "toy world only: the tiny tokenizer learns its pieces from the instructions of all the run's "
                          "datasets (all, the auxiliary tasks' included) or of the target suites alone (targets)",
        "seed": "seed of the weights, the banks, the splits and the augmentation",
        "save_every": "save a resumable checkpoint every N steps (0 = only at the end)",
        "log_every": "steps per metrics.jsonl row and progress-bar update",
        "eval_trials": f"after training, closed-loop trials per task of the toy suites (0 = none, at most "
                       f"{toy_world.N_INIT_STATES})",
        "eval_every": "closed-loop success every N steps and at the end, into curve.jsonl (0 = none); training goes "
                      "on exactly as without",
        "curve_trials": f"trials per task at each --eval-every point (1 to {toy_world.N_INIT_STATES})",
        "merge_lora": "write LoRA-merged weights into the final checkpoint",
        "mar_hidden": "MAR's width (paper: 2048)",
        "mar_latent": "the stochastic path's latent size dz (paper: 2048)",
        "mar_heads": "MAR's attention heads",
        "mar_attentive": "MAR's attention (default); --no-mar-attentive: a Neural Process's mean over the context "
                         "instead",
        "mar_reading": f"where MAR reads: {' or '.join(mv.MAR_READINGS)} (once: one query before the action, its W_m m "
                       "added at every position; per-position: a query at each decoded token, keys from the same "
                       "position of the context frames)",
        "center_crop": "take the 0.9-area centre crop at evaluation (the model's setting for its checkpoint; "
                       "on wherever --image-aug trains on random crops)",
    }


def differing_values(name: str, was, now) -> tuple[str, str]:
    """Two values of a flag, as a message says them: ("--lora-rank 32", "0"); a switch as both its flags,
    ("--image-aug", "--no-image-aug")."""
    flag = name.replace("_", "-")
    if isinstance(was, bool):
        return f"--{'' if was else 'no-'}{flag}", f"--{'' if now else 'no-'}{flag}"
    return f"--{flag} {was!r}", repr(now)


def _add_flag(p, name, type_name, text, default, tiny_default=None):
    flag = "--" + name.replace("_", "-")
    defaults = "default: the model's" if name in MODEL_FLAGS else (
        f"default {default!r}" + ("" if tiny_default is None else f"; with --tiny {tiny_default!r}"))
    help = f"{text} ({defaults})"
    if type_name in ("bool", bool):
        p.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help)
    else:
        kind = {"int": int, "float": float, "str": str}[type_name if isinstance(type_name, str) else type_name.__name__]
        p.add_argument(flag, type=kind, default=None, help=help)


# The tiny run's tower is pre-trained (stage 0) and then frozen. No image augmentation: the frozen tower reports
# absolute positions, and the random crop moves the frame by up to 3 px, most of the expert's 5 px proportional
# zone (toy_world.EXPERT_GAIN); the colour jitter goes with it (one flag, as in OpenVLA). The decoder names its plan
# before each action (plan_tokens; toy_curriculum.py, "Plans"); stage 1 is off, as it asks the same. The lr cools down
# to 0 over the last quarter of each stage: OpenVLA keeps its lr constant, but the tiny run stops far from converged
# (about one pass over its target frames), and the cooldown lowers the loss it stops at. The step counts fit the
# run in ten minutes on two CPU cores, with a margin; the figures that chose them are in docs/tiny_run.md.
TINY_DEFAULTS = dict(out="runs/tiny", max_steps=3000, batch_size=32, lr=1e-3, cooldown=0.25, K=200, b_C=16,
                     log_every=25, eval_trials=5, vision_steps=1000, freeze_vision=True, image_aug=False,
                     plan_tokens=5)


def parse_args(argv=None):
    args = build_parser().parse_args(argv)
    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name) is not None}
    base = dict(TINY_DEFAULTS) if args.tiny else {}
    try:
        config = TrainConfig(**{**base, **given})
    except ValueError as e:  # the checks of TrainConfig.__post_init__
        raise TrainError(str(e)) from None
    model_overrides = {n: getattr(args, n) for n in MODEL_FLAGS if getattr(args, n) is not None}
    return args, config, model_overrides


# ----------------------------------------------------------------------------------------------------
# Model


def build_model(cfg: TrainConfig, tiny: bool, overrides: dict, device, tokenizer=None) -> mv.MetaVLA:
    """--init's checkpoint, or (--tiny) a fresh tiny model reading text with `tokenizer` (text_tokenizer)."""
    if cfg.init:
        model = mv.MetaVLA.from_pretrained(cfg.init, dtype=torch.float32, device=device, **overrides)
    elif tiny:
        torch.manual_seed(cfg.seed)
        config = mv.MetaVLAConfig.tiny(text_vocab=tokenizer.vocab_size, plan_tokens=cfg.plan_tokens, **overrides)
        model = mv.MetaVLA(config, tokenizer)
        model = toy_curriculum.ordinal_action_rows(model).to(device)  # a decoder from scratch: the bins' order
    else:
        raise TrainError("no model: pass --init DIR (e.g. the openvla-7b checkpoint) or use --tiny")
    if cfg.image_aug and "center_crop" not in overrides and not model.config.center_crop:
        # Trained on random 0.9-area crops, it acts on the centre one, as OpenVLA's fine-tunes do
        # (run_libero_eval.py's center_crop=True), though the base openvla-7b it starts from loads uncropped.
        model.config = dataclasses.replace(model.config, center_crop=True)
    if model.config.plan_tokens != cfg.plan_tokens:  # no weights depend on it: an --init model takes the run's
        model.config = dataclasses.replace(model.config, plan_tokens=cfg.plan_tokens)
    if cfg.uses_mar and model.mar is None:
        sizes = {k: overrides[k] for k in ("mar_hidden", "mar_latent", "mar_heads", "mar_reading", "mar_attentive")
                 if k in overrides}
        model.enable_mar(stochastic=cfg.recipe == "metavla-stochastic", **sizes)
    if not cfg.uses_mar and model.mar is not None:
        raise TrainError(f"--recipe sft: the --init checkpoint {cfg.init} already has MAR")
    if cfg.uses_mar and model.config.mar_stochastic != (cfg.recipe == "metavla-stochastic"):
        raise TrainError(f"--recipe {cfg.recipe}: the --init checkpoint's MAR has "
                         f"stochastic={model.config.mar_stochastic}")
    if cfg.lora_rank:
        # LoRA on the backbone's linear layers; the backbone itself is frozen. MAR and the new LM-head
        # columns W_m are new weights and are trained in full.
        torch.manual_seed(cfg.seed)  # the adapters' A matrices: the same on every rank and on resume
        model.enable_lora(cfg.lora_rank, cfg.lora_alpha or None, cfg.lora_dropout)
    return model


# ----------------------------------------------------------------------------------------------------
# Checkpoints and resume


def rng_state(generator: torch.Generator) -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "augment": generator.get_state()}


def set_rng_state(state: dict, generator: torch.Generator):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    generator.set_state(state["augment"])


def save_checkpoint(model, cfg, run: dict, step, optimizer, target_bank, context_bank, generator, merge=False):
    """OUT/checkpoint: the model directory plus train_state.pt, replaced atomically. `run` holds what
    rebuilds the same model on resume (--tiny, the model flags), the figures of stages 0 and 1 (for a resumed
    run's summary), the context bank's state before its last draw, and the context pairs training was using (the
    final checkpoint's own memory is re-encoded)."""
    state = {"step": step, "train_config": dataclasses.asdict(cfg), **run, "optimizer": optimizer.state_dict(),
             "rng": rng_state(generator), "target_bank": target_bank.state_dict(),
             "context_bank": context_bank.state_dict() if context_bank else None}
    to_save = model
    if merge:  # the published weights: adapters folded in, a plain MetaVLA checkpoint
        import copy
        to_save = copy.deepcopy(model).merge_lora()
    path = Path(cfg.out) / "checkpoint"
    to_save.save_pretrained(path, extra_files={"train_state.pt": lambda p: torch.save(state, p)})
    return path


def load_vision_tower(model: mv.MetaVLA, path: Path) -> None:
    """--vision-from: the towers take stage 0's tower of an earlier run (its --out/vision_tower.safetensors),
    strictly: the same tower architecture, every key."""
    if not path.is_file():
        raise TrainError(f"--vision-from {path}: no such file (a run with --vision-steps writes {VISION_TOWER})")
    tensors = loading.load_tensors(path)
    want = model.towers.state_dict()
    if tensors.keys() != want.keys() or any(tensors[k].shape != want[k].shape for k in want):
        wrong = sorted(set(tensors) ^ set(want)) or [k for k in want if tensors[k].shape != want[k].shape]
        raise TrainError(f"--vision-from {path}: not this model's tower (key {wrong[0]!r} differs)")
    model.towers.load_state_dict(tensors)


def vision_tower_file(flag: str) -> Path:
    """--vision-from: stage 0's tower file, or the run directory that holds it."""
    path = Path(flag)
    if path.is_dir():
        if not (path / VISION_TOWER).is_file():
            raise TrainError(f"--vision-from {flag}: a directory without {VISION_TOWER} (a run with --vision-steps "
                             "writes it into its --out)")
        return path / VISION_TOWER
    if not path.is_file():
        raise TrainError(f"--vision-from {flag}: no such file (a run with --vision-steps writes {VISION_TOWER})")
    return path


TRAIN_STATE_KEYS = ("step", "train_config", "tiny", "model_overrides", "optimizer", "rng", "target_bank",
                    "context_bank", "last_draw", "training_context")  # what save_checkpoint writes


def load_train_state(out: Path) -> dict:
    loading.recover_directory(out / "checkpoint")  # a save that a crash interrupted between its renames
    ckpt = out / "checkpoint"
    path = ckpt / "train_state.pt"
    if not path.exists():
        raise TrainError(f"--resume {out}: no {path} (a run saves it with --save-every N and at its end)")
    try:
        state = torch.load(path, weights_only=False)
    except Exception:  # cut short or not torch.save's: OSError, RuntimeError, EOFError, pickle's errors
        state = None
    if not isinstance(state, dict) or any(k not in state for k in TRAIN_STATE_KEYS):
        try:  # the weights beside it are read by --init, which needs no train_state.pt
            for file in loading.checkpoint_files(ckpt):
                loading.read_header(file)
            usable = f"the weights in {ckpt} are whole and can start a new run: --init {ckpt} --out NEW"
        except loading.CheckpointError as e:
            usable = f"the weights beside it are damaged too ({e})"
        raise TrainError(f"--resume {out}: {path} is damaged (cut short, or not a train.py state), so the run cannot "
                         f"continue; {usable}")
    return state


def trained_model_flags(run: Path, overrides: dict) -> dict:
    """The MODEL_FLAGS a run was trained with: those it was given, else its model's (checkpoint/config.json)."""
    config = loading.read_json(run / "checkpoint" / "config.json").get("metavla", {})
    return {n: overrides[n] if n in overrides else config.get(n) for n in MODEL_FLAGS}


def load_weights(model: mv.MetaVLA, ckpt: Path):
    """Resume: the rebuilt model (same recipe, same LoRA adapters) takes the saved tensors, strictly."""
    missing, unexpected = model.load_state_dict(loading.checkpoint_tensors(ckpt), strict=False)
    if missing or unexpected:
        raise TrainError(f"--resume {ckpt}: weights do not match the run's model (missing {missing[:3]}, unexpected "
                         f"{unexpected[:3]})")


def check_weights(model: nn.Module, step: int) -> None:
    """Before each save, on every rank (DDP keeps their weights equal, so they agree without a word): weights
    that a finite loss still left NaN or infinite (an update too large) are never written."""
    for name, t in model.state_dict().items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise TrainError(f"step {step}: the weights hold NaN or infinite values ({name}); training ends without "
                             "saving (a lower --lr may help)")


def losses_finite(loss: float, world: int, device) -> bool:
    """Whether every rank's loss of this step is finite. The ranks agree before the backward pass, so all end at
    the same step: a rank that ended alone would leave the others waiting in the gradients' all-reduce."""
    finite = math.isfinite(loss)
    if world == 1:
        return finite
    flag = torch.tensor([float(finite)], device=device)
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MIN)
    return bool(flag.item())


# What a run writes into --out; --overwrite removes these, and nothing else the directory may hold.
VISION_TOWER = "vision_tower.safetensors"  # stage 0's tower as it left stage 0 (for another run's --vision-from)
CURVE = "curve.jsonl"  # --eval-every: one row per point, {"step", "success_rate", "per_suite"}
RUN_FILES = ("checkpoint", "metrics.jsonl", "train_config.json", "curves.png", "eval_results.jsonl", VISION_TOWER,
             CURVE, "curve")


def check_out(out: Path, overwrite: bool) -> None:
    """A new run's --out: new or empty (a lock file aside), unless --overwrite. A second run must not replace a
    finished run's checkpoint without a word (the `--tiny` default, runs/tiny, is the same directory every time).
    --resume is named only where there is a train_state.pt to resume from: a run killed in its first save leaves
    none (only a .checkpoint.tmp-* beside its metrics)."""
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out}: is a file, expected a directory")
    held = sorted(p.name for p in out.iterdir() if p.name != LOCK) if out.is_dir() else []
    if held and not overwrite:
        shown = ", ".join(held[:3]) + (", ..." if len(held) > 3 else "")
        resumable = any((out / name / "train_state.pt").is_file() for name in ("checkpoint", ".checkpoint.new",
                                                                               ".checkpoint.old"))
        if not resumable:
            raise TrainError(f"--out {out}: not empty (holds {shown}) and without a checkpoint/train_state.pt to "
                             "resume from; pass --overwrite to replace it, or another --out")
        raise TrainError(f"--out {out}: not empty (holds {shown}); pass --resume {out} to continue its run, "
                         "--overwrite to replace it, or another --out")


LOCK = ".train.lock"  # in --out while a run writes there: flock'ed, holding the run's PID


class RunLock:
    """A run's claim on its directory: OUT/.train.lock, locked (flock) for as long as the run lives, holding its
    PID. A second run into the same directory is refused, naming that PID, before it writes anything. The kernel
    drops a lock when its process ends, however it ends, so the file a killed run leaves blocks nothing (a
    --resume takes it over). A run that ends, or is refused, removes the file, and the directories `claim` made
    while they are empty.

    Removing a lock file is safe because `claim` checks, once it holds the lock, that the path still names the
    file it locked: a process that opened the file before its holder removed it has locked a file no one else
    will open, and tries again."""

    def __init__(self):
        self.fd, self.path, self.made = None, None, []

    def claim(self, out: Path, flag: str) -> None:
        if out.exists() and not out.is_dir():
            raise TrainError(f"{flag} {out}: is a file, expected a directory")
        self.made = [d for d in (out, *out.parents) if not d.exists()]  # deepest first
        path = out / LOCK
        while True:
            out.mkdir(parents=True, exist_ok=True)
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except FileNotFoundError:  # a refused run removed the directory it had made: make it again
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise TrainError(f"{flag} {out}: in use by another train.py run (PID {self._holder(path)}); wait for "
                                 "it to end" + (", or pass another --out" if flag == "--out" else "")) from None
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # its holder removed the file after this process opened it
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd, self.path = fd, path

    @staticmethod
    def _holder(path: Path) -> str:
        """The PID in a held lock file; its holder writes it just after locking, so an empty file is waited on."""
        for _ in range(20):
            with contextlib.suppress(FileNotFoundError):
                text = path.read_text().strip()
                if text:
                    return text
            time.sleep(0.05)
        return "unknown"

    def release(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)  # while still locked: see the class docstring
            os.close(self.fd)
            self.fd = None
        for d in self.made:
            try:
                d.rmdir()  # only while empty: a run's files, or another run's lock, keep it
            except OSError:
                break
        self.made = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def remove_run(out: Path) -> None:
    """--overwrite: the old run's files go (RUN_FILES, and what a killed save or resume left beside them)."""
    for path in [*(out / name for name in RUN_FILES), *out.glob(".checkpoint.*"), *out.glob(".metrics.jsonl.*")]:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def truncate_metrics(path: Path, step: int) -> None:
    """Resume: metrics.jsonl (and curve.jsonl) keep the rows of the steps the checkpoint holds. A run that crashed
    logged steps after its last save, which the resumed run trains and logs again; a crash while writing can also
    leave its last row cut short. Rewritten beside and renamed, so a crash here leaves the old file."""
    if not path.exists():
        return
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    kept = []
    for i, line in enumerate(lines):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # the row being written when the run was killed
            raise TrainError(f"{path}: line {i + 1} is not JSON (expected one metrics row per line)") from None
        if row["step"] <= step:
            kept.append(line)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(line + "\n" for line in kept))
    os.replace(tmp, path)


def pick_device(flag: str, world: int, local: int) -> torch.device:
    """--device, checked before anything loads (metavla.torch_device). Under torchrun with CUDA, each process
    takes the GPU of its LOCAL_RANK."""
    try:
        device = mv.torch_device(flag)
        if device.type == "cuda" and world > 1:
            device = mv.torch_device(f"cuda:{local}")
    except ValueError as e:
        raise TrainError(f"--device {e}") from None
    return device


# ----------------------------------------------------------------------------------------------------
# Metrics and the convergence plot (the paper's appendix figure: accuracy, imitation loss, L1 loss)


def plot_curves(metrics_path: Path, png: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = loading.read_jsonl(metrics_path)
    if not rows:
        return
    steps = [r["step"] for r in rows]
    panels = [("action_accuracy", "Action accuracy"), ("imitation_loss", "Imitation loss (CE)"),
              ("l1_loss", "L1 loss (normalised)")]
    if "plan_loss" in rows[0]:  # --plan-tokens: the plan's CE, beside the action's
        panels.append(("plan_loss", "Plan loss (CE)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2))
    for ax, (key, title) in zip(axes, panels):
        ax.plot(steps, [r[key] for r in rows], lw=1.2)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------
# The loop


@dataclass
class Run:
    """Everything the loop needs, set up by `start_run`: the model, the banks, the optimiser and where to write."""

    cfg: TrainConfig
    meta: dict  # what the checkpoint records about the run: tiny, model overrides, the figures of stages 0 and 1
    rank: int
    world: int
    device: torch.device
    suites: dict
    model: mv.MetaVLA
    net: nn.Module  # the model, or its DDP wrapper
    optimizer: torch.optim.Optimizer
    target_bank: data.TargetBank
    context_bank: data.ContextBank | None
    generator: torch.Generator  # image augmentation
    plans: dict | None  # the toy plan tokens' labels per dataset (toy_curriculum), None without plan tokens
    start: int
    last_draw: dict | None
    out: Path
    metrics_file: object
    lock: RunLock  # the claim on --out, released when the run ends
    window: list = field(default_factory=list)
    t0: float = 0.0  # the start, moved back by seconds_before on a resume: seconds() is the whole run's
    seconds_before: float = 0.0  # a resumed run's seconds up to its save

    def seconds(self) -> float:
        return time.time() - self.t0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def close(self) -> None:
        """The run ends here: metrics.jsonl is closed and --out given back (for a run that does not train, e.g.
        table1.py's look at a run as it started)."""
        if self.metrics_file is not None:
            self.metrics_file.close()
        self.lock.release()

    def check_loss(self, step: int, loss: float) -> None:
        """Before the update, so the weights stay those of the last step; every rank agrees (losses_finite)."""
        if not losses_finite(loss, self.world, self.device):
            whose = f"the loss is {loss}" if not math.isfinite(loss) else "another rank's loss is not finite"
            raise TrainError(f"step {step + 1}: {whose}; training ends without saving (a lower --lr may help)")

    def log(self, step: int, result, lr: float, bar) -> None:
        """One metrics.jsonl row (means over the last --log-every steps) and the progress bar's figures."""
        row = {"loss": result.loss.item(), "imitation_loss": result.ce.item(),
               "action_accuracy": result.action_accuracy.item(), "l1_loss": result.l1_loss.item(), "lr": lr}
        if result.kl is not None:
            row["kl"] = result.kl.item()
        if result.plan_ce is not None:
            row["plan_loss"] = result.plan_ce.item()
        self.window.append(row)
        if self.is_main and ((step + 1) % self.cfg.log_every == 0 or step + 1 == self.cfg.max_steps):
            mean = {k: float(np.mean([r[k] for r in self.window])) for k in self.window[0]}
            line = {"step": step + 1, **mean, "seconds": round(self.seconds(), 2)}
            self.metrics_file.write(json.dumps(line) + "\n")
            self.metrics_file.flush()
            bar.set_postfix(loss=f"{mean['loss']:.3f}", acc=f"{mean['action_accuracy']:.3f}",
                            l1=f"{mean['l1_loss']:.3f}")
            self.window = []

    def curve_point(self, step: int) -> None:
        """--eval-every in the middle of the run: the weights of `step` with the memory a policy acts with (as the
        final checkpoint holds them) go to OUT/curve/checkpoint and are evaluated (curve_row). The training
        memory and every RNG state are put back, so that the run ends with the weights it has without."""
        if not self.is_main:
            return  # the other ranks wait in their next all-reduce
        rng, training_context = rng_state(self.generator), self.model.context
        acting_context(self)
        ckpt = self.out / "curve" / "checkpoint"
        self.model.save_pretrained(ckpt)
        curve_row(self, ckpt, step)
        shutil.rmtree(ckpt)
        if training_context is not None:
            self.model.set_context(*training_context)
        set_rng_state(rng, self.generator)

    def save(self, step: int) -> None:
        """A resumable checkpoint in the middle of the run (finish_run writes the last one)."""
        check_weights(self.model, step)  # on every rank: non-finite weights are never written
        if self.is_main:
            save_checkpoint(self.model, self.cfg, {**self.meta, "last_draw": self.last_draw,
                                                   "training_context": self.model.context, "seconds": self.seconds()},
                            step, self.optimizer, self.target_bank, self.context_bank, self.generator)


def train(argv=None) -> dict:
    """The paper's loop (sec. 3.2.3): every K steps the context bank gives MAR a new memory; every step a batch of
    targets from the target bank, the loss of eq. (2), one AdamW step (loop.run). `start_run` checks the input and
    builds everything (data, banks, model, the toy curriculum, resume); `finish_run` saves and evaluates."""
    r = start_run(argv)
    model, cfg = r.model, r.cfg
    cpu_bf16 = r.device.type == "cpu" and cfg.cpu_bf16
    autocast = torch.autocast(r.device.type, dtype=torch.bfloat16, enabled=r.device.type == "cuda" or cpu_bf16)

    def step(i):
        if r.context_bank is not None and r.context_bank.due(i):
            # every K steps: new pairs (x_C, y_C), a new memory; on the CPU with --cpu-bf16 their forward pass runs
            # under the autocast too (the memory itself is kept in fp32)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cpu_bf16):
                r.last_draw = refresh_context(model, r.context_bank, r.plans)
        batch = r.target_bank.next_batch()
        px = model.preprocess(batch.images, train=cfg.image_aug, generator=r.generator)
        ids, mask, labels = model.tokenize(batch.instructions, batch.actions, batch.action_mask,
                                           plans=toy_curriculum.batch_plans(r.plans, batch))
        with autocast:
            result = r.net(px, ids, mask, labels, all_logits=False)  # loss: -eq. (2) per labelled token
        r.check_loss(i, result.loss.item())
        return result.loss, result

    def after(i, result, lr, bar):
        r.log(i, result, lr, bar)
        if cfg.save_every and (i + 1) % cfg.save_every == 0 and i + 1 < cfg.max_steps:
            r.save(i + 1)
        if cfg.eval_every and (i + 1) % cfg.eval_every == 0 and i + 1 < cfg.max_steps:
            r.curve_point(i + 1)

    r.t0 = time.time() - r.seconds_before
    with r.lock:  # --out is given back however the run ends (a killed process's lock goes with it)
        loop.run(r.optimizer, cfg.max_steps, lambda i: loop.lr_at(cfg, i), step, after=after, start=r.start,
                 show=r.is_main)
        return finish_run(r)


def start_run(argv) -> Run:
    """The input checks, then data, banks, model, the toy curriculum, the optimiser and a resumed state. The run's
    directory is claimed first (RunLock, held by Run.lock until the run ends) and given back if this fails."""
    lock = RunLock()
    try:
        return _start_run(argv, lock)
    except BaseException:
        lock.release()
        raise


@dataclass
class RunInput:
    """What the command line asks for, checked: the flags, the run they resume, the device."""

    args: argparse.Namespace
    cfg: TrainConfig
    overrides: dict  # MODEL_FLAGS given (or, resumed, the run's own)
    tiny: bool
    resume: dict | None  # train_state.pt of the run --resume continues
    device: torch.device
    vision_from: Path | None  # --vision-from's tower file (not on resume: the checkpoint holds the tower)


def _start_run(argv, lock: RunLock) -> Run:
    rank, world, local = (int(os.environ.get(k, d)) for k, d in (("RANK", 0), ("WORLD_SIZE", 1), ("LOCAL_RANK", 0)))
    # Input first: every rank checks the flags and the data on its own before the process group exists, so that
    # bad input ends each process in one line (a rank that failed after it would leave the others to fail in the
    # connection errors of their next collective call). The model is built after the barrier, on every rank
    # alike: a bad --init fails all of them there, before their first collective call.
    with input_checks():
        run = read_input(argv, rank, world, local, lock)
    cfg = run.cfg
    if run.args.threads:
        torch.set_num_threads(run.args.threads)
    if run.device.type == "cuda" and world > 1:
        torch.cuda.set_device(run.device)
    evaluate.seed_everything(cfg.seed + rank)
    suites, aux = load_data_and_join(run, rank, world)
    with input_checks():
        target_bank, context_bank = make_banks(cfg, suites, aux, rank, world)
        model = model_for_run(run, suites, aux)
        plans = run_plans(cfg, suites, aux, model)
        if run.vision_from is not None:
            load_vision_tower(model, run.vision_from)
    if run.resume:  # the checkpoint holds what the curriculum made, and its figures for the summary
        stages, vision_tower = run.resume.get("stages", {}), None
        if cfg.freeze_vision:
            model.towers.requires_grad_(False)
    else:
        stages, vision_tower = toy_curriculum.before_training(model, cfg, curriculum_suites(cfg, suites),
                                                              show=rank == 0)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = loop.adamw(trainable, cfg)
    generator = torch.Generator().manual_seed(cfg.seed + rank)  # image augmentation
    start, last_draw = 0, None
    if run.resume:
        start, last_draw = restore_state(run, model, optimizer, target_bank, context_bank, generator)
    model.train()
    net = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[run.device.index] if run.device.type == "cuda"
                                                  else None)
    out = Path(cfg.out)
    metrics_file = None
    if rank == 0:
        write_run_files(run, out, start, vision_tower)
        n_trainable = sum(p.numel() for p in trainable)
        print(f"recipe {cfg.recipe} | aux {cfg.aux} | targets {', '.join(target_suites(cfg, suites))} | "
              f"{n_trainable / 1e6:.2f}M trainable of {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M | "
              f"device {run.device} x {world}", file=sys.stderr)
        metrics_file = open(out / "metrics.jsonl", "a" if run.resume else "w")
    meta = {"tiny": run.tiny, "model_overrides": run.overrides, "stages": stages}
    return Run(cfg, meta, rank, world, run.device, suites, model, net, optimizer, target_bank, context_bank, generator,
               plans, start, last_draw, out, metrics_file, lock,
               seconds_before=run.resume.get("seconds", 0.0) if run.resume else 0.0)


def read_input(argv, rank: int, world: int, local: int, lock: RunLock) -> RunInput:
    """The flags, checked; --out claimed (rank 0) and found empty, or the --resume run claimed and its state read;
    the device; --vision-from's file and --init's directory found."""
    args, cfg, overrides = parse_args(argv)
    tiny, resume = args.tiny, None
    if args.resume:
        cfg, tiny, overrides, resume = resumed_run(args, rank, lock)
    else:
        if rank == 0:  # the one process that writes to --out claims it, then finds it empty
            lock.claim(Path(cfg.out), "--out")
        check_out(Path(cfg.out), args.overwrite)
    if args.threads < 0:
        raise TrainError(f"--threads must be 0 (torch's choice) or more, got {args.threads}")
    device = pick_device(args.device, world, local)
    if cfg.cpu_bf16 and device.type != "cpu":
        raise TrainError(f"--cpu-bf16: the run is on {device}, which trains under bf16 autocast already; drop the flag")
    vision_from = vision_tower_file(cfg.vision_from) if cfg.vision_from and not resume else None
    if cfg.init and not cfg.init.startswith(loading.HUB_PREFIX):  # a missing --init now, not after the data
        init = loading.resolve_path(cfg.init)
        if not (init / "config.json").is_file():
            raise TrainError(f"--init {cfg.init}: {init / 'config.json'}: missing (expected a checkpoint "
                             f"directory){loading.run_directory_hint(cfg.init)}")
    return RunInput(args, cfg, overrides, tiny, resume, device, vision_from)


def resumed_run(args, rank: int, lock: RunLock) -> tuple[TrainConfig, bool, dict, dict]:
    """--resume: the run's directory claimed (rank 0), its train_state.pt read, and the flags given checked against
    the ones it trained with (only RESUMABLE ones may change) -> (its config, tiny, model overrides, state)."""
    if args.overwrite:
        raise TrainError(f"--resume {args.resume} and --overwrite: give one (--resume continues the run, "
                         "--overwrite replaces it)")
    if args.out is not None and Path(args.out) != Path(args.resume):
        raise TrainError(f"--resume {args.resume} and --out {args.out}: a resumed run writes to its own "
                         "directory; drop --out")
    if rank == 0 and Path(args.resume).is_dir():  # a missing run is refused by load_train_state
        lock.claim(Path(args.resume), "--resume")
    resume = load_train_state(Path(args.resume))
    stored = stored_config(resume["train_config"], Path(args.resume) / "checkpoint" / "train_state.pt")
    trained = {f.name: getattr(stored, f.name) for f in fields(TrainConfig) if f.name not in RESUMABLE}
    if any(getattr(args, n) is not None for n in MODEL_FLAGS):  # the model is rebuilt as the run built it
        trained |= trained_model_flags(Path(args.resume), resume["model_overrides"])
    for name, value in trained.items():
        given = getattr(args, name)
        if given is not None and given != value:
            (was, now), flag = differing_values(name, value, given), "--" + name.replace("_", "-")
            raise TrainError(f"--resume {args.resume}: the checkpoint was trained with {was}, not {now}; drop "
                             f"{now if isinstance(given, bool) else flag} to continue its run, or start a new "
                             "--out instead")
    changes = {n: getattr(args, n) for n in RESUMABLE if getattr(args, n) is not None}
    cfg = dataclasses.replace(stored, **{**changes, "out": args.resume})
    if cfg.max_steps < resume["step"]:
        raise TrainError(f"--max-steps {cfg.max_steps}: the run in {args.resume} has trained {resume['step']} "
                         "steps already; pass as many or more")
    return cfg, resume["tiny"], resume["model_overrides"], resume


def load_data_and_join(run: RunInput, rank: int, world: int) -> tuple[dict, dict]:
    """The run's suites and auxiliary tasks (load_suites), and, under torchrun, the process group joined. The one
    wait: the toy demos, when missing, are made by rank 0 alone; the other ranks read them after the barrier. The
    VERSION file is written last, so its presence says the folder is complete."""
    cfg = run.cfg
    waits = world > 1 and rank != 0 and run.tiny and not cfg.data and not (TOY_DATA_DIR / "VERSION").exists()
    if not waits:
        with input_checks():
            suites, aux = load_suites(cfg, run.tiny)
    if world > 1:
        # From here on a rank that fails leaves without taking the group down: its one line is printed at once,
        # before torchrun, seeing a process exit, ends the others.
        torch.distributed.init_process_group("nccl" if run.device.type == "cuda" else "gloo")
        torch.distributed.barrier()  # rank 0 has made the toy demos, if they were missing
    if waits:
        with input_checks():
            suites, aux = load_suites(cfg, run.tiny)
    return suites, aux


def model_for_run(run: RunInput, suites: dict, aux: dict) -> mv.MetaVLA:
    """The run's model (build_model) with its datasets' statistics; a tiny model reads text with the run's own
    tokenizer, or a resumed run's. The toy-only stages are checked here, before any trains."""
    cfg, tokenizer = run.cfg, None
    if cfg.tokenizer_text != "all" and not (run.tiny and not cfg.init):
        raise TrainError(f"--tokenizer-text {cfg.tokenizer_text}: only a --tiny run without --init trains a tokenizer")
    if run.tiny and not cfg.init:  # a resumed run reads the text as its checkpoint does
        stored = Path(run.args.resume or "") / "checkpoint" / "tokenizer.model"
        text_aux = aux if cfg.tokenizer_text == "all" else {}
        tokenizer = mv.SentencePieceTokenizer(stored) if run.resume else toy_curriculum.text_tokenizer(suites, text_aux)
    model = build_model(cfg, run.tiny, run.overrides, run.device, tokenizer)  # same seed: every rank's weights alike
    model.dataset_statistics = statistics(suites, aux)
    if not run.resume:  # the toy-only stages, each refused by its flag in the order they run
        toy_curriculum.check(cfg, curriculum_suites(cfg, suites))
    return model


def restore_state(run: RunInput, model, optimizer, target_bank, context_bank, generator) -> tuple[int, dict | None]:
    """--resume: the weights, the optimiser, both banks, the augmentation's RNG and the memory the loop last trained
    with, as the run saved them -> (its step, its last context draw)."""
    resume = run.resume
    load_weights(model, Path(run.args.resume) / "checkpoint")
    optimizer.load_state_dict(resume["optimizer"])
    target_bank.load_state_dict(resume["target_bank"])
    if context_bank:
        context_bank.load_state_dict(resume["context_bank"])
    set_rng_state(resume["rng"], generator)
    if resume["training_context"] is not None:
        model.set_context(*resume["training_context"])
    return resume["step"], resume["last_draw"]


def write_run_files(run: RunInput, out: Path, start: int, vision_tower: dict | None) -> None:
    """Rank 0, once every check has passed: the old run goes (--overwrite), a resumed run's rows after its step go,
    and train_config.json (and stage 0's tower) are written."""
    if run.args.overwrite:  # the checks have passed: only now does the old run go
        remove_run(out)
    out.mkdir(parents=True, exist_ok=True)
    if run.resume:
        truncate_metrics(out / "metrics.jsonl", start)
        truncate_metrics(out / CURVE, start)
    (out / "train_config.json").write_text(json.dumps(dataclasses.asdict(run.cfg), indent=2) + "\n")
    if vision_tower is not None:
        loading.save_tensors(vision_tower, out / VISION_TOWER)


def finish_run(r: Run) -> dict:
    """The final checkpoint (with the context memory a policy acts with), the curves, the closing evaluation."""
    cfg, model, context_bank, out = r.cfg, r.model, r.context_bank, r.out
    seconds = r.seconds()
    check_weights(model, cfg.max_steps)
    training_context = model.context  # resume continues from the memory the loop last trained with
    acting_context(r)
    summary = {"steps": cfg.max_steps, "seconds": round(seconds, 1), "recipe": cfg.recipe, "aux": cfg.aux,
               **r.meta["stages"]}
    # A run resumed where it had ended trains nothing: its checkpoint already holds these weights, and saving them
    # again would give them a new weights_stamp, under which the evaluations they already made would be refused.
    new_weights = r.start < cfg.max_steps or cfg.merge_lora
    if r.is_main:
        r.metrics_file.close()
        run = {**r.meta, "last_draw": r.last_draw, "training_context": training_context, "seconds": seconds}
        ckpt = out / "checkpoint"
        if new_weights:
            save_checkpoint(model, cfg, run, cfg.max_steps, r.optimizer, r.target_bank, context_bank, r.generator,
                            merge=cfg.merge_lora)
        plot_curves(out / "metrics.jsonl", out / "curves.png")
        last = loading.read_jsonl(out / "metrics.jsonl")[-1]
        summary.update(checkpoint=str(ckpt),
                       **{k: round(last[k], 4) for k in ("imitation_loss", "action_accuracy", "l1_loss")})
        resumed = f", {r.start} of them before --resume" if r.start else ""
        print(f"trained {cfg.max_steps} steps in {seconds:.0f} s{resumed}: accuracy {last['action_accuracy']:.3f}, "
              f"imitation loss {last['imitation_loss']:.3f}, L1 {last['l1_loss']:.4f}\n"
              f"checkpoint {ckpt}\ncurves {out / 'curves.png'}", file=sys.stderr)
        if cfg.eval_every:
            curve_row(r, ckpt, cfg.max_steps)
        if cfg.eval_trials:
            if new_weights:  # results an earlier run left in OUT (same flags) are not theirs
                for old in [out / "eval_results.jsonl", *out.glob("eval_results_*.jsonl")]:  # a --world's: per fact
                    old.unlink(missing_ok=True)
            summary.update(closed_loop(ckpt, sorted(target_suites(cfg, r.suites)), cfg.eval_trials, r.device,
                                       out / "eval_results.jsonl", world=cfg.world))
    if r.world > 1:
        torch.distributed.destroy_process_group()
    return summary


def acting_context(r: Run) -> None:
    """The memory a policy acts with: the run's last draw of the context bank, encoded again by the current
    weights (docs/design.md, "The context memory"); the bank is left where it was."""
    if r.context_bank is None or r.last_draw is None:
        return
    after = r.context_bank.state_dict()
    r.context_bank.load_state_dict(r.last_draw)
    refresh_context(r.model, r.context_bank, r.plans)
    r.context_bank.load_state_dict(after)


def curve_row(r: Run, ckpt: Path, step: int) -> None:
    """One point of success against steps: `ckpt` evaluated with --curve-trials trials per task (its episodes in
    OUT/curve/step{step}.jsonl), one row of OUT/curve.jsonl."""
    where = r.out / "curve"
    results = where / f"step{step}.jsonl"
    for old in [results, *where.glob(f"step{step}_*.jsonl")]:  # a resumed run's weights at this step are new ones
        old.unlink(missing_ok=True)
    row = closed_loop(ckpt, sorted(target_suites(r.cfg, r.suites)), r.cfg.curve_trials, r.device, results,
                      world=r.cfg.world)
    with open(r.out / CURVE, "a") as f:
        f.write(json.dumps({"step": step, "trials": r.cfg.curve_trials, **row}) + "\n")
    print(f"step {step}: closed-loop success {row.get('success_rate', float('nan')):.1%} ({r.cfg.curve_trials} trials "
          f"per task)", file=sys.stderr)


def closed_loop(ckpt: Path, suites: list, trials: int, device, results: Path, flags=(), world: str = "toy") -> dict:
    """After training: success rates on the target suites through evaluate.py's rollout loop (toy suites
    only: LIBERO evaluation is its own, much longer, command). `flags`: more of evaluate.py's (--mar off).
    A --world's run is evaluated under each of its evaluation facts (toy_controls.eval_facts) in turn, the
    memory drawn under the same fact, each fact's episodes in a results file of its own beside `results`."""
    if world != "toy":
        rows = {fact: closed_loop(ckpt, suites, trials, device, results.with_name(f"{results.stem}_{fact}.jsonl"),
                                  ("--world", world, "--fact", fact, *flags))
                for fact in toy_controls.eval_facts(world)}
        return {"success_rate": float(np.mean([r["success_rate"] for r in rows.values()])),
                "per_suite": {toy_controls.SUITE: float(np.mean([r["success_rate"] for r in rows.values()]))},
                "per_fact": {fact: r["success_rate"] for fact, r in rows.items()}}
    toy = [s for s in suites if s.startswith("toy_")]
    if not toy:
        return {}
    # Toy environments are cheap: a suite's episodes all step together, one batched policy call per step (the
    # default of 10 suits LIBERO's simulators, whose steps cost far more than the policy's).
    batch = max(len(toy_world.SUITES[s]) for s in toy) * trials
    # On CPU, one worker process per thread the run had (at most one per suite), each with its share of the cores
    # (evaluate.py): decoding a batch of 50 one token at a time is mostly per-op overhead, which a second thread
    # does not share but a second process does (docs/tiny_run.md).
    workers = 1 if torch.device(device).type != "cpu" else min(len(toy), torch.get_num_threads(), evaluate.cpu_cores())
    result = evaluate.evaluate(["--checkpoint", str(ckpt), "--suite", ",".join(toy), "--trials", str(trials),
                                "--envs-per-worker", str(batch), "--workers", str(workers),
                                "--results", str(results), "--device", str(device), *flags])
    return {"success_rate": result["success_rate"],
            "per_suite": {k: v["success_rate"] for k, v in result["suites"].items()}}


def main(argv=None) -> int:
    try:
        summary = train(argv)
    except ERRORS as e:
        world = int(os.environ.get("WORLD_SIZE", 1))  # under torchrun, each rank's line says which rank it is
        where = f"rank {os.environ.get('RANK', 0)}: " if world > 1 else ""
        # One write for the whole line: under torchrun the ranks share stderr, and a print's text and its newline
        # are two writes, between which another rank's line can land.
        sys.stderr.write(f"train.py: error: {where}{e}\n")
        return 2
    if "--json" in (argv if argv is not None else sys.argv[1:]):
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
