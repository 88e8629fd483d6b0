"""When the context matters: MAR in the toy worlds where only the context can tell the right action.

    python controls.py --world hidden-embodiment      # 5 rows x seeds 7, 8, 9 into runs/controls/hidden-embodiment
    python controls.py --world hidden-goal
    python controls.py --world hidden-goal --seeds 7 --rows sft,metavla --max-steps 200  # reduced (a train.py flag)
    python controls.py --world hidden-embodiment --jobs 2  # two rows at a time, one thread each (2 cores)

The worlds (toy_controls.py) vary toy_goal so that the frame and the instruction leave one fact open (the arm's
remounted axes, or each object's destination) and the window's demonstrations close it. Each row is
`train.py --tiny --world W` with one recipe, everything else the world's settings below; rows of one seed share
stage 0 (the first row trains the tower, the others read it with --vision-from).

Rows: SFT (no context: its ceiling is an average over the fact); MetaVLA reading once (the paper's design); MAR
read at each decoded position; the stochastic path; an NP's mean in place of MAR's attention (--no-mar-attentive).
Each checkpoint is evaluated under every evaluation fact (toy_controls.eval_facts) with a memory drawn under it,
and every MetaVLA checkpoint three more ways: a memory drawn under another fact (toy_controls.other_fact), the
matched memory with its actions shuffled across its pairs, and without MAR (--mar off). hidden-embodiment adds
the held-out transform (flip-xy, never trained on) with a memory drawn under it. Also measured: in hidden-goal, the
share of MAR's attention on the pairs of the frame's own task against an even spread; in hidden-embodiment, for the
stochastic row, whether the prior's mean tells the transforms apart (a nearest-mean probe) and the KL's size.

Resumable as table1.py: a line in results.jsonl is not run again, a cut-off run resumes from its last save, an
evaluation a line lacks is made next time. --jobs N runs N rows side by side, each in its own process. Writes
OUT/results.jsonl, OUT/controls.md and OUT/controls.png.
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import itertools
import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import evaluate
import loading
import metavla as mv
import run_data
import table1
import toy_controls
import train

ROWS = {  # name: (label, train.py flags beyond --tiny --world)
    "sft": ("SFT", ["--recipe", "sft"]),
    "metavla": ("MetaVLA, read once", ["--recipe", "metavla"]),
    "metavla-per-position": ("MetaVLA, read at each decoded position", ["--recipe", "metavla",
                                                                         "--mar-reading", "per-position"]),
    "metavla-stochastic": ("MetaVLA-stochastic", ["--recipe", "metavla-stochastic"]),
    "metavla-np": ("MetaVLA, an NP's mean in place of the attention", ["--recipe", "metavla", "--no-mar-attentive"]),
}
# The worlds' training settings, the same for every row: a fresh window (a new fact, a new draw of the context)
# every K steps. Why these values: docs/table1.md, "When the context matters".
WORLD_FLAGS = {"hidden-embodiment": ["--K", "1", "--lr", "3e-4", "--max-steps", "4000"],
               "hidden-goal": ["--K", "1", "--lr", "3e-4", "--max-steps", "4000"]}
TRIALS = 5  # per task and fact: 150 episodes per evaluation in hidden-embodiment, 240 in hidden-goal
EVALUATIONS = {"mismatched": "a memory drawn under another fact", "shuffled": "the matched memory, actions shuffled",
               "mar-off": "without MAR (--mar off)"}
ATTENTION_FACTS = 4  # hidden-goal: memories (facts) the attention share is averaged over
PROBE_DRAWS = 8  # hidden-embodiment, stochastic row: memories per transform for the probe
SEEDS = table1.SEEDS


def parse_args(argv=None):
    p = evaluate.OneLineParser(prog="controls.py", description=__doc__.split("\n")[0],
                               formatter_class=argparse.RawDescriptionHelpFormatter,
                               epilog="Any other flag is train.py's, given to every run (e.g. --max-steps 200).")
    p.add_argument("--world", choices=tuple(WORLD_FLAGS), help="which world's table")
    p.add_argument("--mar-alone", action="store_true", help="instead: MAR alone on synthetic sets with a hidden sign, "
                   "over sets per step, K and lr (MAR_ALONE_GRID; docs/table1.md gives its cost)")
    p.add_argument("--seeds", default=SEEDS, help=f"comma-separated training seeds (default {SEEDS})")
    p.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated rows (default all: {', '.join(ROWS)})")
    p.add_argument("--out", help="the table's directory (default runs/controls/WORLD)")
    p.add_argument("--trials", type=int, default=TRIALS, help=f"trials per task and fact (default {TRIALS})")
    p.add_argument("--facts", type=int, default=0, help="evaluate under the first N evaluation facts only (a reduced "
                   "table; default 0: all)")
    p.add_argument("--jobs", type=int, default=1, help="rows run side by side, each in its own process with an equal "
                   "share of the CPU cores (at most one row a core) and its output in OUT/seedS/ROW.log (default 1: "
                   "one at a time, output here)")
    args, train_flags = p.parse_known_args(argv)
    if args.mar_alone:
        if train_flags or args.world:
            given = " ".join(train_flags) or "--world"
            raise table1.TableError(f"--mar-alone takes no --world or train.py flags, got {given}")
        args.out = Path(args.out or "runs/controls")
        return args, []
    if not args.world:
        raise table1.TableError("give --world hidden-embodiment or --world hidden-goal (or --mar-alone)")
    if args.trials < 1 or args.facts < 0 or args.jobs < 1:
        raise table1.TableError(f"--trials {args.trials}, --facts {args.facts}, --jobs {args.jobs}: expected 1 or "
                                "more, 0 (all) or more, and 1 or more")
    cores = evaluate.cpu_cores()
    if args.jobs > cores:  # two torch processes sharing a core can each run many times slower, not 2x
        raise table1.TableError(f"--jobs {args.jobs}: more rows side by side than the {cores} CPU cores this "
                                f"process may use; give at most --jobs {cores}")
    args.out = Path(args.out or f"runs/controls/{args.world}")
    fixed = {"--recipe", "--world", "--seed", "--out", "--resume", "--overwrite", "--vision-from", "--json",
             "--mar-reading", "--mar-attentive", "--no-mar-attentive", "--eval-trials"}
    table1.check_table_flags(args, ROWS, train_flags, fixed,
                             lambda name, seed, out: run_argv(args, name, seed, out, train_flags),
                             evaluation_flags(args))
    return args, train_flags


def evaluation_flags(args) -> dict:
    return {"--trials": args.trials, "--facts": args.facts}


def run_argv(args, name: str, seed: int, out: Path, train_flags, vision_from: Path | None = None) -> list:
    argv = ["--tiny", "--world", args.world, *WORLD_FLAGS[args.world], *ROWS[name][1], "--seed", str(seed),
            "--save-every", str(table1.SAVE_EVERY), "--eval-trials", "0", *train_flags]
    return argv + (["--vision-from", str(vision_from)] if vision_from else []) + ["--out", str(out)]


# ----------------------------------------------------------------------------------------------------
# Evaluations: every fact with its own memory


def evaluate_facts(args, ckpt: Path, facts: list, how: str, where: Path) -> dict:
    """Closed-loop success of `ckpt` under each fact: the memory drawn under it ("matched", "held-out"), under
    another ("mismatched"), shuffled, or no MAR. -> {"success_rate": the mean over facts, "per_fact": {fact: rate}}."""
    world = args.world
    n_tasks = toy_controls.WorldBenchmark(world, facts[0]).n_tasks
    per_fact = {}
    for fact in facts:
        flags = ["--world", world, "--fact", fact]
        flags += {"mismatched": ["--memory-fact", toy_controls.other_fact(world, fact)],
                  "shuffled": ["--context", "shuffled"], "mar-off": ["--mar", "off"]}.get(how, [])
        with contextlib.redirect_stdout(sys.stderr):  # each call's success table; the markdown goes to stdout
            result = evaluate.evaluate(["--checkpoint", str(ckpt), "--suite", toy_controls.SUITE,
                                        "--trials", str(args.trials), "--envs-per-worker", str(n_tasks * args.trials),
                                        "--results", str(where / f"eval_{how}_{fact}.jsonl"), "--device", "cpu",
                                        *flags])
        per_fact[fact] = result["success_rate"]
    return {"success_rate": float(np.mean(list(per_fact.values()))), "per_fact": per_fact}


def wanted_evaluations(args, recipe: str) -> dict:
    """{evaluation: the facts it runs under} for a row of `recipe`."""
    facts = toy_controls.eval_facts(args.world)[:args.facts or None]
    wanted = {"matched": facts}
    if recipe != "sft":
        wanted |= {how: facts for how in EVALUATIONS}
    if args.world == "hidden-embodiment":
        wanted["held-out"] = [toy_controls.HELD_OUT]
    return wanted


def inside_measure(args, line: dict) -> str | None:
    """What a line measures inside the model beyond its evaluations: "attention", "probe" or None."""
    if args.world == "hidden-goal" and line["recipe"] != "sft" and line["row"] != "metavla-np":
        return "attention"
    if args.world == "hidden-embodiment" and line["row"] == "metavla-stochastic":
        return "probe"
    return None


def add_evaluations(args, line: dict, where: Path) -> bool:
    """The evaluations a line lacks; -> whether any was added."""
    wanted = wanted_evaluations(args, line["recipe"])
    evaluations = line.setdefault("evaluations", {})
    missing = [how for how in wanted if how not in evaluations]
    for how in missing:
        print(f"controls: {line['row']}, seed {line['seed']}: evaluated, {how}", file=sys.stderr)
        evaluations[how] = evaluate_facts(args, Path(line["checkpoint"]), wanted[how], how, where)
    return bool(missing)


# ----------------------------------------------------------------------------------------------------
# Looking inside: hidden-goal's attention, hidden-embodiment's latent


def world_parts(line: dict):
    """A finished run's config, world suites, banks, model and plans, rebuilt from its directory."""
    run = Path(line["checkpoint"]).parent
    cfg = run_data.read_train_config(run / "train_config.json")
    suites, aux = run_data.load_suites(cfg, tiny=True)
    targets, bank = run_data.make_banks(cfg, suites, aux, 0, 1)
    model = mv.MetaVLA.from_pretrained(line["checkpoint"]).eval()
    plans = run_data.run_plans(cfg, suites, aux, model)
    return cfg, targets, bank, model, plans


