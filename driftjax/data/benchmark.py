"""Loader throughput on a LIBERO-shaped synthetic dataset (256² PNG, 2 cameras -> 224²).

    python -m driftjax.data.benchmark --out /tmp/bench_data [--frames 600] [--batch 32]

Prints a table and writes `loader_throughput.json` under --out: samples/s when the loader
is drained as fast as it can go (cold: PNG decode + resize every sample; warm: second
epoch from the resized-image cache) for several worker counts, and how long `next()`
blocks while the caller spends `--step_ms` per step (what the accelerator would wait).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from driftjax.data.lerobot import LeRobotDataset, LeRobotWriter
from driftjax.data.loader import DataLoader
from driftjax.data.synthetic import synthetic_features


def _render_like(rng: np.random.Generator, t: int, size: int) -> np.ndarray:
    """Flat-shaded boxes on a gradient: compresses and decodes like simulator renders."""
    yy, xx = np.mgrid[:size, :size]
    img = np.stack([(yy // 2) % 256, np.full_like(yy, 90), (xx // 3) % 256], -1).astype(np.uint8)
    for _ in range(4):
        y, x = rng.integers(0, size - 40, 2)
        img[y : y + 40, x + t % 8 : x + t % 8 + 30] = rng.integers(0, 256, 3)
    return img


def write_dataset(root: Path, frames: int, size: int = 256, episode_len: int = 100) -> Path:
    feats = synthetic_features("libero", image_size=size)
    rng = np.random.default_rng(0)
    with LeRobotWriter(root, fps=10, features=feats, robot_type="panda") as w:
        for e in range(max(1, frames // episode_len)):
            imgs = np.stack([_render_like(rng, t, size) for t in range(episode_len)])
            w.add_episode(
                {
                    "image": imgs,
                    "wrist_image": imgs[:, ::-1].copy(),
                    "state": rng.normal(size=(episode_len, 8)).astype(np.float32),
                    "actions": rng.normal(size=(episode_len, 7)).astype(np.float32),
                },
                f"task {e % 3}",
            )
    return root


def _drain(loader: DataLoader, n: int) -> float:
    it = iter(loader)
    next(it)  # thread start-up
    t0 = time.perf_counter()
    for _ in range(n):
        next(it)
    return (time.perf_counter() - t0) / n


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--image_size", type=int, default=224)
    p.add_argument("--workers", default="1,4,8")
    p.add_argument("--step_ms", type=float, default=100.0)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"frames": args.frames, "batch": args.batch, "image_size": args.image_size,
                     "cpus": os.cpu_count(), "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        root = write_dataset(Path(tmp) / "ds", args.frames)
        results["write_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ds = LeRobotDataset(root)
        results["open_s"] = time.perf_counter() - t0
        per_epoch = ds.num_frames // args.batch
        common = dict(batch_size=args.batch, horizon=10, seed=0, image_size=args.image_size, num_cameras=3)
        print(f"{'workers':>7} {'cold samples/s':>15} {'warm samples/s':>15} {'wait ms @' + str(int(args.step_ms)) + 'ms step':>22}")
        for workers in [int(w) for w in args.workers.split(",")]:
            cold = _drain(DataLoader(ds, num_workers=workers, cache_images=False, prefetch=4, **common), per_epoch - 1)
            warm_loader = DataLoader(ds, num_workers=workers, cache_images=True, prefetch=4, **common)
            _drain(warm_loader, per_epoch - 1)  # fills the cache
            warm_loader.load_state_dict({"epoch": 1, "index": 0})
            warm = _drain(warm_loader, per_epoch - 1)
            # Simulated training: the caller works step_ms per batch; measure time blocked in next().
            it = iter(DataLoader(ds, num_workers=workers, cache_images=False, prefetch=2, **common))
            next(it)
            waits = []
            for _ in range(min(per_epoch - 1, 10)):
                time.sleep(args.step_ms / 1e3)
                t0 = time.perf_counter()
                next(it)
                waits.append(time.perf_counter() - t0)
            row = {
                "workers": workers,
                "cold_samples_per_s": args.batch / cold,
                "warm_samples_per_s": args.batch / warm,
                "mean_wait_ms": 1e3 * float(np.mean(waits)),
            }
            results["runs"].append(row)
            print(f"{workers:>7} {row['cold_samples_per_s']:>15.0f} {row['warm_samples_per_s']:>15.0f} {row['mean_wait_ms']:>22.1f}")
    (out / "loader_throughput.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {out / 'loader_throughput.json'}")


if __name__ == "__main__":
    main()
