"""The pi0.5-architecture policy: prefix encoder, action-expert heads and sampling.

Conventions (all follow openpi's pi0.5 so its checkpoints compute the same function):

* Flow time ``t`` runs from 1 (pure noise) to 0 (data): ``x_t = t * noise + (1 - t) * actions``;
  the flow head predicts the velocity ``v = noise - actions`` and sampling integrates with
  Euler steps ``x <- x - v / K`` from t = 1 (so the paper's tau = 1 - t).
* The prefix is every camera's image tokens (SigLIP + projection; tokens of a masked camera
  are kept but carry mask False) followed by the text tokens (embedding * sqrt(width)).
  Prefix tokens attend bidirectionally to valid prefix tokens; suffix (action) tokens attend
  to the valid prefix and to each other; the prefix never sees the suffix (prefix-LM mask
  built from per-token ``ar_mask`` flags, as in openpi's ``make_attn_mask``).
* RoPE positions are ``cumsum(valid) - 1`` over prefix then suffix.
* The expert reads the time through adaptive RMSNorm: ``cond = swish(time_mlp_out(swish(
  time_mlp_in(posemb_sincos(t, W, 4e-3, 4.0)))))``.
* Heads: ``flow`` (velocity), ``drift`` (one pass, the expert fed the constant t = 1;
  ``actions = noise - F(noise)`` by default, i.e. exactly the 1-step Euler map of the same
  network), ``meanflow`` (average velocity u(z, t, h = t - r): a second time through a
  zero-initialised ``interval_mlp``), ``snapflow`` (velocity F(x, t, s) with the target time
  s through a zero-initialised ``target_time_mlp``).

Shapes: B batch, N cameras, S image side, L text tokens, P prefix length, H horizon,
A = action_dim (32, padded), G siblings.
"""

from __future__ import annotations

import functools
from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp

from driftjax.models import gemma, siglip
from driftjax.models import layers as L
from driftjax.models.config import TIME_EMBEDDINGS, ModelConfig

METHODS = ("drift", "flow", "meanflow", "snapflow")
# Method-specific second-time MLPs (both zero-initialised at the output, so training starts
# from the plain flow network).
EXTRA_TIME_MLP = {"meanflow": "interval_mlp", "snapflow": "target_time_mlp"}


@flax.struct.dataclass
class Observation:
    """What the policy sees.

    images: (B, N, S, S, 3) float32 in [-1, 1]; image_mask: (B, N) bool (False: camera
    absent, its tokens are masked out); tokens: (B, L) int32 prompt ids (state included as
    text, see ``tokenizer.tokenize_prompt``); token_mask: (B, L) bool (False on padding).
    """

    images: jax.Array
    image_mask: jax.Array
    tokens: jax.Array
    token_mask: jax.Array

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]


@flax.struct.dataclass
class PrefixCache:
    """Per-layer keys/values of the prefix, computed once per condition.

    k, v: (depth, B, P, K, H) in the compute dtype (k has RoPE applied); mask: (B, P) bool.
    """

    k: jax.Array
    v: jax.Array
    mask: jax.Array


def _check_method(method: str):
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def check_observation(config: ModelConfig, obs: Observation):
    """Raises a ValueError naming the first field whose shape disagrees with the config."""
    b = obs.images.shape[0]
    want = {
        "images": (b, config.num_cameras, config.image_size, config.image_size, 3),
        "image_mask": (b, config.num_cameras),
        "tokens": (b, config.max_token_len),
        "token_mask": (b, config.max_token_len),
    }
    for name, shape in want.items():
        got = tuple(getattr(obs, name).shape)
        if got != shape:
            raise ValueError(f"Observation.{name} has shape {got}, config {config.name!r} expects {shape}")


# ---------------------------------------------------------------------------------------------
# Parameters.


def _init_time_mlp(width: int, *, zero_out: bool) -> tuple[dict, dict]:
    return L.dense_params(width, width), L.dense_params(width, width, zero=zero_out)


