"""Bad input to train.py: each case is refused in one line that names the flag (or file) and what it expected,
with exit code 2, before anything trains. `train.main` runs in-process; none of these builds a model."""
import json
import os

import h5py
import numpy as np
import pytest
import torch

import data
import evaluate
import loading
import toy_world
import train

MISSING_DATA = "/nonexistent/libero"  # a flag refused before the data loads never reaches this directory


@pytest.fixture(autouse=True)
def nothing_is_built(monkeypatch):
    """Every refusal here comes before a model exists (and so before any training step)."""
    def build_model(*args, **kwargs):
        raise AssertionError("a model was built: the input should have been refused before")
    monkeypatch.setattr(train, "build_model", build_model)


def refused(capsys, argv) -> str:
    """train.main(argv) exits 2 with one line on stderr; -> that line."""
    code = train.main(argv)
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("train.py: error: "), lines
    return lines[0]


def write_suite(root, name: str, size: int):
    """A one-demo suite directory whose frames are size x size, marked as the toy world's (whose frames are
    read at their stored size; LIBERO's are resized to the towers' input as they load)."""
    (root / name).mkdir(parents=True)
    with h5py.File(root / name / f"{name}_task_demo.hdf5", "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_name": data.TOY_ENV_NAME})
        f["data/demo_0/actions"] = np.zeros((3, 7), np.float32)
        f["data/demo_0/obs/agentview_rgb"] = np.zeros((3, size, size, 3), np.uint8)
    return root / name


@pytest.mark.parametrize("flags,message", [
    (["--lr", "-1"], "--lr must be a positive number, got -1.0"),
    (["--lr", "nan"], "--lr must be a positive number, got nan"),
    (["--max-steps", "0"], "--max-steps must be at least 1, got 0"),
    (["--max-steps", "-3"], "--max-steps must be at least 1, got -3"),
    (["--eval-trials", "51"], f"--eval-trials must be 0 (none) to {toy_world.N_INIT_STATES}"),
    (["--log-every", "0"], "--log-every must be at least 1"),
    (["--device", "gpu0"], "--device gpu0: expected cpu, cuda or cuda:N"),
    (["--threads", "-2"], "--threads must be 0 (torch's choice) or more, got -2"),
    (["--K", "0"], "--K must be at least 1, got 0"),
    (["--b-C", "0"], "--b-C must be at least 1, got 0"),
    (["--batch-size", "0"], "--batch-size must be at least 1, got 0"),
    (["--vision-batch-size", "-1"], "--vision-batch-size must be at least 1, got -1"),
    (["--aux", "nonsense"], "--aux must be one of none, 1single+1bimanual, 3single, 5single+1bimanual, got 'nonsense'"),
])
def test_bad_flags_are_refused_before_the_data_loads(capsys, tmp_path, flags, message):
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(tmp_path / "run"), *flags])
    assert message in line and MISSING_DATA not in line


def test_the_eval_trials_limit_is_the_toy_tasks_initial_states(capsys, tmp_path):
    """50 trials pass the check (the data is refused next); 51 do not. The closing evaluation runs the toy
    suites, and each toy task has that many initial states, the most trials evaluate.py takes."""
    assert len(toy_world.toy_benchmark("toy_goal").get_task_init_states(0)) == toy_world.N_INIT_STATES
    argv = ["--tiny", "--data", MISSING_DATA, "--out", str(tmp_path / "run")]
    line = refused(capsys, argv + ["--eval-trials", str(toy_world.N_INIT_STATES)])
    assert f"--data {MISSING_DATA}: no such directory" in line
    assert "--eval-trials" in refused(capsys, argv + ["--eval-trials", str(toy_world.N_INIT_STATES + 1)])


def test_cuda_is_refused_where_torch_finds_none(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for device in ("cuda", "cuda:1"):
        line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(tmp_path / "run"), "--device", device])
        assert f"--device {device}: torch finds no CUDA device" in line and "use cpu" in line


def make_run(out):
    """A finished run's files, as far as the refusals look."""
    (out / "checkpoint").mkdir(parents=True)
    (out / "checkpoint" / "train_state.pt").write_bytes(b"a good checkpoint")
    (out / "metrics.jsonl").write_text('{"step": 1}\n')
    return out


