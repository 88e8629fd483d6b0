"""The paper's table 1 at toy scale: SFT and MetaVLA, with and without the auxiliary tasks, over seeds.

    python table1.py                          # 7 rows x seeds 7, 8, 9, the tiny run's settings
    python table1.py --seeds 7 --rows sft,metavla --max-steps 300    # a reduced table (train.py flags pass on)

The paper's table 1 (sec. 4, LIBERO, four suites' average): SFT-4LIBERO 76.2; SFT co-trained on the
auxiliary tasks 8.6; MetaVLA 77.8; MetaVLA with the auxiliary tasks in its context bank 79.3. Here each row is
`train.py --tiny` with one recipe and one auxiliary setting, everything else the tiny run's; two rows the paper
does not have: the stochastic path, and MAR read at each decoded position. The auxiliary rows take the toy tasks
that stand in for the paper's six GR00T tasks (`--aux 5single+1bimanual`: five tasks seen by another camera,
one of another embodiment; toy_world.py). One more row separates the two things the auxiliary tasks change in
MetaVLA: its context bank and its tiny tokenizer, which learns their instructions too (`--tokenizer-text`).

- Rows of one seed share stage 0: the first row trains the vision tower, the others read it (`--vision-from`),
  rows added to the table later too.
- The MetaVLA rows are evaluated three times more, with MAR's context taken apart or drawn anew (evaluate.py
  `--mar off`, `--context shuffled`, `--context redraw`): if MetaVLA's success comes from its context, the first
  two should fall, and the third tells how much one draw of context pairs matters.
- Success against steps: the CURVE_ROWS are also evaluated at every quarter of their steps (--curve-points).
- What MAR attends to: each MetaVLA run's cross-attention at step 0 and trained, by the context pair's task.
- Resumable: a run whose line is in results.jsonl is not run again; an interrupted one resumes from its last
  save (every SAVE_EVERY steps); an ablation, curve or attention measurement a line lacks is made next time.
- Writes OUT/results.jsonl (one line per run), OUT/attention.jsonl, OUT/table1.md (mean and min-max over
  seeds), OUT/table1.png (a bar per row and suite, each seed a dot), OUT/steps.png and OUT/attention.png.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import evaluate
import loading
import toy_curriculum
import toy_world
import train

AUX = "5single+1bimanual"  # the toy stand-in for the paper's six GR00T tasks
ROWS = {  # name: (the paper's row and its LIBERO average, train.py flags beyond --tiny)
    "sft": ("SFT-4LIBERO (76.2)", ["--recipe", "sft"]),
    "sft+aux": ("SFT co-trained on the auxiliary tasks (8.6)", ["--recipe", "sft", "--aux", AUX]),
    "metavla": ("MetaVLA (77.8)", ["--recipe", "metavla"]),
    "metavla+aux": ("MetaVLA, auxiliary tasks in the context bank (79.3)", ["--recipe", "metavla", "--aux", AUX]),
    # the auxiliary row's tokenizer is trained on the auxiliary instructions too: this row reads text as the MetaVLA
    # row does and keeps the auxiliary tasks in its context bank (docs/table1.md, "The auxiliary rows' 8 points")
    "metavla+aux-tokenizer": ("MetaVLA, auxiliary tasks in the context bank, the tokenizer without them (not in "
                              "table 1)", ["--recipe", "metavla", "--aux", AUX, "--tokenizer-text", "targets"]),
    "metavla-stochastic": ("MetaVLA-stochastic (not in table 1)", ["--recipe", "metavla-stochastic"]),
    "metavla-per-position": ("MetaVLA, MAR read at each decoded position (not in table 1)",
                             ["--recipe", "metavla", "--mar-reading", "per-position"]),
}
# Success against steps (the paper's efficiency claim, 75K steps against SFT's 240K): these rows are also
# evaluated at every quarter of their steps (--curve-points), 2 trials per task (--curve-trials; train.py --eval-every).
CURVE_ROWS = ("sft", "metavla", "metavla-per-position")
ABLATIONS = {"mar-off": ["--mar", "off"], "context-shuffled": ["--context", "shuffled"],  # evaluate.py flags
             "context-redraw": ["--context", "redraw"]}
SUITES = toy_world.TOY_SUITES
SAVE_EVERY = 500  # an interrupted run loses at most this many steps
SEEDS = "7,8,9"
TABLE_FLAGS = "table_flags.json"  # in OUT: the train.py flags every run of the table was given, its evaluation flags


class TableError(ValueError):
    """A bad flag; printed as one line."""


def evaluation_flags(args) -> dict:
    return {"--curve-points": args.curve_points, "--curve-trials": args.curve_trials}


def parse_args(argv=None):
    p = evaluate.OneLineParser(prog="table1.py", description=__doc__.split("\n")[0],
                               formatter_class=argparse.RawDescriptionHelpFormatter,
                               epilog="Any other flag is train.py's, given to every run (e.g. --max-steps 300).")
    p.add_argument("--seeds", default=SEEDS, help=f"comma-separated training seeds (default {SEEDS})")
    p.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated rows (default all: {', '.join(ROWS)})")
    p.add_argument("--out", default="runs/table1", help="the table's directory (default runs/table1)")
    p.add_argument("--curve-points", type=int, default=4,
                   help=f"closed-loop evaluations of the rows {', '.join(CURVE_ROWS)} at this many evenly spaced "
                        "steps, the last at the end (default 4)")
    p.add_argument("--curve-trials", type=int, default=2, help="trials per task at each of those points (default 2)")
    args, train_flags = p.parse_known_args(argv)
    if args.curve_points < 1:
        raise TableError(f"--curve-points {args.curve_points}: expected 1 or more")
    fixed = {"--recipe", "--aux", "--aux-data", "--seed", "--out", "--resume", "--overwrite", "--vision-from", "--json",
             "--mar-reading", "--eval-every", "--curve-trials"}
    check_table_flags(args, ROWS, train_flags, fixed,
                      lambda name, seed, out: run_argv(args, name, seed, out, train_flags), evaluation_flags(args))
    return args, train_flags


def check_table_flags(args, rows: dict, train_flags: list, fixed: set, argv_of, evaluation: dict) -> None:
    """A table command's --seeds and --rows, parsed in place, train.py's own checks of every run's flags
    (`argv_of(row, seed, out)`), and those flags and the `evaluation` ones against the table's in OUT, before the
    first run starts; flags in `fixed` are the table's to set."""
    try:
        args.seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        raise TableError(f"--seeds {args.seeds}: expected comma-separated integers, e.g. 7,8,9") from None
    args.rows = args.rows.split(",")
    unknown = [r for r in args.rows if r not in rows]
    if unknown:
        raise TableError(f"--rows: unknown row {unknown[0]!r}, expected some of {', '.join(rows)}")
    clash = [f for f in train_flags if f.split("=")[0] in fixed]
    if clash:
        raise TableError(f"{clash[0]}: the table sets it for each run; give the other train.py flags only")
    for name in args.rows:
        try:
            train.parse_args(argv_of(name, args.seeds[0], Path(args.out) / "check"))
        except SystemExit:
            raise TableError(f"train.py refuses the flags {' '.join(train_flags)} (see python train.py "
                             "--help)") from None
        except train.TrainError as e:
            raise TableError(f"row {name}: {e}") from None
    check_flags_of_out(args.out, train_flags, evaluation)


