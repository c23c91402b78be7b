"""openpi <-> driftjax parameter mapping: an explicit, checked name-and-shape table.

driftjax's params tree uses openpi's pi0.5 names and layouts (scanned stacks, layer axis
first), so every openpi leaf maps to the driftjax leaf of the same path. The table below is
still written out leaf by leaf, with each expected shape as a function of the
:class:`ModelConfig`, because it is the contract a checkpoint is checked against: a
loader built on it reports every missing, unexpected, mis-shaped or non-float leaf by name
and never fills a hole silently.

Leaf groups (``Leaf.group``):

* ``vision``  ``PaliGemma/img/...``  the SigLIP ViT and its ``head`` to the decoder width
* ``llm``     ``PaliGemma/llm/...``  the Gemma backbone (expert 0)
* ``expert``  ``PaliGemma/llm/...`` leaves with the ``_1`` suffix (expert 1, adaRMS norms)
* ``action``  ``action_in_proj``, ``action_out_proj``, ``time_mlp_in``, ``time_mlp_out``
* ``extra``   driftjax-only: MeanFlow's ``interval_mlp_*``, SnapFlow's ``target_time_mlp_*``
  (no openpi counterpart; exported under the same names, ignored by openpi's loaders)

The backbone (what DriftingVLA's recipe keeps) is ``vision`` + ``llm``; the rest is the
action expert, which ``policy.reinit_action_expert`` redraws.

Everything here is structural and works on numpy arrays, jax arrays and under
``jax.eval_shape`` (abstract leaves); reading files lives in ``pretrained.py``.
"""

from __future__ import annotations

import dataclasses
import fnmatch
from typing import Iterable, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from driftjax.models.config import ModelConfig

GROUPS = ("vision", "llm", "expert", "action", "extra")
BACKBONE_GROUPS = ("vision", "llm")
OPENPI_GROUPS = ("vision", "llm", "expert", "action")
# Method-specific extra time MLP of the driftjax heads (policy.EXTRA_TIME_MLP).
_EXTRA_MLP = {"meanflow": "interval_mlp", "snapflow": "target_time_mlp"}
_METHODS = ("drift", "flow", "meanflow", "snapflow")


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One row of the mapping: where a leaf lives on each side and its shape."""

    openpi: str  # '/'-joined path in openpi's pure params dict
    driftjax: str  # '/'-joined path in driftjax's params tree
    shape: tuple[int, ...]
    group: str  # one of GROUPS

    @property
    def backbone(self) -> bool:
        return self.group in BACKBONE_GROUPS


class MappingError(ValueError):
    """A checkpoint does not match the mapping; every offending leaf is named.

    Attributes: ``missing`` (expected, absent), ``unexpected`` (present, not in the mapping),
    ``mismatched`` (``"path: shape (..), want (..)"`` or ``"path: dtype .., want a float dtype"``).
    """

    def __init__(self, what: str, missing=(), unexpected=(), mismatched=(), hint: str = ""):
        self.missing, self.unexpected, self.mismatched = list(missing), list(unexpected), list(mismatched)
        lines = [f"{what}: {len(self.missing)} missing, {len(self.unexpected)} unexpected, "
                 f"{len(self.mismatched)} mismatched leaves"]
        for title, items in (("missing", self.missing), ("unexpected", self.unexpected),
                             ("mismatched", self.mismatched)):
            lines += [f"  {title}: {item}" for item in items]
        if hint:
            lines.append(hint)
        super().__init__("\n".join(lines))


# ---------------------------------------------------------------------------------------------
# The table.


def _dense(name: str, d_in: int, d_out: int, lead: tuple = ()) -> list:
    """A (optionally layer-stacked) Dense layer's two rows: kernel (in, out), bias (out)."""
    return [(f"{name}/kernel", (*lead, d_in, d_out)), (f"{name}/bias", (*lead, d_out))]


