"""table1.py: a reduced table (one seed, two rows, two steps) end to end, its resumption, its bad flags."""
import json
import subprocess

import pytest

import data
import table1
import train

FAST = ["--batch-size", "4", "--K", "2", "--b-C", "2", "--eval-trials", "1", "--log-every", "1",
        "--context-fraction", "0.5", "--vision-steps", "2", "--vision-batch-size", "4", "--max-steps", "2"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    data.make_toy_demos(root, n_per_task=2, progress=False)
    return root


def test_a_reduced_table_runs_end_to_end_and_is_not_run_twice(toy, tmp_path, capsys, monkeypatch):
    out = tmp_path / "table"
    argv = ["--seeds", "7", "--rows", "sft,metavla", "--out", str(out), "--data", str(toy), "--curve-points", "2",
            "--curve-trials", "1", *FAST]
    assert table1.main(argv) == 0
    lines = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [(r["row"], r["recipe"], r["seed"], r["steps"]) for r in lines] == [("sft", "sft", 7, 2),
                                                                               ("metavla", "metavla", 7, 2)]
    sft, meta = lines
    # the second row of the seed read the first row's stage-0 tower
    assert sft["vision_from"] is None and meta["vision_from"] == str(out / "seed7" / "sft" / train.VISION_TOWER)
    for r in lines:
        assert set(r["per_suite"]) == set(table1.SUITES) and 0 <= r["success_rate"] <= 1
    assert "ablations" not in sft and set(meta["ablations"]) == set(table1.ABLATIONS)
    table = (out / "table1.md").read_text()
    assert "| SFT-4LIBERO (76.2) |" in table and "evaluated with --mar off" in table
    assert "evaluated with --context shuffled" in table and (out / "table1.png").stat().st_size > 0
    for r in lines:  # success against steps: --curve-points 2 of 2 steps
        assert [p["step"] for p in r["curve"]] == [1, 2] and all(p["trials"] == 1 for p in r["curve"])
    assert "| row | step 1 | step 2 |" in table and (out / "steps.png").stat().st_size > 0
    # MAR's attention over the context pairs, at step 0 and trained, by group: shares of one whole
    (attention,) = [json.loads(line) for line in (out / "attention.jsonl").read_text().splitlines()]
    assert (attention["row"], attention["seed"]) == ("metavla", 7) and attention["frames"] == 8 * 4  # 8 batches of 4
    for stage in ("uniform", "step 0", "trained"):
        assert set(attention[stage]) == set(table1.GROUPS)
        assert sum(attention[stage].values()) == pytest.approx(1.0, abs=1e-3)
    assert attention["uniform"]["auxiliary"] == 0  # no auxiliary tasks in this row
    assert {f["suite"] for f in attention["picture"]} == set(table1.SUITES)
    assert "| metavla | trained |" in table and (out / "attention.png").stat().st_size > 0
    # each line, and OUT/table_flags.json, hold the train.py flags the runs were given
    train_flags = ["--data", str(toy), *FAST]
    assert all(r["train_flags"] == train_flags for r in lines)
    assert json.loads((out / table1.TABLE_FLAGS).read_text()) == {
        "train_flags": train_flags, "evaluation": {"--curve-points": 2, "--curve-trials": 1}}
    capsys.readouterr()

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run ran again")
    monkeypatch.setattr(subprocess, "run", no_training)
    assert table1.main(argv) == 0  # every run is in results.jsonl: only the table is written again
    assert (out / "results.jsonl").read_text().count("\n") == 2
    # other train.py flags, or other curve evaluations, into the same --out: refused before anything runs
    before = (out / "results.jsonl").read_text()
    assert table1.main([*argv[:-1], "3"]) == 2  # --max-steps 3
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"table1.py: error: {out / table1.TABLE_FLAGS}: the runs in {out} were given")
    assert err.endswith("--max-steps 3; give the same flags, or another --out")
    assert table1.main([*argv, "--curve-trials", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith(f"the table in {out} was evaluated with --curve-trials 1, this call gives --curve-trials 3; "
                        "give the same, or another --out")
    assert (out / "results.jsonl").read_text() == before
    # an ablation a line lacks (cut off, or added since) is evaluated on the next call, without training
    meta["ablations"].pop("context-redraw")
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in (sft, meta)))
    assert table1.main(argv) == 0
    again = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert set(again[1]["ablations"]) == set(table1.ABLATIONS) and again[0] == sft
    assert "evaluated with --context redraw" in (out / "table1.md").read_text()
    # a line of a curve row without its curve (trained before the curve was measured): trained again beside it,
    # with the curve; training is deterministic, so it ends with the line's weights
    monkeypatch.undo()
    sft.pop("curve")
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in (sft, again[1])))
    assert table1.main(argv) == 0
    last = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [p["step"] for p in last[0]["curve"]] == [1, 2] and last[0]["curve_run_same_weights"] is True
    # a row added to the table later reads the stage-0 tower the seed's first row trained
    later = list(argv)
    later[later.index("--rows") + 1] = "metavla-stochastic"
    assert table1.main(later) == 0
    added = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()][-1]
    tower = str(out / "seed7" / "sft" / train.VISION_TOWER)
    assert (added["row"], added["vision_from"]) == ("metavla-stochastic", tower)


