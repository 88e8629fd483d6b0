"""A run's data as its TrainConfig names it: the suites, the paper's two banks, the plan labels, and the context
memory they give MAR (paper sec. 3.2.2-3.2.3).

train.py builds a run from these, and so do the evaluations that need a run's context bank after training:
evaluate.py --context redraw (`fresh_context`) and a toy_controls world's memory (`world_memory`), each from the
run's train_config.json. They live here, below train.py and evaluate.py, so that neither imports the other's
command line.

  * `TrainConfig`: every flag of a run (train.py builds its command line from the fields);
  * `load_suites`, `make_banks`: the target suites and auxiliary tasks, and the TargetBank and ContextBank;
  * `refresh_context`: a draw of the context bank through the current backbone into MAR's memory (x_C, y_C);
  * `run_plans`: the toy plan tokens' labels of the frames a step reads.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

import data
import loading
import metavla as mv
import toy_controls
import toy_curriculum
import toy_world

RECIPES = ("sft", "metavla", "metavla-stochastic")
TOY_DATA_DIR = Path("toy_data")  # where `--tiny` caches the toy demos (python data.py --make-toy)


class TrainError(ValueError):
    """A bad flag combination or missing input; train.py prints it as one line and exits non-zero."""


TOKENIZER_TEXTS = ("all", "targets")  # TrainConfig.tokenizer_text


@dataclass
class TrainConfig:
    """Every field is a command-line flag (`--max-steps`, `--b-C`, ...). Defaults are the paper's run."""

    recipe: str = "metavla"
    aux: str = "none"  # "none" | "1single+1bimanual" | "3single" | "5single+1bimanual"
    each: str = ""  # one suite as the only target (the "EACH" ablation); "" = all suites
    data: str = ""  # a directory of LIBERO-layout suites (one sub-directory of *_demo.hdf5 per suite)
    aux_data: str = ""  # real auxiliary tasks: every LeRobot v2 folder / *_demo.hdf5 in it (instead of --aux)
    init: str = ""  # start from a checkpoint directory (ours, or OpenVLA's HF layout), or hf:org/name from the hub
    out: str = "runs/metavla"  # must be empty or new: --resume continues the run in it, --overwrite replaces it
    max_steps: int = 75_000  # paper: 75K steps for every MetaVLA variant
    batch_size: int = 16  # per device; paper: 16 x 8 GPUs = 128
    lr: float = 5e-4  # OpenVLA finetune.py / paper table of hyperparameters, constant
    cooldown: float = 0.0  # share of each loop's steps (stages 0, 1, VLA) at its end: lr linearly to 0
    weight_decay: float = 0.01  # torch's AdamW default, which OpenVLA keeps
    lora_rank: int = 0  # 0 = train every weight; paper: 32
    lora_alpha: float = 0.0  # 0 = OpenVLA's min(rank, 16)
    lora_dropout: float = 0.0
    K: int = 200  # context refresh period in steps (paper sec. 3.2.3)
    b_C: int = 32  # samples drawn from each context task at every refresh (paper sec. 3.2.3)
    context_fraction: float = 0.2  # share of each in-domain suite's demos held out as its context set
    full_data: bool = False  # SFT only: learn from every target demo (default: MetaVLA's target split, the same demos)
    target_sampling: str = ""  # "tasks" (each task alike) | "frames" (each frame alike); "" = tasks for SFT with
    # auxiliary targets, whose short tasks frames would give a few percent of a batch; frames otherwise
    image_aug: bool = True  # random-resized crop + colour jitter (OpenVLA's LIBERO fine-tunes)
    # CPU only: the VLA steps under bf16 autocast, as CUDA always trains (weights and AdamW state stay fp32)
    cpu_bf16: bool = False
    vision_steps: int = 0  # stage 0, toy world only: pre-train the tower on the demos' states (0 = none)
    vision_batch_size: int = 64
    vision_from: str = ""  # stage 0's tower from an earlier run's vision_tower.safetensors instead of training it again
    freeze_vision: bool = False  # keep the vision tower(s) fixed while the VLA trains
    ground_steps: int = 0  # stage 1, toy world only: the decoder answers "where should the gripper go?" (0 = none)
    plan_tokens: int = 0  # toy world only: before each action the decoder names its plan,
    # toy_curriculum.PLAN_LAYOUTS[n] (5: gripper x, y, the kind of object it heads for, that object's x, y); 0 = the
    # action alone, as OpenVLA
    # drop OpenVLA's no-op actions while reading the in-domain suites (OpenVLA regenerate_libero_dataset.py)
    filter_noops: bool = False
    # a toy world where only the context tells the right action (toy_controls.WORLDS): hidden-embodiment,
    # hidden-goal; its targets are the varied toy_goal alone. "toy": the toy suites as they are
    world: str = "toy"
    # toy world only: the tiny tokenizer is trained on the instructions of every dataset the run reads ("all", the
    # auxiliary tasks' included) or of its target suites alone ("targets": with --aux, the tokenizer of the same
    # run without it)
    tokenizer_text: str = "all"
    seed: int = 7
    save_every: int = 0  # 0 = save only at the end
    log_every: int = 10
    eval_trials: int = 0  # > 0: after training, closed-loop evaluation with this many trials per task
    eval_every: int = 0  # > 0: also every N steps and at the end, --curve-trials per task: success against steps
    curve_trials: int = 2
    merge_lora: bool = False  # write LoRA-merged weights in the final checkpoint

    def __post_init__(self):
        if self.recipe not in RECIPES:
            raise ValueError(f"--recipe must be one of {', '.join(RECIPES)}, got {self.recipe!r}")
        for name in ("K", "b_C", "batch_size", "vision_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.max_steps < 1:  # 0 steps would save a checkpoint of a step that never ran
            raise ValueError(f"--max-steps must be at least 1, got {self.max_steps}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"--lr must be a positive number, got {self.lr}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"--weight-decay must be 0 or more, got {self.weight_decay}")
        if self.log_every < 1 or self.save_every < 0:
            raise ValueError(f"--log-every must be at least 1 and --save-every 0 (only at the end) or more, got "
                             f"{self.log_every} and {self.save_every}")
        if self.lora_rank < 0 or not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"--lora-rank must be 0 (none) or more and --lora-dropout in [0, 1), got {self.lora_rank} "
                             f"and {self.lora_dropout}")
        # The closing evaluation (closed_loop) runs the toy suites, whose tasks have N_INIT_STATES initial states
        # each; evaluate.py refuses more trials than that, but only once training is over.
        if not 0 <= self.eval_trials <= toy_world.N_INIT_STATES:
            raise ValueError(f"--eval-trials must be 0 (none) to {toy_world.N_INIT_STATES} (the toy tasks' initial "
                             f"states), got {self.eval_trials}")
        if self.eval_every < 0 or not 1 <= self.curve_trials <= toy_world.N_INIT_STATES:
            raise ValueError(f"--eval-every must be 0 (none) or more and --curve-trials 1 to "
                             f"{toy_world.N_INIT_STATES}, got {self.eval_every} and {self.curve_trials}")
        if self.target_sampling not in ("", *data.TARGET_SAMPLING):
            raise ValueError(f"--target-sampling must be one of {', '.join(data.TARGET_SAMPLING)}, got "
                             f"{self.target_sampling!r}")
        if self.full_data and self.uses_mar:
            raise ValueError(f"--full-data is for --recipe sft: {self.recipe} holds out its context split by design")
        if self.plan_tokens not in (0, *toy_curriculum.PLAN_LAYOUTS):
            raise ValueError("--plan-tokens must be 0 (none), " + ", ".join(
                f"{n} ({what})" for n, what in toy_curriculum.PLAN_LAYOUTS.items())
                             + f"; got {self.plan_tokens}")
        if self.plan_tokens and self.ground_steps:
            raise ValueError(f"--ground-steps {self.ground_steps} with --plan-tokens {self.plan_tokens}: stage 1 asks "
                             "what the plan tokens already answer at every VLA step; pass --ground-steps 0 (or "
                             "--plan-tokens 0)")
        if self.vision_steps < 0 or self.ground_steps < 0:
            raise ValueError(f"--vision-steps and --ground-steps must be 0 or more, got {self.vision_steps}, "
                             f"{self.ground_steps}")
        if not 0.0 <= self.cooldown <= 1.0:
            raise ValueError(f"--cooldown must be a share of the steps in [0, 1], got {self.cooldown}")
        if not 0.0 < self.context_fraction < 1.0:
            raise ValueError(f"--context-fraction must be in (0, 1), got {self.context_fraction}")
        if self.aux not in toy_world.AUX_SETTINGS:
            raise ValueError(f"--aux must be one of {', '.join(toy_world.AUX_SETTINGS)}, got {self.aux!r}")
        toy_controls.check_world(self.world)
        if self.tokenizer_text not in TOKENIZER_TEXTS:
            raise ValueError(f"--tokenizer-text must be one of {', '.join(TOKENIZER_TEXTS)}, got "
                             f"{self.tokenizer_text!r}")
        if self.world != "toy" and (self.each or self.aux != "none" or self.aux_data):
            raise ValueError(f"--world {self.world} varies the toy world's {toy_controls.SUITE} alone: it takes no "
                             "--each, --aux or --aux-data")
        if self.aux_data and self.aux != "none":  # both name the auxiliary tasks: silently dropping one would surprise
            raise ValueError(f"--aux {self.aux} and --aux-data {self.aux_data}: give one (--aux picks toy auxiliary "
                             "tasks, --aux-data takes every dataset in a directory)")

    @property
    def uses_mar(self) -> bool:
        return self.recipe != "sft"

    def sampling(self, has_aux: bool) -> str:
        """The TargetBank's sampling: --target-sampling, or its default. The paper's step counts (18.75K per
        suite alone, 7.5K per task in the ten-task mixture) weigh tasks alike; SFT + aux then gives the
        auxiliary tasks their share, as the paper's co-training does."""
        return self.target_sampling or ("tasks" if has_aux and not self.uses_mar else "frames")


