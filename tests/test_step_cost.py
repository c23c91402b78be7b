"""benchmarks/step_cost.py: variants parse as asked, and freezing the backbone takes its
backward pass out of the compiled step."""

import json

import pytest

from tests.benchmark_scripts import load_benchmark

sc = load_benchmark("step_cost")


def test_a_variant_is_a_name_and_its_config_overrides():
    assert sc.parse_variant("joint") == ("joint", ())
    assert sc.parse_variant("frozen:train.freeze_backbone=True,drift.num_siblings=4") == (
        "frozen", ("--config.train.freeze_backbone=True", "--config.drift.num_siblings=4"))
    for bad in (":method=flow", "x:method", "x:=flow"):
        with pytest.raises(SystemExit):
            sc.parse_variant(bad)


def test_the_expert_only_step_costs_less_than_the_joint_one(tmp_path, capsys):
    """The tiny preset's two default variants, really compiled: with the backbone frozen
    XLA has fewer flops and bytes to do (its backward pass is gone), and the ratios are to
    the first variant. A flow variant's method reaches the config, not the drift default."""
    assert sc.main(["--out", str(tmp_path), "--preset", "tiny", "--image-size", "0", "--batch", "2", "--siblings", "2",
                    "--dtype", "float32", "--steps", "1", "--variant", "joint",
                    "--variant", "expert-only:train.freeze_backbone=True", "--variant", "flow:method=flow"]) == 0
    report = json.loads((tmp_path / "step_cost.json").read_text())
    joint, frozen, flow = report["variants"]
    assert joint["ratio"] == {"flops": 1.0, "bytes_accessed": 1.0, "step_s": 1.0}
    assert 0 < frozen["flops"] < 0.9 * joint["flops"] and frozen["ratio"]["flops"] == frozen["flops"] / joint["flops"]
    assert frozen["bytes_accessed"] < joint["bytes_accessed"]
    assert flow["flops"] < joint["flops"]  # one chunk per condition instead of G = 2 siblings
    assert "| expert-only |" in capsys.readouterr().out
