"""JAX's persistent compilation cache, on by default for driftjax's entry points.

Compiling a scanned VLA or a vmapped MJX rollout takes tens of seconds; the cache makes the
second run (a resume, an evaluation of the same shapes, the test suite) skip it.
"""

from __future__ import annotations

import os

import jax

DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "driftjax", "jax")


def enable_compilation_cache(path: str | None = None) -> str:
    """Enables the cache (``$DRIFTJAX_JAX_CACHE`` or ~/.cache/driftjax/jax) unless one is set."""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    path = path or os.environ.get("DRIFTJAX_JAX_CACHE", DEFAULT_DIR)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def warm_in_parallel(jobs, *, max_workers: int | None = None) -> int:
    """Compiles several jitted programs side by side, into the persistent cache.

    ``jobs``: ``(jitted_fn, example_args)`` pairs. XLA releases the GIL while it compiles, so
    programs that each take tens of seconds (an MJX suite's rollout scan) compile together
    on a many-core host instead of one after another; the later ordinary calls then load
    them from the cache. Only an optimization: a job that fails to lower or compile is
    reported and skipped (the ordinary call will raise the real error). Does nothing when
    the cache is off. Returns the number of programs compiled.
    """
    import concurrent.futures
    import warnings

    jobs = list(jobs)
    if not jax.config.jax_compilation_cache_dir or len(jobs) < 2:
        return 0

    def compile_one(job):
        fn, args = job
        fn.lower(*args).compile()

    done = 0
    with concurrent.futures.ThreadPoolExecutor(max_workers or len(jobs)) as pool:
        for future in [pool.submit(compile_one, job) for job in jobs]:
            try:
                future.result()
                done += 1
            except Exception as err:  # noqa: BLE001 - an optimization must not change behaviour
                warnings.warn(f"ahead-of-time compile skipped: {type(err).__name__}: {err}", RuntimeWarning,
                              stacklevel=2)
    return done