def test_a_finished_run_is_never_replaced_without_overwrite(capsys, tmp_path):
    """A second run into the same --out is refused, naming --resume and --overwrite; a refused run with
    --overwrite (here --max-steps 0) leaves the old files as they were."""
    out = make_run(tmp_path / "run")
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(out)])
    assert f"--out {out}: not empty" in line and f"--resume {out}" in line and "--overwrite" in line
    line = refused(capsys, ["--tiny", "--out", str(out), "--overwrite", "--max-steps", "0"])
    assert "--max-steps must be at least 1" in line
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(out), "--overwrite"])
    assert f"--data {MISSING_DATA}" in line
    assert (out / "checkpoint" / "train_state.pt").read_bytes() == b"a good checkpoint"
    assert (out / "metrics.jsonl").read_text() == '{"step": 1}\n'


def test_a_run_killed_in_its_first_save_is_offered_overwrite_not_resume(capsys, tmp_path):
    """Killed while writing its first checkpoint, a run leaves its metrics and a .checkpoint.tmp-*, but no
    train_state.pt: --resume would fail, so the refusal names --overwrite alone, which then goes on."""
    out = tmp_path / "run"
    (out / ".checkpoint.tmp-x1y2").mkdir(parents=True)
    (out / "metrics.jsonl").write_text('{"step": 1}\n')
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(out)])
    assert f"--out {out}: not empty" in line and "without a checkpoint/train_state.pt to resume from" in line
    assert "--overwrite" in line and "--resume" not in line
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(out), "--overwrite"])
    assert f"--data {MISSING_DATA}" in line


def test_a_directory_a_live_run_holds_is_refused_naming_its_pid(capsys, tmp_path):
    """A live run's lock (here this process's, on a file of its own) refuses --out and --resume alike, naming the
    PID; the lock file a killed run leaves, no longer locked, neither blocks a run nor makes --out "not empty"."""
    out = make_run(tmp_path / "run")
    with train.RunLock() as held:
        held.claim(out, "--out")
        line = refused(capsys, ["--resume", str(out)])
        assert line.endswith(f"--resume {out}: in use by another train.py run (PID {os.getpid()}); wait for it to end")
        fresh = tmp_path / "fresh"
        held.release()
        held.claim(fresh, "--out")
        line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(fresh)])
        assert f"--out {fresh}: in use by another train.py run (PID {os.getpid()}); wait for it to end, or pass " \
               "another --out" in line
    assert not fresh.exists()  # released: the lock file and the directory the claim made are gone
    fresh.mkdir()
    (fresh / train.LOCK).write_text("12345\n")  # left by a run that was killed
    assert f"--data {MISSING_DATA}: no such directory" in refused(capsys, ["--tiny", "--data", MISSING_DATA,
                                                                         "--out", str(fresh)])
    assert sorted(p.name for p in fresh.iterdir()) == []  # the refused run removed the file it had taken over


def test_a_refused_run_leaves_no_directory_behind(capsys, tmp_path):
    out = tmp_path / "new" / "run"
    assert f"--data {MISSING_DATA}" in refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(out)])
    assert not (tmp_path / "new").exists()


def test_a_run_directory_given_for_a_checkpoint_names_its_checkpoint(capsys, tmp_path):
    run = make_run(tmp_path / "run")
    (run / "checkpoint" / "config.json").write_text("{}")
    line = refused(capsys, ["--tiny", "--init", str(run), "--data", MISSING_DATA, "--out", str(tmp_path / "out")])
    assert line.endswith(f"--init {run}: {run / 'config.json'}: missing (expected a checkpoint directory); this looks "
                         f"like a run directory; its weights are in {run / 'checkpoint'}")
    line = refused(capsys, ["--tiny", "--init", str(tmp_path), "--data", MISSING_DATA, "--out", str(tmp_path / "out")])
    assert line.endswith("missing (expected a checkpoint directory)")  # not a run directory: no hint


def test_vision_from_a_directory_without_the_tower(capsys, tmp_path):
    run = make_run(tmp_path / "run")
    line = refused(capsys, ["--tiny", "--vision-from", str(run), "--data", MISSING_DATA, "--out", str(tmp_path / "o")])
    assert f"--vision-from {run}: a directory without {train.VISION_TOWER}" in line


def test_a_json_error_names_the_place_once(tmp_path):
    (tmp_path / "config.json").write_text('{\n  "llm": "unterminated\n}\n')
    with pytest.raises(loading.CheckpointError) as e:
        loading.read_json(tmp_path / "config.json")
    where = "at line 2, column 23"
    assert str(e.value) == f"{tmp_path / 'config.json'}: not valid JSON (Invalid control character {where})"
    (tmp_path / "config.json").write_text('{"llm": "unterminated')
    with pytest.raises(loading.CheckpointError, match=r"\(Unterminated string starting at line 1, column 9\)$"):
        loading.read_json(tmp_path / "config.json")


