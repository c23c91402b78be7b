"""The VLA model (issue 3): masks, caching, sibling cost, gradients, presets, dtypes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax import models as M
from driftjax.models import tokenizer as T
from driftjax.models.interop import flatten
from driftjax.objectives import make_loss

CFG = M.get_preset("tiny")


def make_obs(cfg, key, batch=2):
    k1, k2 = jax.random.split(key)
    images = jax.random.uniform(k1, (batch, cfg.num_cameras, cfg.image_size, cfg.image_size, 3), minval=-1, maxval=1)
    texts = ["pick the cube", "open"] * batch
    ids, mask = T.tokenize_batch(texts[:batch], max_len=cfg.max_token_len)
    image_mask = np.ones((batch, cfg.num_cameras), bool)
    image_mask[-1, -1] = False
    return M.Observation(images=images, image_mask=jnp.asarray(image_mask), tokens=jnp.asarray(ids), token_mask=jnp.asarray(mask))


def make_batch(cfg, key, batch=2):
    k1, k2 = jax.random.split(key)
    dim_mask = np.zeros((batch, cfg.action_dim), bool)
    dim_mask[:, :7] = True
    step_mask = np.ones((batch, cfg.action_horizon), bool)
    step_mask[0, -3:] = False
    return {
        "obs": make_obs(cfg, k1, batch),
        "actions": jax.random.uniform(k2, (batch, cfg.action_horizon, cfg.action_dim), minval=-1, maxval=1),
        "dim_mask": jnp.asarray(dim_mask),
        "step_mask": jnp.asarray(step_mask),
    }


@pytest.fixture(scope="module")
def params():
    return M.init_params(CFG, jax.random.key(0), method="flow")


@pytest.fixture(scope="module")
def obs():
    return make_obs(CFG, jax.random.key(1))


@pytest.fixture(scope="module")
def prefix(params, obs):
    return jax.jit(lambda p, o: M.embed_prefix(p, CFG, o))(params, obs)


def test_pi05_preset_matches_published_sizes():
    cfg = M.get_preset("pi05")
    shapes = flatten(jax.eval_shape(lambda k: M.init_params(cfg, k, method="flow"), jax.random.key(0)))
    s = {k: tuple(v.shape) for k, v in shapes.items()}
    # So400m/14: width 1152, depth 27, MLP 4304, 16 heads; 224 px -> 256 tokens.
    assert s["PaliGemma/img/embedding/kernel"] == (14, 14, 3, 1152)
    assert s["PaliGemma/img/pos_embedding"] == (1, 256, 1152)
    assert s["PaliGemma/img/Transformer/encoderblock/MlpBlock_0/Dense_0/kernel"] == (27, 1152, 4304)
    assert s["PaliGemma/img/Transformer/encoderblock/MultiHeadDotProductAttention_0/query/kernel"] == (27, 1152, 16, 72)
    assert s["PaliGemma/img/head/kernel"] == (1152, 2048)
    # Gemma-2B: width 2048, depth 18, MLP 16384, 8 heads, 1 KV head, head dim 256.
    assert s["PaliGemma/llm/embedder/input_embedding"] == (257_152, 2048)
    assert s["PaliGemma/llm/layers/attn/q_einsum/w"] == (18, 8, 2048, 256)
    assert s["PaliGemma/llm/layers/attn/kv_einsum/w"] == (18, 2, 1, 2048, 256)
    assert s["PaliGemma/llm/layers/mlp/gating_einsum"] == (18, 2, 2048, 16_384)
    # Gemma-300M expert: width 1024, MLP 4096, same head layout, adaRMS norms.
    assert s["PaliGemma/llm/layers/attn/q_einsum_1/w"] == (18, 8, 1024, 256)
    assert s["PaliGemma/llm/layers/attn/attn_vec_einsum_1/w"] == (18, 8, 256, 1024)
    assert s["PaliGemma/llm/layers/mlp_1/linear"] == (18, 4096, 1024)
    assert s["PaliGemma/llm/layers/pre_attention_norm_1/Dense_0/kernel"] == (18, 1024, 3072)
    assert s["action_in_proj/kernel"] == (32, 1024) and s["action_out_proj/kernel"] == (1024, 32)
    total = sum(int(np.prod(v)) for v in s.values())
    assert total == 3_353_433_872, total  # openpi's pi0.5 tree (params_tree_full.json): 3.35B
    assert all(v.dtype == jnp.float32 for v in shapes.values())


@pytest.mark.parametrize("method", M.METHODS)
def test_init_eval_shape_every_method(method):
    shapes = jax.eval_shape(lambda k: M.init_params(CFG, k, method=method), jax.random.key(0))
    names = set(shapes)
    assert {"PaliGemma", "action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"} <= names
    assert ("interval_mlp_in" in names) == (method == "meanflow")
    assert ("target_time_mlp_in" in names) == (method == "snapflow")


def test_prefix_unaffected_by_action_tokens(params, prefix):
    tokens, mask = prefix
    b = tokens.shape[0]
    fwd = jax.jit(lambda p, x, t: M.joint_forward(p, CFG, tokens, mask, x, M.time_condition(p, CFG, t)))
    x1 = jax.random.normal(jax.random.key(2), (b, CFG.action_horizon, CFG.action_dim))
    r1 = fwd(params, x1, jnp.full((b,), 0.3))
    r2 = fwd(params, 3.0 * x1 + 1.0, jnp.full((b,), 0.9))
    # Valid prefix tokens never see the suffix. (A masked prefix token's row is fully masked
    # and attends uniformly to everything, as in openpi; nothing ever reads its output.)
    valid = np.asarray(mask)
    assert not valid.all()  # the fixture has a masked camera and text padding
    np.testing.assert_array_equal(np.asarray(r1["prefix_out"])[valid], np.asarray(r2["prefix_out"])[valid])
    assert float(jnp.max(jnp.abs(r1["out"] - r2["out"]))) > 1e-3  # ...while the suffix does change


def test_cached_generation_equals_uncached_forward(params, prefix):
    tokens, mask = prefix
    b = tokens.shape[0]
    x = jax.random.normal(jax.random.key(3), (b, CFG.action_horizon, CFG.action_dim))
    t = jnp.array([0.2, 0.8])

    @jax.jit
    def both(p):
        full = M.joint_forward(p, CFG, tokens, mask, x, M.time_condition(p, CFG, t))["out"]
        return full, M.velocity(p, CFG, M.prefix_from_tokens(p, CFG, tokens, mask), x, t)

    full, cached = both(params)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(full), atol=1e-5, rtol=1e-5)


def test_masked_camera_and_padding_change_nothing(params, obs):
    def run(o):
        return M.sample_actions(params, CFG, o, jax.random.key(4), method="drift", num_steps=1)

    base = run(obs)
    # obs has camera N-1 of sample 1 masked: changing that image changes nothing ...
    obs2 = obs.replace(images=obs.images.at[-1, -1].set(0.5))
    np.testing.assert_allclose(np.asarray(run(obs2)), np.asarray(base), atol=1e-6)
    # ... nor does a padding token; a valid image does.
    pad = int(np.argmin(np.asarray(obs.token_mask[0])))
    assert not bool(obs.token_mask[0, pad])
    obs3 = obs.replace(tokens=obs.tokens.at[0, pad].set(77))
    np.testing.assert_allclose(np.asarray(run(obs3)), np.asarray(base), atol=1e-6)
    obs4 = obs.replace(images=obs.images.at[0, 0].set(0.0))
    assert float(jnp.max(jnp.abs(run(obs4)[0] - base[0]))) > 1e-4


def _flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost["flops"])


def test_sibling_cost_grows_only_by_expert_share():
    # A realistic prefix: 2 cameras x 64 patches + 32 text tokens = 160 prefix tokens, H = 10.
    cfg = M.get_preset("tiny", image_size=64, max_token_len=32)
    p = jax.eval_shape(lambda k: M.init_params(cfg, k, method="drift"), jax.random.key(0))
    o = jax.eval_shape(lambda: make_obs(cfg, jax.random.key(0)))

    def gen(g):
        def fn(p, o, n):
            return M.generate_siblings(p, cfg, M.encode_prefix(p, cfg, o), n)

        n = jax.ShapeDtypeStruct((2, g, cfg.action_horizon, cfg.action_dim), jnp.float32)
        return _flops(fn, p, o, n)

    prefix_only = _flops(lambda p, o: M.encode_prefix(p, cfg, o), p, o)
    f1, f8 = gen(1), gen(8)
    expert = f1 - prefix_only
    assert 0 < expert < prefix_only
    assert f8 < 0.3 * 8 * f1, (f1, f8)
    # The growth is the expert's share, G - 1 more times, and nothing else.
    np.testing.assert_allclose(f8 - f1, 7 * expert, rtol=0.15)


def _norms(tree):
    return {k: float(jnp.sqrt(jnp.sum(jnp.square(v)))) for k, v in flatten(tree).items()}


def _train_step(method):
    """One SGD step (and, for drift, the same step with a frozen backbone, in the same
    compiled program: the forward passes are shared) plus sampling from the stepped params."""
    params = M.init_params(CFG, jax.random.key(13), method=method)
    batch = make_batch(CFG, jax.random.key(14))
    loss_fn = make_loss(method, CFG, num_siblings=4)
    frozen_fn = make_loss(method, CFG, num_siblings=4, freeze_backbone=True)
    steps = 10 if method == "flow" else 1

    @jax.jit
    def step(p, key):
        (loss, metrics), g = jax.value_and_grad(loss_fn, has_aux=True)(p, batch, key)
        new = jax.tree.map(lambda w, d: w - 1e-2 * d, p, g)
        out = {"new": new, "grads": g, "loss": loss, "metrics": metrics}
        if method == "drift":
            out["frozen_grads"] = jax.grad(lambda p: frozen_fn(p, batch, key)[0])(p)
        else:
            out["actions"] = M.sample_actions(new, CFG, batch["obs"], key, method=method, num_steps=steps)
        return out

    out = step(params, jax.random.key(15))
    if method == "drift":  # the public entry point, compiled once and shared with other tests
        out["actions"] = M.sample_actions(out["new"], CFG, batch["obs"], jax.random.key(4), method="drift", num_steps=1)
    out["grads"] = _norms(out["grads"])
    if "frozen_grads" in out:
        out["frozen_grads"] = _norms(out["frozen_grads"])
    return {**out, "params": params, "batch": batch}


@pytest.fixture(scope="module")
def trained():
    """One SGD step of every head, computed once."""
    return {m: _train_step(m) for m in M.METHODS}


def test_gradients_reach_backbone_and_expert(trained):
    r = trained["drift"]
    loss, metrics, g = r["loss"], r["metrics"], r["grads"]
    assert np.isfinite(float(loss)) and all(np.isfinite(float(v)) for v in metrics.values())
    groups = {
        "vision": [v for k, v in g.items() if k.startswith("PaliGemma/img/")],
        "text embedding": [g["PaliGemma/llm/embedder/input_embedding"]],
        "backbone layers": [v for k, v in g.items() if M.is_backbone_path(k) and "/llm/layers/" in k],
        "expert layers": [v for k, v in g.items() if not M.is_backbone_path(k) and "/llm/layers/" in k],
        "action projections": [g["action_in_proj/kernel"], g["action_out_proj/kernel"]],
    }
    for name, vals in groups.items():
        assert vals and sum(vals) > 0, f"no gradient reaches the {name}"


def test_frozen_backbone_gets_exactly_zero_gradient(trained):
    g = trained["drift"]["frozen_grads"]
    backbone = {k: v for k, v in g.items() if M.is_backbone_path(k)}
    expert = {k: v for k, v in g.items() if not M.is_backbone_path(k)}
    assert backbone and all(v == 0.0 for v in backbone.values())
    assert sum(expert.values()) > 0
    assert g["action_out_proj/kernel"] > 0


def test_backbone_mask_and_reinit(params):
    mask = flatten(M.backbone_mask(params))
    assert mask["PaliGemma/img/Transformer/encoderblock/LayerNorm_1/scale"]  # a "_1" in the ViT is backbone
    assert mask["PaliGemma/llm/layers/attn/q_einsum/w"] and not mask["PaliGemma/llm/layers/attn/q_einsum_1/w"]
    assert not mask["PaliGemma/llm/final_norm_1/Dense_0/kernel"] and not mask["time_mlp_in/kernel"]
    new = flatten(M.reinit_action_expert(params, CFG, jax.random.key(9), method="drift"))
    old = flatten(params)
    assert set(new) == set(old)
    for k in old:
        same = np.array_equal(np.asarray(new[k]), np.asarray(old[k]))
        if mask[k]:
            assert same, f"backbone leaf {k} changed"
        elif "kernel" in k and "Dense_0" not in k and "_mlp_out" not in k or k.endswith("/w"):
            assert not same, f"expert leaf {k} was not re-initialised"


def test_drift_head_warm_start_is_one_step_flow(params, prefix):
    """Drifting from a flow checkpoint (expert kept) starts exactly as 1-step flow."""
    noise = jax.random.normal(jax.random.key(10), (2, CFG.action_horizon, CFG.action_dim))

    @jax.jit
    def run(p, tokens, mask):
        cache = M.prefix_from_tokens(p, CFG, tokens, mask)
        drift = M.generate_chunk(p, CFG, cache, noise)
        flow1 = M.sample_from_cache(p, CFG, cache, noise, method="flow", num_steps=1)
        return drift, flow1, M.generate_siblings(p, CFG, cache, jnp.stack([noise, -noise], axis=1))

    drift, flow1, sib = run(params, *prefix)
    np.testing.assert_allclose(np.asarray(drift), np.asarray(flow1), atol=1e-6)
    np.testing.assert_allclose(np.asarray(sib[:, 0]), np.asarray(drift), atol=1e-5)


def test_extra_time_inputs_start_at_zero(params, prefix):
    x = jax.random.normal(jax.random.key(11), (2, CFG.action_horizon, CFG.action_dim))
    t = jnp.array([0.7, 0.4])
    converted = {m: M.convert_params(params, CFG, jax.random.key(12), method=m) for m in ("meanflow", "snapflow")}

    @jax.jit
    def run(params, converted, tokens, mask):
        cache = M.prefix_from_tokens(params, CFG, tokens, mask)
        outs = {"flow": M.velocity(params, CFG, cache, x, t)}
        for m, p in converted.items():
            for second in (0.0, 0.5):
                outs[f"{m}@{second}"] = M.velocity(p, CFG, cache, x, t, method=m, second=jnp.full((2,), second))
        return outs

    outs = run(params, converted, *prefix)
    for k, out in outs.items():
        np.testing.assert_allclose(np.asarray(out), np.asarray(outs["flow"]), atol=1e-6, err_msg=str(k))
    with pytest.raises(KeyError, match="convert_params"):
        jax.eval_shape(lambda p: M.time_condition(p, CFG, t, method="snapflow", second=t), params)


def test_the_smooth_time_embedding_flattens_the_time_derivative(params):
    """MeanFlow's target holds du/dt: under pi05's embedding (periods down to 0.004) the
    adaRMS condition's slope in t is steep, under the smooth one (periods from 1) it is not;
    both embed the same params, and old checkpoints' configs load as pi05."""
    t = jnp.array([0.2, 0.5, 0.8])
    slopes = {}
    for name in M.TIME_EMBEDDINGS:
        cfg = CFG.replace(time_embedding=name)
        _, slope = jax.jvp(lambda t: M.time_condition(params, cfg, t), (t,), (jnp.ones_like(t),))
        assert np.all(np.isfinite(np.asarray(slope))), name
        slopes[name] = float(jnp.sqrt(jnp.mean(jnp.square(slope))))
    assert CFG.time_embedding == "pi05"
    assert slopes["smooth"] < 0.05 * slopes["pi05"], slopes
    with pytest.raises(ValueError, match="time_embedding"):
        CFG.replace(time_embedding="steep")
    assert M.saved_model_fields({"width": 3}) == {"time_embedding": "pi05", "width": 3}
    assert M.saved_model_fields({"time_embedding": "smooth"})["time_embedding"] == "smooth"


