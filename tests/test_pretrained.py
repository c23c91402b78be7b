"""Pretrained weights (issue 8): openpi checkpoints and PaliGemma npz into driftjax params.

Synthetic checkpoints have openpi's exact tree (names and ranks from the full-size pi0.5
tree ``params_tree_full.json`` of the openpi fixture, dimensions rescaled to a small
config) and are written with orbax as openpi writes ``<checkpoint>/params``. Each leaf holds
values no other leaf holds, so "every leaf lands where the mapping says" is an exact check.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from driftjax import models as M
from driftjax.models import interop, pretrained
from driftjax.models.interop import MappingError

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(os.environ.get("DRIFTJAX_OPENPI_PARITY", REPO.parent / "shared" / "openpi_parity"))
FULL_TREE = FIXTURE / "params_tree_full.json"

# Reduced width with (mostly) distinct sizes, so a swapped axis cannot go unnoticed.
CFG = M.ModelConfig(
    name="reduced", vocab_size=50, width=48, depth=2, mlp_dim=40, num_heads=4, num_kv_heads=1, head_dim=8,
    expert_width=24, expert_mlp_dim=20, vit_width=12, vit_depth=3, vit_mlp_dim=28, vit_num_heads=2,
    patch_size=4, image_size=8, action_dim=5, max_token_len=8, remat=False, unroll_layers=True,
)
# Full pi0.5 size -> CFG size, per dimension value (test-side, independent of interop's table).
_RESCALE = {
    257_152: CFG.vocab_size, 2048: CFG.width, 18: CFG.depth, 16_384: CFG.mlp_dim, 8: CFG.num_heads,
    1: 1, 256: CFG.head_dim, 1024: CFG.expert_width, 3072: 3 * CFG.expert_width, 4096: CFG.expert_mlp_dim,
    1152: CFG.vit_width, 27: CFG.vit_depth, 4304: CFG.vit_mlp_dim, 16: CFG.vit_num_heads,
    72: CFG.vit_width // CFG.vit_num_heads, 14: CFG.patch_size, 3: 3, 2: 2, 32: CFG.action_dim,
}


def _full_leaves() -> dict:
    if not FULL_TREE.exists():
        pytest.fail(f"openpi fixture not found at {FIXTURE} (CI checks it out as ../shared/openpi_parity; "
                    "or set DRIFTJAX_OPENPI_PARITY)")
    return {l["path"]: tuple(l["shape"]) for l in json.loads(FULL_TREE.read_text())["leaves"]}


def _reduced_shape(path: str, shape: tuple) -> tuple:
    if path.endswith("pos_embedding"):  # (1, tokens, width): 256 here counts image tokens
        return (1, CFG.tokens_per_image, CFG.vit_width)
    return tuple(_RESCALE[d] for d in shape)


@pytest.fixture(scope="module")
def reduced_shapes():
    return {p: _reduced_shape(p, s) for p, s in _full_leaves().items()}


def _distinct(shapes: dict) -> dict:
    """Leaf i holds i * 2**14 + (0, 1, 2, ...): exact in float32, unique across the tree."""
    return {p: (np.float32(i * 2**14) + np.arange(int(np.prod(s)), dtype=np.float32)).reshape(s)
            for i, (p, s) in enumerate(sorted(shapes.items()), start=1)}


def _save(path: Path, item: dict) -> Path:
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(path, args=ocp.args.PyTreeSave(item))
    return path


@pytest.fixture(scope="module")
def source(reduced_shapes):
    return _distinct(reduced_shapes)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, source):
    """A released-style openpi checkpoint: ``<ckpt>/params`` holding ``{"params": pure_dict}``."""
    root = tmp_path_factory.mktemp("openpi") / "pi05_reduced"
    _save(root / "params", {"params": interop.unflatten(source)})
    return root


def _assert_same_flat(got: dict, want: dict):
    assert set(got) == set(want), sorted(set(got) ^ set(want))
    for k in want:
        assert got[k].dtype == np.float32, k
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


# ---------------------------------------------------------------------------------------------
# The mapping table.


def test_full_size_mapping_is_openpis_pi05_tree():
    """The explicit table for ``pi05`` is openpi's full tree, and maps onto driftjax's pi05
    params by ``jax.eval_shape`` in both directions (nothing allocated)."""
    full = _full_leaves()
    cfg = M.get_preset("pi05")
    assert interop.openpi_shapes(cfg) == full
    model = jax.eval_shape(lambda k: M.init_params(cfg, k, method="flow"), jax.random.key(0))
    abstract = {p: jax.ShapeDtypeStruct(s, np.float32) for p, s in full.items()}
    for tree in ({"params": abstract}, {"params": {p + "/value": v for p, v in abstract.items()}}):
        loaded = jax.eval_shape(lambda t: interop.params_from_openpi(t, cfg), tree)
        assert jax.tree.structure(loaded) == jax.tree.structure(model)
        assert jax.tree.map(lambda a: a.shape, loaded) == jax.tree.map(lambda a: a.shape, model)
    backbone = jax.eval_shape(lambda t: interop.params_from_openpi(t, cfg, backbone_only=True), abstract)
    assert set(interop.flatten(backbone)) == {p for p in full if M.is_backbone_path(p)}
    exported = jax.eval_shape(lambda p: interop.params_to_openpi(p, cfg), model)
    assert {p: tuple(a.shape) for p, a in exported.items()} == full
    # A checkpoint of a different model is refused by name, even abstractly.
    with pytest.raises(MappingError, match=r"PaliGemma/llm/layers/mlp/linear: shape \(18, 16384, 2048\)"):
        jax.eval_shape(lambda t: interop.params_from_openpi(t, cfg.replace(mlp_dim=8192)), abstract)


def test_reduced_mapping_follows_the_config(reduced_shapes):
    """Rescaling openpi's tree gives exactly the table for the reduced config and exactly
    the model's own parameter shapes; meanflow/snapflow add only their extra MLPs."""
    assert interop.openpi_shapes(CFG) == reduced_shapes
    for method in ("flow", "drift", "meanflow", "snapflow"):
        model = jax.eval_shape(lambda k, m=method: M.init_params(CFG, k, method=m), jax.random.key(0))
        table = interop.leaf_table(CFG, method=method)
        assert {l.driftjax: l.shape for l in table.values()} == {
            k: tuple(v.shape) for k, v in interop.flatten(model).items()}
        extra = {k for k, l in table.items() if l.group == "extra"}
        assert extra == set(table) - set(reduced_shapes)
        assert bool(extra) == (method in ("meanflow", "snapflow"))
    groups = {l.group for l in interop.leaf_table(CFG).values()}
    assert groups == {"vision", "llm", "expert", "action"}
    assert all(l.backbone == M.is_backbone_path(l.driftjax) for l in interop.leaf_table(CFG).values())


