"""What a train step costs, one config variant against another: XLA's flops and bytes, and time.

Each variant is driftjax's real train step (``driftjax.train.build_training``) for the
LIBERO recipe's config at one preset, G, batch and camera size, plus the variant's own
config overrides. Its cost is read from the compiled program (``cost_analysis``: flops and
bytes accessed, which do not depend on how busy the machine is) and timed (the median of
``--steps`` steps after one warm-up step, which does). Ratios are to the first variant.

First use: the Expert-only ablation freezes the backbone, so XLA drops the backbone's
backward pass, and the paper grid's sizing needs to know by how much (docs/results.md,
"Running the GPU grid"). The default variants are exactly that pair:

    python benchmarks/step_cost.py --preset small --image-size 64 --batch 8 --out DIR
    python benchmarks/step_cost.py --variant joint --variant frozen:train.freeze_backbone=True \\
        --variant flow:method=flow --out DIR

A variant is ``NAME`` or ``NAME:KEY=VALUE,KEY=VALUE`` (config keys without ``config.``).
Writes ``<out>/step_cost.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path
from train_throughput import environment, synthetic_batch, time_steps, training_config

DEFAULT_VARIANTS = ("joint", "expert-only:train.freeze_backbone=True")


def parse_variant(text: str) -> tuple[str, tuple[str, ...]]:
    """``NAME[:KEY=VALUE,...]`` -> (name, ``--config.KEY=VALUE`` flags)."""
    name, _, overrides = text.partition(":")
    if not name:
        raise SystemExit(f"--variant {text!r}: needs a name before the overrides")
    flags = []
    for item in filter(None, overrides.split(",")):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise SystemExit(f"--variant {text!r}: {item!r} is not KEY=VALUE")
        flags.append(f"--config.{key}={value}")
    return name, tuple(flags)


def step_cost(preset: str, *, siblings: int, batch: int, dtype: str, image_size: int, extra: tuple[str, ...],
              steps: int) -> dict:
    """One variant's train step on the first device: compile time, XLA's flops and bytes
    accessed per step, and the median seconds per step (``steps`` timed after one)."""
    import jax

    from driftjax import sharding, train

    # The variant's flags come after training_config's own, so a `method=...` of its wins.
    config, model_config = training_config(preset, method="drift", siblings=siblings, batch=batch, dtype=dtype,
                                           image_size=image_size, extra=extra)
    mesh = sharding.make_mesh(1, devices=[jax.local_devices()[0]])
    parts = train.build_training(config, model_config, mesh)
    state = parts.init_state()
    data = sharding.global_batch_from_local(synthetic_batch(model_config, batch), mesh)
    t0 = time.perf_counter()
    compiled = parts.step_fn.lower(state, data).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost  # one dict per device in older JAX
    _, times, metrics = time_steps(compiled, state, data, warmup=1, steps=steps)
    return {"compile_s": compile_s, "flops": float(cost.get("flops", float("nan"))),
            "bytes_accessed": float(cost.get("bytes accessed", float("nan"))),
            "step_s": statistics.median(times), "step_times_s": times, "loss": float(metrics["loss"])}


def with_ratios(results: list[dict]) -> list[dict]:
    """Each variant's flops, bytes and step time over the first variant's."""
    base = results[0]
    for r in results:
        r["ratio"] = {k: r[k] / base[k] if base[k] else float("nan") for k in ("flops", "bytes_accessed", "step_s")}
    return results


def table(results: list[dict]) -> str:
    head = "| variant | GFLOP / step | GB accessed / step | step (s) | flops ratio | bytes ratio | time ratio |"
    lines = [head, "|" + "---|" * 7]
    for r in results:
        q = r["ratio"]
        lines.append(f"| {r['variant']} | {r['flops'] / 1e9:.1f} | {r['bytes_accessed'] / 1e9:.2f} | {r['step_s']:.3f} | "
                     f"{q['flops']:.2f} | {q['bytes_accessed']:.2f} | {q['step_s']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for step_cost.json")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--image-size", type=int, default=64, help="camera size in pixels (0: the preset's own)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--siblings", type=int, default=8, help="G (drift variants)")
    ap.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"))
    ap.add_argument("--steps", type=int, default=3, help="timed steps per variant, after one warm-up step")
    ap.add_argument("--variant", action="append", help=f"NAME[:KEY=VALUE,...], repeatable (default: {DEFAULT_VARIANTS})")
    args = ap.parse_args(argv)
    out = output_dir(args.out, "step_cost.json")
    variants = [parse_variant(v) for v in (args.variant or DEFAULT_VARIANTS)]
    if len({name for name, _ in variants}) != len(variants):
        raise SystemExit("--variant names must differ")
    results = []
    for name, extra in variants:
        print(f"{name}: compiling and timing ({' '.join(extra) or 'the recipe as it is'}) ...", flush=True)
        results.append({"variant": name, "overrides": list(extra),
                        **step_cost(args.preset, siblings=args.siblings, batch=args.batch, dtype=args.dtype,
                                    image_size=args.image_size, extra=extra, steps=args.steps)})
    with_ratios(results)
    report = {"preset": args.preset, "image_size": args.image_size, "batch": args.batch, "siblings": args.siblings,
              "dtype": args.dtype, "environment": environment(), "variants": results}
    (out / "step_cost.json").write_text(json.dumps(report, indent=2))
    print(table(results))
    print(f"wrote {out / 'step_cost.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
