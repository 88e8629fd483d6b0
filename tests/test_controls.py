"""toy_controls.py and controls.py: the worlds where only the context tells the right action, their banks and
environments, and a reduced table of each world end to end."""
import json

import numpy as np
import pytest
import torch

import data
import evaluate
import toy_controls
import toy_world
import train

FAST = ["--batch-size", "4", "--b-C", "4", "--log-every", "1", "--context-fraction", "0.5", "--vision-steps", "2",
        "--vision-batch-size", "4"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    data.make_toy_demos(root, n_per_task=2, progress=False)
    return root


def world_run(world, toy, K=3, recipe="metavla"):
    cfg = train.TrainConfig(recipe=recipe, world=world, data=str(toy), K=K, b_C=8, batch_size=16,
                            context_fraction=0.5, seed=3)
    suites, aux = train.load_suites(cfg, tiny=False)
    return cfg, suites, *train.make_banks(cfg, suites, aux, 0, 1)


@pytest.fixture
def one_thread():  # small matmuls: threads spend more on keeping in step than they save
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_mar_reads_a_hidden_sign_from_its_context(one_thread):
    """MAR fused as MetaVLA fuses it, p = base(x_T) + W_m m with W_m zero-initialised, fitted for 300 Adam steps on
    sets whose sign only the context pairs show, each step 8 sets with their own signs (controls.mar_alone). Matched
    with its own context it predicts y; given the same context with its actions moved to other pairs (as evaluate.py
    --context shuffled does), or the other sign's, it cannot."""
    import controls

    r = controls.mar_alone(sets=8, K=1, lr=1e-3, steps=300, x_dim=8, hidden=32, Nc=32, Nt=16)
    assert r["matched"] < 0.25 and r["shuffled"] > 0.75 and r["mismatched"] > 2, r  # 1: the sign not read


def test_facts_parse_name_and_mismatch():
    assert toy_controls.parse_fact("hidden-goal", "1,2,3,0") == (1, 2, 3, 0)
    assert toy_controls.fact_name("hidden-goal", (1, 2, 3, 0)) == "1,2,3,0"
    for world in ("hidden-embodiment", "hidden-goal"):
        for fact in toy_controls.eval_facts(world):
            other = toy_controls.other_fact(world, fact)
            assert other != fact and toy_controls.parse_fact(world, other) is not None
    assert toy_controls.other_fact("hidden-embodiment", "flip-xy") in toy_controls.TRAIN_TRANSFORMS
    # every object meets each of its destinations equally often over the evaluation facts
    for k, o in enumerate(toy_controls.GOAL_OBJECTS):
        picks = [toy_controls.parse_fact("hidden-goal", f)[k] for f in toy_controls.GOAL_EVAL_FACTS]
        assert sorted(set(picks)) == list(range(len(toy_controls.GOAL_CHOICES[o])))
        assert len({picks.count(g) for g in set(picks)}) == 1
    for bad, world in (("flip-z", "hidden-embodiment"), ("0,9,0,0", "hidden-goal"), ("0,1", "hidden-goal")):
        with pytest.raises(toy_controls.ControlError, match="--fact"):
            toy_controls.parse_fact(world, bad)


def test_windows_draw_training_transforms_only_and_the_flips_are_involutions():
    drawn = {toy_controls.window_fact("hidden-embodiment", 7, w) for w in range(200)}
    assert drawn == set(toy_controls.TRAIN_TRANSFORMS) and toy_controls.HELD_OUT not in drawn
    a = np.random.default_rng(0).uniform(-1, 1, (5, 7))
    for name in toy_controls.TRANSFORMS:
        np.testing.assert_array_equal(toy_controls.transform(toy_controls.transform(a, name), name), a)
        np.testing.assert_array_equal(toy_controls.transform(a, name)[:, 2:], a[:, 2:])  # dz .. gripper untouched
    np.testing.assert_array_equal(toy_controls.transform(a, "flip-x")[:, :2], a[:, :2] * [-1, 1])


def test_hidden_embodiment_banks_flip_targets_and_context_alike_per_window(toy):
    cfg, suites, targets, bank = world_run("hidden-embodiment", toy)
    for ds in suites.values():  # q01 = -q99 on dx, dy: normalising commutes with a flip
        q01, q99 = (np.array(ds.statistics()["action"][k][:2]) for k in ("q01", "q99"))
        np.testing.assert_allclose(q01, -q99, atol=1e-6)
    plain = data.TargetBank([data.split_demos(suites["toy_goal"], 0.5, cfg.seed)[0]], 16, cfg.seed)
    for step in range(9):  # three windows of K = 3
        if bank.due(step):
            pairs, window = bank.draw(), step // cfg.K
        fact = toy_controls.window_fact("hidden-embodiment", cfg.seed, window)
        batch, reference = targets.next_batch(), plain.next_batch()
        np.testing.assert_allclose(batch.actions, toy_controls.transform(reference.actions, fact), atol=1e-6)
    reference_pairs = data.ContextBank(bank.datasets, bank.b_C, bank.K, bank.seed)
    reference_pairs.draws = bank.draws - 1
    np.testing.assert_allclose(pairs.actions, toy_controls.transform(reference_pairs.draw().actions, fact), atol=1e-6)


def test_hidden_goal_banks_take_each_objects_current_task(toy):
    cfg, suites, targets, bank = world_run("hidden-goal", toy)
    names = [t.name for t in toy_world.SUITES["toy_goal"]]
    for window in range(3):
        fact = toy_controls.window_fact("hidden-goal", cfg.seed, window)
        current = {names[toy_controls.goal_task(fact, k)] for k in range(len(toy_controls.GOAL_OBJECTS))}
        pairs = bank.draw()
        goal_pairs = [t for d, t in zip(pairs.datasets, pairs.tasks) if d == "toy_goal"]
        assert sorted(goal_pairs) == sorted([t for t in current for _ in range(8 // 4)])  # b_C 8, evenly per object
        assert {d for d in pairs.datasets} == set(toy_world.TOY_SUITES)  # the other suites' pairs as in the tiny run
        for _ in range(cfg.K):
            batch = targets.next_batch()
            assert set(batch.tasks) <= current
            assert all(i.endswith("where the demonstrations put it") for i in batch.instructions)
    assert all("where the demonstrations" in i for i in pairs.instructions[:8])
    with pytest.raises(data.DataError, match="--b-C 6.*multiple of 4"):
        toy_controls.WorldContextBank("hidden-goal", bank.datasets, 6, 3, 0)


@pytest.mark.parametrize("world, fact", [("hidden-embodiment", "flip-x"), ("hidden-embodiment", "flip-xy"),
                                         ("hidden-goal", "1,2,3,0")])
def test_the_expert_told_the_fact_solves_the_world(world, fact, tmp_path):
    summary = evaluate.evaluate(["--policy", "expert", "--suite", "toy_goal", "--world", world, "--fact", fact,
                                 "--trials", "2", "--results", str(tmp_path / "r.jsonl")])
    assert summary["success_rate"] == 1.0
    if world == "hidden-goal":
        record = json.loads((tmp_path / "r.jsonl").read_text().splitlines()[0])
        assert record["world"] == f"{world}:{fact}" and "where the demonstrations" in record["instruction"]


def test_a_transformed_environment_moves_the_arm_the_other_way():
    env = toy_controls.WorldBenchmark("hidden-embodiment", "flip-x").make_env(0)
    plain = toy_world.toy_benchmark("toy_goal").make_env(0)
    state = toy_world.toy_benchmark("toy_goal").get_task_init_states(0)[0]
    env.set_init_state(state)
    plain.set_init_state(state)
    action = np.array([1.0, 1.0, 0, 0, 0, 0, -1.0])
    env.step(action)
    plain.step(action)
    start = toy_world.ToyWorld(env.task)
    start.set_state(state)
    np.testing.assert_allclose(env.world.arm[0] - start.arm[0], (plain.world.arm[0] - start.arm[0]) * [-1, 1])


@pytest.mark.parametrize("argv, pattern", [
    (["--world", "hidden-goal", "--suite", "toy_goal"], "--world hidden-goal: give --fact"),
    (["--world", "hidden-goal", "--suite", "toy_object", "--fact", "0,0,0,0"], "give --suite toy_goal"),
    (["--suite", "toy_goal", "--fact", "flip-x"], "--fact and --memory-fact name a fact of a --world"),
    (["--world", "hidden-embodiment", "--suite", "toy_goal", "--fact", "flip-z"], "--fact 'flip-z'"),
    (["--world", "elsewhere", "--suite", "toy_goal", "--fact", "x"], "--world 'elsewhere'"),
])
def test_evaluate_refuses_bad_world_flags(argv, pattern):
    with pytest.raises(evaluate.EvalError, match=pattern):
        evaluate.evaluate(["--policy", "expert", *argv])


def test_train_refuses_a_world_with_each_or_aux():
    with pytest.raises(train.TrainError, match="--world hidden-goal varies the toy world's toy_goal alone"):
        train.parse_args(["--tiny", "--world", "hidden-goal", "--each", "toy_goal"])
    with pytest.raises(train.TrainError, match="--world"):
        train.parse_args(["--tiny", "--world", "nowhere"])


@pytest.mark.parametrize("world", ["hidden-embodiment", "hidden-goal"])
def test_a_reduced_table_of_each_world_runs_end_to_end(world, toy, tmp_path, capsys):
    import controls

    out = tmp_path / world
    argv = ["--world", world, "--seeds", "7", "--rows", "sft,metavla-stochastic", "--out", str(out), "--trials", "1",
            "--facts", "2", "--data", str(toy), "--max-steps", "2", "--K", "1", *FAST]
    assert controls.main(argv) == 0
    lines = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [(r["row"], r["seed"], r["steps"]) for r in lines] == [("sft", 7, 2), ("metavla-stochastic", 7, 2)]
    sft, meta = lines
    held = {"held-out"} if world == "hidden-embodiment" else set()
    assert set(sft["evaluations"]) == {"matched"} | held
    assert set(meta["evaluations"]) == {"matched", "mismatched", "shuffled", "mar-off"} | held
    facts = toy_controls.eval_facts(world)[:2]
    for line in lines:
        assert list(line["evaluations"]["matched"]["per_fact"]) == facts
        assert all(0 <= r["success_rate"] <= 1 for r in line["evaluations"].values())
    if world == "hidden-goal":
        assert 0 <= meta["attention"]["same_task"] <= 1 and meta["attention"]["even"] == pytest.approx(1 / 16)
    else:
        assert 0 <= meta["probe"]["probe_accuracy"] <= 1 and meta["probe"]["kl_last"] >= 0
        per = meta["probe"]["per_transform"]
        assert list(per) == list(toy_controls.TRAIN_TRANSFORMS)
        assert sum(per.values()) / len(per) == pytest.approx(meta["probe"]["probe_accuracy"])
        assert len(meta["probe"]["centre_distances"]) == 3
    table = (out / "controls.md").read_text()
    assert "| SFT |" in table and "| MetaVLA-stochastic |" in table and (out / "controls.png").stat().st_size > 0
    capsys.readouterr()
    assert controls.main(argv) == 0  # resumed: nothing to train or evaluate again
    assert "controls:" not in capsys.readouterr().err
    # the lines hold the train.py flags their runs were given, and another call into OUT gives the same
    assert all(r["train_flags"] == argv[argv.index("--data"):] for r in lines)
    assert controls.main([*argv, "--cpu-bf16"]) == 2
    assert capsys.readouterr().err.strip().endswith("--cpu-bf16; give the same flags, or another --out")
    assert controls.main([*argv, "--trials", "2"]) == 2
    assert capsys.readouterr().err.strip().endswith("evaluated with --trials 1, this call gives --trials 2; give the "
                                                    "same, or another --out")


def test_rows_side_by_side_wait_for_their_seeds_tower_and_write_one_table(toy, tmp_path, capsys, monkeypatch):
    import controls

    monkeypatch.setattr(evaluate, "cpu_cores", lambda: 2)  # one thread a row, on any machine
    out = tmp_path / "jobs"
    argv = ["--world", "hidden-embodiment", "--seeds", "7,8", "--rows", "sft,metavla", "--out", str(out), "--trials",
            "1", "--facts", "1", "--jobs", "2", "--data", str(toy), "--max-steps", "2", "--K", "1", *FAST]
    assert controls.main(argv) == 0
    lines = {(r["row"], r["seed"]): r for r in map(json.loads, (out / "results.jsonl").read_text().splitlines())}
    assert set(lines) == {(row, seed) for row in ("sft", "metavla") for seed in (7, 8)}
    for seed in (7, 8):  # each seed's MetaVLA row read the tower its SFT row trained, not the other seed's
        assert lines[("metavla", seed)]["vision_from"] == str(out / f"seed{seed}" / "sft" / train.VISION_TOWER)
        assert set(lines[("metavla", seed)]["evaluations"]) == {"matched", "mismatched", "shuffled", "mar-off",
                                                                "held-out"}
        assert "trained 2 steps" in (out / f"seed{seed}" / "sft.log").read_text()
    table = (out / "controls.md").read_text()
    assert "| SFT |" in table and "| MetaVLA, read once |" in table
    err = capsys.readouterr().err
    assert err.count(": started, 1 thread(s)") == 4
    assert controls.main(argv) == 0  # resumed: every row has its line, nothing is started again
    assert "started" not in capsys.readouterr().err


def test_a_row_that_fails_side_by_side_names_itself_and_its_log(toy, tmp_path, capsys, monkeypatch):
    import controls

    monkeypatch.setattr(evaluate, "cpu_cores", lambda: 2)
    out = tmp_path / "jobs"
    (out / "seed7").mkdir(parents=True)
    (out / "seed7" / "sft").write_text("not a run directory")  # train.py refuses it as --out
    argv = ["--world", "hidden-goal", "--seeds", "7", "--rows", "sft,metavla", "--out", str(out), "--jobs", "2",
            "--data", str(toy), "--max-steps", "2", *FAST]
    assert controls.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("controls.py: error: row sft, seed 7 failed (exit 2)") and "sft.log" in err
    assert not (out / "results.jsonl").exists()


def test_more_rows_side_by_side_than_cores_is_refused(tmp_path, capsys):
    import controls

    cores = evaluate.cpu_cores()
    assert controls.main(["--world", "hidden-goal", "--jobs", str(cores + 1), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"controls.py: error: --jobs {cores + 1}: more rows side by side than the {cores} CPU cores this "
                   f"process may use; give at most --jobs {cores}")
    assert not (tmp_path / "t").exists()