def _vision_rows(c: ModelConfig) -> list:
    wv, lv, fv, nv, p = c.vit_width, c.vit_depth, c.vit_mlp_dim, c.vit_num_heads, c.patch_size
    hv = wv // nv
    img, blk = "PaliGemma/img", "PaliGemma/img/Transformer/encoderblock"
    mha = f"{blk}/MultiHeadDotProductAttention_0"
    rows = [
        (f"{img}/embedding/kernel", (p, p, 3, wv)),  # HWIO patch conv
        (f"{img}/embedding/bias", (wv,)),
        (f"{img}/pos_embedding", (1, c.tokens_per_image, wv)),  # learned, no cls token
    ]
    for ln in ("LayerNorm_0", "LayerNorm_1"):
        rows += [(f"{blk}/{ln}/scale", (lv, wv)), (f"{blk}/{ln}/bias", (lv, wv))]
    for proj in ("query", "key", "value"):
        rows += [(f"{mha}/{proj}/kernel", (lv, wv, nv, hv)), (f"{mha}/{proj}/bias", (lv, nv, hv))]
    rows += [(f"{mha}/out/kernel", (lv, nv, hv, wv)), (f"{mha}/out/bias", (lv, wv))]
    rows += _dense(f"{blk}/MlpBlock_0/Dense_0", wv, fv, (lv,)) + _dense(f"{blk}/MlpBlock_0/Dense_1", fv, wv, (lv,))
    rows += [(f"{img}/Transformer/encoder_norm/scale", (wv,)), (f"{img}/Transformer/encoder_norm/bias", (wv,))]
    rows += _dense(f"{img}/head", wv, c.width)  # to the decoder width
    return [(k, s, "vision") for k, s in rows]


def _decoder_rows(c: ModelConfig, expert: bool) -> list:
    """Gemma decoder leaves of one expert (0: backbone, RMSNorm; 1: action expert, adaRMS)."""
    d, f = (c.expert_width, c.expert_mlp_dim) if expert else (c.width, c.mlp_dim)
    depth, n, k, h = c.depth, c.num_heads, c.num_kv_heads, c.head_dim
    s, group = ("_1", "expert") if expert else ("", "llm")
    lay = "PaliGemma/llm/layers"
    rows = [
        (f"{lay}/attn/q_einsum{s}/w", (depth, n, d, h)),
        (f"{lay}/attn/kv_einsum{s}/w", (depth, 2, k, d, h)),  # [0] = k, [1] = v
        (f"{lay}/attn/attn_vec_einsum{s}/w", (depth, n, h, d)),
        (f"{lay}/mlp{s}/gating_einsum", (depth, 2, d, f)),  # [0] gelu gate, [1] linear branch
        (f"{lay}/mlp{s}/linear", (depth, f, d)),
    ]
    if expert:  # adaRMS: Dense(cond) -> [scale, shift, gate]
        for norm in ("pre_attention_norm_1", "pre_ffw_norm_1"):
            rows += _dense(f"{lay}/{norm}/Dense_0", d, 3 * d, (depth,))
        rows += _dense("PaliGemma/llm/final_norm_1/Dense_0", d, 3 * d)
    else:
        rows += [
            ("PaliGemma/llm/embedder/input_embedding", (c.vocab_size, d)),
            (f"{lay}/pre_attention_norm/scale", (depth, d)),
            (f"{lay}/pre_ffw_norm/scale", (depth, d)),
            ("PaliGemma/llm/final_norm/scale", (d,)),
        ]
    return [(key, shp, group) for key, shp in rows]


def _action_rows(c: ModelConfig) -> list:
    we, a = c.expert_width, c.action_dim
    rows = _dense("action_in_proj", a, we) + _dense("action_out_proj", we, a)
    rows += _dense("time_mlp_in", we, we) + _dense("time_mlp_out", we, we)
    return [(k, s, "action") for k, s in rows]


def _check_method(method: str):
    if method not in _METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {_METHODS}")


def leaf_table(config: ModelConfig, *, method: str = "flow", groups: Iterable[str] = GROUPS) -> dict[str, Leaf]:
    """The mapping for ``config``: {openpi path: Leaf}, sorted by path.

    ``method`` adds the head's driftjax-only ``extra`` leaves (meanflow, snapflow); drift and
    flow have exactly openpi's 51 pi0.5 leaves. ``groups`` selects rows (see module doc).
    """
    _check_method(method)
    groups = tuple(groups)
    unknown = set(groups) - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown leaf groups {sorted(unknown)}; choose from {GROUPS}")
    rows = _vision_rows(config) + _decoder_rows(config, False) + _decoder_rows(config, True) + _action_rows(config)
    if method in _EXTRA_MLP:
        name, we = _EXTRA_MLP[method], config.expert_width
        rows += [(k, s, "extra") for k, s in _dense(f"{name}_in", we, we) + _dense(f"{name}_out", we, we)]
    # Identity on names (driftjax adopted openpi's), spelled out so a rename is one edit here.
    table = {k: Leaf(openpi=k, driftjax=k, shape=tuple(int(x) for x in s), group=g) for k, s, g in rows if g in groups}
    return dict(sorted(table.items()))