def stored_config(stored: dict, where) -> TrainConfig:
    """A run's TrainConfig as it was saved (train_config.json, or train_state.pt's copy), `where` named in the
    error. A key this version does not know (a run made by another version of the code) is refused in one line
    rather than as a TypeError; a key it lacks takes its default, the behaviour before that flag existed."""
    unknown = sorted(set(stored) - {f.name for f in dataclasses.fields(TrainConfig)})
    if unknown:
        raise TrainError(f"{where}: {', '.join(unknown)}: not a setting of this version's train.py (a run made by "
                         "another version of the code?); expected only run_data.TrainConfig's fields")
    try:
        return TrainConfig(**stored)
    except ValueError as e:  # a value __post_init__ refuses
        raise TrainError(f"{where}: {e}") from None


def read_train_config(path: Path) -> TrainConfig:
    """A run directory's train_config.json (stored_config)."""
    return stored_config(loading.read_json(path), path)


# ----------------------------------------------------------------------------------------------------
# Suites and banks (paper sec. 3.2.2)


def load_suites(cfg: TrainConfig, tiny: bool):
    """-> (in-domain suites {name: dataset}, auxiliary tasks {name: dataset})."""
    root = Path(cfg.data) if cfg.data else TOY_DATA_DIR
    if not cfg.data:
        if not tiny:
            raise TrainError("no --data directory: pass --data DIR with LIBERO-layout suites (see README.md, "
                             "'Reproduce the paper on GPUs'), or use --tiny for the toy world")
        if not (root / "toy_spatial").exists():
            print(f"making the toy demos in {root}/ (once; python data.py --make-toy {root})", file=sys.stderr)
            data.make_toy_demos(root)
        # A cache from older code or an interrupted make (VERSION is written last): never train on it.
        found = (root / "VERSION").read_text().strip() if (root / "VERSION").exists() else None
        if found != str(toy_world.TOY_WORLD_VERSION):
            what = f"toy-world version {found}" if found else "no VERSION file (older code, or an interrupted make)"
            raise TrainError(f"{root}/: {what}, this code makes toy-world version {toy_world.TOY_WORLD_VERSION}: "
                             f"delete the folder (a cache) or run python data.py --make-toy {root}")
    if not root.is_dir():
        raise TrainError(f"--data {root}: no such directory (expected one sub-directory of *_demo.hdf5 files per "
                         "suite)")
    suite_dirs = sorted(d for d in root.iterdir()
                        if d.is_dir() and d.name != toy_world.TOY_AUX and any(d.glob("*.hdf5")))
    if not suite_dirs:
        raise TrainError(f"--data {root}: no suite directories with *_demo.hdf5 files inside")
    suites = {d.name: data.LiberoSuite(d, filter_noops=cfg.filter_noops) for d in suite_dirs}
    if cfg.each and cfg.each not in suites:
        raise TrainError(f"--each {cfg.each}: not a suite in {root} (have {', '.join(suites)})")
    aux = {}
    if cfg.aux_data:  # real auxiliary data: every LeRobot folder or *_demo.hdf5 file in the directory joins
        aux_root = Path(cfg.aux_data)
        if not aux_root.is_dir():
            raise TrainError(f"--aux-data {aux_root}: no such directory (expected LeRobot v2 folders or *_demo.hdf5 "
                             "files)")
        for entry in sorted(aux_root.iterdir()):
            if (entry / "meta" / "info.json").exists():
                aux[entry.name] = data.LeRobotDataset(entry)
            elif entry.name.endswith("_demo.hdf5"):
                aux[entry.name.removesuffix("_demo.hdf5")] = data.LiberoSuite(entry)
        if not aux:
            raise TrainError(f"--aux-data {aux_root}: no LeRobot folders (meta/info.json) or *_demo.hdf5 files inside")
    else:
        aux_root = root / toy_world.TOY_AUX
        for name in toy_world.aux_tasks(cfg.aux):
            file = aux_root / f"{name}_demo.hdf5"
            if not file.exists():
                raise TrainError(f"--aux {cfg.aux}: no demos for auxiliary task {name!r} ({file} is missing)")
            aux[name] = data.LiberoSuite(file)
    same_frame_size(root, suites, "--aux-data" if cfg.aux_data else "--aux", aux)
    return toy_controls.world_suites(cfg.world, suites), aux


