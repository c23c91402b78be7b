"""Check a LeRobot dataset and compute its norm stats from the command line.

    python -m driftjax.data check PATH [--feature_map libero|lerobot]
    python -m driftjax.data stats PATH --out norm_stats.json [--feature_map ...]

`check` opens (and so validates) the dataset and prints its layout and feature mapping;
it exits with status 1 and the error naming the file on a malformed dataset.
"""

from __future__ import annotations

import argparse
import sys

from driftjax.data.features import open_dataset
from driftjax.data.lerobot import DatasetError
from driftjax.data.normalize import compute_norm_stats, save_norm_stats


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m driftjax.data", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("check", "stats"):
        s = sub.add_parser(name)
        s.add_argument("path")
        s.add_argument("--feature_map", default=None)
        s.add_argument("--min_episode_length", type=int, default=1)
        if name == "stats":
            s.add_argument("--out", required=True)
    args = p.parse_args(argv)
    try:
        ds, fm = open_dataset(args.path, args.feature_map, min_episode_length=args.min_episode_length)
    except (DatasetError, KeyError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.cmd == "check":
        lengths = [e.length for e in ds.episodes]
        print(f"{ds.root}: LeRobot {ds.version}, {ds.fps:g} fps, {ds.num_episodes} episodes, "
              f"{ds.num_frames} frames (episode length {min(lengths)}..{max(lengths)}), {len(ds.tasks)} tasks")
        for key, spec in ds.features.items():
            print(f"  {key:32s} {spec['dtype']:8s} {list(spec['shape'])}")
        print(f"feature map {fm.name!r}: cameras {list(fm.cameras)}, state {fm.state!r}, actions {fm.actions!r}")
    else:
        path = save_norm_stats(compute_norm_stats(ds, fm), args.out)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