def _lazy_action_expert(config: ModelConfig, method: str) -> dict:
    w = config.expert_width
    out = {
        "PaliGemma": {"llm": gemma.init_expert_llm(config)},
        "action_in_proj": L.dense_params(config.action_dim, w),
        "action_out_proj": L.dense_params(w, config.action_dim),
    }
    out["time_mlp_in"], out["time_mlp_out"] = _init_time_mlp(w, zero_out=False)
    if method in EXTRA_TIME_MLP:
        name = EXTRA_TIME_MLP[method]
        out[f"{name}_in"], out[f"{name}_out"] = _init_time_mlp(w, zero_out=True)
    return out


@functools.partial(jax.jit, static_argnums=(0,), static_argnames=("method",))
def init_action_expert(config: ModelConfig, key: jax.Array, *, method: str) -> dict:
    """Fresh action-expert leaves: ``PaliGemma/llm`` ``*_1`` weights, action in/out
    projections, the time MLP and the method's extra MLP. Same layout as ``init_params``."""
    _check_method(method)
    return L.materialize(_lazy_action_expert(config, method), key)


def _merge(backbone: dict, expert: dict) -> dict:
    llm = gemma.merge_llm(backbone["PaliGemma"]["llm"], expert["PaliGemma"]["llm"])
    out = {"PaliGemma": {**backbone["PaliGemma"], "llm": llm}}
    out.update({k: v for k, v in backbone.items() if k != "PaliGemma"})
    out.update({k: v for k, v in expert.items() if k != "PaliGemma"})
    return out


@functools.partial(jax.jit, static_argnums=(0,), static_argnames=("method",))
def init_params(config: ModelConfig, key: jax.Array, *, method: str) -> dict:
    """Fresh float32 parameters in openpi's tree layout (see docs/model.md).

    Jitted (one compiled program instead of hundreds of eager ops) and works under
    ``jax.eval_shape`` (no allocation). ``method`` selects the head's extra
    leaves: drift and flow share one tree; meanflow adds ``interval_mlp_{in,out}``,
    snapflow ``target_time_mlp_{in,out}``.
    """
    _check_method(method)
    k_backbone, k_expert = jax.random.split(key)
    backbone = {"PaliGemma": {"img": siglip.init_siglip(config), "llm": gemma.init_backbone_llm(config)}}
    return _merge(L.materialize(backbone, k_backbone), L.materialize(_lazy_action_expert(config, method), k_expert))


