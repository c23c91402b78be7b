"""Which dataset columns are the cameras, the state and the actions.

Datasets name their columns differently; the rest of the pipeline speaks canonical names
only: `cameras` (ordered list of image columns), `state`, `actions`, and `prompt` (the task
string of the frame, from the task table). Two naming conventions are recognized:

  libero   openpi's LIBERO conversion: `image` (agent view), `wrist_image`, `state` (8),
           `actions` (7).
  lerobot  LeRobot's standard: `observation.images.*` (or `observation.image`),
           `observation.state`, `action`.

`detect_feature_map(features)` picks the one that fits; pass `override` (a name above, a
`FeatureMap`, or a dict of its fields) for anything else.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any


@dataclasses.dataclass(frozen=True)
class FeatureMap:
    """Dataset column names of the canonical features.

    Attributes:
      name: the convention's name (for logs and errors).
      cameras: image/video columns, in the order the model sees them (base view first).
      state: proprioceptive state column, (D_s,) per frame.
      actions: action column, (D_a,) per frame.
    """

    name: str
    cameras: tuple[str, ...]
    state: str
    actions: str

    def check(self, features: Mapping[str, Mapping[str, Any]], where: str = "dataset") -> FeatureMap:
        """Raises KeyError naming what is absent from `features`; returns self."""
        missing = [c for c in (*self.cameras, self.state, self.actions) if c not in features]
        if missing:
            raise KeyError(
                f"{where}: feature map {self.name!r} needs column(s) {missing}; the dataset has "
                f"{sorted(features)}"
            )
        for cam in self.cameras:
            if features[cam].get("dtype") not in ("image", "video"):
                raise KeyError(f"{where}: camera column {cam!r} has dtype {features[cam].get('dtype')!r}, not image/video")
        return self


LIBERO = FeatureMap(name="libero", cameras=("image", "wrist_image"), state="state", actions="actions")


def lerobot_map(features: Mapping[str, Mapping[str, Any]]) -> FeatureMap:
    """LeRobot's standard names; cameras are every `observation.image*` column, in order."""
    cams = tuple(
        k
        for k, s in features.items()
        if (k.startswith("observation.images.") or k == "observation.image")
        and s.get("dtype") in ("image", "video")
    )
    return FeatureMap(name="lerobot", cameras=cams, state="observation.state", actions="action")


def detect_feature_map(
    features: Mapping[str, Mapping[str, Any]],
    override: str | FeatureMap | Mapping[str, Any] | None = None,
    where: str = "dataset",
) -> FeatureMap:
    """The feature map for a dataset's `features` (meta/info.json), checked against them.

    Args:
      features: name -> spec, as in meta/info.json.
      override: "libero" / "lerobot", a FeatureMap, or a dict with `cameras`, `state`,
        `actions` (and optionally `name`); None auto-detects.
      where: what to name in errors (e.g. the dataset root).
    """
    if isinstance(override, FeatureMap):
        return override.check(features, where)
    if isinstance(override, Mapping):
        fields = dict(override)
        fields.setdefault("name", "custom")
        fields["cameras"] = tuple(fields.get("cameras", ()))
        return FeatureMap(**fields).check(features, where)
    if override == "libero":
        return LIBERO.check(features, where)
    if override == "lerobot":
        fm = lerobot_map(features)
        if not fm.cameras:
            raise KeyError(f"{where}: no observation.images.* camera columns in {sorted(features)}")
        return fm.check(features, where)
    if override is not None:
        raise ValueError(f"unknown feature map {override!r}; use 'libero', 'lerobot', a FeatureMap or a dict")
    if all(k in features for k in ("state", "actions", "image")):
        cams = tuple(c for c in LIBERO.cameras if c in features)  # wrist view is optional
        return dataclasses.replace(LIBERO, cameras=cams).check(features, where)
    fm = lerobot_map(features)
    if fm.state in features and fm.actions in features and fm.cameras:
        return fm.check(features, where)
    raise KeyError(
        f"{where}: cannot tell which columns are cameras/state/actions from {sorted(features)}; "
        "expected LIBERO names (image, wrist_image, state, actions) or LeRobot names "
        "(observation.images.*, observation.state, action). Pass a feature map override, e.g. "
        "{'cameras': [...], 'state': ..., 'actions': ...}."
    )


def open_dataset(root, feature_map=None, **kwargs):
    """Opens a LeRobot dataset loading only the columns the policy uses.

    The feature map is decided from meta/info.json first, so unused cameras (or a video
    column nobody needs) are neither read nor decoded.

    Args:
      root: dataset directory.
      feature_map: override for `detect_feature_map`.
      **kwargs: passed to `LeRobotDataset` (e.g. `min_episode_length`).
    Returns:
      (dataset, feature_map).
    """
    from driftjax.data.lerobot import STANDARD_FEATURES, LeRobotDataset, read_info  # noqa: PLC0415

    info = read_info(root)
    declared = {k: v for k, v in info["features"].items() if k not in STANDARD_FEATURES}
    fm = detect_feature_map(declared, feature_map, where=str(root))
    ds = LeRobotDataset(root, keys=[*fm.cameras, fm.state, fm.actions], **kwargs)
    return ds, fm
