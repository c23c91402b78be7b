"""Tiny random LeRobot datasets for tests and smoke runs (no simulator needed)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from driftjax.data.lerobot import V21, LeRobotWriter

_NAMES = {
    "libero": {"cameras": ("image", "wrist_image"), "state": "state", "actions": "actions"},
    "lerobot": {
        "cameras": ("observation.images.base", "observation.images.wrist"),
        "state": "observation.state",
        "actions": "action",
    },
}


def synthetic_features(naming: str = "libero", image_size: int = 32, state_dim: int = 8, action_dim: int = 7):
    """LeRobot feature specs with LIBERO (`image`, ...) or LeRobot (`observation.*`) names."""
    names = _NAMES[naming]
    feats = {
        cam: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channel"]}
        for cam in names["cameras"]
    }
    feats[names["state"]] = {"dtype": "float32", "shape": (state_dim,), "names": [names["state"]]}
    feats[names["actions"]] = {"dtype": "float32", "shape": (action_dim,), "names": [names["actions"]]}
    return feats


def synthetic_episode(
    rng: np.random.Generator, length: int, features, episode: int = 0
) -> dict[str, np.ndarray]:
    """Random frames for `features`. Vectors encode (episode, frame) in their first two
    dims (state: e + t/1000, actions: t) so tests can tell rows apart."""
    frames = {}
    t = np.arange(length, dtype=np.float32)
    for key, spec in features.items():
        shape = tuple(spec["shape"])
        if spec["dtype"] == "image":
            frames[key] = rng.integers(0, 256, (length, *shape), dtype=np.uint8)
        else:
            x = rng.normal(size=(length, *shape)).astype(spec["dtype"])
            x[:, 0] = episode + t / 1000.0
            if shape[0] > 1:
                x[:, 1] = t
            frames[key] = x
    return frames


def write_synthetic_dataset(
    root: str | os.PathLike,
    *,
    lengths: Sequence[int] = (12, 7, 20, 5),
    naming: str = "libero",
    version: str = V21,
    image_size: int = 32,
    state_dim: int = 8,
    action_dim: int = 7,
    fps: int = 10,
    seed: int = 0,
    tasks: Sequence[str] = ("pick up the red cube", "put the bowl on the plate"),
) -> Path:
    """Writes a random dataset (episode e has `lengths[e]` frames, task `tasks[e % len]`)."""
    rng = np.random.default_rng(seed)
    feats = synthetic_features(naming, image_size, state_dim, action_dim)
    with LeRobotWriter(root, fps=fps, features=feats, robot_type="synthetic", version=version) as w:
        for e, length in enumerate(lengths):
            w.add_episode(synthetic_episode(rng, int(length), feats, e), tasks[e % len(tasks)])
    return Path(root)
