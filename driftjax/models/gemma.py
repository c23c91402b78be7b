"""Gemma decoder carrying two weight sets (pi0 / pi0.5 "mixture" layout).

Expert 0 (the backbone, plain RMSNorm) processes prefix tokens; expert 1 (the action expert,
adaptive RMSNorm conditioned on a vector) processes suffix tokens. Both run through ONE
attention per layer: queries, keys and values of both groups are concatenated along the
sequence, so suffix tokens read the prefix under the prefix-LM mask, while each group keeps
its own norms, QKV, output and MLP weights.

Parameter tree (openpi's names under ``PaliGemma/llm``; the ``_1`` suffix marks the expert;
L = depth, N = heads, K = kv heads, H = head dim, D = width of that expert, F = its MLP dim):

    embedder/input_embedding                      (V, D0)
    layers/attn/q_einsum{,_1}/w                   (L, N, D, H)
    layers/attn/kv_einsum{,_1}/w                  (L, 2, K, D, H)   [0]=k, [1]=v
    layers/attn/attn_vec_einsum{,_1}/w            (L, N, H, D)
    layers/mlp{,_1}/gating_einsum                 (L, 2, D, F)      [0] gelu gate, [1] linear
    layers/mlp{,_1}/linear                        (L, F, D)
    layers/pre_attention_norm/scale, layers/pre_ffw_norm/scale             (L, D0)
    layers/pre_attention_norm_1/Dense_0/{kernel (L, D1, 3*D1), bias (L, 3*D1)}  (same for pre_ffw_norm_1)
    final_norm/scale (D0,)    final_norm_1/Dense_0/{kernel (D1, 3*D1), bias (3*D1,)}

The KV cache returned by a prefix pass has openpi's layout (layer, B, S, K, H), k with RoPE.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp

from driftjax.models import layers as L
from driftjax.models.config import ModelConfig

EXPERT_SUFFIX = "_1"


def _n(name: str, i: int) -> str:
    return name if i == 0 else f"{name}_{i}"


def _widths(cfg: ModelConfig):
    return (cfg.width, cfg.expert_width), (cfg.mlp_dim, cfg.expert_mlp_dim)


def init_expert_layers(cfg: ModelConfig, i: int) -> dict:
    """Weights of expert ``i`` (0: backbone, 1: action expert), split by top-level subtree.

    Returns {"attn": {...}, "mlp_i": {...}, "pre_attention_norm_i": ..., "pre_ffw_norm_i": ...}
    with every leaf stacked over the depth (layer axis first).
    """
    (w0, w1), (f0, f1) = _widths(cfg)
    d, f = (w0, f0) if i == 0 else (w1, f1)
    depth, n, kh, h = cfg.depth, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    attn = {
        _n("q_einsum", i): {"w": L.lecun_normal((depth, n, d, h), in_axis=-2, out_axis=-1, batch_axis=(0, 1))},
        _n("kv_einsum", i): {
            "w": L.lecun_normal((depth, 2, kh, d, h), in_axis=-2, out_axis=-1, batch_axis=(0, 1, 2))
        },
        _n("attn_vec_einsum", i): {
            "w": L.lecun_normal((depth, n, h, d), in_axis=(1, 2), out_axis=-1, batch_axis=(0,))
        },
    }
    mlp = {
        "gating_einsum": L.lecun_normal((depth, 2, d, f), in_axis=-2, out_axis=-1, batch_axis=(0, 1)),
        "linear": L.lecun_normal((depth, f, d), in_axis=-2, out_axis=-1, batch_axis=(0,)),
    }
    out = {"attn": attn, _n("mlp", i): mlp}
    for name in ("pre_attention_norm", "pre_ffw_norm"):
        out[_n(name, i)] = _init_norm(cfg, i, layers=depth)
    return out


def _init_norm(cfg: ModelConfig, i: int, layers: Optional[int] = None) -> dict:
    lead = () if layers is None else (layers,)
    if i == 0:
        return {"scale": jnp.zeros((*lead, cfg.width), jnp.float32)}
    d = cfg.expert_width
    # adaRMS modulation [scale, shift, gate]: zero kernel (openpi), bias giving gate = 1 so a
    # fresh expert is an ordinary pre-norm residual stack and gradients reach every weight at
    # step 0 (openpi zero-initialises the gate too; it only ever trains from pretrained weights).
    bias = jnp.concatenate([jnp.zeros((2 * d,), jnp.float32), jnp.ones((d,), jnp.float32)])
    return {
        "Dense_0": {
            "kernel": jnp.zeros((*lead, d, 3 * d), jnp.float32),
            "bias": jnp.broadcast_to(bias, (*lead, 3 * d)),
        }
    }


def init_backbone_llm(cfg: ModelConfig) -> dict:
    """Backbone leaves of ``PaliGemma/llm`` (embedder, expert-0 layers, final_norm)."""
    lay = init_expert_layers(cfg, 0)
    return {
        "embedder": {"input_embedding": L.normal((cfg.vocab_size, cfg.width), 1.0 / cfg.width**0.5)},
        "layers": lay,
        "final_norm": _init_norm(cfg, 0),
    }


def init_expert_llm(cfg: ModelConfig) -> dict:
    """Action-expert leaves of ``PaliGemma/llm`` (``*_1`` layers and ``final_norm_1``)."""
    lay = init_expert_layers(cfg, 1)
    return {"layers": lay, "final_norm_1": _init_norm(cfg, 1)}


def merge_llm(backbone: dict, expert: dict) -> dict:
    """Merges the two halves into one ``PaliGemma/llm`` tree (``attn`` holds both experts)."""
    layers = dict(backbone["layers"])
    for name, sub in expert["layers"].items():
        layers[name] = {**layers.get(name, {}), **sub} if name == "attn" else sub
    out = {k: v for k, v in backbone.items() if k != "layers"}
    out.update({k: v for k, v in expert.items() if k != "layers"})
    out["layers"] = layers
    return out


def embed_tokens(llm: dict, cfg: ModelConfig, tokens: jax.Array) -> jax.Array:
    """Text token ids (B, T) to (B, T, D0) embeddings, scaled by sqrt(D0), in the compute dtype."""
    table = llm["embedder"]["input_embedding"]
    x = jnp.take(table, tokens, axis=0)
    x = x * jnp.sqrt(table.shape[-1]).astype(x.dtype)
    return x.astype(cfg.compute_dtype)


def _norm(lp: dict, name: str, i: int, x, cond):
    if i == 0:
        return L.rms_norm(lp[name]["scale"], x), None
    return L.ada_rms_norm(lp[_n(name, i)], x, cond)


def _residual(x, y, gate):
    return x + y if gate is None else x + y * gate


def _attention(ap: dict, cfg: ModelConfig, xs, positions, mask, cache_kv):
    """One attention over the concatenation of all present groups.

    Args:
      xs: tuple of (B, T_i, D_i) or None per expert.
      positions: (B, sum T_i) int.
      mask: (B, sum T_i, S) bool, S = cached length + sum T_i.
      cache_kv: None or (k, v), each (B, S_cache, K, H), prepended to this pass's keys.
    Returns:
      (outputs per expert, (k, v) of this pass's tokens (B, sum T_i, K, H)).
    """
    dtype = next(x.dtype for x in xs if x is not None)
    qs, ks, vs = [], [], []
    for i, x in enumerate(xs):
        if x is None:
            continue
        qs.append(jnp.einsum("BTD,NDH->BTNH", x, ap[_n("q_einsum", i)]["w"].astype(dtype)))
        k, v = jnp.einsum("BSD,CKDH->CBSKH", x, ap[_n("kv_einsum", i)]["w"].astype(dtype))
        ks.append(k)
        vs.append(v)
    q, k, v = (jnp.concatenate(a, axis=1) for a in (qs, ks, vs))
    q = L.apply_rope(q, positions)
    q = q * jnp.asarray(cfg.head_dim**-0.5, dtype)
    k = L.apply_rope(k, positions)
    new_kv = (k, v)
    if cache_kv is not None:
        k = jnp.concatenate([cache_kv[0].astype(dtype), k], axis=1)
        v = jnp.concatenate([cache_kv[1].astype(dtype), v], axis=1)
    b, t, n, h = q.shape
    kh = cfg.num_kv_heads
    if mask.shape != (b, t, k.shape[1]):
        raise ValueError(f"attention mask {mask.shape} does not match queries {q.shape} and keys {k.shape}")
    q = q.reshape(b, t, kh, n // kh, h)
    logits = jnp.einsum("BTKGH,BSKH->BKGTS", q, k, preferred_element_type=jnp.float32)
    logits = jnp.where(mask[:, None, None, :, :], logits, L.BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
    enc = jnp.einsum("BKGTS,BSKH->BTKGH", probs, v).reshape(b, t, n, h)
    outs, start = [], 0
    for i, x in enumerate(xs):
        if x is None:
            outs.append(None)
            continue
        end = start + x.shape[1]
        outs.append(jnp.einsum("BTNH,NHD->BTD", enc[:, start:end], ap[_n("attn_vec_einsum", i)]["w"].astype(dtype)))
        start = end
    return outs, new_kv


def _mlp(mp: dict, x):
    w = mp["gating_einsum"].astype(x.dtype)
    gate = L.gelu(jnp.dot(x, w[0]))
    return jnp.dot(gate * jnp.dot(x, w[1]), mp["linear"].astype(x.dtype))


def _block(lp: dict, cfg: ModelConfig, xs, cond, positions, mask, cache_kv):
    normed, gates = [], []
    for i, x in enumerate(xs):
        if x is None:
            normed.append(None)
            gates.append(None)
            continue
        y, g = _norm(lp, "pre_attention_norm", i, x, cond)
        normed.append(y)
        gates.append(g)
    attn_out, kv = _attention(lp["attn"], cfg, normed, positions, mask, cache_kv)
    xs = [None if x is None else _residual(x, y, g) for x, y, g in zip(xs, attn_out, gates)]
    out = []
    for i, x in enumerate(xs):
        if x is None:
            out.append(None)
            continue
        y, g = _norm(lp, "pre_ffw_norm", i, x, cond)
        out.append(_residual(x, _mlp(lp[_n("mlp", i)], y), g))
    return tuple(out), kv


def _layer_subtree(layers: dict, present: Sequence[bool]) -> dict:
    """Only the layer weights of the experts that run (a prefix-only pass needs no expert)."""
    keep = {}
    for name, sub in layers.items():
        if name == "attn":
            keep["attn"] = {k: v for k, v in sub.items() if present[1 if k.endswith(EXPERT_SUFFIX) else 0]}
        elif present[1 if name.endswith(EXPERT_SUFFIX) else 0]:
            keep[name] = sub
    return keep


def forward(
    llm: dict,
    cfg: ModelConfig,
    xs: Sequence[Optional[jax.Array]],
    positions: jax.Array,
    mask: jax.Array,
    cond: Optional[jax.Array] = None,
    kv_cache: Optional[tuple[jax.Array, jax.Array]] = None,
):
    """Runs the two-expert decoder.

    Args:
      llm: the ``PaliGemma/llm`` subtree.
      xs: (prefix (B, Tp, D0) or None, suffix (B, Ts, D1) or None) token embeddings.
      positions: (B, Tp + Ts) RoPE positions of the tokens that run.
      mask: (B, Tp + Ts, S) bool attention mask (query, key); S includes the cached keys.
      cond: (B, D1) adaRMS conditioning for the expert (required iff the suffix runs).
      kv_cache: None or (k, v), each (depth, B, S_cache, K, H).
    Returns:
      (final-normed outputs per expert (None where not run), (k, v) of this pass's tokens,
      each (depth, B, Tp + Ts, K, H)).
    """
    xs = tuple(None if x is None else x.astype(cfg.compute_dtype) for x in xs)
    present = tuple(x is not None for x in xs)
    if present[1] and cond is None:
        raise ValueError("the action expert needs its adaRMS conditioning vector `cond`")
    layers = _layer_subtree(llm["layers"], present)

    def block(lp, xs, cache_kv):
        return _block(lp, cfg, xs, cond, positions, mask, cache_kv)

    if cfg.remat:
        block = jax.checkpoint(block, policy=jax.checkpoint_policies.nothing_saveable)

    def step(xs, scanned):
        lp, cache_kv = scanned
        xs, kv = block(lp, xs, cache_kv)
        return xs, kv

    xs, kv = jax.lax.scan(step, xs, (layers, kv_cache), unroll=cfg.unroll_layers)
    outs = []
    for i, x in enumerate(xs):
        if x is None:
            outs.append(None)
        elif i == 0:
            outs.append(L.rms_norm(llm["final_norm"]["scale"], x))
        else:
            outs.append(L.ada_rms_norm(llm["final_norm_1"], x, cond)[0])
    return outs, kv
