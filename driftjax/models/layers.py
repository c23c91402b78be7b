"""Stateless building blocks shared by the ViT, the decoder and the policy heads.

Every function takes its weights explicitly (a dict in openpi's naming: ``kernel``/``bias``,
``scale``, ...). ``dtype`` is the compute dtype; weights are cast to it at use, the way
Flax's ``dtype=`` argument does, so fp32 master weights drive bf16 matmuls.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

# Masked attention logit. A finite number (Gemma's choice, kept by openpi) rather than -inf:
# a query whose row is fully masked (a padding token) then attends uniformly instead of
# producing NaNs, and outputs match openpi's bit for bit on such rows.
BIG_NEG = -2.3819763e38
NORM_EPS = 1e-6


def dense(p: dict, x: jax.Array, dtype=None) -> jax.Array:
    """x @ kernel + bias over the last axis. ``dtype=None`` promotes (nnx.Linear's rule)."""
    kernel, bias = p["kernel"], p.get("bias")
    if dtype is None:
        dtype = jnp.result_type(x, kernel)
    y = jnp.dot(x.astype(dtype), kernel.astype(dtype))
    if bias is not None:
        y = y + bias.astype(dtype)
    return y


def layer_norm(p: dict, x: jax.Array, dtype, eps: float = NORM_EPS) -> jax.Array:
    """Flax ``nn.LayerNorm``: statistics in float32 (fast variance), output in ``dtype``."""
    xf = x.astype(jnp.float32)
    mean = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.maximum(0.0, jnp.mean(jnp.square(xf), axis=-1, keepdims=True) - jnp.square(mean))
    mul = jax.lax.rsqrt(var + eps) * p["scale"]
    y = (xf - mean) * mul + p["bias"]
    return y.astype(dtype)


def rms_norm(scale: jax.Array, x: jax.Array) -> jax.Array:
    """Gemma RMSNorm, ``rms(x) * (1 + scale)``, computed in float32, returned in x.dtype."""
    var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
    normed = x * jnp.reciprocal(jnp.sqrt(var + NORM_EPS))
    return (normed * (1 + scale)).astype(x.dtype)


def ada_rms_norm(p: dict, x: jax.Array, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
    """pi0.5's adaptive RMSNorm.

    Args:
      p: {"Dense_0": {"kernel": (C, 3*W), "bias": (3*W,)}}.
      x: (B, T, W) activations.
      cond: (B, C) conditioning vector (the time embedding).
    Returns:
      (normed (B, T, W), gate (B, 1, W)): ``rms(x) * (1 + scale) + shift`` and the gate the
      caller applies to the residual branch (``x + y * gate``).
    """
    dtype = x.dtype
    modulation = dense(p["Dense_0"], cond, dtype)
    scale, shift, gate = jnp.split(modulation[:, None, :], 3, axis=-1)
    var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
    normed = x * jnp.reciprocal(jnp.sqrt(var + NORM_EPS))
    return (normed * (1 + scale) + shift).astype(dtype), gate


def gelu(x: jax.Array) -> jax.Array:
    """GELU with the tanh approximation (Flax's and Gemma's default)."""
    return jax.nn.gelu(x, approximate=True)


def apply_rope(x: jax.Array, positions: jax.Array, max_wavelength: float = 10_000.0) -> jax.Array:
    """Rotary position embedding on the last axis (split-halves convention).

    Args:
      x: (B, T, N, H).
      positions: (B, T) integer positions.
    Returns:
      (B, T, N, H) in x.dtype (the rotation itself runs in float32).
    """
    half = x.shape[-1] // 2
    freq_exponents = (2.0 / x.shape[-1]) * jnp.arange(half, dtype=jnp.float32)
    timescale = max_wavelength**freq_exponents
    radians = positions[..., None] / timescale[None, None, :]
    radians = radians[..., None, :].astype(jnp.float32)
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x, 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


def posemb_sincos(t: jax.Array, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> jax.Array:
    """Sine-cosine embedding of scalar times, periods log-spaced in [min_period, max_period].

    Args:
      t: (B,) times (pi0.5's flow time lives in [0, 1]).
    Returns:
      (B, dim) float32: [sin, cos] halves.
    """
    if dim % 2:
        raise ValueError(f"embedding dim must be even, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    angles = jnp.einsum(
        "i,j->ij", t.astype(jnp.float32), 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST
    )
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Initializers.
#
# Init functions build a tree whose random leaves are `Lazy` placeholders; `materialize`
# fills them all from a handful of bulk draws (one normal and one uniform stream, in bins of
# at most 2**30 values). One draw per leaf would give XLA a separate random-number kernel per
# leaf, which on CPU costs seconds of compile time each; bulk draws compile once.


class Lazy(NamedTuple):
    """A random leaf to fill: ``normal`` (std ``scale``) or ``uniform`` in [-scale, scale)."""

    kind: str
    shape: tuple
    scale: float


def _fans(shape, in_axis, out_axis, batch_axis):
    nd = len(shape)
    norm = lambda a: tuple(i % nd for i in ((a,) if isinstance(a, int) else a))  # noqa: E731
    ins, outs, bats = norm(in_axis), norm(out_axis), norm(batch_axis)
    receptive = math.prod(d for i, d in enumerate(shape) if i not in ins + outs + bats)
    fan_in = math.prod(shape[i] for i in ins) * receptive
    fan_out = math.prod(shape[i] for i in outs) * receptive
    return fan_in, fan_out


def lecun_normal(shape, in_axis=-2, out_axis=-1, batch_axis=()) -> Lazy:
    fan_in, _ = _fans(shape, in_axis, out_axis, batch_axis)
    return Lazy("normal", tuple(shape), 1.0 / math.sqrt(fan_in))


def xavier_uniform(shape, in_axis=-2, out_axis=-1, batch_axis=()) -> Lazy:
    fan_in, fan_out = _fans(shape, in_axis, out_axis, batch_axis)
    return Lazy("uniform", tuple(shape), math.sqrt(6.0 / (fan_in + fan_out)))


def normal(shape, std) -> Lazy:
    return Lazy("normal", tuple(shape), float(std))


def dense_params(d_in: int, d_out: int, *, layers: int | None = None, zero: bool = False, bias: bool = True):
    """A Dense layer (optionally stacked over ``layers``): lecun-normal kernel, zero bias."""
    lead = () if layers is None else (layers,)
    if zero:
        kernel = jnp.zeros((*lead, d_in, d_out), jnp.float32)
    else:
        kernel = lecun_normal((*lead, d_in, d_out), batch_axis=tuple(range(len(lead))))
    p = {"kernel": kernel}
    if bias:
        p["bias"] = jnp.zeros((*lead, d_out), jnp.float32)
    return p


_BIN = 2**30


def materialize(tree, key: jax.Array):
    """Replaces every Lazy leaf with float32 values drawn from ``key`` (deterministic)."""
    is_lazy = lambda x: isinstance(x, Lazy)  # noqa: E731
    leaves, treedef = jax.tree_util.tree_flatten(tree, is_leaf=is_lazy)
    out = list(leaves)
    for kind_id, kind in enumerate(("normal", "uniform")):
        idx = [i for i, leaf in enumerate(leaves) if is_lazy(leaf) and leaf.kind == kind]
        bins, cur, size = [], [], 0
        for i in idx:
            n = math.prod(leaves[i].shape)
            if cur and size + n > _BIN:
                bins.append(cur)
                cur, size = [], 0
            cur.append(i)
            size += n
        if cur:
            bins.append(cur)
        for b, members in enumerate(bins):
            total = sum(math.prod(leaves[i].shape) for i in members)
            k = jax.random.fold_in(jax.random.fold_in(key, kind_id), b)
            if kind == "normal":
                buf = jax.random.normal(k, (total,), jnp.float32)
            else:
                buf = jax.random.uniform(k, (total,), jnp.float32, minval=-1.0, maxval=1.0)
            off = 0
            for i in members:
                n = math.prod(leaves[i].shape)
                out[i] = buf[off : off + n].reshape(leaves[i].shape) * jnp.float32(leaves[i].scale)
                off += n
    bad = [leaf for leaf in leaves if is_lazy(leaf) and leaf.kind not in ("normal", "uniform")]
    if bad:
        raise ValueError(f"unknown Lazy kinds {[b.kind for b in bad]}")
    return jax.tree_util.tree_unflatten(treedef, out)
