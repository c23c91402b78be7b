"""Numerical parity with openpi's JAX pi0.5 (issue 10).

The fixture ``../shared/openpi_parity`` (beside the repository) holds openpi's outputs for
a reduced-width pi0.5 (Gemma "dummy" for both experts, full So400m/14 vision) whose weights
are regenerated bit-exactly from a hash recipe. The weights are loaded through driftjax's
openpi name mapping (``params_from_openpi``) and every recorded tensor is compared.

Convention boundaries (none needed a conversion): driftjax's flow time runs 1 (noise) -> 0
like openpi's; its KV cache has openpi's (layer, B, S, K, H) layout; the prefix carries no
autoregressive flags, so ``prefix_ar_mask`` is all False by construction; openpi's images
dict in order (base, left wrist, right wrist) is driftjax's camera axis.
"""

from __future__ import annotations

import hashlib
import json
import os
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax import models as M
from driftjax.models import policy
from driftjax.objectives import flow as flow_obj

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(os.environ.get("DRIFTJAX_OPENPI_PARITY", REPO.parent / "shared" / "openpi_parity"))
CACHE = Path(os.environ.get("DRIFTJAX_PARITY_CACHE", Path.home() / ".cache" / "driftjax" / "parity"))
CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


def _require_fixture():
    if not (FIXTURE / "reference.npz").is_file() or not (FIXTURE / "params_tree.json").is_file():
        pytest.fail(
            f"openpi parity fixture not found at {FIXTURE} (expected reference.npz and params_tree.json; "
            "CI checks it out as ../shared/openpi_parity beside the repo, or set DRIFTJAX_OPENPI_PARITY)"
        )


# --- the fixture's weight recipe (numpy, not jnp: FMA would change the rounding) ----------


def _hash_uniform(path: str, n: int) -> np.ndarray:
    z = np.arange(n, dtype=np.uint64) | (np.uint64(zlib.crc32(path.encode())) << np.uint64(32))
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(40)).astype(np.float32) * np.float32(2.0**-24)


def _hash_leaf(leaf: dict) -> np.ndarray:
    u = _hash_uniform(leaf["path"], leaf["size"])
    half = np.float32(leaf["hash_halfwidth"])
    return (np.float32(leaf["hash_offset"]) + half * (np.float32(2) * u - np.float32(1))).reshape(leaf["shape"])


def _hash_params_cached() -> dict:
    """{openpi path: float32 array}, generated once and kept on disk (memory-mapped)."""
    tree_json = FIXTURE / "params_tree.json"
    digest = hashlib.sha256(tree_json.read_bytes()).hexdigest()[:16]
    leaves = json.loads(tree_json.read_text())["leaves"]
    folder = CACHE / digest
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for leaf in leaves:
        f = folder / (leaf["path"].replace("/", "__") + ".npy")
        if not f.is_file():
            arr = _hash_leaf(leaf)
            # The recipe's own checksum guards against a wrong regeneration.
            np.testing.assert_allclose(arr.ravel()[:4], leaf["hash_first4"], rtol=0, atol=0)
            tmp = f.with_suffix(".tmp.npy")
            np.save(tmp, arr)
            os.replace(tmp, f)
            del arr
        out[leaf["path"]] = np.load(f, mmap_mode="r")
    return out


# --- comparison -----------------------------------------------------------------------------


def _compare(results: dict, ref, specs: list[tuple[str, str, float, float]]):
    """specs: (result name, reference key, atol, rtol); rtol is relative to max|ref|.

    Returns rows (name, max_abs_err, max_abs_ref, ok) in spec order.
    """
    rows = []
    for name, key, atol, rtol in specs:
        got, want = np.asarray(results[name]), np.asarray(ref[key])
        if got.shape != want.shape:
            rows.append((name, float("inf"), 0.0, False, f"shape {got.shape} != {want.shape}"))
            continue
        if want.dtype == bool or np.issubdtype(want.dtype, np.integer):
            err = float(np.max(got.astype(np.int64) != want.astype(np.int64)))
            rows.append((name, err, 1.0, err == 0, "exact"))
            continue
        err = float(np.max(np.abs(got.astype(np.float64) - want.astype(np.float64))))
        scale = float(np.max(np.abs(want)))
        tol = atol + rtol * scale
        ok = bool(np.isfinite(err) and err <= tol)
        rows.append((name, err, scale, ok, f"tol {tol:.2e}"))
    return rows


def _assert_rows(rows, label):
    table = "\n".join(
        f"  {'ok ' if ok else 'BAD'} {name:28s} max|err|={err:.3e} max|ref|={scale:.3e} ({note})"
        for name, err, scale, ok, note in rows
    )
    bad = [r for r in rows if not r[3]]
    assert not bad, (
        f"{label}: first diverging tensor is {bad[0][0]!r} (max abs error {bad[0][1]:.3e}, "
        f"max abs reference {bad[0][2]:.3e}, {bad[0][4]}); all tensors:\n{table}"
    )
    print(f"{label}:\n{table}")


# --- fixtures -----------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def ref():
    _require_fixture()
    return dict(np.load(FIXTURE / "reference.npz"))