def draw_memory(model, bank, plans, world: str, fact: str, draw: int):
    """Install a memory under `fact` (draw index `draw`) -> the drawn pairs (data.Batch, in the memory's order)."""
    bank.fact, bank.draws = toy_controls.parse_fact(world, fact), draw
    before = bank.state_dict()
    run_data.refresh_context(model, bank, plans if model.config.mar_sets > 1 else None)
    bank.load_state_dict(before)
    return bank.draw()


def attention_share(line: dict) -> dict:
    """hidden-goal: over 256 target frames under each of ATTENTION_FACTS facts, the share of MAR's cross-attention on
    the memory's pairs of the frame's own task (its object's current task), and the share an even spread gives."""
    cfg, targets, bank, model, plans = world_parts(line)
    shares, even = [], []
    for k, fact in enumerate(toy_controls.GOAL_EVAL_FACTS[:ATTENTION_FACTS]):
        pairs = draw_memory(model, bank, plans, cfg.world, fact, 10_000 + k)
        targets.fact = toy_controls.parse_fact(cfg.world, fact)
        for _ in range(table1.ATTENTION_BATCHES):
            frames = targets.next_batch()
            w = table1.attention_weights(model, frames, plans)  # (F, Nc)
            same = torch.tensor([[(pd, pt) == (d, t) for pd, pt in zip(pairs.datasets, pairs.tasks)]
                                 for d, t in zip(frames.datasets, frames.tasks)])  # (F, Nc)
            shares.append(float((w * same).sum(1).mean()))
            even.append(float(same.float().mean(1).mean()))
    return {"same_task": round(statistics.mean(shares), 4), "even": round(statistics.mean(even), 4)}


