"""train.py: every recipe runs, resume is exact (also after a save killed half way), LoRA touches only what it
should, two Gloo processes train together and end with equal weights, a non-finite loss or weight ends the
run without a save, and bad input fails in one line (in each process). More bad input: tests/test_inputs.py."""
import dataclasses
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import backbone
import data
import evaluate
import loading
import loop
import metavla as mv
import openvla_fixture
import run_data
import toy_curriculum
import toy_world
import train

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--tiny", "--batch-size", "4", "--K", "2", "--b-C", "2", "--eval-trials", "0", "--log-every", "1",
        "--context-fraction", "0.5",  # 2 demos per task: one target, one context
        "--vision-steps", "2", "--vision-batch-size", "4"]  # --tiny: plan tokens (5), no stage 1


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    data.make_toy_demos(root, n_per_task=2, progress=False)
    return root


def run(toy, out, *flags):
    code = train.main(FAST + ["--data", str(toy), "--out", str(out), *flags])
    assert code == 0
    return out / "checkpoint"


def weights(ckpt: Path) -> dict:
    state = {}
    for file in loading.checkpoint_files(ckpt):
        header, start = loading.read_header(file)
        with open(file, "rb") as f:
            state.update({k: loading.read_tensor(f, i, start) for k, i in header.items()})
    return state


def assert_same(a, b, where="train_state"):
    """Nested dicts, lists and tuples of tensors, arrays and plain values, equal bit for bit."""
    assert type(a) is type(b), where
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def metric_steps(out: Path) -> list:
    return [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("recipe,aux,reading", [
    ("sft", "none", "once"), ("sft", "1single+1bimanual", "once"), ("metavla", "none", "once"),
    ("metavla", "5single+1bimanual", "once"), ("metavla-stochastic", "3single", "once"),
    ("metavla", "1single+1bimanual", "per-position"), ("metavla-stochastic", "none", "per-position")])
def test_each_recipe_trains_and_acts(toy, tmp_path, recipe, aux, reading):
    more = [] if recipe == "sft" else ["--mar-reading", reading]
    ckpt = run(toy, tmp_path, "--recipe", recipe, "--aux", aux, "--max-steps", "3", *more)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3] and all(r["loss"] > 0 for r in rows)
    assert ("kl" in rows[0]) == (recipe == "metavla-stochastic")
    assert (tmp_path / "curves.png").stat().st_size > 0
    model = mv.MetaVLA.from_pretrained(ckpt)
    assert (model.mar is not None) == (recipe != "sft")
    if model.mar is not None:  # the memory travels with the checkpoint: b_C from each context task
        n_tasks = 4 + len(toy_world.aux_tasks(aux))
        positions = () if reading == "once" else (5 + 7,)  # per position: the plan's 5 tokens and the action's 7
        assert model.config.mar_reading == reading
        assert model.context[0].shape == (2 * n_tasks, *positions, model.config.llm.hidden)
    assert set(model.dataset_statistics) >= set(toy_world.TOY_SUITES)
    bench = toy_world.toy_benchmark("toy_goal")
    env = bench.make_env(0)
    obs = env.set_init_state(bench.get_task_init_states(0)[0])
    image = obs["agentview_image"][::-1, ::-1]
    action = model.predict_action(image, bench.get_task(0).language, unnorm_key="toy_goal")
    assert action.shape == (7,)
    if model.mar is not None:  # the trained MAR reads its memory's actions: moving them moves the logits
        model.eval()
        ids, mask, _ = model.tokenize([bench.get_task(0).language])
        with torch.no_grad():
            px = model.preprocess(image[None])
            before = model(px, ids, mask).logits
            after = mv.shuffle_context(model, seed=1)(px, ids, mask).logits
        assert not torch.equal(before, after)


def test_each_ablation_targets_one_suite(toy, tmp_path):
    run(toy, tmp_path, "--each", "toy_goal", "--max-steps", "1")
    cfg = train.TrainConfig(each="toy_goal", batch_size=4, context_fraction=0.5, data=str(toy))
    bank, _ = train.make_banks(cfg, *train.load_suites(cfg, True), 0, 1)
    assert set(bank.next_batch().datasets) == {"toy_goal"}


def assert_same_run(straight: Path, split: Path, differ=("out",)):
    """Two checkpoints of the same run: the weights, the context memory, and in train_state.pt the optimiser's
    moments, both banks' positions, the RNG states and the context draw, all bit for bit; of the flags, all but
    `differ`."""
    a, b = weights(straight), weights(split)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    memory = [loading.load_tensors(c / "context_memory.safetensors") for c in (straight, split)]
    assert_same(*memory, "context_memory")
    states = [torch.load(c / "train_state.pt", weights_only=False) for c in (straight, split)]
    for state in states:
        for flag in differ:  # each run's own directory, and what is allowed to differ
            state["train_config"].pop(flag)
        assert state.pop("seconds") > 0  # the wall time it took, which no two runs share
        state["stages"] = {k: v for k, v in state["stages"].items() if not k.endswith("_seconds")}  # stage 0's too
    assert states[0]["optimizer"]["state"] and states[0]["context_bank"] is not None
    assert_same(*states)


def test_resume_ends_with_the_weights_of_an_uninterrupted_run(toy, tmp_path):
    flags = ["--recipe", "metavla", "--K", "3", "--seed", "3"]
    straight = run(toy, tmp_path / "straight", *flags, "--max-steps", "8")
    run(toy, tmp_path / "split", *flags, "--max-steps", "4")
    assert train.main(["--resume", str(tmp_path / "split"), "--max-steps", "8"]) == 0
    assert_same_run(straight, tmp_path / "split" / "checkpoint")
    assert metric_steps(tmp_path / "split") == list(range(1, 9))


def test_success_against_steps_leaves_the_run_as_it_is(toy, tmp_path):
    """--eval-every 2: closed-loop success at steps 2 and 4 in curve.jsonl (their episodes beside it), and the run
    ends with the weights, memory, optimiser, banks and RNG of the same run without it."""
    flags = ["--recipe", "metavla", "--K", "3", "--seed", "3", "--each", "toy_goal", "--max-steps", "4"]
    straight = run(toy, tmp_path / "straight", *flags)
    curved = run(toy, tmp_path / "curved", *flags, "--eval-every", "2", "--curve-trials", "1")
    assert_same_run(straight, curved, differ=("out", "eval_every", "curve_trials"))
    rows = loading.read_jsonl(tmp_path / "curved" / train.CURVE)
    assert [r["step"] for r in rows] == [2, 4] and all(r["trials"] == 1 for r in rows)
    assert all(0 <= r["success_rate"] <= 1 and set(r["per_suite"]) == {"toy_goal"} for r in rows)
    for step in (2, 4):
        episodes = loading.read_jsonl(tmp_path / "curved" / "curve" / f"step{step}.jsonl")
        assert len(episodes) == len(toy_world.SUITES["toy_goal"])  # one trial of each task
    assert not (tmp_path / "curved" / "curve" / "checkpoint").exists()  # the point's weights are not kept