@pytest.fixture(scope="session")
def openpi_params():
    _require_fixture()
    flat = _hash_params_cached()
    # Through driftjax's openpi mapping, with the config's shape check.
    params = M.params_from_openpi(flat, M.get_preset("openpi_dummy"), dtype=None)
    return jax.tree.map(jnp.asarray, params)


def _observation(ref) -> M.Observation:
    return M.Observation(
        images=jnp.stack([ref[f"in/image/{c}"] for c in CAMERAS], axis=1),
        image_mask=jnp.stack([ref[f"in/image_mask/{c}"] for c in CAMERAS], axis=1),
        tokens=jnp.asarray(ref["in/tokenized_prompt"]),
        token_mask=jnp.asarray(ref["in/tokenized_prompt_mask"]),
    )


def _run(params, cfg, ref, *, full: bool) -> dict:
    """driftjax's counterparts of the fixture's tensors (one ViT pass per call, plus one
    end-to-end ``sample_actions`` in the full float32 run)."""
    obs = _observation(ref)
    out = {}
    embed = jax.jit(lambda p, o: policy.embed_prefix(p, cfg, o, return_aux=True))
    tokens, mask, aux = embed(params, obs)
    out["prefix_tokens"], out["prefix_mask"] = tokens, mask
    out["prefix_ar_mask"] = np.zeros(mask.shape[1], bool)
    x_t, t = jnp.asarray(ref["in/x_t"]), jnp.asarray(ref["in/time"])

    @jax.jit
    def suffix_pass(p, tokens, mask, x_t, t):
        cond = M.time_condition(p, cfg, t)
        res = M.joint_forward(p, cfg, tokens, mask, x_t, cond)
        res["adarms_cond"], res["suffix_tokens"] = cond, M.embed_suffix(p, x_t)
        return res

    res = suffix_pass(params, tokens, mask, x_t, t)
    out["suffix_out"], out["v_t"] = res["suffix_out"], res["out"]
    sample = jax.jit(
        lambda p, c, n, k: M.sample_from_cache(p, cfg, c, n, method="flow", num_steps=k), static_argnums=3
    )
    cache_fn = jax.jit(lambda p, tokens, mask: policy.prefix_from_tokens(p, cfg, tokens, mask, return_outputs=True))
    cache, prefix_only = cache_fn(params, tokens, mask)
    noise = jnp.asarray(ref["in/noise"])
    out["actions_sampled"] = sample(params, cache, noise, 10)
    if not full:
        return out
    out["prefix_out"], out["adarms_cond"], out["suffix_tokens"] = res["prefix_out"], res["adarms_cond"], res["suffix_tokens"]
    out["attn_mask"], out["positions"] = res["attn_mask"], res["positions"]
    out["suffix_mask"] = np.ones(x_t.shape[:2], bool)
    out["suffix_ar_mask"] = np.arange(x_t.shape[1]) == 0
    out["prefix_only_out"], out["kv_cache_k"], out["kv_cache_v"] = prefix_only, cache.k, cache.v
    out["siglip_base_stem"] = aux["stem"][:, 0]
    out["siglip_base_encoded"] = aux["encoded"][:, 0]
    out["siglip_base_logits"] = aux["logits_2d"][:, 0]
    out["actions_sampled_1step"] = sample(params, cache, noise, 1)
    noise7 = jax.random.normal(jax.random.key(7), noise.shape)
    out["noise_rng7"] = noise7
    out["actions_sampled_rng7"] = sample(params, cache, noise7, 10)
    # openpi's compute_loss(key(123)): driftjax's flow objective draws the same noise and time.
    actions = jnp.asarray(ref["in/actions"])
    noise_l, time_l = flow_obj.sample_noise_and_time(jax.random.key(123), actions)
    out["compute_loss_rng123_noise"], out["compute_loss_rng123_time"] = noise_l, time_l
    x_l = time_l[:, None, None] * noise_l + (1 - time_l[:, None, None]) * actions
    v_l = jax.jit(lambda p, c, x, t: M.velocity(p, cfg, c, x, t))(params, cache, x_l, time_l)
    out["compute_loss_rng123"] = jnp.mean(jnp.square(v_l - (noise_l - actions)), axis=-1)
    # The one public entry point, end to end (a second ViT pass).
    out["actions_sampled_e2e"] = M.sample_actions(
        params, cfg, _observation(ref), jax.random.key(0), method="flow", num_steps=10, noise=noise
    )
    return jax.tree.map(np.asarray, out)