@pytest.mark.parametrize("method", M.METHODS)
def test_every_head_trains_a_step_and_samples(trained, method):
    r = trained[method]
    params, p1, loss, metrics, acts = r["params"], r["new"], r["loss"], r["metrics"], r["actions"]
    assert np.isfinite(float(loss)), method
    assert metrics and all(jnp.ndim(v) == 0 and np.isfinite(float(v)) for v in metrics.values()), metrics
    assert any(float(jnp.max(jnp.abs(a - b))) > 0 for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(params)))
    if method == "snapflow":  # the loss is the weighted sum
        np.testing.assert_allclose(
            float(loss), 0.5 * float(metrics["flow_mse"]) + 0.05 * float(metrics["shortcut_mse"]), rtol=1e-6
        )
    assert acts.shape == (2, CFG.action_horizon, CFG.action_dim) and acts.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(acts)))


@pytest.mark.parametrize("method", M.METHODS)
def test_bf16_compute_with_fp32_params_is_finite(method):
    """The GPU grid trains every method in bfloat16 (MeanFlow's JVP and SnapFlow's second
    time input included): a dtype clash there would cost a device session, not a CPU run."""
    cfg = M.get_preset("tiny", dtype="bfloat16")
    params = M.init_params(cfg, jax.random.key(17), method=method)
    batch = make_batch(cfg, jax.random.key(18))
    loss_fn = make_loss(method, cfg, **({"num_siblings": 4} if method == "drift" else {}))

    @jax.jit
    def run(p, key):
        (loss, _), g = jax.value_and_grad(loss_fn, has_aux=True)(p, batch, key)
        cache = M.encode_prefix(p, cfg, batch["obs"])
        return loss, g, cache.k.dtype == jnp.bfloat16, M.sample_from_cache(p, cfg, cache, batch["actions"], method=method,
                                                                           num_steps=2)

    loss, g, cache_is_bf16, acts = run(params, jax.random.key(19))
    assert np.isfinite(float(loss))
    assert all(leaf.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(g))
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(params))
    assert bool(cache_is_bf16)
    assert acts.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(acts)))


