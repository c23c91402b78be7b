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


def test_start_compiles_lowers_in_order_and_compiles_each_as_soon_as_it_is_lowered():
    """Lowering holds the GIL, so `start_compiles` lowers the jobs one at a time in their
    order: the first program is compiled and ready while a later job is still lowering."""
    import threading

    from driftjax.compile_cache import start_compiles

    args = (jnp.ones(4),)
    log, inside, later_may_finish = [], [], threading.Event()

    class Recorded:
        def __init__(self, k):
            self.k, self.fn = k, jax.jit(lambda x, k=k: x * k)

        def lower(self, *a):
            inside.append(self.k)
            assert len(inside) == 1, f"lowerings overlap: {inside}"  # a failed lowering: that future is None
            log.append(("start", self.k))
            if self.k == 2:  # held until the test has seen job 0 compiled
                assert later_may_finish.wait(60), "job 0 never compiled while job 2 lowered"
            lowered = self.fn.lower(*a)
            log.append(("end", self.k))
            inside.remove(self.k)
            return lowered

    futures = start_compiles([(Recorded(k), args) for k in range(4)], max_workers=2)
    first = futures[0].result(timeout=60)
    assert not futures[2].done() and not futures[3].done()
    later_may_finish.set()
    compiled = [f.result(timeout=60) for f in futures]
    assert first is compiled[0] and all(c is not None for c in compiled)
    assert log == [(what, k) for k in range(4) for what in ("start", "end")]
    for k, c in enumerate(compiled):
        np.testing.assert_allclose(np.asarray(c(*args)), float(k))


def test_call_compiled_falls_back_to_the_jitted_function():
    fn = jax.jit(lambda x: x * 2)
    (compiled,) = compile_in_parallel([(fn, (jnp.ones(4),))])
    np.testing.assert_allclose(np.asarray(call_compiled(None, fn, jnp.ones(3))), 2.0)  # nothing compiled
    with pytest.warns(RuntimeWarning, match="not usable"):  # other shapes than compiled for
        out = call_compiled(compiled, fn, jnp.ones(5))
    np.testing.assert_allclose(np.asarray(out), 2.0)
    assert out.shape == (5,)


def test_programs_compiled_ahead_are_the_ones_a_cell_runs(tmp_path):
    """benchmarks/compile_ahead.py --quick, on a fresh cache: the train step that
    `train.precompile` compiles from shapes alone is the one `train` then loads instead of
    compiling (both JAX's log and `persistent_cache_hits` say so), and the rollouts that
    `evaluate.export_evaluation` exports and compiles from a checkpoint are loaded from the
    exported programs and found in the cache again in a process with other allocator
    settings."""
    import json
    import os
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "compile_ahead.py"), "--quick", "--out",
                          str(tmp_path)], cwd=root, capture_output=True, text=True, timeout=1200, env=env)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    report = json.loads((tmp_path / "compile_ahead.json").read_text())
    assert report["precompile"]["cache_hits"] == []  # the cache was fresh: the precompile compiled
    assert report["train_step_from_cache"] and report["train"]["first_step_from_cache"]
    assert report["warm_eval"]["programs"] == 1 and report["warm_eval"]["cache_hits"] == []
    assert report["eval_from_cache"] and report["eval"]["cache_hits"] == ["jit_call"]  # loaded, not traced
    assert report["eval"]["programs_from_cache"] >= 1 and report["warm_eval"]["programs_from_cache"] == 0


