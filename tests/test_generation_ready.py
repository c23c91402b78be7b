"""benchmarks/generation_ready.py: when each suite's generation rollout is lowered / ready."""

import json

import jax
import jax.numpy as jnp
import pytest

from tests.benchmark_scripts import load_benchmark


def test_time_lowering_reports_every_job_in_both_ways():
    """In order and in threads, each job's lowering time and module size come back under
    its suite's name; a module's text is the same either way for programs that share no
    helper functions."""
    bench = load_benchmark("generation_ready")
    jobs = [(jax.jit(lambda x, k=k: jnp.sin(x) * k + jnp.cumsum(x)), (jnp.ones(8),)) for k in range(3)]
    suites = ("a", "b", "c")
    in_order = bench.time_lowering(jobs, suites, "order")
    threads = bench.time_lowering(jobs, suites, "threads")
    for report, how in ((in_order, "order"), (threads, "threads")):
        assert report["lowering"] == how and report["suites"] == list(suites)
        assert set(report["lowered_s"]) == set(suites) and all(t >= 0 for t in report["lowered_s"].values())
        assert all(n > 100 for n in report["module_chars"].values())
    times = [in_order["lowered_s"][s] for s in suites]
    assert times == sorted(times)  # one after another
    assert in_order["module_chars"] == threads["module_chars"]


def test_lowering_a_real_suite_and_refusing_an_unknown_one(tmp_path):
    """The script's own path through `generate.generation_jobs`, on one suite at 32 px
    (lowering only: an MJX compile takes minutes on a small CPU)."""
    bench = load_benchmark("generation_ready")
    report = bench.main(["--suites", "spatial", "--image-size", "32", "--lower-only", "order", "--out",
                         str(tmp_path)])
    saved = json.loads((tmp_path / "lower_order.json").read_text())
    assert saved == report and saved["suites"] == ["spatial"] and saved["image_size"] == 32
    assert saved["lowered_s"]["spatial"] > 0 and saved["module_chars"]["spatial"] > 100_000
    with pytest.raises(SystemExit, match="unknown"):
        bench.main(["--suites", "spatial,kitchen", "--lower-only", "order", "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()
