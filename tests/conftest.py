"""Shared test set-up: JAX's persistent compilation cache, GPU-only test selection, and a
tiny trained run for the tests that need a checkpoint."""

import jax
import pytest

from driftjax.compile_cache import enable_compilation_cache

# Compiles dominate the suite's time on the 2-core CI machine; cache them across runs.
enable_compilation_cache()


def _has_gpu() -> bool:
    try:
        return bool(jax.devices("gpu"))
    except RuntimeError:
        return False


def pytest_collection_modifyitems(config, items):
    """GPU-only tests run only where JAX sees a GPU (and always run there)."""
    if _has_gpu():
        return
    gpu_items = [item for item in items if item.get_closest_marker("gpu")]
    if gpu_items:
        config.hook.pytest_deselected(items=gpu_items)
        items[:] = [item for item in items if not item.get_closest_marker("gpu")]


@pytest.fixture(scope="session")
def has_gpu() -> bool:
    return _has_gpu()


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A tiny policy trained for 200 steps on a synthetic LIBERO-named dataset, with its
    step-100 and step-200 checkpoints kept (shared by the evaluator's and the probes' tests)."""
    import subprocess
    import sys

    from driftjax.data.synthetic import write_synthetic_dataset

    tmp = tmp_path_factory.mktemp("tiny_run")
    data = write_synthetic_dataset(tmp / "data", lengths=(30, 25, 40, 20), image_size=32)
    run = tmp / "run"
    cmd = [sys.executable, "-m", "driftjax.train", "--config", "tiny", f"--config.data.path={data}",
           f"--config.run_dir={run}", "--config.train.steps=200", "--config.train.save_every=100",
           "--config.train.keep_every=100", "--config.train.log_every=50", "--config.train.progress=False"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return run