def latent_probe(line: dict) -> dict:
    """hidden-embodiment, stochastic row: PROBE_DRAWS memories under each training transform, the prior's mean
    mu(s̄_C) of each; a nearest-mean classifier fitted on half the draws names the transform of the other half
    (chance: 1 / 3). With the batch KL the run logged at its end (a collapsed latent's is near 0)."""
    cfg, _, bank, model, plans = world_parts(line)

    @torch.no_grad()
    def prior_mean(c: str, d: int) -> torch.Tensor:  # (dz,)
        draw_memory(model, bank, plans, cfg.world, c, 20_000 + d)
        return model.context_memory().prior_mu[0]

    mus = {c: torch.stack([prior_mean(c, d) for d in range(PROBE_DRAWS)]) for c in toy_controls.TRAIN_TRANSFORMS}
    half = PROBE_DRAWS // 2
    centres = torch.stack([m[:half].mean(0) for m in mus.values()])  # (3, dz)
    right = [int(torch.cdist(m[half:], centres).argmin(1).eq(i).sum()) for i, m in enumerate(mus.values())]
    spread = float(torch.cat([m - m.mean(0) for m in mus.values()]).norm(dim=1).mean())
    between = torch.pdist(centres)  # (3,) the centres' distances, pairs in itertools.combinations' order
    names = list(mus)
    pairs = {f"{a}|{b}": round(float(d), 5) for (a, b), d in zip(itertools.combinations(names, 2), between)}
    metrics = loading.read_jsonl(Path(line["checkpoint"]).parent / "metrics.jsonl")
    kl = [r["kl"] for r in metrics[-10:] if "kl" in r]
    return {"probe_accuracy": sum(right) / (len(mus) * (PROBE_DRAWS - half)),
            "per_transform": {c: r / (PROBE_DRAWS - half) for c, r in zip(names, right)},
            "centre_distance": round(float(between.mean()), 5), "centre_distances": pairs,
            "within_spread": round(spread, 5), "kl_last": float(np.mean(kl)) if kl else None}


