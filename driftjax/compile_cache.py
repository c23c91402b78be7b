"""JAX's persistent compilation cache, on by default for driftjax's entry points.

Compiling a scanned VLA or a vmapped MJX rollout takes tens of seconds; the cache makes the
second run (a resume, an evaluation of the same shapes, the test suite) skip it.
"""

from __future__ import annotations

import concurrent.futures
import os
import warnings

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


_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_cache_hits = 0


def _count_cache_hits(event: str, *args, **kwargs) -> None:
    global _cache_hits
    if event == _CACHE_HIT_EVENT:
        _cache_hits += 1


jax.monitoring.register_event_listener(_count_cache_hits)


def persistent_cache_hits() -> int:
    """Programs this process has loaded from the persistent cache so far, instead of
    compiling them (take the difference around a call to see whether it compiled)."""
    return _cache_hits


def compile_in_parallel(jobs, *, max_workers: int | None = None) -> list:
    """Compiles several jitted programs side by side; returns their executables.

    ``jobs``: ``(jitted_fn, example_args)`` pairs. XLA releases the GIL while it compiles, so
    programs that each take tens of seconds (an MJX suite's rollout scan) compile together
    on a many-core host instead of one after another. Each result is the ahead-of-time
    ``Compiled`` executable (call it with arguments of the example's shapes and dtypes) or
    ``None`` where lowering or compiling failed: that is reported as a warning, and the
    caller falls back to the ordinary jitted call, which raises the real error. The
    persistent cache, when on, stores them as usual.
    """
    jobs = list(jobs)
    if not jobs:
        return []

    def compile_one(job):
        fn, args = job
        return fn.lower(*args).compile()

    results = []
    with concurrent.futures.ThreadPoolExecutor(max_workers or len(jobs)) as pool:
        for future in [pool.submit(compile_one, job) for job in jobs]:
            try:
                results.append(future.result())
            except Exception as err:  # noqa: BLE001 - an optimization must not change behaviour
                warnings.warn(f"ahead-of-time compile skipped: {type(err).__name__}: {err}", RuntimeWarning,
                              stacklevel=2)
                results.append(None)
    return results


def call_compiled(compiled, fallback, *args):
    """``compiled(*args)``, or ``fallback(*args)`` (the jitted function) when there is no
    executable or the arguments do not match the one it was compiled for."""
    if compiled is not None:
        try:
            return compiled(*args)
        except (TypeError, ValueError) as err:  # argument shapes/dtypes differ from the example
            warnings.warn(f"ahead-of-time executable not usable ({err}); compiling on first use", RuntimeWarning,
                          stacklevel=2)
    return fallback(*args)