def same_frame_size(root: Path, suites: dict, aux_flag: str, aux: dict) -> None:
    """A run's datasets have frames of one size: a batch stacks frames of several suites (the context bank and
    stage 0 too), which takes them alike. Refused while loading, naming two datasets and their sizes."""
    named = [(f"suite {n}", ds) for n, ds in suites.items()] + [(f"{aux_flag} task {n}", ds) for n, ds in aux.items()]
    first_name, first = named[0]
    for name, ds in named[1:]:
        if tuple(ds.image_shape) != tuple(first.image_shape):
            (h, w), (h2, w2) = first.image_shape[:2], ds.image_shape[:2]
            raise TrainError(f"--data {root}: {first_name} has {h}x{w} frames, {name} has {h2}x{w2}; one run takes "
                             "one frame size")


def target_suites(cfg: TrainConfig, suites: dict) -> dict:
    """The suites a run learns (and is evaluated on): all in-domain suites, the one of `--each`, or a --world's."""
    if cfg.world != "toy":
        return {toy_controls.SUITE: suites[toy_controls.SUITE]}
    return {cfg.each: suites[cfg.each]} if cfg.each else suites


def curriculum_suites(cfg: TrainConfig, suites: dict) -> dict:
    """The suites stage 0 (and stage 1) learn from: the targets; a --world's run all four toy suites, so that its
    tower is the tiny run's."""
    return suites if cfg.world != "toy" else target_suites(cfg, suites)