def train_settings(train_flags: list):
    """What train.py flags set (the config and the model's overrides): flags in another order, or written
    --flag=value, set the same; flags train.py no longer takes set nothing it can compare."""
    try:
        _, config, overrides = train.parse_args(["--tiny", *train_flags])
    except (SystemExit, train.TrainError):
        return None
    return config, overrides


def check_flags_of_out(out: Path, train_flags: list, evaluation: dict) -> None:
    """Every run of a table takes the train.py flags of the table's first call, and every evaluation its
    `evaluation` flags ({flag: value}), both in OUT/TABLE_FLAGS: a later call with others would put rows made
    two ways into one table (and a cut-off run resumes with the flags it started with, whatever the call gives)."""
    path = Path(out) / TABLE_FLAGS
    if not path.exists():
        return
    given = loading.read_json(path, TableError)
    before = given.get("train_flags") if isinstance(given, dict) else None
    if (not isinstance(before, list) or not all(isinstance(f, str) for f in before)
            or not isinstance(given.get("evaluation"), dict)):
        raise TableError(f"{path}: expected {{\"train_flags\": [strings], \"evaluation\": {{flag: value}}}}")
    settings = train_settings(before)
    if before != train_flags and (settings is None or settings != train_settings(train_flags)):
        was, now = " ".join(before) or "none", " ".join(train_flags) or "none"
        raise TableError(f"{path}: the runs in {out} were given the train.py flags {was}, this call gives {now}; "
                         "give the same flags, or another --out")
    changed = [f for f, v in evaluation.items() if given["evaluation"].get(f, v) != v]
    if changed:
        f = changed[0]
        raise TableError(f"{path}: the table in {out} was evaluated with {f} {given['evaluation'][f]}, this call "
                         f"gives {f} {evaluation[f]}; give the same, or another --out")


