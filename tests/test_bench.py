"""Tests for bench.py: the JSON it prints, the timing helper's direction, the target check, bad flags.

Speed is *not* asserted here (it depends on the hardware and on what else runs): the structure of what
bench.py reports is, and the ratio arithmetic on a made-up clock. The cheap sections run once in a
subprocess with --quick.
"""
import json
import math
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bench  # noqa: E402

CHEAP = ("speedup_vs_transformers", "kv_cache_speedup", "mar_overhead", "load_peak_rss_ratio")
ROW_KEYS = {"name", "ours", "baseline", "unit", "ratio", "ratio_iqr", "ratio_is", "target", "met", "hardware", "note"}


@pytest.fixture(scope="module")
def quick_run():
    out = subprocess.run([sys.executable, str(ROOT / "bench.py"), "--quick", "--json", "--only", ",".join(CHEAP)],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout, json.loads(out.stdout.strip().splitlines()[-1])


def test_quick_json_structure(quick_run):
    stdout, result = quick_run
    assert set(result) >= {"date", "quick", "wall_s", "threads", "hardware", "sections", "rows"}
    assert result["quick"] is True and result["wall_s"] > 0
    assert "cores" in result["hardware"]["cpu"] and "torch" in result["hardware"]["cpu"]
    if platform.libc_ver()[0] == "glibc":  # in-process timings keep freed memory (bench.keep_freed_memory)
        assert result["hardware"]["cpu"].endswith("freed memory kept in the process")
    assert list(result["sections"]) == list(CHEAP)
    for name, sec in result["sections"].items():
        assert sec["status"] in ("ok", "skipped"), (name, sec)
        if sec["status"] == "skipped":
            assert sec["message"], name  # a skip always says why
    measured = [r for r in result["rows"] if "skipped" not in r]
    for section in ("speedup_vs_transformers", "kv_cache_speedup", "load_peak_rss_ratio"):
        assert any(r["name"].startswith(section + "/") for r in measured), section
    for r in measured:
        assert set(r) == ROW_KEYS, r["name"]
        assert r["hardware"] in result["hardware"].values(), r["name"]
        assert isinstance(r["ours"], float) and math.isfinite(r["ours"]) and r["ours"] > 0, r
        if r["baseline"] is not None:
            assert math.isfinite(r["baseline"]) and r["baseline"] > 0, r
        if r["ratio"] is not None:
            assert math.isfinite(r["ratio"]) and r["ratio"] > 0 and r["ratio_is"], r
        if r["ratio_iqr"] is not None:
            assert r["ratio_iqr"][0] <= r["ratio"] <= r["ratio_iqr"][1], r
        if r["target"] is not None:
            assert isinstance(r["met"], bool), r  # a target is always judged, whatever the outcome
        assert r["name"] in stdout  # every JSON row is also in the printed table
    assert stdout.strip().splitlines()[-1].startswith("{")


def test_paired_ratio_is_baseline_over_ours():
    """bench.paired on a clock that each call moves on by a fixed amount (ours 2 s, the baseline 6 s): the
    direction and the arithmetic of the ratio, without timing anything real."""
    now = [0.0]

    def advance(seconds):
        def call():
            now[0] += seconds
        return call
    ours, baseline, ratios = bench.paired(advance(2.0), advance(6.0), rounds=3, warmup=1, clock=lambda: now[0])
    assert (ours, baseline, ratios) == (2.0, 6.0, [3.0, 3.0, 3.0])
    r = bench.row("x", ours, baseline, "s", [2.0, 3.0, 4.0], "b / o", "cpu")
    assert r["ratio"] == 3.0 and r["ratio_iqr"] == [2.5, 3.5]


def test_row_judges_targets_both_ways():
    r = bench.row("x", 1.0, 2.0, "ms", 2.0, "b / o", "cpu", (">=", 1.0))
    assert r["met"] is True and r["target"] == ">= 1"
    assert bench.row("x", 1.0, 2.0, "ms", 1.05, "w / wo", "cpu", ("<=", 1.02))["met"] is False
    assert bench.row("x", 1.0, None, "s", None, "", "cpu")["met"] is None
    # measured ratios meet a target only with their whole interquartile range on its side
    rounds = [0.98, 1.01, 1.02, 1.03, 1.06]  # median 1.02, quartiles 1.01-1.03
    assert bench.row("x", 1.0, 1.0, "ms", rounds, "b / o", "cpu", (">=", 1.0))["met"] is True
    # the median on it, q1 below
    assert bench.row("x", 1.0, 1.0, "ms", rounds, "b / o", "cpu", (">=", 1.02))["met"] is False
    assert bench.row("x", 1.0, 1.0, "ms", rounds, "w / wo", "cpu", ("<=", 1.03))["met"] is True
    assert bench.row("x", 1.0, 1.0, "ms", rounds, "w / wo", "cpu", ("<=", 1.025))["met"] is False


def test_unknown_section_is_rejected():
    out = subprocess.run([sys.executable, str(ROOT / "bench.py"), "--only", "kv_cache_speedup,nope"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 2
    assert "nope" in out.stderr and "kv_cache_speedup" in out.stderr


def test_gpu_section_skips_without_cuda():
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is available: the GPU section would run for real")
    with pytest.raises(bench.Skip, match="CUDA"):
        bench.gpu_7b(bench.QUICK, bench.hardware())


def test_gpu_latency_rows_dry_run_on_cpu():
    """The body of the GPU section (prefill, with/without MAR, batched, decode vs bandwidth) on the tiny
    model and the CPU, so that the code a GPU run depends on has run at least once."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(bench.THREADS)  # as bench.main does: two threads on a shared 2-core machine crawl
    try:
        model = bench.tiny_policy(mar=True)
        rows = bench.latency_rows(model, torch.device("cpu"), bench.QUICK, "dry", "cpu")
    finally:
        torch.set_num_threads(threads)
    assert [r["name"] for r in rows] == ["dry/prefill", "dry/predict_action B=1",
                                         f"dry/actions per s B={bench.GPU_BATCH}", "dry/decode step vs bandwidth"]
    for r in rows:
        assert math.isfinite(r["ours"]) and r["ours"] > 0, r
        assert r["ratio"] is None or (math.isfinite(r["ratio"]) and r["ratio"] > 0), r


def test_the_twin_without_mar_is_built_without_importing_dynamo():
    """twin_without_mar builds on the meta device, where torch.nn.init's decompositions would import torch._dynamo
    (its memory and seconds: docs/benchmarks.md). A fresh process, as the test process may have imported it
    already; the twin's parameters are the model's."""
    code = ("import sys, bench\n"
            "model = bench.tiny_policy(mar=True)\n"
            "twin = bench.twin_without_mar(model)\n"
            "assert twin.llm.lm_head.weight is model.llm.lm_head.weight\n"
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False"]


def test_cpu_bf16_row_times_two_copies_of_one_model_and_names_the_cpus_bf16_units():
    """The --cpu-bf16 row on a small batch: both sides ran (finite, positive samples/s, a ratio per round), the
    fp32 side's model is the one given, and the note says which bf16 units the CPU has (or "none")."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(bench.THREADS)
    try:
        torch.manual_seed(0)
        model = bench.mv.MetaVLA(bench.mv.MetaVLAConfig.tiny(mar=True))
        model.set_context(*bench.random_context(model, 2, 4))
        before = {n: p.clone() for n, p in model.named_parameters()}
        r = bench.cpu_bf16_step(model, 2, bench.QUICK, "cpu")
    finally:
        torch.set_num_threads(threads)
    assert r["name"] == "train_throughput/tiny step, --cpu-bf16" and set(r) == ROW_KEYS
    assert math.isfinite(r["ours"]) and r["ours"] > 0 and math.isfinite(r["baseline"]) and r["baseline"] > 0
    assert r["ratio_iqr"][0] <= r["ratio"] <= r["ratio_iqr"][1]
    assert any(not torch.equal(p, before[n]) for n, p in model.named_parameters())  # the fp32 side trained it
    assert r["note"].endswith(bench.cpu_bf16_units()) and bench.cpu_bf16_units()
