"""SigLIP-style ViT image encoder (big_vision's ViT, ``pool_type="none"``), as openpi uses it.

Parameter tree (openpi's names under ``PaliGemma/img``; layer axis first in the scanned stack):

    embedding/{kernel (p, p, 3, Wv) HWIO, bias (Wv,)}
    pos_embedding (1, P, Wv)                       learned, P = (image_size / p)**2
    Transformer/encoderblock/LayerNorm_0/{scale, bias} (L, Wv)
    Transformer/encoderblock/MultiHeadDotProductAttention_0/{query,key,value}/{kernel (L, Wv, Nv, Hv), bias (L, Nv, Hv)}
    Transformer/encoderblock/MultiHeadDotProductAttention_0/out/{kernel (L, Nv, Hv, Wv), bias (L, Wv)}
    Transformer/encoderblock/LayerNorm_1/{scale, bias} (L, Wv)
    Transformer/encoderblock/MlpBlock_0/Dense_0/{kernel (L, Wv, Fv), bias (L, Fv)}
    Transformer/encoderblock/MlpBlock_0/Dense_1/{kernel (L, Fv, Wv), bias (L, Wv)}
    Transformer/encoder_norm/{scale, bias} (Wv,)
    head/{kernel (Wv, W), bias (W,)}               projection to the decoder width W

Numerics follow openpi: the patch embedding and position embedding run in float32, the
transformer and head in the compute dtype, LayerNorm statistics in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from driftjax.models import layers as L
from driftjax.models.config import ModelConfig


def init_siglip(cfg: ModelConfig) -> dict:
    """Fresh ViT parameters in openpi's layout (random leaves as ``layers.Lazy``)."""
    wv, fv, nv, depth, p = cfg.vit_width, cfg.vit_mlp_dim, cfg.vit_num_heads, cfg.vit_depth, cfg.patch_size
    hv = wv // nv
    ones = lambda *s: jnp.ones(s, jnp.float32)  # noqa: E731
    zeros = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    qkv = lambda: {  # noqa: E731
        "kernel": L.xavier_uniform((depth, wv, nv, hv), in_axis=1, out_axis=(2, 3), batch_axis=(0,)),
        "bias": zeros(depth, nv, hv),
    }
    block = {
        "LayerNorm_0": {"scale": ones(depth, wv), "bias": zeros(depth, wv)},
        "LayerNorm_1": {"scale": ones(depth, wv), "bias": zeros(depth, wv)},
        "MultiHeadDotProductAttention_0": {
            "query": qkv(),
            "key": qkv(),
            "value": qkv(),
            "out": {
                "kernel": L.xavier_uniform((depth, nv, hv, wv), in_axis=(1, 2), out_axis=3, batch_axis=(0,)),
                "bias": zeros(depth, wv),
            },
        },
        "MlpBlock_0": {
            "Dense_0": {
                "kernel": L.xavier_uniform((depth, wv, fv), batch_axis=(0,)),
                "bias": L.normal((depth, fv), 1e-6),
            },
            "Dense_1": {
                "kernel": L.xavier_uniform((depth, fv, wv), batch_axis=(0,)),
                "bias": L.normal((depth, wv), 1e-6),
            },
        },
    }
    return {
        "embedding": {
            "kernel": L.lecun_normal((p, p, 3, wv), in_axis=(0, 1, 2), out_axis=3),
            "bias": zeros(wv),
        },
        "pos_embedding": L.normal((1, cfg.tokens_per_image, wv), 1.0 / wv**0.5),
        "Transformer": {
            "encoderblock": block,
            "encoder_norm": {"scale": ones(wv), "bias": zeros(wv)},
        },
        # openpi zero-initialises the head (it always loads PaliGemma). Training from scratch
        # needs a non-zero head, or no gradient reaches the ViT at step 0.
        "head": L.dense_params(wv, cfg.width),
    }


def _encoder_block(bp: dict, x: jax.Array, num_heads: int, dtype) -> jax.Array:
    """Pre-norm block: x + MHSA(LN(x)); x + MLP(LN(x)). x: (N, P, Wv)."""
    att = bp["MultiHeadDotProductAttention_0"]
    y = L.layer_norm(bp["LayerNorm_0"], x, dtype)
    proj = lambda q: jnp.einsum("npd,dkh->npkh", y, q["kernel"].astype(dtype)) + q["bias"].astype(dtype)  # noqa: E731
    q, k, v = proj(att["query"]), proj(att["key"]), proj(att["value"])
    head_dim = q.shape[-1]
    q = q / jnp.sqrt(head_dim).astype(dtype)
    logits = jnp.einsum("nqkh,nskh->nkqs", q, k)
    probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
    enc = jnp.einsum("nkqs,nskh->nqkh", probs, v)
    y = jnp.einsum("nqkh,khd->nqd", enc, att["out"]["kernel"].astype(dtype)) + att["out"]["bias"].astype(dtype)
    x = x + y
    y = L.layer_norm(bp["LayerNorm_1"], x, dtype)
    mlp = bp["MlpBlock_0"]
    y = L.gelu(L.dense(mlp["Dense_0"], y, dtype))
    y = L.dense(mlp["Dense_1"], y, dtype)
    return x + y


def encode_images(p: dict, cfg: ModelConfig, images: jax.Array, *, return_aux: bool = False):
    """Images to decoder-width tokens.

    Args:
      p: the ``PaliGemma/img`` subtree.
      images: (N, S, S, 3) float in [-1, 1], S = cfg.image_size.
    Returns:
      tokens (N, P, W) in the compute dtype; with ``return_aux`` also a dict with ``stem``
      (N, S/p, S/p, Wv) float32, ``encoded`` (N, P, Wv) (after ``encoder_norm``) and
      ``logits_2d`` (N, S/p, S/p, W) - openpi's intermediate outputs.
    """
    dtype = cfg.compute_dtype
    if images.shape[1:] != (cfg.image_size, cfg.image_size, 3):
        raise ValueError(f"images must be (N, {cfg.image_size}, {cfg.image_size}, 3), got {images.shape}")
    images = images.astype(jnp.float32)
    patch = cfg.patch_size
    # Non-overlapping patch embedding as one matmul (the HWIO conv kernel flattened over
    # (row, col, channel)): identical to a stride-p VALID conv, and much cheaper to compile.
    n, side = images.shape[0], cfg.image_size // patch
    patches = images.reshape(n, side, patch, side, patch, 3).transpose(0, 1, 3, 2, 4, 5)
    patches = patches.reshape(n, side, side, patch * patch * 3)
    kernel = p["embedding"]["kernel"].reshape(patch * patch * 3, -1)
    stem = jnp.dot(patches, kernel, precision=jax.lax.Precision.HIGHEST) + p["embedding"]["bias"]
    n, h, w, c = stem.shape
    x = stem.reshape(n, h * w, c) + p["pos_embedding"]
    x = x.astype(dtype)

    block = lambda bp, x: _encoder_block(bp, x, cfg.vit_num_heads, dtype)  # noqa: E731
    if cfg.remat:
        block = jax.checkpoint(block, policy=jax.checkpoint_policies.nothing_saveable)

    def step(x, bp):
        return block(bp, x), None

    x, _ = jax.lax.scan(step, x, p["Transformer"]["encoderblock"], unroll=cfg.unroll_layers)
    encoded = L.layer_norm(p["Transformer"]["encoder_norm"], x, dtype)
    tokens = L.dense(p["head"], encoded, dtype)
    if not return_aux:
        return tokens
    aux = {"stem": stem, "encoded": encoded, "logits_2d": tokens.reshape(n, h, w, -1)}
    return tokens, aux