def openpi_shapes(config: ModelConfig, *, backbone_only: bool = False) -> dict[str, tuple[int, ...]]:
    """{openpi path: shape} of an openpi pi0.5 checkpoint for ``config`` (the backbone alone
    with ``backbone_only``): what ``params_tree_full.json`` lists for the ``pi05`` preset."""
    groups = BACKBONE_GROUPS if backbone_only else OPENPI_GROUPS
    return {k: leaf.shape for k, leaf in leaf_table(config, groups=groups).items()}


# ---------------------------------------------------------------------------------------------
# Tree helpers.


def flatten(tree: Mapping, sep: str = "/") -> dict:
    """Nested dict -> {'a/b/c': leaf}."""
    out = {}

    def rec(t, prefix):
        for k, v in t.items():
            key = f"{prefix}{sep}{k}" if prefix else str(k)
            if isinstance(v, Mapping):
                rec(v, key)
            else:
                out[key] = v

    rec(tree, "")
    return out


def unflatten(flat: Mapping, sep: str = "/") -> dict:
    """{'a/b/c': leaf} -> nested dict."""
    out: dict = {}
    for key, v in flat.items():
        parts = key.split(sep)
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out


def openpi_flat(tree: Mapping) -> dict:
    """Any openpi params tree -> {path: leaf}: nested or '/'-flat, with or without the
    ``{"params": ...}`` wrapper of saved checkpoints, with or without the ``/value`` suffix
    of training-style (nnx.State) checkpoints.

    As in openpi's ``restore_params``, ``/value`` is stripped only when *every* leaf has it;
    a partly suffixed tree keeps its suffixes and fails the name check.
    """
    if set(tree) == {"params"}:
        tree = tree["params"]
    flat = flatten(tree) if any(isinstance(v, Mapping) for v in tree.values()) else dict(tree)
    if flat and all(k.endswith("/value") for k in flat):
        flat = {k[: -len("/value")]: v for k, v in flat.items()}
    return flat


def _cast(v, dtype):
    """float cast for numpy / jax arrays; traced (eval_shape, jit) leaves stay jax values."""
    if dtype is None:
        return v
    try:
        return np.asarray(v, dtype)
    except jax.errors.TracerArrayConversionError:
        return v.astype(dtype)


def check_leaves(got: Mapping, want: Mapping[str, tuple], what: str, *, hint: str = ""):
    """Raises :class:`MappingError` unless ``got`` ({path: array-like}) has exactly the paths
    of ``want`` ({path: shape}), each with that shape and a floating dtype."""
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    bad = []
    for k in sorted(set(want) & set(got)):
        shape, dtype = tuple(np.shape(got[k])), getattr(got[k], "dtype", None)
        if shape != tuple(want[k]):
            bad.append(f"{k}: shape {shape}, want {tuple(want[k])}")
        elif dtype is None or not jnp.issubdtype(dtype, jnp.floating):
            bad.append(f"{k}: dtype {dtype}, want a float dtype")
    if missing or unexpected or bad:
        raise MappingError(what, missing, unexpected, bad, hint)


def _ignored(path: str, ignore: Iterable[str]) -> bool:
    return any(fnmatch.fnmatchcase(path, pattern) for pattern in ignore)


# ---------------------------------------------------------------------------------------------
# openpi -> driftjax.