F32 = 1e-4
FLOAT32_SPECS = [
    # name, reference key, atol, rtol (relative to max|ref|)
    ("siglip_base_stem", "out/siglip_base_stem", 0, F32),
    ("siglip_base_encoded", "out/siglip_base_encoded", 0, F32),
    ("siglip_base_logits", "out/siglip_base_logits", 0, F32),
    ("prefix_tokens", "out/prefix_tokens", 0, F32),
    ("prefix_mask", "out/prefix_mask", 0, 0),
    ("prefix_ar_mask", "out/prefix_ar_mask", 0, 0),
    ("suffix_tokens", "out/suffix_tokens", F32, F32),
    ("suffix_mask", "out/suffix_mask", 0, 0),
    ("suffix_ar_mask", "out/suffix_ar_mask", 0, 0),
    ("adarms_cond", "out/adarms_cond", F32, F32),
    ("attn_mask", "out/attn_mask", 0, 0),
    ("positions", "out/positions", 0, 0),
    ("prefix_only_out", "out/prefix_only_out", F32, F32),
    ("kv_cache_k", "out/kv_cache_k", F32, F32),
    ("kv_cache_v", "out/kv_cache_v", F32, F32),
    ("prefix_out", "out/prefix_out", F32, F32),
    ("suffix_out", "out/suffix_out", F32, F32),
    ("v_t", "out/v_t", F32, 0),
    ("actions_sampled", "out/actions_sampled", F32, 0),
    ("actions_sampled_e2e", "out/actions_sampled", F32, 0),
    ("actions_sampled_1step", "out/actions_sampled_1step", F32, 0),
    ("noise_rng7", "out/noise_rng7", 1e-6, 0),
    ("actions_sampled_rng7", "out/actions_sampled_rng7", F32, 0),
    ("compute_loss_rng123_noise", "out/compute_loss_rng123_noise", 1e-6, 0),
    ("compute_loss_rng123_time", "out/compute_loss_rng123_time", 1e-6, 0),
    ("compute_loss_rng123", "out/compute_loss_rng123", F32, F32),
]
# bf16 vs openpi's bf16: both round differently from float32 (openpi's own bf16-vs-fp32 gap
# is ~6e-3 relative on v_t), so compare relative to the tensor's scale, loosely.
# Measured on CPU (jax 0.10): prefix_tokens 1.8e-2, suffix_out 8e-3, v_t 3.6e-3, actions 1e-3
# (bf16 ulps compound differently through 27 ViT layers depending on XLA's fusions).
BF16_SPECS = [
    ("prefix_tokens", "out_bf16/prefix_tokens", 0, 4e-2),
    ("suffix_out", "out_bf16/suffix_out", 0, 3e-2),
    ("v_t", "out_bf16/v_t", 0, 2e-2),
    ("actions_sampled", "out_bf16/actions_sampled", 0, 1e-2),
]


def test_fixture_covers_every_recorded_tensor(ref):
    recorded = {k for k in ref if k.startswith("out")}
    compared = {key for _, key, _, _ in FLOAT32_SPECS + BF16_SPECS}
    assert recorded == compared, f"not compared: {sorted(recorded - compared)}; unknown: {sorted(compared - recorded)}"


def test_parity_float32(openpi_params, ref):
    cfg = M.get_preset("openpi_dummy", dtype="float32")
    results = _run(openpi_params, cfg, ref, full=True)
    _assert_rows(_compare(results, ref, FLOAT32_SPECS), "float32 parity with openpi")


def test_parity_bfloat16(openpi_params, ref):
    cfg = M.get_preset("openpi_dummy", dtype="bfloat16")
    results = jax.tree.map(lambda a: np.asarray(a, np.float32), _run(openpi_params, cfg, ref, full=False))
    rows = _compare(results, ref, BF16_SPECS)
    _assert_rows(rows, "bfloat16 parity with openpi")
    # The loose tolerance must still separate a correct model from a wrong one: bf16 results
    # are closer to openpi's bf16 than openpi's float32 v_t is to a changed input (t + 0.1
    # moves v_t by ~1.0, see the fixture's README).
    assert np.max(np.abs(results["v_t"] - ref["out_bf16/v_t"])) < 0.1


def test_orbax_checkpoint_leaves_land_where_the_mapping_says():
    """openpi's released layout (``ckpt_struct``: every leaf holds ``leaf_id + 0.01 * pattern``)
    loads through ``pretrained.load_openpi_params`` with each leaf at its own path."""
    _require_fixture()
    from driftjax.models import pretrained

    leaves = {l["path"]: l for l in json.loads((FIXTURE / "params_tree.json").read_text())["leaves"]}
    params = pretrained.load_openpi_params(FIXTURE / "ckpt_struct", M.get_preset("openpi_dummy"))
    flat = M.interop.flatten(params)
    assert set(flat) == set(leaves)
    for path, leaf in leaves.items():
        arr = flat[path]
        assert arr.shape == tuple(leaf["shape"]), path
        # The integer part identifies the leaf; the fractional part is a per-index pattern.
        first = arr.reshape(-1)[:64]
        np.testing.assert_array_equal(np.floor(first + 1e-3), leaf["struct_leaf_id"], err_msg=path)
        idx = np.unravel_index(np.arange(first.size), arr.shape)
        pattern = sum((ax + 1) * i for ax, i in enumerate(idx)) % 97
        np.testing.assert_allclose(first, leaf["struct_leaf_id"] + 0.01 * pattern, atol=1e-3, err_msg=path)
    backbone = M.interop.flatten(
        pretrained.load_openpi_params(FIXTURE / "ckpt_struct", M.get_preset("openpi_dummy"), backbone_only=True)
    )
    assert set(backbone) == {p for p in leaves if M.is_backbone_path(p)}
