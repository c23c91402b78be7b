"""JAX's persistent compilation cache, on by default for driftjax's entry points.

Compiling a scanned VLA or a vmapped MJX rollout takes tens of seconds; the cache makes the
second run (a resume, an evaluation of the same shapes, the test suite) skip it. Programs
compiled side by side in threads, and programs exported ahead (`jax.export`), which a later
process loads without tracing their Python function again, are here too, and so are the
keys jax files programs under, part by part (`capture_cache_keys`): a program carried from
another machine loads only where its key is the same.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import logging
import os
import re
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


@dataclasses.dataclass
class CacheKey:
    """One persistent-cache key, as jax computed it: ``digest`` names the entry's file
    (``<program>-<digest>-cache``), and ``parts`` gives, for each thing jax hashes into it
    ("computation", "jax_lib version", "backend version", "XLA flags", "compile_options",
    "accelerator_config", ...), that part's own sha256 in hex. Two machines' keys for one
    program differ where their parts do: that says why a carried program missed."""

    digest: str = ""
    parts: dict = dataclasses.field(default_factory=dict)

    def describe(self, width: int = 8) -> str:
        """``"computation 9f0d3452, jax_lib version 40d13e87, ..."``: each part's digest cut
        to ``width`` hex digits, in jax's order."""
        return ", ".join(f"{name} {digest[:width]}" for name, digest in self.parts.items())


class _KeyRecorder(logging.Handler):
    """Hands the key parts jax logs at debug level (``jax._src.cache_key``: "get_cache_key
    hash of serialized <part>: <hex>", then the key so far) to the capture of the thread
    that computed them: side-by-side compiles each get their own keys."""

    PART = re.compile(r"get_cache_key hash of serialized (.+): ([0-9a-f]+)$")
    SO_FAR = re.compile(r"get_cache_key hash after serializing (.+): ([0-9a-f]+)$")

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.local = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        sink = getattr(self.local, "sink", None)
        if sink is None:
            return
        message = record.getMessage()
        if part := self.PART.match(message):
            name, digest = part.groups()
            if name == "computation" or not sink:  # a key's first part: a new key
                sink.append(CacheKey())
            sink[-1].parts[name] = digest
        elif (so_far := self.SO_FAR.match(message)) and sink:
            sink[-1].digest = so_far.group(2)  # after the last part: the key itself


_KEY_LOGGER = logging.getLogger("jax._src.cache_key")
_key_recorder = _KeyRecorder()
_key_captures = 0  # captures open now, any thread; guarded by _key_lock
_key_lock = threading.Lock()
_key_logger_state = None  # (level, propagate) before the first open capture


@contextlib.contextmanager
def capture_cache_keys(into: list | None = None):
    """Within the block, the persistent-cache keys this thread computes (one `CacheKey` per
    program it compiles with the cache on, hit or miss) are appended to the yielded list
    (``into``, or a new one).

    jax logs each key's parts only at debug level; while any capture is open that logger is
    at debug and does not propagate, so nothing extra is printed. Where a jax version logs
    no parts, the list stays empty."""
    global _key_captures, _key_logger_state
    keys: list[CacheKey] = [] if into is None else into
    with _key_lock:
        if _key_captures == 0:
            _key_logger_state = (_KEY_LOGGER.level, _KEY_LOGGER.propagate)
            _KEY_LOGGER.addHandler(_key_recorder)
            _KEY_LOGGER.setLevel(logging.DEBUG)
            _KEY_LOGGER.propagate = False
        _key_captures += 1
    outer = getattr(_key_recorder.local, "sink", None)
    _key_recorder.local.sink = keys
    try:
        yield keys
    finally:
        _key_recorder.local.sink = outer
        if outer is not None:
            outer.extend(keys)
        with _key_lock:
            _key_captures -= 1
            if _key_captures == 0:
                _KEY_LOGGER.removeHandler(_key_recorder)
                _KEY_LOGGER.setLevel(_key_logger_state[0])
                _KEY_LOGGER.propagate = _key_logger_state[1]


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


def start_compiles(jobs, *, max_workers: int | None = None,
                   cache_keys: list | None = None) -> list[concurrent.futures.Future]:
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

    ``cache_keys``: a list of one list per job; each job's compile appends the persistent-
    cache keys it computed (`CacheKey`, `capture_cache_keys`) before its future is done.
    """

    def compile_one(lowering: concurrent.futures.Future, keys: list | None):
        try:
            with capture_cache_keys(keys) if keys is not None else contextlib.nullcontext():
                return lowering.result().compile()
        except Exception as err:  # noqa: BLE001 - an optimization must not change behaviour
            warnings.warn(f"ahead-of-time compile skipped: {type(err).__name__}: {err}", RuntimeWarning,
                          stacklevel=2)
            return None

    jobs = list(jobs)
    if cache_keys is not None and len(cache_keys) != len(jobs):
        raise ValueError(f"cache_keys has {len(cache_keys)} lists for {len(jobs)} jobs")
    if not jobs:
        return []
    lowerer = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="driftjax-lower")
    compilers = concurrent.futures.ThreadPoolExecutor(max_workers or len(jobs), thread_name_prefix="driftjax-compile")
    lowerings = [lowerer.submit(fn.lower, *args) for fn, args in jobs]  # one worker: in order
    sinks = cache_keys if cache_keys is not None else [None] * len(jobs)
    futures = [compilers.submit(compile_one, lowering, keys) for lowering, keys in zip(lowerings, sinks)]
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
