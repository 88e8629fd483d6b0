"""Bad input to train.py: each case is refused in one line that names the flag (or file) and what it expected,
with exit code 2, before anything trains. `train.main` runs in-process; none of these builds a model."""
import json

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
])
def test_bad_flags_are_refused_before_the_data_loads(capsys, tmp_path, flags, message):
    line = refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(tmp_path / "run"), *flags])
    assert message in line and MISSING_DATA not in line


def test_the_eval_trials_limit_is_the_toy_tasks_initial_states(capsys, tmp_path):
    """50 trials pass the check (the data is refused next); 51 do not. The closing evaluation runs the toy
    suites, and each toy task has that many initial states, the most trials evaluate.py takes."""
    assert len(toy_world.toy_benchmark("toy_goal").get_task_init_states(0)) == toy_world.N_INIT_STATES
    argv = ["--tiny", "--data", MISSING_DATA, "--out", str(tmp_path / "run")]
    assert f"--data {MISSING_DATA}: no such directory" in refused(capsys, argv + ["--eval-trials", str(toy_world.N_INIT_STATES)])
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
    assert "--max-steps must be at least 1" in refused(capsys, ["--tiny", "--out", str(out), "--overwrite", "--max-steps", "0"])
    assert f"--data {MISSING_DATA}" in refused(capsys, ["--tiny", "--data", MISSING_DATA, "--out", str(out), "--overwrite"])
    assert (out / "checkpoint" / "train_state.pt").read_bytes() == b"a good checkpoint"
    assert (out / "metrics.jsonl").read_text() == '{"step": 1}\n'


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
    monkeypatch.setattr(huggingface_hub, "snapshot_download", lambda repo: asked.append(repo) or str(tmp_path / "snapshot"))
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
