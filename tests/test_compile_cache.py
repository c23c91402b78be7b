"""driftjax.compile_cache: parallel ahead-of-time compiles land in the persistent cache."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax.compile_cache import warm_in_parallel


def _cache_files() -> set[str]:
    root = jax.config.jax_compilation_cache_dir
    return {os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs} if os.path.isdir(root) else set()


@pytest.fixture
def cache_everything():
    """Store every compile (the entry points keep only those over 1 s)."""
    assert jax.config.jax_compilation_cache_dir  # conftest enables it, as the entry points do
    old = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    yield
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old)


def test_warm_in_parallel_compiles_every_job_into_the_cache(cache_everything):
    salt = float(np.random.default_rng().integers(1 << 30))  # programs no earlier run has cached
    jobs = [(jax.jit(lambda x, k=k: jnp.sin(x) * salt + k), (jnp.ones((8, 8)),)) for k in range(3)]
    before = _cache_files()
    with pytest.warns(RuntimeWarning, match="ahead-of-time compile skipped"):
        # a job that cannot lower (shape mismatch) is reported, not raised: the ordinary call raises it
        done = warm_in_parallel(jobs + [(jax.jit(lambda x: x @ jnp.ones((3, 3))), (jnp.ones((8, 8)),))])
    assert done == 3
    assert len(_cache_files() - before) >= 3  # one entry per program
    for fn, args in jobs:
        assert np.all(np.isfinite(np.asarray(fn(*args))))


def test_warm_in_parallel_is_a_no_op_for_fewer_than_two_jobs():
    assert warm_in_parallel([]) == 0
    assert warm_in_parallel([(jax.jit(jnp.sin), (jnp.ones(3),))]) == 0