def test_an_interrupted_run_resumes_and_one_killed_before_its_first_save_starts_over(tmp_path, monkeypatch):
    seen = []

    def fake_run(cmd, **kwargs):
        seen.append(cmd[2:])
        return subprocess.CompletedProcess(cmd, 0, stdout=json.dumps({"recipe": "sft"}) + "\n")
    monkeypatch.setattr(subprocess, "run", fake_run)
    saved, unsaved, new = tmp_path / "saved", tmp_path / "unsaved", tmp_path / "new"
    (saved / "checkpoint").mkdir(parents=True)
    (saved / "checkpoint" / "train_state.pt").write_bytes(b"")
    unsaved.mkdir()
    for out in (saved, unsaved, new):
        table1.train_run(["--tiny", "--out", str(out)], out)
    assert seen == [["--resume", str(saved), "--json"], ["--tiny", "--out", str(unsaved), "--overwrite", "--json"],
                    ["--tiny", "--out", str(new), "--json"]]


def test_a_table_takes_one_set_of_flags_in_any_order_or_spelling(tmp_path):
    evaluation = {"--trials": 5}
    table1.check_flags_of_out(tmp_path, ["--lr", "1e-3"], {"--trials": 2})  # no runs yet: anything goes
    table1.write_flags_of_out(tmp_path, ["--max-steps", "300", "--b-C", "8"], evaluation)
    table1.check_flags_of_out(tmp_path, ["--max-steps", "300", "--b-C", "8"], evaluation)
    table1.check_flags_of_out(tmp_path, ["--b-C=8", "--max-steps", "300"], evaluation)  # the same settings
    with pytest.raises(table1.TableError, match=r"given the train.py flags --max-steps 300 --b-C 8, this call "
                                                r"gives --max-steps 300; give the same"):
        table1.check_flags_of_out(tmp_path, ["--max-steps", "300"], evaluation)
    with pytest.raises(table1.TableError, match="this call gives none"):
        table1.check_flags_of_out(tmp_path, [], evaluation)
    with pytest.raises(table1.TableError, match="evaluated with --trials 5, this call gives --trials 2"):
        table1.check_flags_of_out(tmp_path, ["--max-steps", "300", "--b-C", "8"], {"--trials": 2})
    table1.write_flags_of_out(tmp_path, ["--no-such-flag"], evaluation)  # a flag train.py no longer takes
    with pytest.raises(table1.TableError, match="given the train.py flags --no-such-flag, this call gives none"):
        table1.check_flags_of_out(tmp_path, [], evaluation)
    for broken in ('{"train_flags": "--lr 1e-3", "evaluation": {}}', '{"train_flags": []}', '[]'):
        (tmp_path / table1.TABLE_FLAGS).write_text(broken)
        with pytest.raises(table1.TableError, match=r"table_flags.json: expected \{"):
            table1.check_flags_of_out(tmp_path, [], evaluation)
    (tmp_path / table1.TABLE_FLAGS).write_text('{"train_flags": [')
    with pytest.raises(table1.TableError, match="table_flags.json: not valid JSON"):
        table1.check_flags_of_out(tmp_path, [], evaluation)


@pytest.mark.parametrize("flags,message", [
    (["--rows", "sft,best"], "--rows: unknown row 'best'"),
    (["--seeds", "7,x"], "--seeds 7,x: expected comma-separated integers"),
    (["--recipe", "sft"], "--recipe: the table sets it for each run"),
    (["--lr", "-1"], "row sft: --lr must be a positive number"),
    (["--max-stepz", "3"], "train.py refuses the flags --max-stepz 3"),
])
def test_bad_flags_are_one_line_before_any_run(flags, message, tmp_path, capsys):
    assert table1.main(["--out", str(tmp_path / "t"), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and err[-1].startswith("table1.py: error:") and not (tmp_path / "t").exists()
