"""Training objectives, each ``loss_fn(params, batch, key) -> (loss, metrics)``.

``batch`` is {"obs": Observation, "actions": (B, H, 32) float32 normalized, "dim_mask":
(B, 32) bool, "step_mask": (B, H) bool}; masks may be omitted (all valid). ``metrics`` is a
dict of scalar arrays.
"""

from __future__ import annotations

import functools
from typing import Sequence

from driftjax.drifting import DEFAULT_TEMPERATURES, GEOMETRIES
from driftjax.models.config import ModelConfig
from driftjax.models.policy import METHODS
from driftjax.objectives import common
from driftjax.objectives.drift import drift_loss
from driftjax.objectives.flow import flow_loss
from driftjax.objectives.meanflow import meanflow_loss
from driftjax.objectives.snapflow import snapflow_loss


def make_loss(
    method: str,
    config: ModelConfig,
    *,
    geometry: str = "pdtd",
    num_siblings: int = 8,
    freeze_backbone: bool = False,
    temperatures: Sequence[float] = DEFAULT_TEMPERATURES,
    equalize_gradient: bool = False,
    meanflow_fm_fraction: float = 0.75,
):
    """Builds ``loss_fn(params, batch, key) -> (loss, metrics)`` for one method.

    Args:
      method: "drift" | "flow" | "meanflow" | "snapflow".
      geometry: drifting geometry, "pdtd" | "chunk" | "step" (drift only).
      num_siblings: G, sibling chunks per condition (drift only).
      freeze_backbone: stop gradients into every backbone leaf (Expert-only ablation); the
        backbone's gradient is then exactly zero.
      temperatures: drifting temperatures (drift only).
      equalize_gradient: every drifting group's gradient the field's size, whatever its
        ruler (drift only; not the paper's: ``driftjax.drifting.pdtd_loss``).
      meanflow_fm_fraction: fraction of the batch with r = t (meanflow only).

    Initialising from a flow checkpoint is done on the params, not here: keep them as they
    are (Warm-start; ``models.convert_params`` adds a missing extra MLP) or call
    ``models.reinit_action_expert`` (DriftingVLA's recipe).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if geometry not in GEOMETRIES:
        raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geometry!r}")
    if num_siblings < 2 and method == "drift":
        raise ValueError(f"drifting needs at least 2 siblings, got num_siblings={num_siblings}")
    if method == "drift":
        inner = functools.partial(drift_loss, geometry=geometry, num_siblings=num_siblings, temperatures=temperatures,
                                  equalize_gradient=equalize_gradient)
    elif method == "flow":
        inner = flow_loss
    elif method == "meanflow":
        inner = functools.partial(meanflow_loss, fm_fraction=meanflow_fm_fraction)
    else:
        inner = snapflow_loss

    def loss_fn(params, batch, key):
        common.check_batch(config, batch)
        if freeze_backbone:
            params = common.freeze_backbone(params)
        return inner(params, config, batch, key)

    loss_fn.method = method
    return loss_fn


__all__ = ["make_loss", "drift_loss", "flow_loss", "meanflow_loss", "snapflow_loss"]
