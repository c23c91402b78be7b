"""Quantile normalization of state and actions, as in openpi's pi0.5 recipes.

    normalize(x)   = (x - q01) / (q99 - q01) * 2 - 1        (the 1st..99th percentile -> [-1, 1])
    unnormalize(y) = (y + 1) / 2 * (q99 - q01) + q01

Statistics are computed once per dataset over every frame (`compute_norm_stats`), saved
beside the checkpoint (`save_norm_stats`) and reused at inference (`load_norm_stats`), so a
policy always sees the scaling it was trained with. The JSON layout is openpi's
(`{"norm_stats": {"state": {"mean", "std", "q01", "q99"}, "actions": {...}}}`), so stats
files from either project load in the other.

A dimension with q99 == q01 (a constant joint, an unused gripper) would divide by zero; it
is instead only centred (x - q01, i.e. 0 for the constant value) and unnormalizes exactly.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

# Ranges below this are treated as constant (no scaling).
_MIN_RANGE = 1e-6


@dataclasses.dataclass(frozen=True)
class FeatureStats:
    """Per-dimension statistics of one feature, each (D,) float32."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    def to_json(self) -> dict[str, list[float]]:
        return {k: np.asarray(getattr(self, k), np.float64).tolist() for k in ("mean", "std", "q01", "q99")}

    @classmethod
    def from_json(cls, d: Mapping[str, list[float]]) -> FeatureStats:
        arrs = {k: np.asarray(d[k], np.float32).reshape(-1) for k in ("mean", "std", "q01", "q99")}
        if len({a.shape for a in arrs.values()}) != 1:
            raise ValueError(f"norm stats entries differ in length: { {k: a.shape for k, a in arrs.items()} }")
        return cls(**arrs)

    @property
    def dim(self) -> int:
        return int(self.q01.shape[0])


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Statistics per canonical feature ("state", "actions")."""

    features: Mapping[str, FeatureStats]

    def __getitem__(self, key: str) -> FeatureStats:
        try:
            return self.features[key]
        except KeyError:
            raise KeyError(f"no norm stats for {key!r}; have {sorted(self.features)}") from None

    def __contains__(self, key: str) -> bool:
        return key in self.features

    def to_json(self) -> dict:
        return {"norm_stats": {k: v.to_json() for k, v in self.features.items()}}

    @classmethod
    def from_json(cls, d: Mapping) -> NormStats:
        body = d.get("norm_stats", d)
        return cls({k: FeatureStats.from_json(v) for k, v in body.items()})


def feature_stats(x: np.ndarray) -> FeatureStats:
    """Stats of samples `x` (N, D) (exact quantiles; N of a few million is fine)."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    if len(x) == 0:
        raise ValueError("cannot compute norm stats of zero samples")
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    return FeatureStats(
        mean=x.mean(0).astype(np.float32),
        std=x.std(0).astype(np.float32),
        q01=q01.astype(np.float32),
        q99=q99.astype(np.float32),
    )


def compute_norm_stats(dataset, feature_map=None) -> NormStats:
    """Stats of the state and action columns over every frame of `dataset`.

    Args:
      dataset: a `LeRobotDataset`.
      feature_map: a `FeatureMap` or override for `detect_feature_map`; None auto-detects.
    Returns:
      NormStats with entries "state" and "actions" (raw, unpadded dimensions).
    """
    from driftjax.data.features import detect_feature_map  # noqa: PLC0415 (avoid a cycle)

    fm = detect_feature_map(dataset.features, feature_map, where=str(dataset.root))
    return NormStats(
        {
            "state": feature_stats(dataset.numeric(fm.state)),
            "actions": feature_stats(dataset.numeric(fm.actions)),
        }
    )


def save_norm_stats(stats: NormStats, path: str | os.PathLike) -> Path:
    """Writes `stats` as JSON (openpi's layout); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(stats.to_json(), indent=2))
    return path


def load_norm_stats(path: str | os.PathLike) -> NormStats:
    """Reads stats written by `save_norm_stats` (or openpi's norm_stats.json)."""
    path = Path(path)
    try:
        return NormStats.from_json(json.loads(path.read_text()))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: norm stats file is missing") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a norm stats file ({e})") from None


def _scale(stats: FeatureStats, dim: int):
    """(lo, mid, half) of the first `dim` dims; degenerate ranges get half = 1."""
    if dim > stats.dim:
        raise ValueError(f"array has {dim} dims but the stats cover {stats.dim}")
    q01, q99 = stats.q01[:dim].astype(np.float32), stats.q99[:dim].astype(np.float32)
    mid = (q01 + q99) / 2
    half = (q99 - q01) / 2
    degenerate = half < _MIN_RANGE / 2
    return np.where(degenerate, q01, mid).astype(np.float32), np.where(degenerate, 1.0, half).astype(np.float32)


def normalize(x, stats: FeatureStats):
    """(..., D) raw -> (..., D) float32 with the q01..q99 range mapped to [-1, 1].

    `x` may be a numpy or a jax array (also inside `jit`: the stats are constants), so the
    loader, the server and the on-device evaluator share one definition. D may be smaller
    than the stats' dimension (the first D are used) but not larger: pad after normalizing.
    """
    if not hasattr(x, "shape"):
        x = np.asarray(x, np.float32)
    centre, half = _scale(stats, x.shape[-1])
    return (x.astype(np.float32) - centre) / half


def unnormalize(y, stats: FeatureStats):
    """Inverse of `normalize` (numpy or jax). `y` may carry padding dims beyond the stats'
    D: they are dropped, so `unnormalize(model_actions, stats)` turns (..., 32) model
    output into (..., D) raw actions."""
    if not hasattr(y, "shape"):
        y = np.asarray(y, np.float32)
    y = y[..., : stats.dim].astype(np.float32)
    centre, half = _scale(stats, y.shape[-1])
    return y * half + centre
