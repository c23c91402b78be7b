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