# ----------------------------------------------------------------------------------------------------
# MAR alone, as MetaVLA fuses it: why one shared fact per step is hard to learn to read
#
# Synthetic sets of 64 context pairs and 32 targets, y = c tanh(M x) with x (16-D) ~ N(0, I) and a hidden sign c
# per set; the head is p = base(x_T) + W_m m with W_m zero-initialised, the shape of [h ; m] into the LM head.
# A VLA batch is one target set with one memory, so each step sees one c (sets 1), kept for K steps (a window);
# the ANP's own training (the GP demo) takes many sets per step.

MAR_ALONE_GRID = [(sets, K, lr, seed) for sets, K, seeds in ((8, 1, (0,)), (1, 1, (0, 1, 2)), (1, 10, (0, 1, 2)),
                                                             (1, 200, (0,)))
                  for lr in (1e-4, 3e-4, 1e-3) for seed in seeds]


def hidden_sign_sets(n, M, generator, Nc=64, Nt=32, c=None):
    """n sets: x (n, Nc + Nt, x_dim), y (n, Nc + Nt, 2) = c tanh(M x), c (n,) the hidden signs (random if None)."""
    x = torch.randn(n, Nc + Nt, M.shape[1], generator=generator)
    c = torch.randint(2, (n,), generator=generator) * 2 - 1.0 if c is None else c
    return x, torch.tanh(x @ M.T) * c[:, None, None], c