class Killed(BaseException):
    """The process dies here."""


@pytest.mark.parametrize("point,restored", [(".checkpoint.new", 2), ("checkpoint", 4)])
def test_a_run_killed_in_its_save_resumes_exactly(toy, tmp_path, monkeypatch, point, restored):
    """--save-every 2, killed while saving step 4 (a killed process cleans nothing up): before its new copy was
    complete (the rename to .checkpoint.new), or between the renames, where no checkpoint/ is left. The resume
    starts from step 2 or 4, drops the metrics rows logged past it, and ends as an uninterrupted run does."""
    flags = ["--recipe", "metavla", "--K", "3", "--seed", "3", "--max-steps", "6", "--save-every", "2"]
    straight = run(toy, tmp_path / "straight", *flags)
    save, rename = train.save_checkpoint, os.rename

    def killing_rename(src, dst):
        if os.path.basename(dst) == point:
            raise Killed
        rename(src, dst)

    def save_killed_at_step_4(model, cfg, run_state, step, *args, **kwargs):
        if step != 4:
            return save(model, cfg, run_state, step, *args, **kwargs)
        with monkeypatch.context() as m:
            m.setattr(os, "rename", killing_rename)
            m.setattr(shutil, "rmtree", lambda path, ignore_errors=False: None)
            save(model, cfg, run_state, step, *args, **kwargs)

    split = tmp_path / "split"
    with monkeypatch.context() as m:
        m.setattr(train, "save_checkpoint", save_killed_at_step_4)
        with pytest.raises(Killed):
            run(toy, split, *flags)
    assert metric_steps(split) == [1, 2, 3, 4] and (split / "checkpoint").exists() == (point != "checkpoint")
    state = torch.load(loading.resolve_path(split / "checkpoint") / "train_state.pt", weights_only=False)
    assert state["step"] == restored
    assert train.main(["--resume", str(split), "--max-steps", "6"]) == 0
    assert_same_run(straight, split / "checkpoint")
    assert metric_steps(split) == list(range(1, 7))  # each step logged once
    assert sorted(p.name for p in split.iterdir() if p.name.startswith(".")) == []  # nothing left beside it


def test_lora_trains_only_adapters_and_mar(toy, tmp_path):
    ckpt = run(toy, tmp_path, "--recipe", "metavla", "--lora-rank", "4", "--max-steps", "2", "--lr", "1e-2")
    cfg = train.TrainConfig(recipe="metavla", lora_rank=4, seed=7, data=str(toy))
    tokenizer = toy_curriculum.text_tokenizer(*train.load_suites(cfg, tiny=True))
    start = train.build_model(cfg, True, {}, "cpu", tokenizer).state_dict()
    end = weights(ckpt)
    assert start.keys() == end.keys()
    changed = {k for k in start if not torch.equal(start[k], end[k])}
    assert changed, "nothing trained"
    allowed = ("lora_A", "lora_B", "mar.", "mar_head.")
    assert all(any(a in k for a in allowed) for k in changed), sorted(changed)[:5]
    assert any("lora_B" in k for k in changed) and any(k.startswith("mar.") for k in changed)
    assert "mar_head.weight" in changed and "llm.lm_head.weight" not in changed
    model = mv.MetaVLA.from_pretrained(ckpt)  # the LoRA checkpoint reloads as it is
    assert model.config.lora_rank == 4
    merged = run(toy, tmp_path / "merged", "--recipe", "metavla", "--lora-rank", "4", "--max-steps", "1",
                 "--merge-lora")
    assert mv.MetaVLA.from_pretrained(merged).config.lora_rank == 0
    assert not any("lora" in k for k in weights(merged))


