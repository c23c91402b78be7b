"""When each suite's demo-generation rollout is ready to run: the dataset's start.

`driftjax.train` generates the demo dataset one suite after another, each as soon as its
MJX rollout is compiled (`driftjax.envs.generate.start_compiling_generation`, through
`driftjax.compile_cache.start_compiles`). This script starts those compiles exactly as the
dataset does and prints, for every suite, the seconds from the start until its executable
was ready and whether the persistent cache answered it; nothing is generated. Run it twice
on one cache to time the warm start (the grid's GPU sessions load spatial's and object's
programs from the carried `.jaxcache/<card>`, docs/results.md "Running the GPU grid").
``--lower-only order|threads`` times the lowering alone (tracing to StableHLO, no compile),
one suite after another as `start_compiles` does, or each in a thread of its own as it did
before session 46, and records each module's size in characters.

    python benchmarks/generation_ready.py --out results/generation_ready            # cold
    python benchmarks/generation_ready.py --out results/generation_ready --tag warm # again
    python benchmarks/generation_ready.py --out results/generation_ready --lower-only threads

On a 2-core CPU the cold compiles take minutes; ``--cache DIR`` keeps them between runs
(the default is JAX's cache of driftjax, ``$DRIFTJAX_JAX_CACHE`` or ~/.cache/driftjax/jax).

Writes ``<out>/generation_ready_<tag>.json`` (``lower_<order|threads>.json`` with ``--lower-only``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import platform
import time

from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suites", default="all", help="comma-separated suite names, or all (the dataset's order)")
    p.add_argument("--image-size", type=int, default=64, help="camera resolution in pixels (the grid's: 64)")
    p.add_argument("--cache", default=None, help="persistent compilation cache folder")
    p.add_argument("--tag", default="cold", help="names the output file (cold, warm, ...)")
    p.add_argument("--lower-only", choices=("order", "threads"), default=None,
                   help="time the lowering alone: one suite after another, or one thread each")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    name = f"lower_{args.lower_only}.json" if args.lower_only else f"generation_ready_{args.tag}.json"
    if args.cache:
        os.environ["DRIFTJAX_JAX_CACHE"] = args.cache

    t_import = time.perf_counter()
    import jax  # noqa: PLC0415 (after the cache folder is chosen)

    from driftjax.compile_cache import enable_compilation_cache, persistent_cache_hits  # noqa: PLC0415
    from driftjax.envs import generate, tabletop  # noqa: PLC0415

    cache = enable_compilation_cache()
    suites = tabletop.SUITE_NAMES if args.suites == "all" else tuple(args.suites.split(","))
    unknown = [s for s in suites if s not in tabletop.SUITE_NAMES]
    if unknown:
        raise SystemExit(f"--suites: unknown {unknown}; expected names from {tabletop.SUITE_NAMES} or all")
    out = output_dir(args.out, name)  # after the checks: a refused run leaves no folder behind
    device = jax.devices()[0].device_kind
    print(f"imports {time.perf_counter() - t_import:.1f} s; cache {cache}; {device}", flush=True)

    if args.lower_only:
        report = time_lowering(generate.generation_jobs(suites, args.image_size), suites, args.lower_only)
        report.update(image_size=args.image_size, device=device, cpus=os.cpu_count())
        (out / name).write_text(json.dumps(report, indent=1) + "\n")
        return report

    t0 = time.perf_counter()
    hits0 = persistent_cache_hits()
    futures = generate.start_compiling_generation(suites, args.image_size)
    started = time.perf_counter() - t0  # the suites' set-up, on the caller's thread
    # Its initial-state samplers are compiled programs too; the rollouts take 10 s or more to
    # lower, so none of theirs has reached the cache by now.
    setup_hits = persistent_cache_hits() - hits0
    done_at = {}
    for suite, future in futures.items():  # the moment each is ready, not when it is asked for
        future.add_done_callback(lambda _, suite=suite: done_at.setdefault(suite, time.perf_counter() - t0))
    ready = {}
    for suite, future in futures.items():
        executable = future.result()
        ready[suite] = {"ready_s": round(done_at.get(suite, time.perf_counter() - t0), 1),
                        "compiled": executable is not None}
        print(f"{suite}: ready at {ready[suite]['ready_s']:.1f} s", flush=True)
    report = {
        "tag": args.tag, "suites": list(suites), "image_size": args.image_size,
        "device": device, "host": platform.node(), "cpus": os.cpu_count(),
        "setup_s": round(started, 1), "ready": ready,
        "rollouts_from_cache": persistent_cache_hits() - hits0 - setup_hits,  # of len(suites)
        "setup_programs_from_cache": setup_hits,
        "all_ready_s": round(time.perf_counter() - t0, 1),
    }
    print(f"set-up {report['setup_s']} s; all ready at {report['all_ready_s']} s; "
          f"{report['rollouts_from_cache']} of {len(suites)} rollouts from the persistent cache", flush=True)
    (out / name).write_text(json.dumps(report, indent=1) + "\n")
    return report


def time_lowering(jobs: list, suites: tuple, how: str) -> dict:
    """Lowers ``jobs`` (`generate.generation_jobs`) in order or one thread each; returns when
    each was lowered (s from the start) and its module's size in characters."""
    def lower(job):
        fn, example = job
        text = fn.lower(*example).as_text()
        return round(time.perf_counter() - t0, 1), len(text)

    t0 = time.perf_counter()
    if how == "order":
        done = [lower(job) for job in jobs]
    else:
        with concurrent.futures.ThreadPoolExecutor(len(jobs)) as pool:
            done = list(pool.map(lower, jobs))
    report = {"lowering": how, "suites": list(suites),
              "lowered_s": {s: d[0] for s, d in zip(suites, done)},
              "module_chars": {s: d[1] for s, d in zip(suites, done)}}
    for s, (at, chars) in zip(suites, done):
        print(f"{s}: lowered at {at:.1f} s ({chars:,} characters)", flush=True)
    return report


if __name__ == "__main__":
    main()