def mar_alone(sets: int, K: int, lr: float, steps: int = 3000, seed: int = 0, x_dim: int = 16, hidden: int = 64,
              Nc: int = 64, Nt: int = 32) -> dict:
    """Fit MAR + base + W_m for `steps` Adam steps, `sets` sets per step, the signs redrawn every K steps; -> the
    normalised MSE (MSE / var y: 1 = the sign not read) with the matched context, the context's actions shuffled
    across its pairs, and the context of the other sign."""
    import anp

    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    M = torch.randn(2, x_dim, generator=g) * 2 / x_dim ** 0.5  # tanh(M x) spread over (-1, 1)
    mar, base = anp.MAR(x_dim, y_dim=2, hidden=hidden, n_heads=4), anp.MLP(x_dim, hidden, 2, 3)
    W_m = torch.nn.Linear(mar.out_dim, 2, bias=False)
    torch.nn.init.zeros_(W_m.weight)
    opt = torch.optim.Adam([*mar.parameters(), *base.parameters(), *W_m.parameters()], lr=lr)

    def predict(x, y_C):
        return torch.stack([base(x[s, Nc:]) + W_m(mar(x[s, Nc:], mar.encode_context(x[s, :Nc], y_C[s], None))[0])
                            for s in range(len(x))])

    c = None
    for step in range(steps):
        if step % K == 0:
            c = torch.randint(2, (sets,), generator=g) * 2 - 1.0
        x, y, _ = hidden_sign_sets(sets, M, g, Nc, Nt, c=c)
        loss = (predict(x, y[:, :Nc]) - y[:, Nc:]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        x, y, c = hidden_sign_sets(64, M, g, Nc, Nt)
        var = y[:, Nc:].var()
        other = -y[:, :Nc]  # the same frames under the other sign

        def nmse(y_C):
            return round(float((predict(x, y_C) - y[:, Nc:]).pow(2).mean() / var), 3)

        return {"sets": sets, "K": K, "lr": lr, "steps": steps, "matched": nmse(y[:, :Nc]),
                "shuffled": nmse(y[:, :Nc][:, torch.randperm(Nc, generator=g)]), "mismatched": nmse(other)}


# ----------------------------------------------------------------------------------------------------
# The table


@contextlib.contextmanager
def results_lock(out: Path):
    """OUT/.results.lock held (flock): rows run side by side (--jobs) each rewrite results.jsonl."""
    with open(out / ".results.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def save_line(results_path: Path, line: dict) -> None:
    """Write one row's line into results.jsonl; the other lines as the file holds them now (a row beside this
    one may have written its own since this process read the file)."""
    with results_lock(results_path.parent):
        done = table1.read_results(results_path)
        done[(line["row"], line["seed"])] = line
        table1.write_results(results_path, done)


def run_table(args, train_flags) -> list:
    out = args.out
    results_path = out / "results.jsonl"
    done = table1.read_results(results_path)
    out.mkdir(parents=True, exist_ok=True)
    table1.write_flags_of_out(out, train_flags, evaluation_flags(args))
    if args.jobs > 1:
        return run_side_by_side(args, train_flags, done)
    for seed in args.seeds:
        tower = table1.seed_tower(out, seed)  # None: the seed's first row trains stage 0
        for name in args.rows:
            where = out / f"seed{seed}" / name
            trained_tower = where / train.VISION_TOWER
            if (name, seed) not in done:
                print(f"controls: {args.world}, {name}, seed {seed}", file=sys.stderr)
                t0 = time.time()
                summary = table1.train_run(run_argv(args, name, seed, where, train_flags, tower), where)
                done[(name, seed)] = {"row": name, "recipe": summary["recipe"], "seed": seed, "world": args.world,
                                      "steps": summary["steps"], "train_seconds": summary["seconds"],
                                      "checkpoint": summary["checkpoint"], "vision_from": summary.get("vision_from"),
                                      "train_flags": train_flags, "wall_seconds": round(time.time() - t0, 1)}
                save_line(results_path, done[(name, seed)])
            tower = tower or (trained_tower if trained_tower.exists() else None)
            line = done[(name, seed)]
            if add_evaluations(args, line, where):
                save_line(results_path, line)
            inside = inside_measure(args, line)
            if inside and inside not in line:
                line[inside] = attention_share(line) if inside == "attention" else latent_probe(line)
                save_line(results_path, line)
    return [done[(n, s)] for n in args.rows for s in args.seeds]


def has_all(args, line: dict | None) -> bool:
    """Whether a row's line holds everything the table asks of it (trained, evaluated, looked inside)."""
    if line is None or not set(wanted_evaluations(args, line["recipe"])) <= set(line.get("evaluations", {})):
        return False
    inside = inside_measure(args, line)
    return inside is None or inside in line


def run_side_by_side(args, train_flags, done: dict) -> list:
    """--jobs N: each row not yet done is `controls.py` for that row and seed alone, N at a time, each with an
    equal share of the CPU cores and its output in OUT/seedS/ROW.log. A seed's rows wait for the stage-0 tower
    of the one that trains it (the first row, unless a tower exists). Each row writes its own line (save_line)."""
    out = args.out
    todo = [(seed, name) for seed in args.seeds for name in args.rows if not has_all(args, done.get((name, seed)))]
    towers = {}  # seed -> the row that trains its tower: its first row still to run, where the seed has no tower
    for seed, name in todo:
        if table1.seed_tower(out, seed) is None:
            towers.setdefault(seed, name)
    threads = str(evaluate.cpu_cores() // args.jobs)
    env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
    here = str(Path(__file__).resolve().parent)
    code = f"import sys; sys.path.insert(0, {here!r}); import controls; sys.exit(controls.main(sys.argv[1:], False))"
    running: dict = {}  # (seed, name) -> (process, log path, start time)
    bar = tqdm(total=len(todo), desc=f"{args.world} rows", unit="row")
    try:
        while todo or running:
            for seed in [s for s in towers if table1.seed_tower(out, s) is not None]:
                del towers[seed]  # stage 0 is over (train.py writes the tower when it is): the others may start
            ready = [t for t in todo if t[0] not in towers or towers[t[0]] == t[1]]
            for seed, name in ready[:args.jobs - len(running)]:
                todo.remove((seed, name))
                log = out / f"seed{seed}" / f"{name}.log"
                log.parent.mkdir(parents=True, exist_ok=True)
                argv = ["--world", args.world, "--seeds", str(seed), "--rows", name, "--out", str(out),
                        "--trials", str(args.trials), "--facts", str(args.facts), *train_flags]
                with open(log, "a") as f:
                    # its own process group: stopping it stops its train.py too
                    process = subprocess.Popen([sys.executable, "-c", code, *argv], stdout=f, stderr=f, env=env,
                                               start_new_session=True)
                running[(seed, name)] = process, log, time.time()
                bar.write(f"controls: {args.world}, {name}, seed {seed}: started, {threads} thread(s) (log {log})",
                          file=sys.stderr)
            time.sleep(1)
            for (seed, name), (process, log, t0) in list(running.items()):
                if process.poll() is None:
                    continue
                del running[(seed, name)]
                if process.returncode != 0:
                    raise table1.TableError(f"row {name}, seed {seed} failed (exit {process.returncode}); its last "
                                            f"line: {last_line(log)} (all of it in {log})")
                bar.update()
                bar.write(f"controls: {args.world}, {name}, seed {seed}: done in {(time.time() - t0) / 60:.0f} min",
                          file=sys.stderr)
    finally:
        for process, _, _ in running.values():  # an error or ^C: the others stop too; each resumes next time
            os.killpg(process.pid, signal.SIGTERM)
            process.wait()
        bar.close()
    done = table1.read_results(args.out / "results.jsonl")
    return [done[(n, s)] for n in args.rows for s in args.seeds]


def last_line(path: Path) -> str:
    lines = [line for line in path.read_text(errors="replace").splitlines() if line.strip()]
    return lines[-1].strip() if lines else "(empty)"


COLUMNS = ("matched", "mismatched", "shuffled", "mar-off", "held-out")


def cell(values: list) -> str:
    v = [100 * x for x in values]
    return "" if not v else f"{statistics.mean(v):.1f}" + (f" ({min(v):.0f}-{max(v):.0f})" if len(v) > 1 else "")


def measured(what: dict) -> str:
    """An attention or probe record as one cell: "key value, key (key value, ...)", a nested dict in brackets."""
    return ", ".join(f"{k} ({measured(v)})" if isinstance(v, dict) else f"{k} {v}" for k, v in what.items())


def markdown(args, lines: list) -> str:
    columns = [c for c in COLUMNS if any(c in line["evaluations"] for line in lines)]
    text = ["| row | " + " | ".join(columns) + " |", "|" + " --- |" * (len(columns) + 1)]
    for name in dict.fromkeys(line["row"] for line in lines):
        mine = [line for line in lines if line["row"] == name]
        cells = [cell([m["evaluations"][c]["success_rate"] for m in mine if c in m["evaluations"]]) for c in columns]
        text.append(f"| {ROWS[name][0]} | " + " | ".join(cells) + " |")
    seeds = sorted({line["seed"] for line in lines})
    hours = sum(line["wall_seconds"] for line in lines) / 3600
    text += ["", "Columns: matched, a memory drawn under the environment's fact; "
             + "; ".join(f"{k}, {v}" for k, v in EVALUATIONS.items())
             + (f"; held-out, {toy_controls.HELD_OUT} with a memory drawn under it" if "held-out" in columns else "")
             + "."]
    text += ["", f"Closed-loop success in %, mean over seeds {', '.join(map(str, seeds))} (min-max); "
                 f"{args.trials} trials per task and fact; {lines[0]['steps']} steps per run; "
                 f"{hours:.1f} h of training."]
    inside = [line for line in lines if "attention" in line or "probe" in line]
    if inside:
        text += ["", "| row | seed | measured |", "| --- | --- | --- |"]
        for line in inside:
            what = line.get("attention") or line.get("probe")
            text.append(f"| {ROWS[line['row']][0]} | {line['seed']} | {measured(what)} |")
    return "\n".join(text) + "\n"


def chart(args, lines: list, png: Path) -> None:
    """A bar per row and evaluation (mean over seeds), each seed a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(line["row"] for line in lines))
    columns = [c for c in COLUMNS if any(c in line["evaluations"] for line in lines)]
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / len(columns)
    for j, c in enumerate(columns):
        for i, name in enumerate(names):
            v = [100 * m["evaluations"][c]["success_rate"] for m in lines if m["row"] == name and c in m["evaluations"]]
            if v:
                x = i + (j - (len(columns) - 1) / 2) * width
                ax.bar(x, statistics.mean(v), width, color=f"C{j}", label=c if i == 0 or c not in
                       ax.get_legend_handles_labels()[1] else None)
                ax.scatter([x] * len(v), v, s=8, color="black", zorder=3)
    ax.set_xticks(range(len(names)), [textwrap.fill(ROWS[n][0], 24) for n in names], fontsize=8)
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{args.world}: success by the memory the policy acts with", fontsize=10)
    ax.legend(fontsize=8, ncol=len(columns))
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def run_mar_alone(args) -> str:
    """MAR_ALONE_GRID, resumable: OUT/mar_alone.jsonl keeps each finished setting. -> a markdown table."""
    path = args.out / "mar_alone.jsonl"
    args.out.mkdir(parents=True, exist_ok=True)
    done = {(r["sets"], r["K"], r["lr"], r["seed"]): r for r in (loading.read_jsonl(path) if path.exists() else [])}
    for key in MAR_ALONE_GRID:
        if key not in done:
            print(f"controls: MAR alone, {key[0]} set(s) per step, K {key[1]}, lr {key[2]}, seed {key[3]}",
                  file=sys.stderr)
            sets, K, lr, seed = key
            done[key] = {**mar_alone(sets, K, lr, seed=seed), "seed": seed}
            with open(path, "a") as f:
                f.write(json.dumps(done[key]) + "\n")
    text = ["| sets per step | K | lr | matched | shuffled | mismatched |", "|" + " --- |" * 6]
    for setting in dict.fromkeys(k[:3] for k in MAR_ALONE_GRID):
        runs = [done[k] for k in MAR_ALONE_GRID if k[:3] == setting]
        text.append(f"| {setting[0]} | {setting[1]} | {setting[2]:g} | "
                    + " | ".join(" / ".join(f"{r[m]:.3f}" for r in runs) for m in ("matched", "shuffled", "mismatched"))
                    + " |")
    return "\n".join(text + ["", f"MSE / var(y) after {runs[0]['steps']} Adam steps, one figure per seed (1: the sign "
                                  "not read; 4: the other sign read)."]) + "\n"


def main(argv=None, table: bool = True) -> int:
    """`table=False`: a row of run_side_by_side's, its line written and the table left to the caller."""
    try:
        args, train_flags = parse_args(argv)
        if args.mar_alone:
            text = run_mar_alone(args)
            (args.out / "mar_alone.md").write_text(text)
            print(text)
            return 0
        lines = run_table(args, train_flags)
    except table1.TableError as e:
        sys.stderr.write(f"controls.py: error: {e}\n")
        return 2
    if not table:
        return 0
    text = markdown(args, lines)
    (args.out / "controls.md").write_text(text)
    chart(args, lines, args.out / "controls.png")
    print(text)
    print("\n".join(str(args.out / f) for f in ("results.jsonl", "controls.md", "controls.png")), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