# ---------------------------------------------------------------------------------------------
# openpi checkpoints.


def test_openpi_checkpoint_every_leaf_lands_where_mapped(ckpt, source):
    model = jax.eval_shape(lambda k: M.init_params(CFG, k, method="flow"), jax.random.key(0))
    for path in (ckpt, ckpt / "params"):
        params = pretrained.load_openpi_params(path, CFG)
        assert jax.tree.structure(params) == jax.tree.structure(model)
        flat = interop.flatten(params)
        table = interop.leaf_table(CFG)
        _assert_same_flat({table[k].openpi: v for k, v in ((l.openpi, flat[l.driftjax]) for l in table.values())},
                          source)


def test_training_style_checkpoint_with_value_suffix(tmp_path, source):
    raw = {"params": interop.unflatten({k + "/value": v for k, v in source.items()})}
    path = _save(tmp_path / "params", raw)
    _assert_same_flat(interop.flatten(pretrained.load_openpi_params(path, CFG)), source)
    # Suffixes on only some leaves are not openpi's format: those leaves are named.
    partial = {k + "/value" if i else k: v for i, (k, v) in enumerate(sorted(source.items()))}
    with pytest.raises(MappingError, match="unexpected: PaliGemma/img/Transformer/encoder_norm/scale/value"):
        interop.params_from_openpi(partial, CFG)


def test_checkpoint_of_bf16_jax_arrays(tmp_path, source):
    """Leaves saved as (sharded) jax.Arrays in bfloat16 restore to numpy and are upcast."""
    bf16 = {k: jax.numpy.asarray(v, jax.numpy.bfloat16) for k, v in source.items()}
    path = _save(tmp_path / "params", {"params": interop.unflatten(bf16)})
    meta = json.loads((path / "_METADATA").read_text())["tree_metadata"]
    assert {m["value_metadata"]["value_type"] for m in meta.values()} == {"jax.Array"}
    got = interop.flatten(pretrained.load_openpi_params(path, CFG))
    _assert_same_flat(got, {k: np.asarray(v, np.float32) for k, v in bf16.items()})


def test_backbone_only_then_fresh_expert(ckpt, source):
    """DriftingVLA's recipe: backbone from the checkpoint, expert redrawn."""
    params = pretrained.load_openpi_params(ckpt, CFG, backbone_only=True)
    flat = interop.flatten(params)
    backbone = {k: v for k, v in source.items() if M.is_backbone_path(k)}
    assert len(backbone) == len([l for l in interop.leaf_table(CFG).values() if l.backbone]) > 30
    _assert_same_flat(flat, backbone)
    full = interop.flatten(M.reinit_action_expert(params, CFG, jax.random.key(1), method="drift"))
    assert set(full) == set(source)
    for k in source:
        same = np.array_equal(np.asarray(full[k]), source[k])
        assert same == M.is_backbone_path(k), k  # backbone kept exactly, expert fresh


