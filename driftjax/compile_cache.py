"""JAX's persistent compilation cache, on by default for driftjax's entry points.

Compiling a scanned VLA or a vmapped MJX rollout takes tens of seconds; the cache makes the
second run (a resume, an evaluation of the same shapes, the test suite) skip it. Programs
compiled side by side in threads, and programs exported ahead (`jax.export`), which a later
process loads without tracing their Python function again, are here too.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import threading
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


def cache_entries() -> frozenset:
    """The file names of the compiled programs (``*-cache``) in the persistent cache now;
    empty where the cache is off or its folder is not there yet."""
    path = jax.config.jax_compilation_cache_dir
    try:
        return frozenset(name for name in os.listdir(path) if name.endswith("-cache")) if path else frozenset()
    except OSError:
        return frozenset()


class CacheWrites:
    """Which compiled programs reach the persistent cache, claimed as they come (thread-safe).

    Made before some compiles start; each `claim` returns the entries written since the
    previous one (or since it was made). Called as each compile finishes, it names the file
    that compile wrote: ``benchmarks/gpu_session.sh`` packs the demo generation's programs
    that way, for the next machine of the card's kind to load instead of compiling them
    (docs/results.md, "Running the GPU grid"). A compile answered by the cache writes nothing.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._seen = cache_entries()

    def claim(self) -> list:
        with self._lock:
            now = cache_entries()
            new, self._seen = sorted(now - self._seen), self._seen | now
            return new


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


def start_compiles(jobs, *, max_workers: int | None = None) -> list[concurrent.futures.Future]:
    """Starts compiling several jitted programs side by side and returns at once.

    ``jobs``: ``(jitted_fn, example_args)`` pairs. XLA releases the GIL while it compiles, so
    programs that each take tens of seconds (an MJX suite's rollout scan) compile together
    on a many-core host instead of one after another, and the caller can run the first
    program while the others still compile. Lowering (tracing the Python function) holds the
    GIL, so the jobs are lowered one after another, in their order, on one thread, and each
    is compiled as soon as it is lowered: the first program is ready after its own lowering,
    not after all of them (lowered in threads, the four MJX suites' rollouts interleave and
    are all lowered together at the end). In order, a program is also the same from run to
    run: lowered in threads, the shared helper functions' names in the MJX rollouts depended
    on how the threads interleaved, so their cache keys could change (docs/results.md,
    "Lowering the generation's rollouts in order").

    One future per job; its result is the ahead-of-time ``Compiled`` executable (call it
    with arguments of the example's shapes and dtypes) or ``None`` where lowering or
    compiling failed: that is reported as a warning, and the caller falls back to the
    ordinary jitted call, which raises the real error. The persistent cache, when on, stores
    them as usual.
    """

    def compile_one(lowering: concurrent.futures.Future):
        try:
            return lowering.result().compile()
        except Exception as err:  # noqa: BLE001 - an optimization must not change behaviour
            warnings.warn(f"ahead-of-time compile skipped: {type(err).__name__}: {err}", RuntimeWarning,
                          stacklevel=2)
            return None

    jobs = list(jobs)
    if not jobs:
        return []
    lowerer = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="driftjax-lower")
    compilers = concurrent.futures.ThreadPoolExecutor(max_workers or len(jobs), thread_name_prefix="driftjax-compile")
    lowerings = [lowerer.submit(fn.lower, *args) for fn, args in jobs]  # one worker: in order
    futures = [compilers.submit(compile_one, lowering) for lowering in lowerings]
    lowerer.shutdown(wait=False)  # the submitted work runs on; the threads end with it
    compilers.shutdown(wait=False)
    return futures


def compile_in_parallel(jobs, *, max_workers: int | None = None) -> list:
    """``start_compiles``, waited for: the executables (or ``None``), in the jobs' order."""
    return [future.result() for future in start_compiles(jobs, max_workers=max_workers)]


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


# --------------------------------------------------------------------------------------
# Programs exported ahead (jax.export): the cache keeps a program's compile, but a process
# that loads it from there still traces and lowers the Python function first, which for an
# MJX evaluation rollout is most of its cost (on a GPU, 54-74 s of 4 suites' ~95 s). An
# exported program is the lowered module itself: a later process deserializes it and goes
# straight to compiling, which the cache then answers.


@functools.cache
def source_fingerprint() -> str:
    """A hash of driftjax's own source files (as this process first read them): a program
    exported by other code is not this code's program, so it is part of every exported
    program's key."""
    import hashlib  # noqa: PLC0415
    import pathlib  # noqa: PLC0415

    digest = hashlib.sha256()
    root = pathlib.Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def program_key(**fields) -> str:
    """A file-name-safe key for an exported program: a hash of ``fields`` (everything that
    shapes the program and everything it closes over), of jax's version and platform, and of
    `source_fingerprint`."""
    import hashlib  # noqa: PLC0415
    import json  # noqa: PLC0415

    text = json.dumps({**fields, "jax": jax.__version__, "platform": jax.default_backend(),
                       "source": source_fingerprint()}, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def export_program(fn, *args) -> bytes:
    """``fn`` (jitted) lowered for arguments shaped like ``args``, serialized (jax.export):
    what `load_programs` compiles without tracing ``fn`` again. Raises where the program
    cannot be exported (a host callback in it, say)."""
    return bytes(jax.export.export(fn)(*args).serialize())


def load_programs(jobs) -> list:
    """Compiles serialized programs (`export_program`) side by side, one thread each;
    returns their executables, as `compile_in_parallel` does.

    ``jobs``: ``(serialized, example_args)`` pairs. Every program is compiled as
    ``jax.jit(exported.call)``, so a process that loads one finds the compile that the
    exporting process cached (`export_and_compile`; jax names a program's cache entry by its
    function, so a normally jitted function's entry is not this one's). ``None`` where a
    program cannot be loaded or does not fit the arguments, with a warning; the caller then
    traces and compiles the function itself.
    """
    return compile_in_parallel([(_Loader(serialized), args) for serialized, args in jobs])


@dataclasses.dataclass(frozen=True)
class _Loader:
    """A serialized program with the ``lower`` that `compile_in_parallel` calls on a jitted one."""

    serialized: bytes

    def lower(self, *args):
        return jax.jit(jax.export.deserialize(bytearray(self.serialized)).call).lower(*args)


def export_and_compile(jobs) -> list[bytes | None]:
    """Exports each ``(jitted_fn, example_args)`` program and compiles it the way
    `load_programs` will (into the persistent cache, when on), side by side; returns the
    serialized programs, ``None`` where one could not be exported (with a warning)."""
    jobs = list(jobs)
    serialized = []
    for fn, args in jobs:  # tracing holds the GIL: threads would not overlap it
        try:
            serialized.append(export_program(fn, *args))
        except Exception as err:  # noqa: BLE001 - the caller compiles the ordinary way instead
            warnings.warn(f"program not exported: {type(err).__name__}: {err}", RuntimeWarning, stacklevel=2)
            serialized.append(None)
    load_programs([(s, args) for s, (_, args) in zip(serialized, jobs) if s is not None])
    return serialized