def write_flags_of_out(out: Path, train_flags: list, evaluation: dict) -> None:
    """OUT/TABLE_FLAGS, once check_flags_of_out has passed (a table from before the file existed gets it now).
    Rows run side by side (controls.py --jobs) find it written already."""
    path, text = Path(out) / TABLE_FLAGS, json.dumps({"train_flags": train_flags, "evaluation": evaluation}) + "\n"
    if not path.exists() or path.read_text() != text:
        tmp = Path(out) / f".{TABLE_FLAGS}.{os.getpid()}.tmp"
        tmp.write_text(text)
        tmp.replace(path)


def run_dir(out: Path, name: str, seed: int) -> Path:
    return out / f"seed{seed}" / name


def seed_tower(out: Path, seed: int) -> Path | None:
    """The stage-0 tower one of the seed's rows in `out` has trained, if one has (one row per seed trains it):
    a row added to the table later reads it too, as the seed's other rows did."""
    towers = sorted((out / f"seed{seed}").glob(f"*/{train.VISION_TOWER}"))
    return towers[0] if towers else None


def run_argv(args, name: str, seed: int, out: Path, train_flags, vision_from: Path | None = None) -> list:
    argv = ["--tiny", *ROWS[name][1], "--seed", str(seed), "--save-every", str(SAVE_EVERY), *train_flags]
    if vision_from is not None:
        argv += ["--vision-from", str(vision_from)]
    if name in CURVE_ROWS:
        steps = train.parse_args(argv)[1].max_steps
        argv += ["--eval-every", str(max(1, steps // args.curve_points)), "--curve-trials", str(args.curve_trials)]
    return argv + ["--out", str(out)]


def train_run(argv: list, out: Path) -> dict:
    """One train.py run in its own process (fresh RNG, threads and memory), resumed when an earlier one was
    cut off after a save; its stderr (progress bars) passes through."""
    state = out / "checkpoint" / "train_state.pt"
    if state.exists():
        argv = ["--resume", str(out), "--json"]
    elif out.exists():
        argv = [*argv, "--overwrite", "--json"]  # cut off before its first save: nothing to keep
    else:
        argv = [*argv, "--json"]
    done = subprocess.run([sys.executable, str(Path(train.__file__)), *argv], stdout=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise TableError(f"train.py {' '.join(argv)} failed (exit {done.returncode}); its error is above")
    return json.loads(done.stdout.strip().splitlines()[-1])


def read_results(path: Path) -> dict:
    """{(row, seed): line} of the finished runs."""
    if not path.exists():
        return {}
    lines = loading.read_jsonl(path, TableError)
    return {(r["row"], r["seed"]): r for r in lines}


def add_ablations(line: dict, where: Path) -> bool:
    """The ablations a MetaVLA run's line lacks, evaluated on its checkpoint as its closing evaluation was (the
    same trials); -> whether any was added."""
    if line["recipe"] == "sft" or not line.get("per_suite"):
        return False
    trials = loading.read_json(where / "train_config.json")["eval_trials"]
    missing = {ab: flags for ab, flags in ABLATIONS.items() if ab not in line.setdefault("ablations", {})}
    for ab, flags in missing.items():
        print(f"table1: {line['row']}, seed {line['seed']}: evaluated with {' '.join(flags)}", file=sys.stderr)
        line["ablations"][ab] = train.closed_loop(Path(line["checkpoint"]), sorted(line["per_suite"]), trials,
                                                  train.mv.torch_device(None), where / f"eval_{ab}.jsonl", flags)
    return bool(missing)


def add_curve(args, line: dict, where: Path, train_flags) -> bool:
    """Success against steps for a finished line of CURVE_ROWS that lacks it (one trained before the curve was
    part of the table): the same run again, the same flags and seed, with the curve's evaluations, in
    WHERE/curve-run. Training is deterministic and the evaluations leave it as it is (train.Run.curve_point), so
    the run ends with the line's weights; `curve_run_same_weights` says whether it did. -> whether one was added."""
    if line["row"] not in CURVE_ROWS or "curve" in line:
        return False
    rerun = where / "curve-run"
    print(f"table1: {line['row']}, seed {line['seed']}: trained again for success against steps", file=sys.stderr)
    vision_from = Path(line["vision_from"]) if line.get("vision_from") else None
    train_run([*run_argv(args, line["row"], line["seed"], rerun, train_flags, vision_from), "--eval-trials", "0"],
              rerun)
    line["curve"] = loading.read_jsonl(rerun / train.CURVE, TableError)
    line["curve_run_same_weights"] = same_weights(Path(line["checkpoint"]), rerun / "checkpoint")
    return True


def same_weights(a: Path, b: Path) -> bool:
    ta, tb = loading.checkpoint_tensors(a), loading.checkpoint_tensors(b)
    return ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)


def write_results(path: Path, done: dict) -> None:
    """results.jsonl, rewritten beside and renamed: a crash leaves the old file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(line) + "\n" for line in done.values()))
    tmp.replace(path)


def run_table(args, train_flags) -> list:
    out = Path(args.out)
    results_path = out / "results.jsonl"
    done = read_results(results_path)
    out.mkdir(parents=True, exist_ok=True)
    write_flags_of_out(out, train_flags, evaluation_flags(args))
    total = len(args.rows) * len(args.seeds)
    for seed in args.seeds:
        tower = seed_tower(out, seed)  # None: the seed's first row trains stage 0, the others read its tower
        for name in args.rows:
            where = run_dir(out, name, seed)
            trained_tower = where / train.VISION_TOWER
            if (name, seed) in done:
                line = done[(name, seed)]
                if add_ablations(line, where):  # an evaluation that was cut off, or one added since
                    write_results(results_path, done)
                if add_curve(args, line, where, train_flags):
                    write_results(results_path, done)
                continue
            print(f"table1: {name}, seed {seed} ({len(done) + 1} of {total})", file=sys.stderr)
            t0 = time.time()
            summary = train_run(run_argv(args, name, seed, where, train_flags, tower), where)
            tower = tower or (trained_tower if trained_tower.exists() else None)
            line = {"row": name, "recipe": summary["recipe"], "aux": summary["aux"], "seed": seed,
                    "steps": summary["steps"], "train_seconds": summary["seconds"], "checkpoint": summary["checkpoint"],
                    "vision_from": summary.get("vision_from"), "train_flags": train_flags,
                    "success_rate": summary.get("success_rate"), "per_suite": summary.get("per_suite")}
            if name in CURVE_ROWS:
                line["curve"] = loading.read_jsonl(where / train.CURVE, TableError)
            add_ablations(line, where)
            line["wall_seconds"] = round(time.time() - t0, 1)
            done[(name, seed)] = line
            write_results(results_path, done)
    return [done[(n, s)] for n in args.rows for s in args.seeds]


# ----------------------------------------------------------------------------------------------------
# The table and the chart


def table_rows(lines: list) -> list:
    """[(label, {column: [rate per seed]})] with the ablations after their row; columns: overall, each suite."""
    out = []
    for name in dict.fromkeys(line["row"] for line in lines):
        mine = [line for line in lines if line["row"] == name]
        variants = [(ROWS[name][0], [(m["success_rate"], m["per_suite"]) for m in mine])]
        for ab in ABLATIONS:
            if all(ab in m.get("ablations", {}) for m in mine):
                variants.append((f"{ROWS[name][0]}, evaluated with --{ab.replace('-', ' ', 1)}",
                                 [(m["ablations"][ab]["success_rate"], m["ablations"][ab]["per_suite"]) for m in mine]))
        for label, runs in variants:
            columns = {"overall": [r for r, _ in runs]}
            for suite in SUITES:
                columns[suite] = [per[suite] for _, per in runs if suite in per]
            out.append((label, columns))
    return out


def markdown(lines: list) -> str:
    seeds = sorted({line["seed"] for line in lines})
    head = ["row", "overall", *SUITES]
    text = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for label, columns in table_rows(lines):
        cells = []
        for key in head[1:]:
            v = [100 * x for x in columns[key]]
            spread = f" ({min(v):.0f}-{max(v):.0f})" if len(v) > 1 else ""
            cells.append("" if not v else f"{statistics.mean(v):.1f}{spread}")
        text.append(f"| {label} | " + " | ".join(cells) + " |")
    hours = sum(line["wall_seconds"] for line in lines) / 3600
    text.append("")
    text.append(f"Success rate in %, mean over seeds {', '.join(map(str, seeds))} (min-max in brackets); "
                f"{lines[0]['steps']} steps per run; {hours:.1f} h of runs in all.")
    curves = curve_table(lines)
    return "\n".join(text + ([""] + curves if curves else [])) + "\n"


def curves_of(lines: list) -> dict:
    """{row: {step: [overall success per seed]}} of the lines that hold a curve."""
    out: dict = {}
    for line in lines:
        for point in line.get("curve", []):
            out.setdefault(line["row"], {}).setdefault(point["step"], []).append(100 * point["success_rate"])
    return out


def curve_table(lines: list) -> list:
    """Success against steps, as markdown lines: one row per table row, one column per evaluated step."""
    curves = curves_of(lines)
    if not curves:
        return []
    steps = sorted({step for points in curves.values() for step in points})
    trials = next(p["trials"] for line in lines for p in line.get("curve", []))
    text = ["| row | " + " | ".join(f"step {s}" for s in steps) + " |", "|" + " --- |" * (len(steps) + 1)]
    for name, points in curves.items():
        cells = [f"{statistics.mean(points[s]):.1f} ({min(points[s]):.0f}-{max(points[s]):.0f})" if s in points else ""
                 for s in steps]
        text.append(f"| {ROWS[name][0]} | " + " | ".join(cells) + " |")
    text.append("")
    text.append(f"Closed-loop success in % during training, {trials} trials per task, mean over the seeds (min-max).")
    return text


def steps_chart(lines: list, png: Path) -> None:
    """Success against steps: a line per row through the mean over seeds, each seed a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, (name, points) in enumerate(curves_of(lines).items()):
        steps = sorted(points)
        color = f"C{list(ROWS).index(name)}"
        ax.plot(steps, [statistics.mean(points[s]) for s in steps], "-o", color=color, label=ROWS[name][0], ms=4)
        for step in steps:
            ax.scatter([step] * len(points[step]), points[step], s=9, color="black", zorder=3)
    ax.set_xlabel("training step")
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(0, 70)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("Success against steps: lines the mean over seeds, dots the seeds")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def chart(lines: list, png: Path) -> None:
    """Left: each row's success per suite (bars the mean over seeds, dots the seeds). Right: the MetaVLA rows'
    overall success as trained and with the context taken apart."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = dict.fromkeys(line["row"] for line in lines)
    keys = ["overall", *SUITES]
    fig, (left, right) = plt.subplots(1, 2, figsize=(15, 5.2), gridspec_kw={"width_ratios": [3, 2]})
    width = 0.8 / len(rows)
    for i, name in enumerate(rows):
        mine = [line for line in lines if line["row"] == name]
        per = {k: [100 * (m["success_rate"] if k == "overall" else m["per_suite"][k]) for m in mine] for k in keys}
        xs = [k + (i - (len(rows) - 1) / 2) * width for k in range(len(keys))]
        left.bar(xs, [sum(per[k]) / len(per[k]) for k in keys], width * 0.95, label=ROWS[name][0], color=f"C{i}")
        for x, k in zip(xs, keys):
            left.scatter([x] * len(per[k]), per[k], s=10, color="black", zorder=3)
    left.set_xticks(range(len(keys)), keys)
    left.set_ylabel("success rate (%)")
    left.set_ylim(0, 105)
    left.grid(axis="y", alpha=0.3)
    left.legend(fontsize=8, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.09))
    left.set_title("Each row over seeds: bars the mean, dots the seeds")
    variants = ["trained", *ABLATIONS]
    meta = [n for n in rows if n != "sft" and not n.startswith("sft")]
    width = 0.8 / len(variants)
    for j, variant in enumerate(variants):
        xs = [i + (j - (len(variants) - 1) / 2) * width for i in range(len(meta))]
        for x, name in zip(xs, meta):
            runs = [line for line in lines if line["row"] == name]
            vals = [100 * (r["success_rate"] if variant == "trained" else r.get("ablations", {}).get(variant, {}).get(
                "success_rate", float("nan"))) for r in runs]
            right.bar(x, sum(vals) / len(vals), width * 0.95, color=f"C{5 + j}", label=variant if x == xs[0] else None)
            right.scatter([x] * len(vals), vals, s=10, color="black", zorder=3)
    right.set_xticks(range(len(meta)), meta, fontsize=8, rotation=20, ha="right")  # the rows' names (--rows)
    right.set_ylim(0, 70)
    right.grid(axis="y", alpha=0.3)
    right.legend(fontsize=8, title="evaluated", ncol=2, loc="upper right")
    right.set_title("MetaVLA rows, overall: the context taken apart")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------
# What MAR attends to: its cross-attention's weights over the context pairs, grouped by each pair's task
#
# If MAR retrieves related demonstrations, a target frame's attention gathers on the pairs of its own task (or
# suite) well above their share of the memory; if it spreads its attention evenly, each group gets its share.

GROUPS = ("same task", "same suite", "other suites", "auxiliary")
ATTENTION_BATCHES = 8  # target-bank batches (of the run's batch size) whose frames are averaged: 256 in the tiny run


def pair_groups(frames, pairs, aux: set) -> torch.Tensor:
    """frames, pairs: data.Batch -> (F, Nc) the index in GROUPS of each pair for each frame."""
    def one(ds, task, pair_ds, pair_task):
        if pair_ds in aux:
            return 3
        return 0 if (pair_ds, pair_task) == (ds, task) else 1 if pair_ds == ds else 2
    return torch.tensor([[one(d, t, pd, pt) for pd, pt in zip(pairs.datasets, pairs.tasks)]
                         for d, t in zip(frames.datasets, frames.tasks)])


@torch.no_grad()
def attention_weights(model, frames, plans) -> torch.Tensor:
    """(F, Nc): each frame's cross-attention over the memory's pairs, averaged over heads (and, with the
    per-position reading, over the decoded positions), its query computed as in training."""
    x = model.context_features(frames.images, frames.instructions, frames.actions, frames.action_mask,
                               toy_curriculum.batch_plans(plans, frames) if model.config.mar_sets > 1 else None)
    w = model.mar.attention(x, model.context_memory())
    return w.mean(1) if w.dim() == 3 else w


def group_shares(weights: torch.Tensor, groups: torch.Tensor) -> dict:
    """{group: the attention on its pairs, summed over them and averaged over frames}."""
    return {g: round(float((weights * (groups == i)).sum(1).mean()), 4) for i, g in enumerate(GROUPS)}


def measure_attention(args, train_flags, line: dict) -> dict:
    """A MetaVLA line's attention at step 0 (the run rebuilt as it started: the same seed, stage-0 tower and
    first context draw) and after training (its checkpoint and the memory it acts with), over the same target
    frames; with the shares a uniform attention would give, and a few frames' weights pair by pair."""
    vision_from = Path(line["vision_from"]) if line.get("vision_from") else None
    with tempfile.TemporaryDirectory() as tmp:
        run = train.start_run(run_argv(args, line["row"], line["seed"], Path(tmp) / "run", train_flags, vision_from))
        run.close()  # a look at the run as it started: nothing trains, --out is given back
    bank, aux = run.context_bank, set(run.context_bank.datasets) - set(run.suites)
    frames = [run.target_bank.next_batch() for _ in range(ATTENTION_BATCHES)]
    stages = {}
    ckpt = Path(line["checkpoint"])
    for stage in ("step 0", "trained"):
        if stage == "step 0":
            model, draw = run.model.eval(), bank.state_dict()  # training's first draw
            train.refresh_context(model, bank, run.plans)
        else:
            model = train.mv.MetaVLA.from_pretrained(ckpt).eval()
            draw = torch.load(ckpt / "train_state.pt", weights_only=False)["last_draw"]  # the memory it acts with
        bank.load_state_dict(draw)
        pairs = bank.draw()  # the memory's pairs, in its order
        w = torch.cat([attention_weights(model, f, run.plans) for f in frames])
        g = torch.cat([pair_groups(f, pairs, aux) for f in frames])
        stages[stage] = (w, g)
    w, g = stages["trained"]
    picked = []  # one frame of each suite, for the picture
    flat = [(ds, task, text) for f in frames for ds, task, text in zip(f.datasets, f.tasks, f.instructions)]
    for suite in SUITES:
        i = next((i for i, (ds, _, _) in enumerate(flat) if ds == suite), None)
        if i is not None:
            picked.append({"suite": suite, "task": flat[i][1], "instruction": flat[i][2], "groups": g[i].tolist(),
                           **{stage: [round(float(v), 5) for v in sw[i]] for stage, (sw, _) in stages.items()}})
    return {"row": line["row"], "seed": line["seed"], "frames": len(w), "pairs": w.shape[1],
            "uniform": group_shares(torch.full_like(w, 1 / w.shape[1]), g),
            **{stage: group_shares(sw, sg) for stage, (sw, sg) in stages.items()}, "picture": picked}


def run_attention(args, train_flags, lines: list) -> list:
    """attention.jsonl: measure_attention of every MetaVLA line it lacks (resumable as results.jsonl)."""
    path = Path(args.out) / "attention.jsonl"
    done = {(a["row"], a["seed"]): a for a in (loading.read_jsonl(path, TableError) if path.exists() else [])}
    for line in lines:
        if line["recipe"] != "sft" and (line["row"], line["seed"]) not in done:
            print(f"table1: {line['row']}, seed {line['seed']}: MAR's attention at step 0 and trained", file=sys.stderr)
            done[(line["row"], line["seed"])] = measure_attention(args, train_flags, line)
            write_results(path, done)
    return [done[k] for k in done if k in {(line["row"], line["seed"]) for line in lines}]


def attention_table(measured: list) -> list:
    """Markdown lines: per MetaVLA row, the attention share of each group (mean over seeds) against uniform."""
    text = ["| row | attention | " + " | ".join(GROUPS) + " |", "|" + " --- |" * (len(GROUPS) + 2)]
    for name in dict.fromkeys(a["row"] for a in measured):
        mine = [a for a in measured if a["row"] == name]
        for stage, label in (("uniform", "spread evenly"), ("step 0", "at step 0"), ("trained", "trained")):
            cells = [f"{100 * statistics.mean(a[stage][g] for a in mine):.1f}" for g in GROUPS]
            text.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    text += ["", f"Share of MAR's cross-attention (%) on the context pairs of the frame's own task, of other tasks of "
             f"its suite, of the other suites and of the auxiliary tasks; {measured[0]['frames']} target frames, mean "
             "over the seeds; 'spread evenly' is each group's share of the pairs."]
    return text


def attention_chart(measured: list, png: Path) -> None:
    """Top: four target frames (one per suite) of one run, the trained attention over each context pair (bars,
    coloured by group) and the step-0 attention (black line). Bottom: each group's share, per MetaVLA row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = next((a for a in measured if a["row"] == "metavla+aux"), measured[0])
    frames = shown["picture"]
    fig = plt.figure(figsize=(16, 7.5))
    grid = fig.add_gridspec(2, max(len(frames), 1), height_ratios=[1, 1])
    for k, frame in enumerate(frames):
        ax = fig.add_subplot(grid[0, k])
        order = sorted(range(len(frame["groups"])), key=lambda i: frame["groups"][i])
        xs = range(len(order))
        ax.bar(xs, [frame["trained"][i] for i in order], width=1.0,
               color=[f"C{frame['groups'][i]}" for i in order])
        ax.plot(xs, [frame["step 0"][i] for i in order], color="black", lw=0.8)
        ax.set_title(f"{frame['suite']}: {frame['instruction'][:38]}", fontsize=8)
        ax.set_xlabel("context pair (by group)", fontsize=8)
        if k == 0:
            ax.set_ylabel("attention weight")
    handles = [plt.Rectangle((0, 0), 1, 1, color=f"C{i}") for i in range(len(GROUPS))]
    fig.legend(handles + [plt.Line2D([0], [0], color="black", lw=0.8)], [*GROUPS, "step 0"], loc="upper right",
               fontsize=8, ncol=5)
    ax = fig.add_subplot(grid[1, :])
    rows = list(dict.fromkeys(a["row"] for a in measured))
    stages = (("uniform", "even"), ("step 0", "step 0"), ("trained", "trained"))
    ticks, labels = [], []
    for i, name in enumerate(rows):  # per row: three stacked bars, each the groups' shares (mean over seeds)
        mine = [a for a in measured if a["row"] == name]
        for j, (stage, label) in enumerate(stages):
            x, bottom = i * 4 + j, 0.0
            for k, g in enumerate(GROUPS):
                share = 100 * statistics.mean(a[stage][g] for a in mine)
                ax.bar(x, share, 0.9, bottom=bottom, color=f"C{k}")
                bottom += share
            ticks.append(x)
            labels.append(f"{label}\n{name}" if j == 1 else label)
    ax.set_xticks(ticks, labels, fontsize=8)
    ax.set_ylabel("share of the attention (%)")
    ax.set_title("Where the attention goes, by group: spread evenly (each group's share of the pairs), at step 0, "
                 "trained (mean over seeds)", fontsize=9)
    fig.suptitle(f"What MAR attends to ({shown['row']}, seed {shown['seed']} above; every MetaVLA row below)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    try:
        args, train_flags = parse_args(argv)
        lines = run_table(args, train_flags)
        attention = run_attention(args, train_flags, lines)
    except TableError as e:
        sys.stderr.write(f"table1.py: error: {e}\n")
        return 2
    out = Path(args.out)
    text = markdown(lines) + ("\n" + "\n".join(attention_table(attention)) + "\n" if attention else "")
    (out / "table1.md").write_text(text)
    chart(lines, out / "table1.png")
    written = [out / "results.jsonl", out / "table1.md", out / "table1.png"]
    if curves_of(lines):
        steps_chart(lines, out / "steps.png")
        written.append(out / "steps.png")
    if attention:
        attention_chart(attention, out / "attention.png")
        written += [out / "attention.jsonl", out / "attention.png"]
    print(text)
    print("\n".join(map(str, written)), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