def make_banks(cfg: TrainConfig, suites: dict, aux: dict, rank: int, world: int):
    """The paper's two banks (sec. 3.2.2). MetaVLA: each in-domain suite split into target and context
    demos; the context bank holds the context splits plus the auxiliary tasks. SFT: the same target demos
    (--full-data: whole suites), auxiliary tasks as extra targets, no context bank. So SFT and MetaVLA
    differ in the recipe, not in the demonstrations they imitate. A --world has banks of its own (toy_controls)."""
    if cfg.world != "toy":
        return toy_controls.make_banks(cfg.world, cfg, suites, aux, rank, world)
    chosen = target_suites(cfg, suites)
    splits = {name: data.split_demos(ds, cfg.context_fraction, cfg.seed) for name, ds in suites.items()}
    sampling = cfg.sampling(bool(aux))
    if not cfg.uses_mar:
        targets = [ds if cfg.full_data else splits[name][0] for name, ds in chosen.items()] + list(aux.values())
        return data.TargetBank(targets, cfg.batch_size, cfg.seed, rank=rank, world_size=world, sampling=sampling), None
    targets = [splits[name][0] for name in chosen]
    contexts = {name: split[1] for name, split in splits.items()} | aux
    return (data.TargetBank(targets, cfg.batch_size, cfg.seed, rank=rank, world_size=world, sampling=sampling),
            data.ContextBank(contexts, cfg.b_C, cfg.K, cfg.seed))


def statistics(suites: dict, aux: dict) -> dict:
    """dataset_statistics.json: per dataset, in OpenVLA's layout, so each suite un-normalises with its own."""
    return {ds.name: ds.statistics() for ds in list(suites.values()) + list(aux.values())}


# ----------------------------------------------------------------------------------------------------
# The context memory (paper sec. 3.2.3), and the plans a step reads