def params_from_openpi(
    tree: Mapping,
    config: Optional[ModelConfig] = None,
    *,
    dtype=np.float32,
    backbone_only: bool = False,
    method: str = "flow",
    ignore: Iterable[str] = (),
) -> dict:
    """openpi pi0.5 params -> driftjax params (nested dict, leaves cast to ``dtype``).

    Args:
      tree: openpi's params, in any form :func:`openpi_flat` accepts.
      config: the target ModelConfig. Every leaf is checked against :func:`leaf_table`:
        missing, unexpected, mis-shaped or non-float leaves raise :class:`MappingError`
        naming each. ``None`` skips the check (structural conversion only).
      dtype: leaf dtype of the result (float32, driftjax's master-weight dtype); ``None``
        keeps the stored arrays as they are.
      backbone_only: keep only the ``vision`` + ``llm`` leaves (DriftingVLA's recipe; follow
        with ``reinit_action_expert``). The checkpoint's own expert leaves, if present, are
        recognised by name and dropped unchecked (their widths may differ from ``config``'s
        fresh expert); a tree with only the backbone (PaliGemma) loads too. Any other name
        is still an error.
      method: with ``backbone_only=False``, also expect the head's ``extra`` leaves
        (meanflow/snapflow exports of driftjax); openpi checkpoints are ``flow``.
      ignore: fnmatch patterns of checkpoint paths to drop before the check (explicit skips,
        e.g. ``["PaliGemma/llm/some_new_leaf"]``).

    Works on numpy arrays and under ``jax.eval_shape``.
    """
    flat = {k: v for k, v in openpi_flat(tree).items() if not _ignored(k, ignore)}
    if config is None:
        from driftjax.models.policy import is_backbone_path  # noqa: PLC0415 (import cycle)

        keep = {k: v for k, v in flat.items() if not backbone_only or is_backbone_path(k)}
        return unflatten({k: _cast(v, dtype) for k, v in keep.items()})
    if backbone_only:
        # Every name a pi0.5 / driftjax export may hold is recognised; only the backbone is kept.
        table = {**leaf_table(config, method="meanflow"), **leaf_table(config, method="snapflow")}
        flat = {k: v for k, v in flat.items() if k not in table or table[k].backbone}
        table = {k: leaf for k, leaf in table.items() if leaf.backbone}
    else:
        table = leaf_table(config, method=method, groups=GROUPS if method in _EXTRA_MLP else OPENPI_GROUPS)
    hint = ""
    extra_names = [k for k in flat if any(k.startswith(n + "_") for n in _EXTRA_MLP.values())]
    if extra_names and not backbone_only and method not in _EXTRA_MLP:
        hint = "  (meanflow/snapflow leaves present: pass method='meanflow' or 'snapflow')"
    check_leaves(flat, {k: leaf.shape for k, leaf in table.items()},
                 f"openpi params do not match config {config.name!r}", hint=hint)
    return unflatten({table[k].driftjax: _cast(flat[k], dtype) for k in table})


# ---------------------------------------------------------------------------------------------
# driftjax -> openpi.


def params_to_openpi(
    params: Mapping,
    config: Optional[ModelConfig] = None,
    *,
    method: str = "flow",
    extras: str = "keep",
    nested: bool = False,
    dtype=np.float32,
) -> dict:
    """driftjax params -> openpi's pure params dict ('/'-flat, or ``nested``).

    Args:
      params: a driftjax params tree (any head).
      config: if given, ``params`` is checked against the mapping for ``config`` and
        ``method`` first (:class:`MappingError` on any difference).
      extras: what to do with driftjax-only ``extra`` leaves (meanflow/snapflow time MLPs):
        ``"keep"`` (exported under their own names; openpi's loaders ignore them and
        :func:`params_from_openpi` with the same ``method`` reads them back), ``"drop"``
        (a strict pi0.5 tree), or ``"error"``.
      dtype: leaf dtype (float32; ``None`` keeps the arrays).
    """
    if extras not in ("keep", "drop", "error"):
        raise ValueError(f"extras must be keep | drop | error, got {extras!r}")
    flat = flatten(params)
    if config is not None:
        table = leaf_table(config, method=method)
        by_driftjax = {leaf.driftjax: leaf for leaf in table.values()}
        check_leaves(flat, {k: leaf.shape for k, leaf in by_driftjax.items()},
                     f"driftjax params do not match config {config.name!r} / method {method!r}")
        renamed = {by_driftjax[k].openpi: v for k, v in flat.items()}
        is_extra = lambda k: table[k].group == "extra"  # noqa: E731
    else:
        renamed = flat
        is_extra = lambda k: any(k.startswith(n + "_") for n in _EXTRA_MLP.values())  # noqa: E731
    extra = sorted(k for k in renamed if is_extra(k))
    if extra and extras == "error":
        raise MappingError("driftjax-only leaves have no openpi name (extras='error')", unexpected=extra)
    if extras == "drop":
        renamed = {k: v for k, v in renamed.items() if not is_extra(k)}
    out = {k: _cast(v, dtype) for k, v in sorted(renamed.items())}
    return unflatten(out) if nested else out


# ---------------------------------------------------------------------------------------------
# PaliGemma (big_vision) names.

