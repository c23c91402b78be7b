"""Per-Dimension Temporal Drifting (PDTD) and the DBP chunk / step geometries.

The objective of DriftingVLA (paper Sec. IV-C, Eqs. 27-35). A batch of G generated sibling
chunks per condition and one demonstrated chunk are reorganised into *drifting groups*:

* ``"pdtd"``  - one group per action channel d; its coordinates are that channel's H-step
  trajectory (the paper's method);
* ``"chunk"`` - a single group holding all H*D coordinates (DBP chunk-wise drifting);
* ``"step"``  - one group per timestep h holding its D channels (DBP step-wise drifting).

Inside every group the drifting field is built from scratch: a distance ruler, coordinate
normalisation, bidirectionally normalised affinities at several temperatures, attraction to
the demonstration balanced against repulsion from the siblings, and a per-temperature RMS
normalisation of the force. Each generated sample is then regressed onto the frozen target
``x_bar + V``. Every statistic is under ``stop_gradient``: the gradient reaches ``generated``
only through ``x_bar = x / eta``.

All groups are processed at once (the group axis is vmapped), so the cost does not grow as a
Python loop over D or H. Masked coordinates (padded action channels, steps past an episode's
end) take no part in any statistic and receive exactly zero gradient.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

GEOMETRIES = ("pdtd", "chunk", "step")
DEFAULT_TEMPERATURES = (0.02, 0.05, 0.2)

# Numerical floors of the public reference implementation (DESIGN.md, "the drifting field").
_SQ_DIST_FLOOR = 1e-8  # squared distances, before the sqrt
_RULER_FLOOR = 1e-3  # ruler s and coordinate scale eta
_SELF_PENALTY = 100.0  # added to a sibling's normalised distance to itself
_AFFINITY_FLOOR = 1e-6  # product of the two softmaxes, before the sqrt
_RMS_FLOOR = 1e-8  # per-temperature force RMS


def _to_groups(x: jax.Array, geometry: str) -> jax.Array:
    """Moves the group axis first and flattens each group's coordinates.

    Args:
      x: (..., H, D) with any leading axes.
    Returns:
      (num_groups, ..., S): pdtd -> (D, ..., H); chunk -> (1, ..., H*D); step -> (H, ..., D).
    """
    lead = x.shape[:-2]
    horizon, dims = x.shape[-2:]
    if geometry == "pdtd":
        return jnp.moveaxis(x, -1, 0)
    if geometry == "chunk":
        return x.reshape((1, *lead, horizon * dims))
    if geometry == "step":
        return jnp.moveaxis(x, -2, 0)
    raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geometry!r}")


def affinity_coefficients(norm_dist: jax.Array, rho: float) -> jax.Array:
    """Signed attraction/repulsion coefficients alpha at one temperature (paper Eqs. 29-32).

    Args:
      norm_dist: (..., G, G+1) normalised distances from each of G siblings to its references
        (the G siblings, then the demonstration), with the self-penalty already added.
      rho: temperature.
    Returns:
      (..., G, G+1) coefficients: negative on the siblings, positive on the demonstration;
      every row sums to zero (cross-side mass coupling).
    """
    num_siblings = norm_dist.shape[-2]
    logits = -norm_dist / rho
    to_refs = jax.nn.softmax(logits, axis=-1)  # each sibling over its references
    to_sibs = jax.nn.softmax(logits, axis=-2)  # each reference over competing siblings
    affinity = jnp.sqrt(jnp.maximum(to_refs * to_sibs, _AFFINITY_FLOOR))
    neg, pos = affinity[..., :num_siblings], affinity[..., num_siblings:]
    return jnp.concatenate(
        [-neg * jnp.sum(pos, -1, keepdims=True), pos * jnp.sum(neg, -1, keepdims=True)],
        axis=-1,
    )


def _group_field(
    x: jax.Array, y: jax.Array, mask: jax.Array, temperatures: Sequence[float]
) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
    """The drifting field of one group (everything here is treated as a constant).

    Args:
      x: (B, G, S) generated siblings, float32, zero where masked.
      y: (B, S) demonstrations, float32, zero where masked.
      mask: (B, S) bool, valid coordinates of each sample.
      temperatures: the bandwidths rho.
    Returns:
      field: (B, G, S) V in normalised coordinates, zero where masked.
      eta: () the coordinate scale of this group.
      stats: ``ruler`` () and ``energy`` (num_temperatures,) = mean F^2 before normalisation;
        ``demo_weight`` (num_temperatures,) the demonstration's mean softmax weight among a
        sibling's references (near 0: the siblings mostly see each other, and the
        attraction sits at the affinity floor); ``demo_distance_ratio`` () the mean
        sibling-to-demonstration distance over the mean sibling-to-sibling distance (0 for
        G = 1): far above 1 means the siblings are a tight cluster away from the demo.
    """
    num_siblings = x.shape[1]
    maskf = mask.astype(jnp.float32)
    sample_valid = jnp.any(mask, axis=-1).astype(jnp.float32)  # (B,)
    num_valid_samples = jnp.maximum(jnp.sum(sample_valid), 1.0)
    coords_per_sample = jnp.sum(maskf, axis=-1)  # (B,)
    num_valid_coords = jnp.maximum(num_siblings * jnp.sum(coords_per_sample), 1.0)

    # References of condition i: its G siblings (u < G) and its demonstration (u = G).
    refs = jnp.concatenate([x, y[:, None, :]], axis=1)  # (B, G+1, S)
    diff = x[:, :, None, :] - refs[:, None, :, :]  # (B, G, G+1, S)
    sq_dist = jnp.sum(diff * diff * maskf[:, None, None, :], axis=-1)
    dist = jnp.sqrt(jnp.maximum(sq_dist, _SQ_DIST_FLOOR))  # (B, G, G+1)

    # Ruler: mean generated-to-reference distance over the samples where the group is valid.
    per_sample_mean = jnp.mean(dist, axis=(1, 2))
    ruler = jnp.sum(per_sample_mean * sample_valid) / num_valid_samples
    mean_coords = jnp.sum(coords_per_sample * sample_valid) / num_valid_samples
    eta = jnp.maximum(ruler / jnp.sqrt(jnp.maximum(mean_coords, 1.0)), _RULER_FLOOR)

    norm_dist = dist / jnp.maximum(ruler, _RULER_FLOOR)
    self_pairs = jnp.eye(num_siblings, num_siblings + 1, dtype=jnp.float32)
    norm_dist = norm_dist + _SELF_PENALTY * self_pairs[None]

    # Diagnostics of the field's geometry (not used by the field itself).
    to_demo = jnp.mean(dist[:, :, num_siblings], axis=1)  # (B,)
    if num_siblings > 1:
        off_diagonal = 1.0 - self_pairs[:, :num_siblings]
        to_sibs_mean = jnp.sum(dist[:, :, :num_siblings] * off_diagonal, axis=(1, 2)) / jnp.sum(off_diagonal)
        demo_distance_ratio = jnp.sum(to_demo * sample_valid) / jnp.maximum(
            jnp.sum(to_sibs_mean * sample_valid), _RULER_FLOOR)
    else:
        demo_distance_ratio = jnp.zeros((), jnp.float32)

    x_bar = x / eta
    refs_bar = refs / eta
    field = jnp.zeros_like(x)
    energies, demo_weights = [], []
    for rho in temperatures:
        demo_share = jax.nn.softmax(-norm_dist / rho, axis=-1)[:, :, num_siblings]  # (B, G)
        demo_weights.append(jnp.sum(jnp.mean(demo_share, axis=1) * sample_valid) / num_valid_samples)
        coeff = affinity_coefficients(norm_dist, rho)  # (B, G, G+1)
        # F_g = sum_u coeff_gu (y_u - x_g), written without materialising the differences.
        force = jnp.einsum("bgu,bus->bgs", coeff, refs_bar)
        force = force - jnp.sum(coeff, -1, keepdims=True) * x_bar
        force = force * maskf[:, None, :]
        energy = jnp.sum(force * force) / num_valid_coords
        energies.append(energy)
        field = field + force / jnp.maximum(jnp.sqrt(energy), _RMS_FLOOR)
    return field, eta, {"ruler": ruler, "energy": jnp.stack(energies), "demo_weight": jnp.stack(demo_weights),
                        "demo_distance_ratio": demo_distance_ratio}


def drift_field(
    generated: jax.Array,
    demo: jax.Array,
    mask: jax.Array,
    *,
    geometry: str = "pdtd",
    temperatures: Sequence[float] = DEFAULT_TEMPERATURES,
) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
    """The drifting field V of every generated coordinate, in normalised units.

    Args:
      generated: (B, G, H, D) float32 siblings, zero where masked.
      demo: (B, H, D) float32 demonstrations, zero where masked.
      mask: (B, H, D) bool valid coordinates.
      geometry: "pdtd" | "chunk" | "step".
      temperatures: bandwidths rho.
    Returns:
      field: (B, G, H, D) V (zero where masked).
      eta: (H, D) the scale of the group each coordinate belongs to.
      stats: per group, ``ruler`` (K,), ``energy`` (K, num_temperatures), ``demo_weight``
        (K, num_temperatures) and ``demo_distance_ratio`` (K,) (see `_group_field`).
    """
    horizon, dims = generated.shape[-2:]
    x = _to_groups(generated, geometry)  # (K, B, G, S)
    y = _to_groups(demo, geometry)  # (K, B, S)
    m = _to_groups(mask, geometry)  # (K, B, S)
    group_fn = jax.vmap(lambda a, b, c: _group_field(a, b, c, tuple(temperatures)))
    field_k, eta_k, stats = group_fn(x, y, m)
    field = _from_groups(field_k, geometry, horizon, dims)
    eta = _eta_per_coordinate(eta_k, geometry, horizon, dims)
    return field, eta, stats


def _from_groups(xk: jax.Array, geometry: str, horizon: int, dims: int) -> jax.Array:
    """Inverse of `_to_groups` for (K, B, G, S) arrays -> (B, G, H, D)."""
    if geometry == "pdtd":
        return jnp.moveaxis(xk, 0, -1)
    if geometry == "chunk":
        return xk[0].reshape((*xk.shape[1:-1], horizon, dims))
    return jnp.moveaxis(xk, 0, -2)


def _eta_per_coordinate(eta_k: jax.Array, geometry: str, horizon: int, dims: int) -> jax.Array:
    """(K,) group scales -> (H, D) scale of each coordinate."""
    if geometry == "pdtd":
        return jnp.broadcast_to(eta_k[None, :], (horizon, dims))
    if geometry == "chunk":
        return jnp.broadcast_to(eta_k[0], (horizon, dims))
    return jnp.broadcast_to(eta_k[:, None], (horizon, dims))


def pdtd_loss(
    generated: jax.Array,
    demo: jax.Array,
    dim_mask: jax.Array | None = None,
    step_mask: jax.Array | None = None,
    *,
    geometry: str = "pdtd",
    temperatures: Sequence[float] = DEFAULT_TEMPERATURES,
    equalize_gradient: bool = False,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Drifting loss of generated sibling chunks against demonstrations (paper Eq. 35).

    Args:
      generated: (B, G, H, D) sibling action chunks from the generator; gradients flow here.
        Any float dtype; computed in float32.
      demo: (B, H, D) demonstrated action chunks.
      dim_mask: (B, D) bool, valid action channels of each sample (padded embodiments).
        ``None`` means all valid.
      step_mask: (B, H) bool, valid timesteps of each sample (chunks running past an
        episode's end). ``None`` means all valid.
      geometry: ``"pdtd"`` (one group per channel, H coordinates each), ``"chunk"`` (one
        group of H*D coordinates) or ``"step"`` (one group per timestep, D coordinates).
      temperatures: softmax bandwidths rho of the multi-scale field.
      equalize_gradient: not the paper's. False (the paper): the loss is taken in each
        group's normalized coordinates x_bar = x / eta, so a group's gradient on ``generated``
        is V / eta, largest where the ruler is smallest. True: each coordinate's squared error
        is weighted by its group's eta over the mean eta, so every group's gradient is
        V / mean(eta), the field's own size whatever the group's ruler. The field, and with
        it every metric, is the same (docs/drifting.md, "Where the gradient goes").

    Returns:
      loss: () float32, mean over valid (i, g, h, d) of (x_bar - sg(x_bar + V))^2 (weighted by
        eta / mean(eta) with ``equalize_gradient``).
      metrics: ``drift_energy/rho=<t>`` () mean F^2 before RMS normalisation, averaged over
        the groups that hold any valid coordinate, per temperature; ``ruler`` () the mean
        ruler over those groups; ``demo_weight/rho=<t>`` () the demonstration's mean softmax
        weight among a sibling's references and ``demo_distance_ratio`` () the mean
        sibling-to-demo over sibling-to-sibling distance, both averaged over those groups
        (diagnostics of the field's geometry); ``ruler_per_group`` (K,),
        ``drift_energy_per_group`` and ``demo_weight_per_group`` (K, num_temperatures) and
        ``demo_distance_ratio_per_group`` (K,), with K = D, 1 or H for pdtd, chunk, step.
    """
    if geometry not in GEOMETRIES:
        raise ValueError(f"geometry must be one of {GEOMETRIES}, got {geometry!r}")
    if generated.ndim != 4:
        raise ValueError(f"generated must be (B, G, H, D), got shape {generated.shape}")
    batch, _, horizon, dims = generated.shape
    if demo.shape != (batch, horizon, dims):
        raise ValueError(
            f"demo must be (B, H, D) = {(batch, horizon, dims)}, got shape {demo.shape}"
        )
    if dim_mask is None:
        dim_mask = jnp.ones((batch, dims), dtype=bool)
    if step_mask is None:
        step_mask = jnp.ones((batch, horizon), dtype=bool)
    if dim_mask.shape != (batch, dims):
        raise ValueError(f"dim_mask must be (B, D) = {(batch, dims)}, got {dim_mask.shape}")
    if step_mask.shape != (batch, horizon):
        raise ValueError(f"step_mask must be (B, H) = {(batch, horizon)}, got {step_mask.shape}")
    temperatures = tuple(float(t) for t in temperatures)
    if not temperatures or any(t <= 0 for t in temperatures):
        raise ValueError(f"temperatures must be positive, got {temperatures}")

    mask = step_mask.astype(bool)[:, :, None] & dim_mask.astype(bool)[:, None, :]  # (B, H, D)
    # `where` (not multiplication) so padded values, even inf or NaN, cannot leak in and
    # their gradient is exactly zero.
    x = jnp.where(mask[:, None], generated.astype(jnp.float32), 0.0)
    y = jnp.where(mask, demo.astype(jnp.float32), 0.0)

    field, eta, stats = drift_field(
        jax.lax.stop_gradient(x), y, mask, geometry=geometry, temperatures=temperatures
    )
    field, eta = jax.lax.stop_gradient(field), jax.lax.stop_gradient(eta)
    x_bar = x / eta
    target = jax.lax.stop_gradient(x_bar + field)
    maskf = jnp.broadcast_to(mask[:, None], x.shape).astype(jnp.float32)
    num_valid = jnp.maximum(jnp.sum(maskf), 1.0)
    if equalize_gradient:  # eta is under stop_gradient: a per-coordinate constant weight
        maskf = maskf * eta / (jnp.sum(jnp.broadcast_to(eta, x.shape) * maskf) / num_valid)
    loss = jnp.sum(jnp.square(x_bar - target) * maskf) / num_valid

    group_valid = jnp.any(_to_groups(mask, geometry), axis=(1, 2)).astype(jnp.float32)  # (K,)
    num_groups = jnp.maximum(jnp.sum(group_valid), 1.0)
    metrics = {
        "ruler": jnp.sum(stats["ruler"] * group_valid) / num_groups,
        "ruler_per_group": stats["ruler"],
        "drift_energy_per_group": stats["energy"],
        "demo_weight_per_group": stats["demo_weight"],
        "demo_distance_ratio_per_group": stats["demo_distance_ratio"],
        "demo_distance_ratio": jnp.sum(stats["demo_distance_ratio"] * group_valid) / num_groups,
    }
    mean_energy = jnp.sum(stats["energy"] * group_valid[:, None], axis=0) / num_groups
    mean_demo_weight = jnp.sum(stats["demo_weight"] * group_valid[:, None], axis=0) / num_groups
    for k, rho in enumerate(temperatures):
        metrics[f"drift_energy/rho={rho:g}"] = mean_energy[k]
        metrics[f"demo_weight/rho={rho:g}"] = mean_demo_weight[k]
    return loss, metrics


def num_groups(geometry: str, horizon: int, dims: int) -> int:
    """Number of drifting groups K of a geometry for (H, D) chunks."""
    return {"pdtd": dims, "chunk": 1, "step": horizon}[geometry]


__all__ = [
    "GEOMETRIES",
    "DEFAULT_TEMPERATURES",
    "pdtd_loss",
    "drift_field",
    "affinity_coefficients",
    "num_groups",
]
