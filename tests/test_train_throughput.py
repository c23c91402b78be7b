"""benchmarks/train_throughput.py: what it measures is what it was asked to, and a file
measured under other settings is never continued as if it were this run's."""

import json

import pytest

from tests.benchmark_scripts import load_benchmark

tt = load_benchmark("train_throughput")


def test_the_camera_size_reaches_the_model_and_zero_keeps_the_presets():
    _, sized = tt.training_config("tiny", method="drift", siblings=2, batch=2, dtype="float32", image_size=48)
    _, preset = tt.training_config("tiny", method="drift", siblings=2, batch=2, dtype="float32")
    assert sized.image_size == 48 and preset.image_size == 32  # the tiny preset's own


@pytest.mark.parametrize("flag", [["--no-remat"], ["--image-size", "64"], ["--dtype", "float32"]])
def test_a_file_of_other_settings_is_not_continued(flag, tmp_path, monkeypatch):
    """Continuing skips the configurations a file already has: with other settings that
    would report the old figures as the new ones'."""
    measured = {"settings": {"dtype": "bfloat16", "remat": True, "batch": 32, "steps": 10, "warmup": 2},
                "runs": [], "notes": []}  # a file from before --image-size existed
    (tmp_path / "train_throughput.json").write_text(json.dumps(measured))
    monkeypatch.setattr(tt, "run_child", lambda *a, **k: pytest.fail("measured despite the mismatch"))
    with pytest.raises(SystemExit):
        tt.main(["--out", str(tmp_path), *flag])
    assert json.loads((tmp_path / "train_throughput.json").read_text()) == measured


def test_a_file_of_the_same_settings_is_continued(tmp_path, monkeypatch, capsys):
    measured = {"settings": {"dtype": "bfloat16", "remat": True, "batch": 32, "steps": 10, "warmup": 2},
                "environment": {}, "runs": [], "notes": []}
    (tmp_path / "train_throughput.json").write_text(json.dumps(measured))
    monkeypatch.setattr(tt, "run_child", lambda *a, **k: {"status": "error", "error": "not measured here"})
    assert tt.main(["--out", str(tmp_path), "--presets", "small", "--siblings", "2", "--no-flow"]) == 0
    assert "continuing" in capsys.readouterr().out
    runs = json.loads((tmp_path / "train_throughput.json").read_text())["runs"]
    assert [(r["preset"], r["siblings"], r["image_size"]) for r in runs] == [("small", 2, 0)]


def test_the_scaling_sweep_refuses_a_file_of_another_preset_dtype_or_batch(tmp_path, monkeypatch):
    """benchmarks/scaling.py continues its file under the same rule (the shared helper)."""
    scaling = load_benchmark("scaling")
    measured = {"settings": {"preset": "pi05", "dtype": "bfloat16", "per_device_batch": 4}, "runs": [], "notes": []}
    (tmp_path / "scaling.json").write_text(json.dumps(measured))
    monkeypatch.setattr(scaling, "environment", lambda: {"backend": "cpu", "device_count": 1})
    monkeypatch.setattr(scaling, "run_child", lambda *a, **k: pytest.fail("measured despite the mismatch"))
    for other in (["--preset", "small"], ["--dtype", "float32"], ["--per-device-batch", "2"]):
        with pytest.raises(SystemExit):
            scaling.main(["--out", str(tmp_path), *other])
    assert json.loads((tmp_path / "scaling.json").read_text()) == measured