def test_an_exported_program_loads_without_its_function_and_takes_its_params_as_arguments():
    """`export_program` / `load_programs`: the loaded executable computes what the jitted
    function does, bit for bit, for params it was not exported with (they are arguments);
    arguments of another shape, or a blob that is no program, load as None with a warning."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pytest

    from driftjax.compile_cache import export_program, load_programs

    @jax.jit
    def fn(params, x):
        return {"y": jnp.tanh(x @ params["w"] + params["b"]).sum(-1), "n": jnp.argmax(x, -1)}

    params = {"w": jnp.linspace(-1, 1, 12).reshape(4, 3), "b": jnp.ones(3)}
    x = jnp.arange(8.0).reshape(2, 4) / 7
    blob = export_program(fn, params, x)
    assert isinstance(blob, bytes) and blob
    other = jax.tree.map(lambda a: a * 0.5 + 0.25, params)
    (loaded,) = load_programs([(blob, (other, x))])
    for got, want in ((loaded(other, x), fn(other, x)), (loaded(params, x), fn(params, x))):
        for key in want:
            np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]))
    assert not np.array_equal(np.asarray(loaded(other, x)["y"]), np.asarray(fn(params, x)["y"]))
    with pytest.warns(RuntimeWarning, match="ahead-of-time compile skipped"):
        assert load_programs([(blob, (params, jnp.ones((3, 4)))), (b"not a program", (params, x))]) == [None, None]


def test_a_program_key_changes_with_what_shapes_the_program():
    from driftjax.compile_cache import program_key

    key = program_key(suite="spatial", chunk=64)
    assert key == program_key(chunk=64, suite="spatial") and len(key) == 32 and key.isalnum()
    assert key != program_key(suite="spatial", chunk=32) and key != program_key(suite="goal", chunk=64)


def test_start_compiles_hands_each_job_the_cache_keys_its_compile_computed(tmp_path):
    """With ``cache_keys``, each side-by-side compile gets the keys it computed: the digest
    that names the file it wrote, and the parts jax hashed into it (the computation differs
    between programs, the machine's parts do not; the compile options may differ too); a
    hit computes the same key again. The debug logger that carries them is quiet and put
    back afterwards. In a process of its own: the cache's folder is fixed once a process
    uses it."""
    import json
    import os
    import subprocess
    import sys

    code = """
import json, logging, jax, jax.numpy as jnp, numpy as np
from driftjax import compile_cache
compile_cache.enable_compilation_cache()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
x = np.ones(7, np.float32)
jobs = [(jax.jit(lambda v: jnp.cumsum(jnp.sin(v) * 3.0)), (x,)), (jax.jit(lambda v: jnp.cos(v) - 1.5), (x,))]
keys = [[], []]
for future in compile_cache.start_compiles(jobs, cache_keys=keys):
    future.result()
jax.clear_caches()
again = [[]]
compile_cache.start_compiles(jobs[:1], cache_keys=again)[0].result()
logger = logging.getLogger("jax._src.cache_key")
print(json.dumps({"keys": [[[k.digest, k.parts] for k in job] for job in keys],
                  "again": [k.digest for k in again[0]], "entries": sorted(compile_cache.cache_entries()),
                  "logger": [logger.level, logger.propagate, len(logger.handlers)]}))
"""
    env = {**os.environ, "DRIFTJAX_JAX_CACHE": str(tmp_path / "cache"), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "get_cache_key" not in out.stderr  # the parts are captured, not printed
    report = json.loads(out.stdout.strip().splitlines()[-1])
    (first,), (second,) = report["keys"]
    for digest, parts in (first, second):
        assert any(entry.endswith(f"-{digest}-cache") for entry in report["entries"]), (digest, report["entries"])
        assert list(parts)[0] == "computation" and "backend version" in parts and "compile_options" in parts
        assert all(len(h) == 64 for h in parts.values())
    assert first[0] != second[0] and first[1]["computation"] != second[1]["computation"]
    machine = ("jax_lib version", "backend version", "XLA flags", "accelerator_config")
    assert [first[1][part] for part in machine] == [second[1][part] for part in machine]
    assert report["again"] == [first[0]]
    assert report["logger"] == [0, True, 0]  # NOTSET, propagating, no handler: as before


def test_start_compiles_wants_one_key_list_per_job():
    from driftjax.compile_cache import start_compiles

    with pytest.raises(ValueError, match="1 lists for 2 jobs"):
        start_compiles([(None, ()), (None, ())], cache_keys=[[]])


def test_a_key_is_described_part_by_part_in_jaxs_order():
    from driftjax.compile_cache import CacheKey

    key = CacheKey("ab" * 32, {"computation": "9f0d3452" + "0" * 56, "backend version": "3357b7ac" + "1" * 56})
    assert key.describe() == "computation 9f0d3452, backend version 3357b7ac"
    assert key.describe(4) == "computation 9f0d, backend version 3357"


def test_cache_writes_names_the_file_each_compile_writes_and_nothing_for_a_hit(tmp_path):
    """`CacheWrites.claim` returns the persistent-cache entry a compile has just written
    (what gpu_session.sh packs for the next machine), and nothing when the cache answered the
    compile. In a process of its own: the cache's folder is fixed once a process uses it."""
    import json
    import os
    import subprocess
    import sys

    code = """
import json, jax, jax.numpy as jnp, numpy as np
from driftjax import compile_cache
compile_cache.enable_compilation_cache()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
writes = compile_cache.CacheWrites()
before = writes.claim()
def program(x):
    return jnp.cumsum(jnp.sin(x) * 3.0)
x = np.ones(7, np.float32)  # not jnp: that would compile (and cache) a program of its own
jax.jit(program).lower(x).compile()
first = writes.claim()
jax.clear_caches()
jax.jit(program).lower(x).compile()  # the same program: loaded from the cache
again = writes.claim()
print(json.dumps({"before": before, "first": first, "again": again,
                  "entries": sorted(compile_cache.cache_entries())}))
"""
    env = {**os.environ, "DRIFTJAX_JAX_CACHE": str(tmp_path / "cache"), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["before"] == [] and report["again"] == []
    assert len(report["first"]) == 1 and report["first"][0].endswith("-cache")
    assert report["first"] == report["entries"] == sorted(
        name for name in os.listdir(tmp_path / "cache") if name.endswith("-cache"))