def test_bad_inputs_raise_clear_errors(params, obs):
    with pytest.raises(ValueError, match="Observation.images"):
        M.encode_prefix(params, CFG, obs.replace(images=obs.images[:, :1]))
    with pytest.raises(ValueError, match="method"):
        M.init_params(CFG, jax.random.key(0), method="ddpm")
    with pytest.raises(ValueError, match="unknown preset"):
        M.get_preset("huge")
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        M.get_preset("tiny", widht=3)


def test_tokenizer_pi05_prompt_and_state_bins():
    assert list(T.discretize_state([-1.0, 0.0, 0.999, 1.0])) == [0, 128, 255, 255]
    text = T.format_prompt("pick_up the cube\n", state=[-1.0, 0.0])
    assert text == "Task: pick up the cube, State: 0 128;\nAction: "
    ids, mask = M.tokenize_prompt("pick up", state=[0.0], max_len=64)
    assert ids.shape == (64,) and ids.dtype == np.int32 and mask.dtype == bool
    n = int(mask.sum())
    assert ids[0] == T.BOS_ID and np.all(ids[n:] == T.PAD_ID) and mask[:n].all()
    assert T.ByteTokenizer().decode(ids[1:n]) == "Task: pick up, State: 128;\nAction: "
    with pytest.warns(UserWarning, match="truncated"):
        ids2, mask2 = M.tokenize_prompt("pick up", max_len=4)
    assert mask2.all() and ids2[0] == T.BOS_ID
    with pytest.raises((ImportError, FileNotFoundError)):
        T.get_tokenizer("sentencepiece", model_path="/nonexistent/tokenizer.model")


def test_openpi_name_mapping_roundtrip(params):
    flat = M.params_to_openpi(params)
    assert "PaliGemma/llm/layers/attn/kv_einsum_1/w" in flat
    back = M.params_from_openpi({k + "/value": v for k, v in flat.items()}, CFG)
    assert jax.tree.structure(back) == jax.tree.structure(params)
    bad = dict(flat)
    bad.pop("action_in_proj/bias")
    with pytest.raises(ValueError, match="action_in_proj/bias"):
        M.params_from_openpi(bad, CFG)