def test_tiny_without_out_writes_runs_tiny_and_refuses_a_second_run(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    make_run(tmp_path / "runs" / "tiny")
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA])
    assert "--out runs/tiny: not empty" in line
    assert "--resume runs/tiny" in line and "--overwrite" in line and "another --out" in line


def test_out_resume_and_overwrite_conflicts(capsys, tmp_path):
    out = make_run(tmp_path / "run")
    assert f"--resume {out} and --overwrite: give one" in refused(capsys, ["--resume", str(out), "--overwrite"])
    line = refused(capsys, ["--resume", str(out), "--out", str(tmp_path / "other")])
    assert f"--resume {out} and --out {tmp_path / 'other'}" in line and "drop --out" in line
    (tmp_path / "file").write_text("x")
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(tmp_path / "file")])
    assert f"--out {tmp_path / 'file'}: is a file, expected a directory" in line


def test_a_mistyped_init_is_a_missing_directory_not_a_download(capsys, tmp_path, monkeypatch):
    """`--init runs/tny` looks like a hub id (org/name): it is "no such directory", with the hf: prefix named,
    and nothing is downloaded. Only hf:org/name downloads."""
    import huggingface_hub

    def no_download(*args, **kwargs):
        raise AssertionError("snapshot_download called")
    monkeypatch.setattr(huggingface_hub, "snapshot_download", no_download)
    monkeypatch.chdir(tmp_path)
    line = refused(capsys, ["--tiny", "--init", "runs/tny", "--out", "out"])
    assert "runs/tny: no such directory" in line and "hf:runs/tny" in line
    line = refused(capsys, ["--tiny", "--init", "nowhere", "--out", "out"])
    assert line.endswith("nowhere: no such directory")  # not org/name: no hint
    with pytest.raises(loading.CheckpointError, match=r"^a/b: no such directory \(a hub model is written hf:a/b\)$"):
        loading.resolve_path("a/b")
    (tmp_path / "snapshot").mkdir()
    asked = []
    monkeypatch.setattr(huggingface_hub, "snapshot_download",
                        lambda repo: asked.append(repo) or str(tmp_path / "snapshot"))
    assert loading.resolve_path("hf:openvla/openvla-7b") == tmp_path / "snapshot" and asked == ["openvla/openvla-7b"]
    with pytest.raises(loading.CheckpointError, match="expected hf:org/name"):
        loading.resolve_path("hf:openvla")


def test_suites_with_other_frame_sizes_are_refused_at_load_time(capsys, tmp_path):
    root = tmp_path / "libero"
    write_suite(root, "libero_goal", 64)
    write_suite(root, "libero_wide", 32)
    line = refused(capsys, ["--tiny", "--data", str(root), "--out", str(tmp_path / "run")])
    assert f"--data {root}: suite libero_goal has 64x64 frames, suite libero_wide has 32x32" in line
    aux = write_suite(tmp_path / "aux", "side", 48)
    (tmp_path / "libero" / "libero_wide" / "libero_wide_task_demo.hdf5").unlink()
    (tmp_path / "libero" / "libero_wide").rmdir()
    line = refused(capsys, ["--tiny", "--data", str(root), "--aux-data", str(aux), "--out", str(tmp_path / "run")])
    assert "suite libero_goal has 64x64 frames, --aux-data task side_task has 48x48" in line


def test_a_value_or_runtime_error_of_the_input_checks_is_one_line(capsys, tmp_path, monkeypatch):
    """The checks before training turn a ValueError or RuntimeError (torch's, MAR's) into one line."""
    root = tmp_path / "libero"
    write_suite(root, "libero_goal", 64)
    for error in (RuntimeError("make_banks: something torch refused\nits second line"), ValueError("a bad value")):
        def make_banks(*args, error=error):
            raise error
        monkeypatch.setattr(train, "make_banks", make_banks)
        line = refused(capsys, ["--tiny", "--data", str(root), "--out", str(tmp_path / "run")])
        assert line == f"train.py: error: {str(error).splitlines()[0]}"


def test_the_closing_evaluations_error_is_one_line(capsys, monkeypatch):
    def train_then_evaluate(argv):
        raise evaluate.EvalError("--trials: toy_goal has 50 initial states per task, got 51")
    monkeypatch.setattr(train, "train", train_then_evaluate)
    assert refused(capsys, []) == "train.py: error: --trials: toy_goal has 50 initial states per task, got 51"