def test_a_non_finite_loss_ends_the_run_at_its_step_without_a_save(toy, tmp_path, monkeypatch, capsys):
    """The third step's loss comes out NaN (infinite, the second time): the run ends there in one line that
    names the step, saves no checkpoint, and its metrics end at the step before."""
    forward, calls = mv.MetaVLA.forward, []

    def forward_going_bad(self, *args, **kwargs):
        out = forward(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == 3:
            out.loss = out.loss * bad
        return out
    monkeypatch.setattr(mv.MetaVLA, "forward", forward_going_bad)
    for bad, shown in ((float("nan"), "nan"), (float("inf"), "inf")):
        calls.clear()
        out = tmp_path / shown
        assert train.main(FAST + ["--data", str(toy), "--out", str(out), "--max-steps", "5"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert lines[-1] == (f"train.py: error: step 3: the loss is {shown}; training ends without saving "
                             "(a lower --lr may help)")
        assert not (out / "checkpoint").exists() and metric_steps(out) == [1, 2]


def test_non_finite_weights_are_never_saved(toy, tmp_path, monkeypatch, capsys):
    """A finite loss whose update leaves a weight infinite (at the last step, so no later loss shows it): the
    run ends before its final save, naming the step and the tensor."""
    adamw = loop.adamw

    def adamw_going_bad(params, cfg):
        optimizer = adamw(params, cfg)
        optimizer.register_step_post_hook(lambda opt, args, kwargs: params[-1].data.view(-1)[0].fill_(float("inf"))
                                          if opt.state[params[0]]["step"] == 2 else None)
        return optimizer
    monkeypatch.setattr(loop, "adamw", adamw_going_bad)
    out = tmp_path / "run"
    assert train.main(FAST + ["--data", str(toy), "--out", str(out), "--max-steps", "2"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("train.py: error: step 2: the weights hold NaN or infinite values (")
    assert "without saving" in line
    assert not (out / "checkpoint").exists()


# Each torchrun process runs train.main through this script, which keeps the model train.build_model returns and,
# once main is done, writes that rank's final weights to SIDE/rank<R>.pt; with NAN_AT=R:S, rank R's S-th forward
# pass returns a NaN loss.
DDP_SCRIPT = """
import os, sys
sys.path.insert(0, {root!r})
import torch
import metavla as mv
import train

rank = os.environ["RANK"]
built, build = [], train.build_model
train.build_model = lambda *args, **kwargs: built.append(build(*args, **kwargs)) or built[-1]
nan_rank, _, nan_call = os.environ.get("NAN_AT", "").partition(":")
if rank == nan_rank:
    forward, calls = mv.MetaVLA.forward, []

    def nan_forward(self, *args, **kwargs):
        out = forward(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == int(nan_call):
            out.loss = out.loss * float("nan")
        return out
    mv.MetaVLA.forward = nan_forward
code = train.main(sys.argv[1:])
if built:
    torch.save(built[0].state_dict(), os.path.join({side!r}, f"rank{{rank}}.pt"))
sys.exit(code)
"""


def torchrun(tmp_path, flags, env=None):
    """Two Gloo processes of train.main on DDP_SCRIPT; -> the finished process."""
    side = tmp_path / "side"
    side.mkdir(exist_ok=True)
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT.format(root=str(ROOT), side=str(side)))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={port}", str(script), *flags]
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)


def test_two_gloo_processes_train_together(toy, tmp_path):
    """Each rank draws its own batches, and DDP averages the gradients: both ranks end with the same weights,
    which rank 0 saves."""
    out = tmp_path / "run"
    done = torchrun(tmp_path, [*FAST, "--data", str(toy), "--out", str(out), "--max-steps", "2", "--device", "cpu"])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "device cpu x 2" in done.stderr
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 2  # rank 0 alone writes
    assert mv.MetaVLA.from_pretrained(out / "checkpoint").context is not None
    ranks = [torch.load(tmp_path / "side" / f"rank{r}.pt") for r in (0, 1)]
    saved = weights(out / "checkpoint")
    assert ranks[0].keys() == ranks[1].keys() == saved.keys()
    assert all(torch.equal(ranks[0][k], ranks[1][k]) and torch.equal(ranks[0][k], saved[k]) for k in saved)
    fresh = train.build_model(train.TrainConfig(data=str(toy), plan_tokens=5), True, {}, "cpu",
                              mv.MetaVLA.from_pretrained(out / "checkpoint").tokenizer).state_dict()
    assert not torch.equal(fresh["llm.lm_head.weight"], saved["llm.lm_head.weight"])  # it trained


def assert_ranks_fail_in_one_line(done, expected: dict):
    """Each rank's error is its one line of `expected` {rank: line}: no traceback through train.py, no connection
    error of a rank left waiting. Once one rank exits, torchrun ends the others (SIGTERM, silent), so a rank that
    had not printed yet prints nothing: at least one line, each an expected one. Rank 0's progress bar returns
    the cursor without a newline, so another rank's line may start after it on the same line."""
    assert done.returncode != 0
    assert f'File "{ROOT / "train.py"}"' not in done.stderr, done.stderr[-3000:]
    assert "Connection closed" not in done.stderr, done.stderr[-3000:]
    lines = re.findall(r"train\.py: error: [^\r\n]*", done.stderr)
    want = {f"train.py: error: rank {r}: {line}" for r, line in expected.items()}
    assert lines and len(lines) == len(set(lines)) and set(lines) <= want, (lines, done.stderr[-3000:])


def test_bad_data_under_torchrun_fails_each_rank_in_one_line(tmp_path):
    """Every rank checks the data before the process group exists: each fails in one line, none in the
    connection errors of a rank that waited for another."""
    done = torchrun(tmp_path, ["--tiny", "--data", "/nonexistent/libero", "--out", str(tmp_path / "run"),
                               "--device", "cpu"])
    line = "--data /nonexistent/libero: no such directory (expected one sub-directory of *_demo.hdf5 files per suite)"
    assert_ranks_fail_in_one_line(done, {0: line, 1: line})


def test_a_nan_loss_on_one_rank_ends_every_rank_at_that_step(toy, tmp_path):
    """Rank 1's second loss is NaN: the ranks agree on it before the backward pass, so rank 0 ends at the same
    step rather than wait in the gradients' all-reduce; nothing is saved, and step 1's row is the last."""
    out = tmp_path / "run"
    done = torchrun(tmp_path, [*FAST, "--data", str(toy), "--out", str(out), "--max-steps", "3", "--device", "cpu"],
                    {"NAN_AT": "1:2"})
    assert_ranks_fail_in_one_line(done, {
        0: "step 2: another rank's loss is not finite; training ends without saving (a lower --lr may help)",
        1: "step 2: the loss is nan; training ends without saving (a lower --lr may help)"})
    assert not (out / "checkpoint").exists() and len((out / "metrics.jsonl").read_text().splitlines()) == 1


@pytest.mark.parametrize("flags,message", [
    (["--data", "/nonexistent/libero"], "--data /nonexistent/libero: no such directory"),
    (["--recipe", "ppo"], "--recipe must be one of"),
    (["--aux", "7single"], "--aux must be one of none, 1single+1bimanual, 3single, 5single+1bimanual, got '7single'"),
    (["--max-steps", "many"], "argument --max-steps: invalid int value: 'many'"),
    (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    (["--each", "toy_kitchen"], "--each toy_kitchen: not a suite"),
    (["--aux", "3single", "--aux-data", "/tmp"], "--aux 3single and --aux-data /tmp: give one"),
    (["--cooldown", "1.5"], "--cooldown must be a share of the steps in [0, 1], got 1.5"),
    (["--tokenizer-text", "aux"], "--tokenizer-text must be one of all, targets, got 'aux'"),
])
def test_bad_input_fails_in_one_line(toy, tmp_path, flags, message):
    flags = flags if "--data" in flags else ["--data", str(toy), *flags]
    done = subprocess.run([sys.executable, "train.py", "--tiny", "--out", str(tmp_path), "--max-steps", "1", *flags],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], done.stderr


def test_empty_suite_and_mismatched_resume(toy, tmp_path):
    empty = tmp_path / "empty"
    (empty / "libero_goal").mkdir(parents=True)
    with pytest.raises(train.TrainError, match="no suite directories"):
        train.train(["--tiny", "--data", str(empty), "--out", str(tmp_path / "run")])
    with pytest.raises(train.TrainError, match="no --data directory"):
        train.train(["--recipe", "sft", "--out", str(tmp_path / "run")])
    run(toy, tmp_path / "a", "--max-steps", "1")
    with pytest.raises(train.TrainError, match="trained with --recipe 'metavla', not 'sft'"):
        train.train(["--resume", str(tmp_path / "a"), "--recipe", "sft"])


def test_resume_refuses_model_flags_that_differ_from_the_runs(toy, tmp_path, capsys):
    """A resumed run is rebuilt as its run built it: a model flag that differs (MAR's width, its reading, the
    centre crop) is refused, naming the flag and both values; the run's own values pass."""
    run(toy, tmp_path / "a", "--max-steps", "1")
    model = json.loads((tmp_path / "a" / "checkpoint" / "config.json").read_text())["metavla"]
    for flags, was, given in ((["--mar-hidden", "32"], f"--mar-hidden {model['mar_hidden']}", "32"),
                              (["--mar-reading", "per-position"], "--mar-reading 'once'", "'per-position'"),
                              (["--no-center-crop"], "--center-crop", "--no-center-crop")):
        assert train.main(["--resume", str(tmp_path / "a"), "--max-steps", "7", *flags]) == 2
        line = capsys.readouterr().err.strip().splitlines()[-1]
        assert line == (f"train.py: error: --resume {tmp_path / 'a'}: the checkpoint was trained with {was}, not "
                        f"{given}; drop {flags[0]} to continue its run, or start a new --out instead")
    assert metric_steps(tmp_path / "a") == [1]  # nothing trained on
    same = ["--mar-hidden", str(model["mar_hidden"]), "--mar-reading", model["mar_reading"], "--center-crop"]
    assert train.main(["--resume", str(tmp_path / "a"), "--max-steps", "2", *same]) == 0
    assert metric_steps(tmp_path / "a") == [1, 2]


def test_a_damaged_train_state_names_the_file_and_the_weights_that_still_serve(toy, tmp_path, capsys):
    """train_state.pt cut short: --resume is refused in one line naming it, and the line's advice works: the
    weights beside it start a new run with --init."""
    ckpt = run(toy, tmp_path / "a", "--max-steps", "1")
    state = ckpt / "train_state.pt"
    state.write_bytes(state.read_bytes()[:5000])
    assert train.main(["--resume", str(tmp_path / "a"), "--max-steps", "2"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == (f"train.py: error: --resume {tmp_path / 'a'}: {state} is damaged (cut short, or not a train.py "
                    f"state), so the run cannot continue; the weights in {ckpt} are whole and can start a new run: "
                    f"--init {ckpt} --out NEW")
    run(toy, tmp_path / "new", "--max-steps", "1", "--init", str(ckpt))
    (ckpt / "model.safetensors").write_bytes((ckpt / "model.safetensors").read_bytes()[:5000])
    assert train.main(["--resume", str(tmp_path / "a"), "--max-steps", "2"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{state} is damaged" in line and "the weights beside it are damaged too" in line and "--init" not in line


def test_two_runs_into_one_out_the_second_is_refused_and_a_killed_runs_lock_blocks_nothing(toy, tmp_path):
    """Two train.py processes started together into one --out: one trains, the other is refused in one line
    naming the first one's PID, and what --out holds is the first one's alone. Killed (SIGKILL) after a save,
    the first leaves its lock file, which --resume takes over and removes when it ends."""
    out = tmp_path / "run"
    argv = [sys.executable, "train.py", *FAST, "--data", str(toy), "--out", str(out), "--max-steps", "1000",
            "--save-every", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    errs = {seed: tmp_path / f"stderr{seed}" for seed in (1, 2)}
    procs = {}
    for seed, err in errs.items():
        with open(err, "w") as f:
            procs[seed] = subprocess.Popen([*argv, "--seed", str(seed)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                           stderr=f)
    deadline = time.time() + 240  # both would train far longer than this: a refusal comes fast or not at all
    try:
        while all(p.poll() is None for p in procs.values()):
            assert time.time() < deadline, "neither run was refused"
            time.sleep(0.1)
        (lost, loser), = [(s, p) for s, p in procs.items() if p.poll() is not None]
        (won, winner), = [(s, p) for s, p in procs.items() if p is not loser]
        lines = errs[lost].read_text().strip().splitlines()
        assert loser.returncode == 2 and lines == [
            f"train.py: error: --out {out}: in use by another train.py run (PID {winner.pid}); wait for it to end, or "
            "pass another --out"], lines
        while not (out / "checkpoint" / "train_state.pt").exists():
            assert winner.poll() is None and time.time() < deadline, errs[won].read_text()[-2000:]
            time.sleep(0.1)
        assert json.loads((out / "train_config.json").read_text())["seed"] == won
        assert (out / train.LOCK).read_text() == f"{winner.pid}\n"
    finally:
        for p in procs.values():
            p.kill()
            p.wait()
    assert (out / train.LOCK).exists()  # a killed process cleans nothing up
    state = torch.load(loading.resolve_path(out / "checkpoint") / "train_state.pt", weights_only=False)
    assert state["train_config"]["seed"] == won
    assert train.main(["--resume", str(out), "--max-steps", str(state["step"] + 1)]) == 0
    assert not (out / train.LOCK).exists()


def test_stale_toy_cache_is_refused(tmp_path, monkeypatch):
    """`--tiny` reuses toy_data/ only when its VERSION is this code's: older demos would silently train on
    another expert's actions, and a folder without VERSION may be an interrupted make."""
    cache = tmp_path / "toy_data"
    (cache / "toy_spatial").mkdir(parents=True)
    monkeypatch.setattr(run_data, "TOY_DATA_DIR", cache)  # where load_suites looks
    flags = ["--tiny", "--max-steps", "1", "--out", str(tmp_path / "run")]
    with pytest.raises(train.TrainError, match="no VERSION file"):
        train.train(flags)
    (cache / "VERSION").write_text("1\n")
    expected = f"toy-world version 1, this code makes toy-world version {toy_world.TOY_WORLD_VERSION}"
    with pytest.raises(train.TrainError, match=expected):
        train.train(flags)
    assert (cache / "toy_spatial").is_dir()  # the cache is left for the user to remove


def test_a_short_tiny_run_learns(toy, tmp_path):
    """The laptop run in miniature: the imitation loss falls and action accuracy rises."""
    run(toy, tmp_path, "--max-steps", "60", "--batch-size", "16", "--log-every", "10")
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["imitation_loss"] < rows[0]["imitation_loss"] - 1.0
    assert rows[-1]["action_accuracy"] > rows[0]["action_accuracy"]


def test_cpu_bf16_trains_under_autocast_and_keeps_its_weights_and_memory_in_fp32(toy, tmp_path, monkeypatch):
    """--cpu-bf16: every step and every context refresh runs under CPU bf16 autocast (seen from inside the Llama's
    attention), the run still learns, and the checkpoint's weights and memory are fp32; without the flag nothing
    runs under autocast, and on a CUDA device the flag is refused before anything loads."""
    seen = []  # per call of a Llama attention layer: whether CPU autocast was on
    forward = backbone.LlamaAttention.forward

    def spy(self, *args):
        seen.append(torch.is_autocast_enabled("cpu"))
        return forward(self, *args)
    monkeypatch.setattr(backbone.LlamaAttention, "forward", spy)
    steps, layers = 60, mv.MetaVLAConfig.tiny().llm.layers
    ckpt = run(toy, tmp_path / "bf16", "--max-steps", str(steps), "--batch-size", "16", "--log-every", "10",
               "--cpu-bf16")
    # each step's targets, and a refresh every K = 2 steps, through every layer; then the memory the checkpoint
    # keeps, encoded again without autocast, as evaluation reads it
    assert sum(seen) == (steps + steps // 2) * layers and not any(seen[sum(seen):])
    rows = [json.loads(line) for line in (tmp_path / "bf16" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["imitation_loss"] < rows[0]["imitation_loss"] - 1.0
    assert {t.dtype for t in weights(ckpt).values() if t.is_floating_point()} == {torch.float32}
    assert mv.MetaVLA.from_pretrained(ckpt).context[0].dtype == torch.float32
    seen.clear()
    run(toy, tmp_path / "fp32", "--max-steps", "1")
    assert seen and not any(seen)
    monkeypatch.setattr(train, "pick_device", lambda *args: torch.device("cuda"))
    with pytest.raises(train.TrainError, match="--cpu-bf16: the run is on cuda, which trains under bf16 autocast"):
        train.train(FAST + ["--data", str(toy), "--out", str(tmp_path / "cuda"), "--cpu-bf16"])


def test_cooldown_takes_the_lr_linearly_to_zero_over_the_last_steps(toy, tmp_path):
    """--cooldown c: the lr stays at --lr until the last c of the steps, then falls linearly towards 0; 0 keeps it
    constant (OpenVLA's). The optimiser gets it at every step (metrics.jsonl logs it), and a resumed run goes on
    along the same schedule."""
    constant = train.TrainConfig(max_steps=100, lr=1e-3)
    assert {loop.lr_at(constant, s) for s in range(100)} == {1e-3}
    cfg = train.TrainConfig(max_steps=100, lr=1e-3, cooldown=0.2)
    assert [loop.lr_at(cfg, s) for s in (0, 79, 80)] == [1e-3] * 3
    assert loop.lr_at(cfg, 90) == pytest.approx(5e-4) and loop.lr_at(cfg, 99) == pytest.approx(5e-5)
    run(toy, tmp_path, "--max-steps", "2", "--cooldown", "0.5")
    assert train.main(["--resume", str(tmp_path), "--max-steps", "8"]) == 0  # on along an 8-step run's schedule
    lrs = [json.loads(line)["lr"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert lrs == pytest.approx([1e-3] * 5 + [7.5e-4, 5e-4, 2.5e-4])  # --tiny's lr 1e-3


def test_cooldown_applies_to_stage_0_over_its_own_steps(toy, monkeypatch):
    """Stage 0 follows the same schedule over --vision-steps (not --max-steps): the lr each AdamW step used."""
    used = []

    def recording_adamw(params, cfg):
        optimizer = torch.optim.AdamW(params, lr=cfg.lr)
        optimizer.register_step_pre_hook(lambda opt, args, kwargs: used.append(opt.param_groups[0]["lr"]))
        return optimizer

    monkeypatch.setattr(loop, "adamw", recording_adamw)
    cfg = train.TrainConfig(data=str(toy), vision_batch_size=4, lr=1e-3, vision_steps=4, max_steps=100, cooldown=0.5)
    suites, _ = train.load_suites(cfg, tiny=True)
    toy_curriculum.pretrain_vision(mv.MetaVLA(mv.MetaVLAConfig.tiny()), suites, cfg, show=False)
    assert used == pytest.approx([1e-3, 1e-3, 1e-3, 5e-4])


def test_stage_0_learns_where_things_are(toy):
    """The tower's pre-training on the toy states: it finds the patch of more of the things shown, and its
    position errors fall well below a fresh tower's."""
    cfg = train.TrainConfig(data=str(toy), vision_batch_size=16, lr=1e-3)
    suites, _ = train.load_suites(cfg, tiny=True)
    errors = []
    for steps in (1, 80):
        torch.manual_seed(0)
        model = mv.MetaVLA(mv.MetaVLAConfig.tiny())
        errors.append(toy_curriculum.pretrain_vision(model, suites, dataclasses.replace(cfg, vision_steps=steps),
                                                     show=False))
    assert errors[1]["vision_found"] > errors[0]["vision_found"] + 0.2
    assert errors[1]["vision_gripper_px"] < 0.5 * errors[0]["vision_gripper_px"]
    assert errors[1]["vision_object_px"] < 0.5 * errors[0]["vision_object_px"]


def test_stage_1_learns_where_the_gripper_should_go(toy):
    """Stage 1's questions: the decoder's answers' position errors fall well below a fresh decoder's."""
    cfg = train.TrainConfig(data=str(toy), batch_size=16, lr=1e-3, recipe="sft")
    suites, aux = train.load_suites(cfg, tiny=True)
    tokenizer = toy_curriculum.text_tokenizer(suites, aux)
    errors = []
    for steps in (1, 300):
        model = train.build_model(cfg, True, {}, "cpu", tokenizer)
        errors.append(toy_curriculum.pretrain_grounding(model, suites, dataclasses.replace(cfg, ground_steps=steps),
                                                        show=False))
    assert errors[1]["ground_px"] < 0.5 * errors[0]["ground_px"]


def test_grounding_answers_are_where_the_expert_heads():
    """toy_world.ToyExpert.plan, the plan's and stage 1's answer: the object to pick while the gripper is empty,
    then the destination of the object it holds (with its index), none while an empty gripper is closed; the
    expert's dx, dy point there."""
    task = toy_world.toy_benchmark("toy_object").get_task(0)  # put the red box (object 1) in the basket (object 0)
    world = toy_world.ToyWorld(task)
    world.set_state(toy_world.sample_state(task, np.random.default_rng(0)))
    target, _, j = toy_world.ToyExpert.plan(world, 0)
    assert np.array_equal(target, world.pos[1]) and j == 1
    action = toy_world.ToyExpert().act(world)
    assert np.all(np.sign(action[:2]) == np.sign(np.round(world.pos[1] - world.arm[0], 3)))
    world.closed[0] = True  # closed on nothing: open where it is
    target, grip, j = toy_world.ToyExpert.plan(world, 0)
    assert np.array_equal(target, world.arm[0]) and grip == toy_world.GRIP_OPEN and j == -1
    world.arm[0], world.held[0] = world.pos[1], 1
    target, _, j = toy_world.ToyExpert.plan(world, 0)
    assert np.array_equal(target, world.pos[0]) and j == 0


def test_the_tiny_run_reads_text_in_word_pieces(toy, tmp_path):
    """toy_curriculum.text_tokenizer: the toy prompts come out as whole words; the checkpoint carries the tokenizer,
    and a resumed run reads text as the checkpoint does."""
    ckpt = run(toy, tmp_path, "--max-steps", "1")
    model = mv.MetaVLA.from_pretrained(ckpt)
    assert model.config.tokenizer == "sentencepiece" and model.config.base_vocab == model.tokenizer.vocab_size + 256
    ids = mv.prompt_ids(model.tokenizer, "put the left bowl on the plate")
    pieces = [model.tokenizer.sp.id_to_piece(i) for i in ids[1:]]
    # OpenVLA's template around the instruction: one piece before it, one after (toy_curriculum.template_pieces)
    head = "\u2581In:\u2581What\u2581action\u2581should\u2581the\u2581robot\u2581take\u2581to"
    words = ["\u2581put", "\u2581the", "\u2581left", "\u2581bowl", "\u2581on", "\u2581the", "\u2581plate"]
    assert pieces == [head, *words, "?\nOut:", "\u2581"]
    want = "In: What action should the robot take to put the left bowl on the plate?\nOut: "
    assert model.tokenizer.decode(ids[1:]) == want
    assert train.main(["--resume", str(tmp_path), "--max-steps", "2"]) == 0
    again = mv.MetaVLA.from_pretrained(ckpt)
    assert again.tokenizer.model_proto == model.tokenizer.model_proto


def test_tokenizer_text_targets_is_the_tokenizer_of_the_run_without_aux_tasks(toy, tmp_path):
    """--tokenizer-text targets: a run with auxiliary tasks reads text with the pieces the same run without them
    learns; by default its tokenizer learns the auxiliary instructions too. A run that trains no tokenizer refuses
    the flag."""
    ckpt = run(toy, tmp_path / "a", "--aux", "5single+1bimanual", "--tokenizer-text", "targets", "--max-steps", "1")
    suites, aux = train.load_suites(train.TrainConfig(data=str(toy), aux="5single+1bimanual"), tiny=True)
    proto = mv.MetaVLA.from_pretrained(ckpt).tokenizer.model_proto
    assert proto == toy_curriculum.text_tokenizer(suites, {}).model_proto
    assert proto != toy_curriculum.text_tokenizer(suites, aux).model_proto
    with pytest.raises(train.TrainError, match="--tokenizer-text targets: only a --tiny run without --init"):
        train.train([*FAST, "--data", str(toy), "--out", str(tmp_path / "b"), "--init", str(ckpt),
                     "--tokenizer-text", "targets"])


def test_a_frozen_tower_stays_as_stage_0_left_it(toy, tmp_path):
    one = weights(run(toy, tmp_path / "one", "--vision-steps", "5", "--max-steps", "1"))
    three = weights(run(toy, tmp_path / "three", "--vision-steps", "5", "--max-steps", "3"))
    free = weights(run(toy, tmp_path / "free", "--vision-steps", "5", "--max-steps", "3", "--no-freeze-vision"))
    torch.manual_seed(train.TrainConfig.seed)  # the run's initial weights (train.build_model)
    fresh = mv.MetaVLA(mv.MetaVLAConfig.tiny()).state_dict()
    tower = [k for k in one if k.startswith("towers.")]
    assert tower and all(torch.equal(one[k], three[k]) for k in tower)
    assert not all(torch.equal(one[k], free[k]) for k in tower)
    assert not torch.equal(one["towers.0.pos_embed"], fresh["towers.0.pos_embed"].to(one["towers.0.pos_embed"].dtype))
    assert not torch.equal(one["llm.lm_head.weight"], three["llm.lm_head.weight"])


def test_the_toy_stages_and_plans_need_toy_suites(toy, tmp_path, capsys):
    """Stage 0, stage 1 and the plan tokens learn from toy-world states: other suites are refused in one line
    that names the flag; stage 1 and the plan tokens ask the same, so not both."""
    (tmp_path / "libero").mkdir()
    (tmp_path / "libero" / "libero_goal").symlink_to(toy / "toy_goal")
    libero = FAST + ["--data", str(tmp_path / "libero"), "--out", str(tmp_path / "run")]
    for flags, flag in (([], "--vision-steps"), (["--vision-steps", "0"], "--plan-tokens"),
                        (["--vision-steps", "0", "--plan-tokens", "0", "--ground-steps", "2"], "--ground-steps")):
        assert train.main(libero + flags) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and f"{flag}: libero_goal is not a toy-world dataset" in lines[0]
        assert "--vision-steps 0 --plan-tokens 0" in lines[0]
    assert train.main(FAST + ["--data", str(toy), "--ground-steps", "2", "--out", str(tmp_path / "both")]) == 2
    line = capsys.readouterr().err.strip()
    assert "--ground-steps 2 with --plan-tokens 5" in line and "\n" not in line
    assert train.main(libero + ["--vision-steps", "0", "--plan-tokens", "0", "--max-steps", "1"]) == 0


def test_plan_labels_are_where_each_batch_frame_heads(toy):
    """toy_curriculum.expert_plans via Batch.indices: each sample's plan is the gripper's position, the expert's next
    target and its kind in its own frame's state (the batch's actions and images are that frame's too)."""
    cfg = train.TrainConfig(data=str(toy), batch_size=16, context_fraction=0.5)
    suites, aux = train.load_suites(cfg, tiny=True)
    bank, _ = train.make_banks(cfg, suites, aux, 0, 1)
    plans = toy_curriculum.expert_plans(suites, "--plan-tokens")
    batch = bank.next_batch()
    for i, (name, index) in enumerate(zip(batch.datasets, batch.indices)):
        ds = suites[name]
        image, _, action, _ = ds.load([index])
        assert np.array_equal(image[0], batch.images[i])
        np.testing.assert_allclose(data.normalize_actions(action, ds.statistics())[0], batch.actions[i, :7], atol=1e-6)
        episode = ds.episodes[ds.episode_of[index]]
        world = toy_world.ToyWorld(next(t for t in toy_world.SUITES[name] if t.name == episode.task))
        world.set_state(ds.states(episode)[list(episode.frames).index(ds.frame_of[index])])
        target, _, j = toy_world.ToyExpert.plan(world, 0)
        p = plans[name]
        np.testing.assert_allclose(p.gripper[index], 2 * world.arm[0] - 1, atol=1e-6)
        np.testing.assert_allclose(p.target[index], 2 * target - 1, atol=1e-6)
        assert p.kind[index] == (world.kinds[j] if j >= 0 else -1)


def test_every_dataset_a_batch_draws_from_has_plans(toy):
    """train.run_plans: SFT draws from the auxiliary tasks too (a side view, a bimanual task: its first arm's plan),
    MetaVLA from the target suites only."""
    for recipe in ("sft", "metavla"):
        cfg = train.TrainConfig(data=str(toy), recipe=recipe, aux="1single+1bimanual", plan_tokens=5,
                                context_fraction=0.5)
        suites, aux = train.load_suites(cfg, tiny=True)
        bank, _ = train.make_banks(cfg, suites, aux, 0, 1)
        model = train.build_model(cfg, True, {}, "cpu", toy_curriculum.text_tokenizer(suites, aux))
        plans = train.run_plans(cfg, suites, aux, model)
        assert set(plans) == {d.name for d in bank.datasets}
        assert all(p.shape == (len(suites.get(n) or aux[n]), 5) for n, p in plans.items())
    assert "toy_bimanual_threading" in train.run_plans(dataclasses.replace(cfg, recipe="sft"), suites, aux, model)


def test_a_tiny_run_names_its_plan_before_acting(toy, tmp_path):
    """--plan-tokens 5 (the tiny default): the checkpoint decodes five plan tokens (gripper x, y, kind, target x, y),
    then the action; the plan's loss is logged beside the imitation loss."""
    ckpt = run(toy, tmp_path, "--max-steps", "2")
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert all(r["plan_loss"] > 0 for r in rows)
    model = mv.MetaVLA.from_pretrained(ckpt)
    assert model.config.plan_tokens == 5
    image = np.zeros((64, 64, 3), np.uint8)
    action, plan = model.predict_action(image, "put the red box in the basket", unnorm_key="toy_object",
                                        return_plan=True)
    assert action.shape == (7,) and plan.shape == (5,) and plan.dtype.kind == "i"  # token ids, not decoded values
    plain = run(toy, tmp_path / "plain", "--plan-tokens", "0", "--max-steps", "1")
    assert "plan_loss" not in (tmp_path / "plain" / "metrics.jsonl").read_text()
    assert mv.MetaVLA.from_pretrained(plain).config.plan_tokens == 0


def test_a_plan_names_the_kind_by_the_instructions_own_word_piece(toy):
    """The tiny tokenizer makes each kind's name one piece, and plan_ids writes that piece between the positions:
    the object to pick (the red box), the destination once it is held (the basket), HERE_PIECE when the gripper
    stays where it is. A tokenizer without these pieces is refused in one line."""
    cfg = train.TrainConfig(data=str(toy), plan_tokens=5)
    suites, aux = train.load_suites(cfg, tiny=True)
    tokenizer = toy_curriculum.text_tokenizer(suites, aux)
    model = train.build_model(cfg, True, {}, "cpu", tokenizer)
    pieces = (toy_curriculum.kind_piece("red box"), toy_curriculum.kind_piece("basket"), toy_curriculum.HERE_PIECE)
    red_box, basket, here = (tokenizer.sp.piece_to_id(p) for p in pieces)
    assert {red_box, basket} <= set(mv.prompt_ids(tokenizer, "put the red box in the basket"))
    kind = np.array([toy_world.KIND_ID["red box"], toy_world.KIND_ID["basket"], -1])
    plans = toy_curriculum.Plans(np.zeros((3, 2), np.float32), np.full((3, 2), 0.5, np.float32), kind)
    ids = toy_curriculum.plan_ids(model, plans, 5)  # (3, 5)
    assert ids[:, 2].tolist() == [red_box, basket, here] and here != tokenizer.sp.unk_id()
    assert np.array_equal(ids[:, [0, 1, 3, 4]], model.action_tokenizer.encode(np.array([[0, 0, 0.5, 0.5]] * 3)))
    with pytest.raises(toy_curriculum.CurriculumError, match="--plan-tokens 4"):
        toy_curriculum.plan_ids(mv.MetaVLA(mv.MetaVLAConfig.tiny()), plans, 5)  # a byte tokenizer


def test_real_auxiliary_data_directory_joins_the_context_bank(toy, tmp_path):
    ckpt = run(toy, tmp_path, "--aux-data", str(toy / toy_world.TOY_AUX), "--max-steps", "1")
    n_aux = len(list((toy / toy_world.TOY_AUX).glob("*_demo.hdf5")))
    assert mv.MetaVLA.from_pretrained(ckpt).context[0].shape[0] == 2 * (4 + n_aux)


def test_metavla_on_an_openvla_checkpoint_with_lora(toy, tmp_path):
    """`--init <openvla dir> --recipe metavla --lora-rank R`: MAR and W_m added to the pretrained backbone,
    a few CPU steps, then `--merge-lora` writes a plain checkpoint that acts."""
    init = tmp_path / "openvla"
    openvla_fixture.make_openvla_checkpoint(init)
    flags = ["--init", str(init), "--data", str(toy), "--recipe", "metavla", "--lora-rank", "4", "--batch-size", "2",
             "--K", "2", "--b-C", "1", "--context-fraction", "0.5", "--mar-hidden", "32", "--mar-latent", "16",
             "--max-steps", "2", "--eval-trials", "0", "--merge-lora", "--out", str(tmp_path / "run")]
    assert train.main(flags) == 0
    model = mv.MetaVLA.from_pretrained(tmp_path / "run" / "checkpoint")
    assert model.mar is not None and model.config.lora_rank == 0 and model.config.tokenizer == "sentencepiece"
    bench = toy_world.toy_benchmark("toy_object")
    obs = bench.make_env(0).set_init_state(bench.get_task_init_states(0)[0])
    action = model.predict_action(obs["agentview_image"][::-1, ::-1], bench.get_task(0).language, "toy_object")
    assert action.shape == (7,)


def test_a_model_trained_on_random_crops_acts_on_the_centre_crop(tmp_path):
    """--init the base openvla-7b layout (no dataset_statistics.json, so it loads uncropped): with --image-aug
    the model a run trains and saves takes the centre crop at evaluation, as OpenVLA's fine-tunes do; without
    augmentation it keeps the base's whole frame; an explicit --no-center-crop wins."""
    init = tmp_path / "openvla"
    openvla_fixture.make_openvla_checkpoint(init, finetuned=False)

    def crop(overrides=None, **flags):
        cfg = train.TrainConfig(init=str(init), recipe="sft", **flags)
        return train.build_model(cfg, False, overrides or {}, "cpu").config.center_crop

    assert mv.checkpoint_center_crop(init)[0] is False
    assert crop() is True and crop(image_aug=False) is False and crop({"center_crop": False}) is False


def test_closed_loop_evaluation_after_training(toy, tmp_path, capsys):
    code = train.main(FAST + ["--data", str(toy), "--out", str(tmp_path), "--max-steps", "1", "--eval-trials", "1",
                              "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary["per_suite"]) == set(toy_world.TOY_SUITES) and 0.0 <= summary["success_rate"] <= 1.0
    results = tmp_path / "eval_results.jsonl"
    assert len(results.read_text().splitlines()) == 40  # one trial of each of 40 tasks
    # Training again into the same OUT writes new weights: the old results (here made all successes) must not
    # stand in for theirs, as evaluate.py's resume would otherwise take them.
    lines = [json.loads(line) for line in results.read_text().splitlines()]
    results.write_text("".join(json.dumps({**r, "success": True}) + "\n" for r in lines))
    assert train.main(FAST + ["--data", str(toy), "--out", str(tmp_path), "--max-steps", "1", "--eval-trials", "1",
                              "--json", "--overwrite"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["success_rate"] == summary["success_rate"] < 1.0
    code = train.main(FAST + ["--data", str(toy), "--out", str(tmp_path / "each"), "--max-steps", "1", "--eval-trials",
                              "1", "--each", "toy_goal", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary["per_suite"]) == {"toy_goal"}  # --each: the one suite it trained on
    assert len((tmp_path / "each" / "eval_results.jsonl").read_text().splitlines()) == 10


def test_a_run_resumed_where_it_ended_keeps_its_checkpoint_and_evaluations(toy, tmp_path, capsys):
    """Resuming a finished run (as table1.py and controls.py do when cut off after a run ended, before its line
    was kept) trains nothing, so its checkpoint stays as it was, and the closing evaluation resumes the episodes it
    already ran instead of refusing them as another checkpoint's. Its seconds are still the whole run's, and its
    summary still holds stage 0's figures."""
    flags = ["--data", str(toy), "--out", str(tmp_path), "--max-steps", "1", "--eval-trials", "1", "--each", "toy_goal"]
    assert train.main(FAST + flags + ["--json"]) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    results, stamp = tmp_path / "eval_results.jsonl", evaluate.weights_stamp(str(tmp_path / "checkpoint"))
    lines = [json.loads(line) for line in results.read_text().splitlines()]
    assert len(lines) == 10 and all(r["weights"] == stamp for r in lines)
    # Cut off during its evaluation: nine episodes kept, all marked successes so that their reuse shows
    results.write_text("".join(json.dumps({**r, "success": True}) + "\n" for r in lines[:9]))
    assert train.main(["--resume", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert evaluate.weights_stamp(str(tmp_path / "checkpoint")) == stamp
    again = [json.loads(line) for line in results.read_text().splitlines()]
    assert again[:9] == [{**r, "success": True} for r in lines[:9]]
    assert {**again[9], "seconds": 0} == {**lines[9], "seconds": 0}  # the one episode run again, as it ran
    assert summary["per_suite"]["toy_goal"] == (9 + lines[9]["success"]) / 10
    before = torch.load(tmp_path / "checkpoint" / "train_state.pt", weights_only=False)["seconds"]
    assert before > 0 and summary["seconds"] >= round(before, 1) >= first["seconds"]  # a 1-step run may round to 0.0
    stage0 = {k: v for k, v in first.items() if k.startswith("vision_")}
    assert stage0 and {k: summary.get(k) for k in stage0} == stage0  # stage 0's figures, though it did not rerun


def test_sft_imitates_metavlas_target_demos_and_samples_tasks_with_aux(toy):
    """SFT and MetaVLA imitate the same demos (the target split; --full-data: all of them). SFT with auxiliary
    targets draws each task alike by default; without them, and MetaVLA always, frames alike."""
    def bank(**flags):
        cfg = train.TrainConfig(data=str(toy), batch_size=4, context_fraction=0.5, **flags)
        return train.make_banks(cfg, *train.load_suites(cfg, True), 0, 1)[0]

    def demos(b):
        return {(d.name, int(i)) for d in b.datasets for i in getattr(d, "indices", range(len(d)))}

    sft, meta, full = bank(recipe="sft"), bank(recipe="metavla"), bank(recipe="sft", full_data=True)
    assert demos(sft) == demos(meta) and len(demos(full)) > len(demos(sft))
    assert (sft.sampling, meta.sampling) == ("frames", "frames")
    assert bank(recipe="sft", aux="3single").sampling == "tasks"
    assert bank(recipe="metavla", aux="3single").sampling == "frames"
    assert bank(recipe="sft", aux="3single", target_sampling="frames").sampling == "frames"
    with pytest.raises(ValueError, match="--full-data is for --recipe sft"):
        train.TrainConfig(recipe="metavla", full_data=True)
    with pytest.raises(ValueError, match="--target-sampling"):
        train.TrainConfig(target_sampling="episodes")


def test_vision_from_reads_stage_zeros_tower_instead_of_training_it(toy, tmp_path, capsys):
    """The first run writes its stage-0 tower; a second run with --vision-from starts from it (no stage 0),
    and a tower of another shape, or a missing file, is refused in one line before anything trains."""
    run(toy, tmp_path / "a", "--max-steps", "1")
    tower = tmp_path / "a" / train.VISION_TOWER
    saved = loading.load_tensors(tower)
    for given, out in ((tower, tmp_path / "b"), (tmp_path / "a", tmp_path / "b2")):  # the file, or the run's directory
        run(toy, out, "--max-steps", "1", "--vision-from", str(given), "--vision-steps", "0")
        b = weights(out / "checkpoint")
        assert saved and all(torch.equal(b[f"towers.{k}"], v) for k, v in saved.items())  # frozen, as --tiny keeps it
        assert not (out / train.VISION_TOWER).exists()
    wrong = dict(saved)
    wrong[next(iter(wrong))] = torch.zeros(3)
    loading.save_tensors(wrong, tmp_path / "wrong.safetensors")
    for path, message in ((tmp_path / "wrong.safetensors", "not this model's tower"),
                          (tmp_path / "none", "no such file")):
        code = train.main(FAST + ["--data", str(toy), "--out", str(tmp_path / "c"), "--vision-from", str(path)])
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert code == 2 and f"--vision-from {path}: {message}" in err and not (tmp_path / "c").exists()


def test_a_run_saved_by_another_version_is_refused_in_one_line(toy, tmp_path, capsys):
    """A train_config.json (read by evaluate.py to redraw the memory) or a train_state.pt (read by --resume) with
    a setting this version does not know: one line naming the file and the key, exit 2, nothing changed."""
    ckpt = run(toy, tmp_path / "meta", "--max-steps", "2", "--save-every", "1")
    config = tmp_path / "meta" / "train_config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "a_later_flag": 1}))
    capsys.readouterr()
    assert evaluate.main(["--checkpoint", str(ckpt), "--suite", "toy_goal", "--trials", "1", "--tasks", "0",
                          "--context", "redraw", "--results", str(tmp_path / "redraw.jsonl")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{config}: a_later_flag: not a setting of this version" in err[0]
    state_path = ckpt / "train_state.pt"
    state = torch.load(state_path, weights_only=False)
    state["train_config"]["a_later_flag"] = 1
    torch.save(state, state_path)
    before = weights(ckpt)
    assert train.main(["--resume", str(tmp_path / "meta"), "--max-steps", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{state_path}: a_later_flag: not a setting of this version" in err[0]
    assert all(torch.equal(before[k], v) for k, v in weights(ckpt).items())


def test_evaluation_can_take_the_context_apart(toy, tmp_path, capsys):
    """evaluate.py on a MetaVLA run: --mar off, --context shuffled and --context redraw (a draw the run never
    made, from its own context split) each run; redraw gives new pairs of the same tasks' frames. An SFT
    checkpoint has no context to take apart."""
    ckpt = run(toy, tmp_path / "meta", "--max-steps", "2")
    model = mv.MetaVLA.from_pretrained(ckpt)
    trained = model.context
    run_data.fresh_context(model, tmp_path / "meta", None, seed=7)
    assert model.context[0].shape == trained[0].shape and not torch.equal(model.context[0], trained[0])
    assert model.context[2].sum() == trained[2].sum()  # the same tasks, so the same action widths
    for flags in (["--mar", "off"], ["--context", "shuffled"], ["--context", "redraw"]):
        code = evaluate.main(["--checkpoint", str(ckpt), "--suite", "toy_goal", "--trials", "1", "--tasks", "0,1",
                              "--results", str(tmp_path / f"{flags[1]}.jsonl"), *flags])
        assert code == 0, capsys.readouterr().err
    sft = run(toy, tmp_path / "sft", "--recipe", "sft", "--max-steps", "1")
    capsys.readouterr()
    assert evaluate.main(["--checkpoint", str(sft), "--suite", "toy_goal", "--trials", "1", "--mar", "off",
                          "--results", str(tmp_path / "sft.jsonl")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--mar off" in err[0] and "has no MAR" in err[0]
