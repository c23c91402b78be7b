"""Shared test set-up: JAX's persistent compilation cache and GPU-only test selection."""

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