def test_backbone_only_ignores_the_checkpoints_expert_width(source):
    """A pi0.5 backbone loads into a config with another expert; loading everything names
    every expert leaf whose shape differs."""
    other = CFG.replace(expert_width=32, expert_mlp_dim=12)
    backbone = interop.flatten(interop.params_from_openpi(source, other, backbone_only=True))
    _assert_same_flat(backbone, {k: v for k, v in source.items() if M.is_backbone_path(k)})
    with pytest.raises(MappingError) as err:
        interop.params_from_openpi(source, other)
    named = {m.split(":")[0] for m in err.value.mismatched}
    want, have = interop.openpi_shapes(other), interop.openpi_shapes(CFG)
    assert named == {k for k in want if want[k] != have[k]}
    assert "action_out_proj/bias" not in named and len(named) == 18  # every expert leaf but that one
    assert not err.value.missing and not err.value.unexpected


@pytest.mark.parametrize("case", ["missing", "extra"])
def test_missing_or_extra_leaf_on_disk_is_named(tmp_path, source, case):
    flat = dict(source)
    if case == "missing":
        name = "PaliGemma/llm/layers/attn/kv_einsum_1/w"
        del flat[name]
    else:
        name = "PaliGemma/llm/layers/attn/lora_a/w"
        flat[name] = np.zeros((2, 3), np.float32)
    path = _save(tmp_path / "params", {"params": interop.unflatten(flat)})
    with pytest.raises(MappingError, match=f"{'missing' if case == 'missing' else 'unexpected'}: {name}") as err:
        pretrained.load_openpi_params(path, CFG)
    assert (err.value.missing if case == "missing" else err.value.unexpected) == [name]
    if case == "extra":  # not part of the backbone either: still an error
        with pytest.raises(MappingError, match=name):
            pretrained.load_openpi_params(path, CFG, backbone_only=True)
        # ... unless skipped by name.
        params = pretrained.load_openpi_params(path, CFG, ignore=["*/lora_*"])
        _assert_same_flat(interop.flatten(params), source)


def test_mismatched_shape_and_dtype_are_named(source):
    flat = dict(source)
    flat["action_in_proj/kernel"] = flat["action_in_proj/kernel"].T
    flat["PaliGemma/img/pos_embedding"] = flat["PaliGemma/img/pos_embedding"].astype(np.int32)
    with pytest.raises(MappingError) as err:
        interop.params_from_openpi(flat, CFG)
    assert err.value.mismatched == [
        "PaliGemma/img/pos_embedding: dtype int32, want a float dtype",
        f"action_in_proj/kernel: shape {(CFG.expert_width, CFG.action_dim)}, want {(CFG.action_dim, CFG.expert_width)}",
    ]
    assert "action_in_proj/kernel" in str(err.value)


# ---------------------------------------------------------------------------------------------
# Export.


def test_export_roundtrip_is_exact(ckpt, tmp_path, source):
    params = pretrained.load_openpi_params(ckpt, CFG)
    out = pretrained.save_openpi_params(params, tmp_path / "export" / "params", CFG)
    raw = pretrained.restore_openpi_tree(out)
    assert set(raw) == {"params"}  # openpi's {"params": pure_dict} item
    original = pretrained.restore_openpi_tree(ckpt)
    assert jax.tree.structure(raw) == jax.tree.structure(original)
    _assert_same_flat(interop.flatten(raw["params"]), source)
    back = pretrained.load_openpi_params(tmp_path / "export", CFG)
    _assert_same_flat(interop.flatten(back), interop.flatten(params))
    with pytest.raises(FileExistsError):
        pretrained.save_openpi_params(params, out, CFG)


def test_export_extras_of_other_heads(source):
    params = interop.params_from_openpi(source, CFG)
    extra = {"interval_mlp_in": {"kernel": np.full((24, 24), 0.5, np.float32), "bias": np.ones(24, np.float32)},
             "interval_mlp_out": {"kernel": np.full((24, 24), 2.0, np.float32), "bias": np.zeros(24, np.float32)}}
    meanflow = {**params, **extra}
    kept = interop.params_to_openpi(meanflow, CFG, method="meanflow")
    assert set(kept) - set(source) == {"interval_mlp_in/kernel", "interval_mlp_in/bias",
                                       "interval_mlp_out/kernel", "interval_mlp_out/bias"}
    back = interop.params_from_openpi(kept, CFG, method="meanflow")
    _assert_same_flat(interop.flatten(back), interop.flatten(meanflow))
    with pytest.raises(MappingError, match="pass method='meanflow'"):
        interop.params_from_openpi(kept, CFG)
    _assert_same_flat(interop.params_to_openpi(meanflow, CFG, method="meanflow", extras="drop"), source)
    with pytest.raises(MappingError, match="interval_mlp_out/kernel"):
        interop.params_to_openpi(meanflow, CFG, method="meanflow", extras="error")
    with pytest.raises(MappingError, match="unexpected: interval_mlp_in/bias"):
        interop.params_to_openpi(meanflow, CFG)  # the flow table has no such leaf