@torch.no_grad()
def refresh_context(model: mv.MetaVLA, bank, plans: dict | None = None, chunk: int = 64) -> dict:
    """Encode the bank's next draw with the current backbone: x_C (Nc, C) (per-position reading: (Nc, J, C))
    and y_C (Nc, 14) + mask. `plans`: the plan labels per dataset (run_plans), which the per-position reading
    gives the context frames as input. Returns the bank's state from before the draw, so that the same draw can
    be encoded again."""
    before = bank.state_dict()
    batch = bank.draw()
    # the per-position reading gives the frames their plans as input; read once, the prompt alone
    frame_plans = toy_curriculum.batch_plans(plans, batch) if model.config.mar_sets > 1 else None
    was_training = model.training
    model.eval()
    x_C = torch.cat([model.context_features(batch.images[i:i + chunk], batch.instructions[i:i + chunk],
                                            batch.actions[i:i + chunk], batch.action_mask[i:i + chunk],
                                            None if frame_plans is None else frame_plans[i:i + chunk])
                     for i in range(0, len(batch.instructions), chunk)]).float()  # fp32 under a bf16 autocast too
    model.train(was_training)
    W = model.config.mar_y_width
    y_C = torch.zeros(len(x_C), W)
    y_mask = torch.zeros(len(x_C), W, dtype=torch.bool)
    A = batch.actions.shape[1]
    y_C[:, :A] = torch.as_tensor(batch.actions[:, :W], dtype=torch.float32)
    y_mask[:, :A] = torch.as_tensor(batch.action_mask[:, :W])
    model.set_context(x_C, y_C, y_mask)
    return before


def run_plans(cfg: TrainConfig, suites: dict, aux: dict, model: mv.MetaVLA) -> dict | None:
    """The toy plan tokens' labels (toy_curriculum.plan_labels) of every dataset whose frames a step reads with
    their plans: the TargetBank's (SFT: the auxiliary tasks too) and, with MAR's per-position reading, the context
    bank's; None without plan tokens."""
    if not cfg.plan_tokens:
        return None
    if model.config.mar_sets > 1:  # the context frames' plans are their input at the positions MAR reads
        datasets = {**suites, **aux}
    else:
        datasets = {**target_suites(cfg, suites), **({} if cfg.uses_mar else aux)}
    return toy_curriculum.plan_labels(model, cfg.plan_tokens, datasets)


# ----------------------------------------------------------------------------------------------------
# A finished run's context bank, for evaluation


def fresh_context(model: mv.MetaVLA, run_dir: Path, data_dir: str | None, seed: int) -> None:
    """evaluate.py --context redraw: the memory from a draw of the run's context bank that training never made
    (the same context split; a draw index past the run's last), so a result does not hang on one draw of pairs.
    `data_dir`: where the run's data is now, if not where its train_config.json says."""
    config = run_dir / "train_config.json"
    if not config.is_file():
        raise TrainError(f"--context redraw: {config} is missing (a train.py run's directory holds it)")
    cfg = read_train_config(config)
    if data_dir is not None:
        cfg = dataclasses.replace(cfg, data=data_dir)
    draw_past_training(model, cfg, seed)


def world_memory(model: mv.MetaVLA, run_dir: Path, world: str, fact_text: str, seed: int) -> None:
    """Install the memory a toy_controls world's policy acts with: a draw of the run's context bank under
    `fact_text`, encoded by the checkpoint's weights; a draw index past training's, so the pairs are new."""
    config = run_dir / "train_config.json"
    if not config.is_file():
        raise toy_controls.ControlError(f"--world {world}: {config} is missing (the memory is drawn from the run's "
                                        "context bank)")
    cfg = read_train_config(config)
    if cfg.world != world:
        raise toy_controls.ControlError(f"--world {world}: the run in {run_dir} was trained in world {cfg.world!r}")
    draw_past_training(model, cfg, seed, toy_controls.parse_fact(world, fact_text))


def draw_past_training(model: mv.MetaVLA, cfg: TrainConfig, seed: int, fact=None) -> None:
    """The run's context bank rebuilt from `cfg`, its draw `seed` past the last one training made, encoded by the
    model's weights into its memory (refresh_context); `fact`: a world's, under which the bank draws."""
    suites, aux = load_suites(cfg, tiny=not cfg.data)  # a --world's suites too (load_suites)
    _, bank = make_banks(cfg, suites, aux, 0, 1)
    if fact is not None:
        bank.fact = fact
    bank.draws = cfg.max_steps // cfg.K + 1 + seed  # training drew 0 .. max_steps // K
    refresh_context(model, bank, run_plans(cfg, suites, aux, model) if model.config.mar_sets > 1 else None)
