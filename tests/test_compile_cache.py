"""driftjax.compile_cache: programs compiled side by side, and the fallback to jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax.compile_cache import call_compiled, compile_in_parallel


def test_compile_in_parallel_returns_working_executables_and_reports_failures():
    programs = [jax.jit(lambda x, k=k: jnp.sin(x) * k) for k in range(3)]
    bad = jax.jit(lambda x: x @ jnp.ones((3, 3)))  # cannot lower for (8, 8)
    args = (jnp.ones((8, 8)),)
    with pytest.warns(RuntimeWarning, match="ahead-of-time compile skipped"):
        compiled = compile_in_parallel([(p, args) for p in programs] + [(bad, args)])
    assert compiled[-1] is None and all(c is not None for c in compiled[:-1])
    for k, (c, p) in enumerate(zip(compiled, programs)):
        np.testing.assert_allclose(np.asarray(c(*args)), np.asarray(p(*args)))
        np.testing.assert_allclose(np.asarray(call_compiled(c, p, *args)), np.sin(1.0) * k, rtol=1e-6)
    assert compile_in_parallel([]) == []


def test_call_compiled_falls_back_to_the_jitted_function():
    fn = jax.jit(lambda x: x * 2)
    (compiled,) = compile_in_parallel([(fn, (jnp.ones(4),))])
    np.testing.assert_allclose(np.asarray(call_compiled(None, fn, jnp.ones(3))), 2.0)  # nothing compiled
    with pytest.warns(RuntimeWarning, match="not usable"):  # other shapes than compiled for
        out = call_compiled(compiled, fn, jnp.ones(5))
    np.testing.assert_allclose(np.asarray(out), 2.0)
    assert out.shape == (5,)