# ---------------------------------------------------------------------------------------------
# PaliGemma (big_vision npz).


@pytest.fixture(scope="module")
def paligemma(source):
    """big_vision names: params/img/... and params/llm/... (the backbone without 'PaliGemma/')."""
    return {"params/" + k[len("PaliGemma/"):]: v for k, v in source.items() if M.is_backbone_path(k)}


def test_paligemma_npz_loads_into_the_backbone(tmp_path, paligemma, source):
    path = tmp_path / "pt_224.npz"
    np.savez(path, **paligemma)
    params = pretrained.load_openpi_params(path, CFG, backbone_only=True)
    _assert_same_flat(interop.flatten(params), {k: v for k, v in source.items() if M.is_backbone_path(k)})
    with pytest.raises(ValueError, match="backbone_only=True"):
        pretrained.load_openpi_params(path, CFG, backbone_only=False)
    full = M.reinit_action_expert(params, CFG, jax.random.key(0), method="drift")
    assert set(interop.flatten(full)) == set(source)


def test_paligemma_unscanned_and_bf16_layouts(tmp_path, paligemma, source):
    """big_vision's unscanned names (encoderblock_<i>, layers/<i>) stack to the same tree;
    a .bf16.npz (bfloat16 saved as 2-byte void) is recovered and upcast."""
    unscanned = {}
    for k, v in paligemma.items():
        for stacked, per_layer in (("img/Transformer/encoderblock/", "img/Transformer/encoderblock_{}/"),
                                   ("llm/layers/", "llm/layers/{}/")):
            if k.startswith("params/" + stacked):
                for i in range(v.shape[0]):
                    unscanned["params/" + per_layer.format(i) + k[len("params/" + stacked):]] = v[i]
                break
        else:
            unscanned[k] = v
    assert "params/llm/layers/1/mlp/linear" in unscanned
    assert "params/img/Transformer/encoderblock_2/LayerNorm_0/bias" in unscanned
    want = {k: v for k, v in source.items() if M.is_backbone_path(k)}
    got = interop.params_from_paligemma(unscanned, CFG)
    _assert_same_flat(interop.flatten(got), want)
    del unscanned["params/llm/layers/1/mlp/linear"]
    with pytest.raises(MappingError, match="missing: llm/layers/1/mlp/linear"):
        interop.params_from_paligemma(unscanned, CFG)

    bf16 = {k: v.astype(jax.numpy.bfloat16) for k, v in paligemma.items()}
    path = tmp_path / "pt_224.bf16.npz"
    np.savez(path, **bf16)
    raw = np.load(path)
    assert raw[next(iter(bf16))].dtype.kind == "V"  # how numpy stores bfloat16
    got = interop.flatten(pretrained.load_paligemma_params(path, CFG))
    _assert_same_flat(got, {k: np.asarray(v.astype(jax.numpy.bfloat16), np.float32) for k, v in want.items()})


def test_paligemma_missing_or_extra_key_is_named(paligemma):
    flat = dict(paligemma)
    del flat["params/img/head/kernel"]
    flat["params/llm/layers/post_ffw_norm/scale"] = np.zeros((CFG.depth, CFG.width), np.float32)
    with pytest.raises(MappingError) as err:
        interop.params_from_paligemma(flat, CFG)
    assert err.value.missing == ["PaliGemma/img/head/kernel"]
    assert err.value.unexpected == ["PaliGemma/llm/layers/post_ffw_norm/scale"]
    flat["params/txt/Encoder_0/kernel"] = np.zeros(3, np.float32)
    with pytest.raises(MappingError, match="unexpected: txt/Encoder_0/kernel"):
        interop.params_from_paligemma(flat, CFG)


def test_nothing_is_downloaded():
    with pytest.raises(ValueError, match="local paths only"):
        pretrained.load_openpi_params("gs://openpi-assets/checkpoints/pi05_base/params", CFG)
    with pytest.raises(FileNotFoundError):
        pretrained.load_openpi_params("/nonexistent/pi05_base", CFG)
    with pytest.raises(FileNotFoundError, match="PaliGemma"):
        pretrained.load_openpi_params("/nonexistent/pt_224.npz", CFG, backbone_only=True)