def _key_str(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def _path_parts(path) -> tuple[str, ...]:
    if isinstance(path, str):
        return tuple(p for p in path.split("/") if p)
    return tuple(_key_str(k) for k in path)


def is_backbone_path(path) -> bool:
    """True for backbone (VLM) leaves: everything under ``PaliGemma`` except the expert's
    ``*_1`` decoder weights. ``path`` is a '/'-joined string or a jax key path."""
    parts = _path_parts(path)
    if not parts or parts[0] != "PaliGemma":
        return False
    if len(parts) > 1 and parts[1] == "llm":
        return not any(p.endswith(gemma.EXPERT_SUFFIX) for p in parts[2:])
    return True


def backbone_mask(params) -> dict:
    """A pytree of bools like ``params``: True on backbone leaves (e.g. for optax.masked)."""
    return jax.tree_util.tree_map_with_path(lambda p, _: is_backbone_path(p), params)


def _filter(params, keep):
    """Nested-dict filter on leaf paths; drops empty subtrees."""

    def rec(tree, prefix):
        if not isinstance(tree, dict):
            return tree if keep(prefix) else None
        out = {}
        for k, v in tree.items():
            sub = rec(v, (*prefix, k))
            if sub is not None and not (isinstance(sub, dict) and not sub):
                out[k] = sub
        return out

    return rec(params, ())


def backbone_params(params) -> dict:
    return _filter(params, is_backbone_path)


def reinit_action_expert(params: dict, config: ModelConfig, key: jax.Array, *, method: str) -> dict:
    """DriftingVLA's recipe: keep the backbone, freshly initialise the expert, the action
    in/out projections and the time MLPs for ``method``."""
    return _merge(backbone_params(params), init_action_expert(config, key, method=method))


def convert_params(params: dict, config: ModelConfig, key: jax.Array, *, method: str) -> dict:
    """Adapts a checkpoint of one head to another while keeping every shared weight (the
    Warm-start ablation): adds the target method's zero-output extra MLP if missing and
    drops other methods' extra MLPs."""
    _check_method(method)
    out = {k: v for k, v in params.items() if not any(k.startswith(n + "_") for n in EXTRA_TIME_MLP.values())}
    if method in EXTRA_TIME_MLP:
        name = EXTRA_TIME_MLP[method]
        if f"{name}_in" in params:
            out[f"{name}_in"], out[f"{name}_out"] = params[f"{name}_in"], params[f"{name}_out"]
        else:
            lazy = dict(zip(("in", "out"), _init_time_mlp(config.expert_width, zero_out=True)))
            fresh = L.materialize(lazy, key)
            out[f"{name}_in"], out[f"{name}_out"] = fresh["in"], fresh["out"]
    return out


def param_count(config: ModelConfig, method: str = "drift") -> dict:
    """Parameter counts from ``jax.eval_shape`` (no allocation): total, vision, backbone
    decoder (with embedding), expert (everything not in the backbone)."""
    shapes = jax.eval_shape(lambda k: init_params(config, k, method=method), jax.random.key(0))
    counts = {"total": 0, "vision": 0, "backbone_llm": 0, "expert": 0}
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        n = int(leaf.size)
        counts["total"] += n
        parts = _path_parts(path)
        if not is_backbone_path(path):
            counts["expert"] += n
        elif parts[1] == "img":
            counts["vision"] += n
        else:
            counts["backbone_llm"] += n
    return counts


# ---------------------------------------------------------------------------------------------
# Prefix.


def make_attn_mask(input_mask: jax.Array, ar_mask: jax.Array) -> jax.Array:
    """Prefix-LM mask from validity and autoregressive flags (openpi's rule).

    A token attends to valid tokens whose cumulative ``ar_mask`` count is <= its own: tokens
    with ar False join the previous block bidirectionally, ar True starts a new block that
    earlier tokens cannot see.

    Args:
      input_mask: (B, T) bool.
      ar_mask: (T,) or (B, T) bool.
    Returns:
      (B, T, T) bool, [query, key].
    """
    ar = jnp.broadcast_to(ar_mask, input_mask.shape).astype(jnp.int32)
    cum = jnp.cumsum(ar, axis=1)
    attn = cum[:, None, :] <= cum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return attn & valid


def embed_prefix(params: dict, config: ModelConfig, obs: Observation, *, return_aux: bool = False):
    """Prefix token embeddings.

    Returns:
      tokens (B, P, W) compute dtype, mask (B, P) bool, with P = N * tokens_per_image + L;
      with ``return_aux`` also SigLIP internals {stem, encoded, logits_2d}, each (B, N, ...).
    """
    check_observation(config, obs)
    b, n = obs.images.shape[:2]
    img = params["PaliGemma"]["img"]
    flat = obs.images.reshape(b * n, *obs.images.shape[2:])
    res = siglip.encode_images(img, config, flat, return_aux=return_aux)
    img_tokens, aux = (res if return_aux else (res, None))
    p = img_tokens.shape[1]
    img_tokens = img_tokens.reshape(b, n * p, -1)
    img_mask = jnp.repeat(obs.image_mask.astype(bool), p, axis=1)
    text = gemma.embed_tokens(params["PaliGemma"]["llm"], config, obs.tokens)
    tokens = jnp.concatenate([img_tokens, text.astype(img_tokens.dtype)], axis=1)
    mask = jnp.concatenate([img_mask, obs.token_mask.astype(bool)], axis=1)
    if not return_aux:
        return tokens, mask
    aux = jax.tree.map(lambda a: a.reshape(b, n, *a.shape[1:]), aux)
    return tokens, mask, aux


def prefix_from_tokens(params: dict, config: ModelConfig, tokens: jax.Array, mask: jax.Array, *, return_outputs=False):
    """Runs the backbone over embedded prefix tokens.

    Args:
      tokens: (B, P, W); mask: (B, P) bool.
    Returns:
      PrefixCache; with ``return_outputs`` also the final-normed prefix outputs (B, P, W).
    """
    attn_mask = make_attn_mask(mask, jnp.zeros(mask.shape[1], bool))
    positions = jnp.cumsum(mask.astype(jnp.int32), axis=1) - 1
    outs, (k, v) = gemma.forward(params["PaliGemma"]["llm"], config, (tokens, None), positions, attn_mask)
    cache = PrefixCache(k=k, v=v, mask=mask)
    return (cache, outs[0]) if return_outputs else cache


def encode_prefix(params: dict, config: ModelConfig, obs: Observation) -> PrefixCache:
    """Runs the backbone over the observation once; returns its per-layer keys/values."""
    tokens, mask = embed_prefix(params, config, obs)
    return prefix_from_tokens(params, config, tokens, mask)


# ---------------------------------------------------------------------------------------------
# Action expert.


def _time_mlp(params: dict, name: str, t: jax.Array, width: int, *, final_swish: bool,
              periods: tuple[float, float]) -> jax.Array:
    emb = L.posemb_sincos(t, width, *periods)
    x = jax.nn.swish(L.dense(params[f"{name}_in"], emb))
    x = L.dense(params[f"{name}_out"], x)
    return jax.nn.swish(x) if final_swish else x


def time_condition(params: dict, config: ModelConfig, t: jax.Array, *, method: str = "flow", second=None) -> jax.Array:
    """adaRMS conditioning vector (B, W_expert) float32 for flow time ``t`` (B,).

    ``second`` is the meanflow interval h = t - r or the snapflow target time s (B,); its
    MLP's output layer starts at zero, so a fresh extra input changes nothing.
    """
    _check_method(method)
    t = jnp.atleast_1d(jnp.asarray(t, jnp.float32))
    periods = TIME_EMBEDDINGS[config.time_embedding]
    cond = _time_mlp(params, "time_mlp", t, config.expert_width, final_swish=True, periods=periods)
    if method in EXTRA_TIME_MLP:
        if second is None:
            raise ValueError(f"method {method!r} needs its second time input")
        name = EXTRA_TIME_MLP[method]
        if f"{name}_in" not in params:
            raise KeyError(
                f"params have no {name}_in/{name}_out for method {method!r}: init with method={method!r} "
                "or adapt a checkpoint with convert_params"
            )
        second = jnp.broadcast_to(jnp.asarray(second, jnp.float32), t.shape)
        cond = cond + _time_mlp(params, name, second, config.expert_width, final_swish=False, periods=periods)
    return cond


def embed_suffix(params: dict, x: jax.Array) -> jax.Array:
    """Action-shaped input (B, H, A) to expert tokens (B, H, W_expert), in float32."""
    return L.dense(params["action_in_proj"], x.astype(jnp.float32))


def expert_apply(params: dict, config: ModelConfig, cache: PrefixCache, x: jax.Array, cond: jax.Array) -> jax.Array:
    """One pass of the action expert over the cached prefix.

    Args:
      cache: PrefixCache of B conditions.
      x: (B, H, A) action-shaped input (noisy actions or noise).
      cond: (B, W_expert) adaRMS conditioning.
    Returns:
      (B, H, A) float32: ``action_out_proj`` of the expert's final-normed outputs.
    """
    b, p = cache.mask.shape
    h = x.shape[1]
    tokens = embed_suffix(params, x)
    positions = jnp.sum(cache.mask.astype(jnp.int32), axis=-1)[:, None] + jnp.arange(h, dtype=jnp.int32)[None]
    attn_mask = jnp.concatenate(
        [jnp.broadcast_to(cache.mask[:, None, :], (b, h, p)), jnp.ones((b, h, h), bool)], axis=-1
    )
    outs, _ = gemma.forward(
        params["PaliGemma"]["llm"], config, (None, tokens), positions, attn_mask, cond, kv_cache=(cache.k, cache.v)
    )
    return L.dense(params["action_out_proj"], outs[1])


def velocity(params, config: ModelConfig, cache: PrefixCache, x_t, t, *, method: str = "flow", second=None):
    """Flow-family network output at (x_t (B, H, A), t (B,)): the velocity for flow and
    snapflow (``second`` = target time s), the average velocity u for meanflow (``second``
    = h = t - r). Returns (B, H, A) float32."""
    return expert_apply(params, config, cache, x_t, time_condition(params, config, t, method=method, second=second))


def generate_chunk(params: dict, config: ModelConfig, cache: PrefixCache, noise: jax.Array) -> jax.Array:
    """Drift head, one pass: Gaussian noise (B, H, A) -> action chunk (B, H, A) float32.

    The expert has no time input (paper Eq. 19): its adaRMS is fed the constant t = 1.
    """
    b = noise.shape[0]
    cond = time_condition(params, config, jnp.ones((b,), jnp.float32), method="drift")
    out = expert_apply(params, config, cache, noise, cond)
    if config.drift_parameterization == "residual":
        return noise.astype(jnp.float32) - out
    return out


def generate_siblings(params: dict, config: ModelConfig, cache: PrefixCache, noise: jax.Array) -> jax.Array:
    """G sibling chunks per condition sharing one prefix cache (paper Eq. 21).

    Args:
      noise: (B, G, H, A).
    Returns:
      (B, G, H, A) float32. The expert is vmapped over G; the cache is not copied or
      recomputed, so only the expert's cost grows with G.
    """
    fn = lambda n: generate_chunk(params, config, cache, n)  # noqa: E731
    return jax.vmap(fn, in_axes=1, out_axes=1)(noise)


def sample_from_cache(params, config: ModelConfig, cache: PrefixCache, noise, *, method: str, num_steps: int = 10):
    """Action chunks (B, H, A) float32 from noise (B, H, A) over a cached prefix.

    drift: one pass (``num_steps`` ignored). flow: ``num_steps`` Euler steps from t = 1,
    dt = -1/K (openpi's loop). meanflow: K average-velocity jumps z_r = z_t - (t - r) u.
    snapflow: K jumps x <- x - (1/K) F(x, t, s = t - 1/K).
    """
    _check_method(method)
    if method == "drift":
        return generate_chunk(params, config, cache, noise)
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    b = noise.shape[0]
    dt = -1.0 / num_steps

    def step(carry, _):
        x, t = carry
        tb = jnp.broadcast_to(t, (b,))
        if method == "flow":
            upd = velocity(params, config, cache, x, tb)
        elif method == "meanflow":
            upd = velocity(params, config, cache, x, tb, method="meanflow", second=jnp.full((b,), -dt, jnp.float32))
        else:
            upd = velocity(params, config, cache, x, tb, method="snapflow", second=tb + dt)
        return (x + dt * upd, t + dt), None

    (x, _), _ = jax.lax.scan(step, (noise.astype(jnp.float32), jnp.float32(1.0)), None, length=num_steps)
    return x


@functools.partial(jax.jit, static_argnames=("config", "method", "num_steps"))
def sample_actions(
    params: dict,
    config: ModelConfig,
    obs: Observation,
    key: jax.Array,
    *,
    method: str,
    num_steps: int = 10,
    noise: Optional[jax.Array] = None,
) -> jax.Array:
    """One jitted entry point for every head: observation -> (B, H, A) float32 chunks in the
    normalized action space (slice the valid dims / unnormalize downstream).

    ``noise`` defaults to ``jax.random.normal(key, (B, H, A))`` (openpi's draw).
    """
    if noise is None:
        noise = jax.random.normal(key, (obs.batch_size, config.action_horizon, config.action_dim))
    cache = encode_prefix(params, config, obs)
    return sample_from_cache(params, config, cache, noise, method=method, num_steps=num_steps)


def joint_forward(params, config: ModelConfig, prefix_tokens, prefix_mask, x, cond):
    """Uncached forward of prefix and suffix together (openpi's ``compute_loss`` pass).

    Args:
      prefix_tokens (B, P, W), prefix_mask (B, P), x (B, H, A), cond (B, W_expert).
    Returns:
      dict: prefix_out (B, P, W), suffix_out (B, H, W_expert), out (B, H, A) float32,
      attn_mask (B, P+H, P+H), positions (B, P+H).
    """
    b, p = prefix_mask.shape
    h = x.shape[1]
    suffix = embed_suffix(params, x)
    input_mask = jnp.concatenate([prefix_mask, jnp.ones((b, h), bool)], axis=1)
    ar = jnp.concatenate([jnp.zeros((p,), bool), jnp.arange(h) == 0])
    attn_mask = make_attn_mask(input_mask, ar)
    positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1
    outs, _ = gemma.forward(params["PaliGemma"]["llm"], config, (prefix_tokens, suffix), positions, attn_mask, cond)
    return {
        "prefix_out": outs[0],
        "suffix_out": outs[1],
        "out": L.dense(params["action_out_proj"], outs[1]),
        "attn_mask": attn_mask,
        "positions": positions,
    }
