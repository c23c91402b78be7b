"""Every benchmark script that writes into an ``--out`` folder checks it before measuring."""

import pytest

from tests.benchmark_scripts import load_benchmark

# script -> (the arguments it needs besides --out, the functions that measure). Each writes
# its figures into the folder.
FOLDER_OUT_SCRIPTS = {
    "amplitude_probe": (["--checkpoint", "run", "--diagnostics", "d.json"], ["probe"]),
    "env_throughput": ([], ["bench"]),
    "eval_throughput": ([], ["random_policy_of"]),
    "generation_ready": (["--lower-only", "order"], ["time_lowering"]),
    "latency": ([], ["bench_config"]),
    "learning_curve": (["--checkpoint", "run"], ["learning_curve"]),
    "pdtd_loss": ([], ["_time"]),
    "render_throughput": ([], ["bench_render"]),
    "scaling": ([], ["measure"]),
    "step_cost": ([], ["step_cost"]),
    "train_throughput": ([], ["measure", "time_steps"]),
}


def test_output_dir_makes_the_folder_and_refuses_file_names(tmp_path):
    output_dir = load_benchmark("outdir").output_dir
    made = output_dir(tmp_path / "a" / "b", "x.json")
    assert made.is_dir() and made == tmp_path / "a" / "b"
    assert output_dir(made, "x.json") == made  # an existing folder is fine
    with pytest.raises(SystemExit, match="names a folder for x.json, not a .json file"):
        output_dir(tmp_path / "result.json", "x.json")
    assert not (tmp_path / "result.json").exists()
    (tmp_path / "taken").write_text("kept")
    with pytest.raises(SystemExit, match="exists and is not a folder"):
        output_dir(tmp_path / "taken", "x.json")
    assert (tmp_path / "taken").read_text() == "kept"


@pytest.mark.parametrize("script", sorted(FOLDER_OUT_SCRIPTS))
def test_a_bad_out_fails_before_any_measurement(script, tmp_path, monkeypatch):
    """Each script's ``main`` stops at a file-like ``--out`` with the helper's message. The
    check must come first: anything it did before (a compile, a rollout) would show up as a
    different error or as seconds of work, so the measuring functions are made to fail."""
    module = load_benchmark(script)
    extra_args, measuring = FOLDER_OUT_SCRIPTS[script]
    for name in measuring:
        assert callable(getattr(module, name, None)), f"{script}.{name} is gone: name what measures now"
        monkeypatch.setattr(module, name, lambda *a, **k: pytest.fail(f"{script} measured despite a bad --out"))
    argv = extra_args + ["--out", str(tmp_path / "figures.json")]
    with pytest.raises(SystemExit, match="--out .*figures.json: names a folder"):
        module.main(argv)
    assert not (tmp_path / "figures.json").exists()