# big_vision's PaliGemma checkpoint (``pt_224.npz``) holds ``params/img/...`` (the SigLIP
# ViT, head to the Gemma width) and ``params/llm/...`` (Gemma-2B): exactly openpi's
# backbone under ``PaliGemma/``. Unscanned big_vision checkpoints name layers
# ``img/Transformer/encoderblock_<i>/...`` and ``llm/layers/<i>/...``; those are stacked.
PALIGEMMA_PREFIXES = {"img/": "PaliGemma/img/", "llm/": "PaliGemma/llm/"}


def paligemma_table(config: ModelConfig) -> dict[str, Leaf]:
    """{big_vision path (without ``params/``): Leaf} of the backbone for ``config``."""
    out = {}
    for leaf in leaf_table(config, groups=BACKBONE_GROUPS).values():
        (bv_prefix, dj_prefix), = [(b, d) for b, d in PALIGEMMA_PREFIXES.items() if leaf.openpi.startswith(d)]
        out[bv_prefix + leaf.openpi[len(dj_prefix):]] = leaf
    return out


def _stack_unscanned(flat: dict, what: str, prefix: str, stacked: str) -> dict:
    """Stacks the per-layer leaves ``{prefix}<i>/rest`` (i = 0..n-1) of an unscanned ``what``
    into ``{stacked}/rest`` with the layer axis first (the scanned layout)."""
    per_layer: dict[str, dict[int, object]] = {}
    rest = {}
    for k, v in flat.items():
        if k.startswith(prefix):
            idx, _, sub = k[len(prefix):].partition("/")
            if idx.isdigit() and sub:
                per_layer.setdefault(sub, {})[int(idx)] = v
                continue
        rest[k] = v
    depth = 1 + max((i for layers in per_layer.values() for i in layers), default=-1)
    absent = sorted(f"{prefix}{i}/{sub}" for sub, layers in per_layer.items() for i in range(depth) if i not in layers)
    if absent:
        raise MappingError(f"unscanned {what} checkpoint: layers 0..{depth - 1} are not all present", missing=absent)
    for sub, layers in per_layer.items():
        rest[f"{stacked}/{sub}"] = np.stack([np.asarray(layers[i]) for i in range(depth)])
    return rest


def paligemma_to_openpi(flat: Mapping, *, ignore: Iterable[str] = ()) -> dict:
    """big_vision PaliGemma leaves ({'params/img/...': array} as in the npz) -> openpi-named
    backbone leaves ({'PaliGemma/img/...': array}); unknown prefixes raise MappingError."""
    flat = dict(flat)
    if flat and all(k.startswith("params/") for k in flat):
        flat = {k[len("params/"):]: v for k, v in flat.items()}
    flat = {k: v for k, v in flat.items() if not _ignored(k, ignore)}
    # Unscanned layouts: img encoderblock_<i> (big_vision vit) and llm layers/<i> (gemma).
    if any(k.startswith("img/Transformer/encoderblock_") for k in flat):
        flat = _stack_unscanned(flat, "ViT", "img/Transformer/encoderblock_", "img/Transformer/encoderblock")
    if any(k.startswith("llm/layers/") and k.split("/")[2:3] and k.split("/")[2].isdigit() for k in flat):
        flat = _stack_unscanned(flat, "Gemma", "llm/layers/", "llm/layers")
    out, unknown = {}, []
    for k, v in flat.items():
        match = [d for b, d in PALIGEMMA_PREFIXES.items() if k.startswith(b)]
        if match:
            out[match[0] + k.split("/", 1)[1]] = v
        else:
            unknown.append(k)
    if unknown:
        raise MappingError("PaliGemma checkpoint has leaves outside img/ and llm/", unexpected=sorted(unknown))
    return out


def params_from_paligemma(flat: Mapping, config: ModelConfig, *, dtype=np.float32, ignore: Iterable[str] = ()) -> dict:
    """big_vision PaliGemma leaves -> driftjax backbone params (``vision`` + ``llm``), every
    leaf checked against ``config`` (see :func:`paligemma_table`)."""
    openpi = paligemma_to_openpi(flat, ignore=ignore)
    table = leaf_table(config, groups=BACKBONE_GROUPS)
    check_leaves(openpi, {k: leaf.shape for k, leaf in table.items()},
                 f"PaliGemma params do not match the backbone of config {config.name!r}",
                 hint="  (PaliGemma 2 / 448 / 896 checkpoints differ from pi0.5's PaliGemma-3B-224 backbone)")
    return unflatten({table[k].driftjax: _cast(openpi[k], dtype) for k in table})
