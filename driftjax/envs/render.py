"""Batched RGB cameras for MJX scenes: an analytic primitive ray caster in pure JAX.

Every pixel casts one ray from the camera through its centre; the ray is tested analytically
against every visible primitive geom (plane, sphere, capsule, ellipsoid, cylinder, box) in
that geom's local frame, the nearest hit wins, and the hit is shaded with Lambert's law
under one directional light plus ambient, with an optional shadow ray toward the light and a
checker on planes. Rays that hit nothing get a sky gradient.

Everything is a pure function of ``(m, d)``: jittable, and vmappable over a batch of
``mjx.Data`` (thousands of environments share one ``mjx.Model``). Geom types and groups are
static numpy fields of ``mjx.Model``, so the geoms are split by type at trace time and each
type's intersection is computed only for the geoms of that type.

Conventions (MuJoCo's): a camera looks along -z of its frame with +y up and +x right;
``m.cam_fovy`` is the vertical field of view in degrees; the horizontal one follows from
the aspect ratio ``width / height``. Row 0 of an image is its top, column 0 its left.

Why not ``mjx.ray``: it returns distance and geom id only (shading needs normals), has no
cylinder, and measured on CPU it is slower than this caster for the same depth image
(numbers in docs/render.md, script benchmarks/render_throughput.py --compare-mjx-ray).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

__all__ = [
    "RenderStyle",
    "RayHits",
    "DEFAULT_GEOM_GROUPS",
    "camera_rays",
    "cast_rays",
    "cast_camera",
    "render",
    "render_cameras",
    "render_depth",
    "save_grid",
]

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_SUPPORTED = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)

# MuJoCo's viewer shows geom groups 0, 1 and 2 by default and hides 3, 4 and 5 (menagerie
# puts collision-only geoms in group 3).
DEFAULT_GEOM_GROUPS = (0, 1, 2)

# MuJoCo's compiled default geom rgba: a geom that still has it and references a material is
# drawn in the material's colour (an explicit geom rgba overrides the material).
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)

_INF = float("inf")


@dataclasses.dataclass(frozen=True)
class RenderStyle:
  """Static shading parameters (hashable, so it can be a static jit argument).

  Attributes:
    light_dir: world direction pointing *toward* the directional light (normalized inside).
    ambient: light that reaches every surface, in [0, 1].
    diffuse: Lambert term weight; a surface facing the light fully gets ambient + diffuse.
    shadows: cast one shadow ray per pixel toward the light (about doubles the cost).
    checker_size: edge of the checker squares drawn on planes, metres; 0 disables it.
    checker_contrast: fraction by which the darker checker squares are dimmed.
    sky_zenith: RGB in [0, 1] of a ray looking straight up.
    sky_horizon: RGB of a ray looking horizontally or down.
  """

  light_dir: tuple[float, float, float] = (0.3, -0.4, 1.0)
  ambient: float = 0.35
  diffuse: float = 0.65
  shadows: bool = True
  checker_size: float = 0.1
  checker_contrast: float = 0.25
  sky_zenith: tuple[float, float, float] = (0.38, 0.52, 0.75)
  sky_horizon: tuple[float, float, float] = (0.78, 0.82, 0.88)


class RayHits(NamedTuple):
  """Nearest surface along each ray; leading shape ``S`` is that of the rays.

  dist: (*S,) float32 distance along the unit ray direction, metres; ``inf`` where no hit.
  geom_id: (*S,) int32 id of the geom hit; -1 where no hit.
  normal: (*S, 3) float32 unit world-frame surface normal facing the ray origin; 0 where no hit.
  """

  dist: jax.Array
  geom_id: jax.Array
  normal: jax.Array


# ----------------------------------------------------------------------------------------
# Which geoms are drawn (static: from numpy fields of mjx.Model)


def _geom_groups_by_type(
    m: mjx.Model,
    geom_groups: Sequence[int] | None,
    geom_ids: Sequence[int] | None,
) -> list[tuple[int, np.ndarray]]:
  """Returns [(geom_type, geom ids of that type to draw)] for the drawn geoms."""
  ngeom = len(m.geom_type)
  keep = np.ones(ngeom, dtype=bool)
  if geom_groups is not None:
    keep &= np.isin(np.asarray(m.geom_group), np.asarray(geom_groups, dtype=np.int64))
  if geom_ids is not None:
    ids = np.asarray(geom_ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= ngeom):
      raise ValueError(f"geom_ids {tuple(geom_ids)} out of range for a model with {ngeom} geoms")
    sel = np.zeros(ngeom, dtype=bool)
    sel[ids] = True
    keep &= sel
  types = np.asarray(m.geom_type)
  unsupported = np.nonzero(keep & ~np.isin(types, _SUPPORTED))[0]
  if unsupported.size:
    names = [mujoco.mjtGeom(int(types[i])).name for i in unsupported]
    raise ValueError(
        f"render: geoms {unsupported.tolist()} have unsupported types {names}; only plane, "
        "sphere, capsule, ellipsoid, cylinder and box are drawn. Exclude them with "
        "geom_groups or geom_ids."
    )
  out = []
  for t in _SUPPORTED:
    (ids,) = np.nonzero(keep & (types == t))
    if ids.size:
      out.append((t, ids.astype(np.int32)))
  return out


def _effective_rgba(m: mjx.Model) -> jax.Array:
  """(ngeom, 4) colour each geom is drawn in, following MuJoCo's material rule."""
  rgba = jnp.asarray(m.geom_rgba, jnp.float32)
  mat_rgba = jnp.asarray(m.mat_rgba, jnp.float32)
  if mat_rgba.shape[0] == 0:
    return rgba
  matid = jnp.asarray(m.geom_matid)
  is_default = jnp.all(rgba == jnp.asarray(_DEFAULT_RGBA, jnp.float32), axis=-1)
  from_mat = mat_rgba[jnp.clip(matid, 0, mat_rgba.shape[0] - 1)]
  return jnp.where(((matid >= 0) & is_default)[:, None], from_mat, rgba)


# ----------------------------------------------------------------------------------------
# Ray-primitive intersections in a geom's local frame.
#
# Vectors are tuples of three arrays (x, y, z) of one broadcast shape (structure of arrays):
# this keeps every step elementwise, so XLA fuses a whole intersection, and the min over
# geoms that follows, into one kernel instead of materializing (pixels, geoms, 3) tensors.
# Each function returns the smallest t >= 0 with o + t v on the surface, inf if none; v
# need not be unit length (the ellipsoid scales it).


def _dot(a, b):
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _nearest_root(a, b, c):
  """Smallest t >= 0 solving a t^2 + 2 b t + c = 0 (a > 0), inf if none."""
  disc = b * b - a * c
  sq = jnp.sqrt(jnp.maximum(disc, 0.0))
  a_safe = jnp.where(a > 0, a, 1.0)
  t0 = (-b - sq) / a_safe
  t1 = (-b + sq) / a_safe
  t = jnp.where(t0 >= 0, t0, jnp.where(t1 >= 0, t1, _INF))
  return jnp.where((disc >= 0) & (a > 0), t, _INF)


def _roots(a, b, c):
  """Both roots of a t^2 + 2 b t + c = 0 (a > 0), each inf where negative or absent."""
  disc = b * b - a * c
  sq = jnp.sqrt(jnp.maximum(disc, 0.0))
  a_safe = jnp.where(a > 0, a, 1.0)
  ok = (disc >= 0) & (a > 0)
  t0 = (-b - sq) / a_safe
  t1 = (-b + sq) / a_safe
  return jnp.where(ok & (t0 >= 0), t0, _INF), jnp.where(ok & (t1 >= 0), t1, _INF)


def _safe_inv(x):
  tiny = 1e-12
  return 1.0 / jnp.where(jnp.abs(x) < tiny, jnp.where(x < 0, -tiny, tiny), x)


def _hit_plane(o, v, size):
  # Only the front (+z) face is drawn, as in MuJoCo; size[0:2] > 0 bounds the rectangle.
  t = -o[2] * _safe_inv(v[2])
  ok = (v[2] < 0) & (o[2] >= 0)
  for k in range(2):
    p = o[k] + t * v[k]
    ok &= (size[k] <= 0) | (jnp.abs(p) <= size[k])
  return jnp.where(ok, t, _INF)


def _hit_sphere(o, v, size):
  r = size[0]
  return _nearest_root(_dot(v, v), _dot(o, v), _dot(o, o) - r * r)


def _hit_ellipsoid(o, v, size):
  # An ellipsoid is the unit sphere scaled per axis; scaling keeps the ray parameter t.
  os_ = tuple(o[k] / size[k] for k in range(3))
  vs = tuple(v[k] / size[k] for k in range(3))
  return _nearest_root(_dot(vs, vs), _dot(os_, vs), _dot(os_, os_) - 1.0)


def _hit_side(o, v, r, h):
  """Nearest hit of the lateral surface of a z-aligned cylinder, |z| <= h."""
  a = v[0] * v[0] + v[1] * v[1]
  b = o[0] * v[0] + o[1] * v[1]
  c = o[0] * o[0] + o[1] * o[1] - r * r
  t0, t1 = _roots(a, b, c)
  t0 = jnp.where(jnp.abs(o[2] + t0 * v[2]) <= h, t0, _INF)
  t1 = jnp.where(jnp.abs(o[2] + t1 * v[2]) <= h, t1, _INF)
  return jnp.minimum(t0, t1)


def _hit_capsule(o, v, size):
  # Union of a finite cylinder and two end spheres: from outside, the first surface the ray
  # meets is the nearest first hit among the three parts.
  r, h = size[0], size[1]
  t = _hit_side(o, v, r, h)
  vv = _dot(v, v)
  for sign in (1.0, -1.0):
    oz = o[2] - sign * h
    oc = (o[0], o[1], oz)
    t = jnp.minimum(t, _nearest_root(vv, _dot(oc, v), _dot(oc, oc) - r * r))
  return t


def _hit_cylinder(o, v, size):
  r, h = size[0], size[1]
  t = _hit_side(o, v, r, h)
  inv = _safe_inv(v[2])
  for sign in (1.0, -1.0):
    tc = (sign * h - o[2]) * inv
    x = o[0] + tc * v[0]
    y = o[1] + tc * v[1]
    ok = (tc >= 0) & (x * x + y * y <= r * r)
    t = jnp.minimum(t, jnp.where(ok, tc, _INF))
  return t


def _hit_box(o, v, size):
  # Slab method: the ray is inside the box for t in [max of entries, min of exits].
  t_in, t_out = -_INF, _INF
  for k in range(3):
    inv = _safe_inv(v[k])
    ta = (-size[k] - o[k]) * inv
    tb = (size[k] - o[k]) * inv
    t_in = jnp.maximum(t_in, jnp.minimum(ta, tb))
    t_out = jnp.minimum(t_out, jnp.maximum(ta, tb))
  ok = (t_out >= t_in) & (t_out >= 0)
  return jnp.where(ok, jnp.where(t_in >= 0, t_in, t_out), _INF)


_HIT_FN = {
    _PLANE: _hit_plane,
    _SPHERE: _hit_sphere,
    _CAPSULE: _hit_capsule,
    _ELLIPSOID: _hit_ellipsoid,
    _CYLINDER: _hit_cylinder,
    _BOX: _hit_box,
}


def _local_normal(gtype, p, size):
  """Outward normal (unnormalized) at local surface point p of a geom of traced type."""
  px, py, pz = p
  sx, sy, sz = size
  zero = jnp.zeros_like(px)
  one = jnp.ones_like(px)
  # Box: the face whose slab the point lies on is the axis with the largest |p| / size.
  qx, qy, qz = (jnp.abs(px) / jnp.maximum(sx, 1e-9), jnp.abs(py) / jnp.maximum(sy, 1e-9),
                jnp.abs(pz) / jnp.maximum(sz, 1e-9))
  bx = (qx >= qy) & (qx >= qz)
  by = ~bx & (qy >= qz)
  bz = ~bx & ~by
  box = (jnp.where(bx, jnp.sign(px), zero), jnp.where(by, jnp.sign(py), zero),
         jnp.where(bz, jnp.sign(pz), zero))
  # Capsule: away from the nearest point of the axis segment.
  capsule = (px, py, pz - jnp.clip(pz, -sy, sy))
  # Cylinder: a cap where the point is closer to the cap plane than to the side.
  on_cap = jnp.abs(jnp.abs(pz) - sy) < jnp.abs(jnp.sqrt(px * px + py * py) - sx)
  cylinder = (jnp.where(on_cap, zero, px), jnp.where(on_cap, zero, py),
              jnp.where(on_cap, jnp.sign(pz), zero))
  ellipsoid = (px / (sx * sx), py / (sy * sy), pz / (sz * sz))
  cases = {
      _PLANE: (zero, zero, one),
      _SPHERE: (px, py, pz),
      _CAPSULE: capsule,
      _ELLIPSOID: ellipsoid,
      _CYLINDER: cylinder,
      _BOX: box,
  }
  out = [zero, zero, zero]
  for t, n in cases.items():
    is_t = gtype == t
    out = [jnp.where(is_t, n[k], out[k]) for k in range(3)]
  return tuple(out)


# ----------------------------------------------------------------------------------------
# Casting


def _nearest(
    m: mjx.Model,
    d: mjx.Data,
    groups: list[tuple[int, np.ndarray]],
    visible: jax.Array,
    origin: jax.Array,
    dirs: jax.Array,
    exclude: jax.Array | None = None,
    want_id: bool = True,
) -> tuple[jax.Array, jax.Array | None]:
  """Nearest hit distance (R,) and geom id (R,) of rays ``origin + t dirs``.

  origin and dirs are each (3,), shared by all rays (a camera's origin, a light's
  direction: the shared part is transformed once per geom), or (R, 3); exclude, if given, is
  (R,) a geom id per ray that the ray ignores (the surface a shadow ray leaves from).
  """
  origin = origin.reshape(-1, 3)
  dirs = dirs.reshape(-1, 3)
  nray = max(origin.shape[0], dirs.shape[0])
  ts = []
  for gtype, ids in groups:
    pos = d.geom_xpos[ids].astype(jnp.float32)  # (n, 3)
    rot = d.geom_xmat[ids].astype(jnp.float32)  # (n, 3, 3), columns = local axes in world
    size = jnp.asarray(m.geom_size, jnp.float32)[ids]  # (n, 3)
    rel = [origin[:, None, k] - pos[None, :, k] for k in range(3)]  # (R or 1, n)
    # World -> local is multiplication by rot^T: component j is the dot with column j.
    o = tuple(sum(rel[k] * rot[None, :, k, j] for k in range(3)) for j in range(3))
    v = tuple(sum(dirs[:, None, k] * rot[None, :, k, j] for k in range(3)) for j in range(3))
    t = _HIT_FN[gtype](o, v, tuple(size[None, :, k] for k in range(3)))  # (R, n)
    ok = visible[ids][None, :]
    if exclude is not None:
      ok = ok & (exclude[:, None] != jnp.asarray(ids)[None, :])
    ts.append(jnp.broadcast_to(jnp.where(ok, t, _INF), (nray, len(ids))))
  if not ts:
    return jnp.full((nray,), _INF, jnp.float32), jnp.full((nray,), -1, jnp.int32)
  # One reduction over all geoms: its result is materialized once, whereas a chain of
  # elementwise per-group minima gets fused into (and recomputed by) every consumer.
  t_all = jnp.concatenate(ts, axis=-1)  # (R, G)
  best_t = jnp.min(t_all, axis=-1)
  if not want_id:
    return best_t, None
  all_ids = jnp.asarray(np.concatenate([ids for _, ids in groups]))
  best_g = jnp.where(jnp.isfinite(best_t), all_ids[jnp.argmin(t_all, axis=-1)], -1)
  return best_t, best_g


def _rotate(rot, x):
  """rot @ x over the last axis, rot (..., 3, 3) and x (..., 3) broadcast.

  Written out elementwise: XLA would lower an einsum here to a batched 3x3 matmul (a
  library call per pixel batch on GPU) instead of fusing it with its neighbours.
  """
  return jnp.stack([sum(rot[..., j, k] * x[..., k] for k in range(3)) for j in range(3)],
                   axis=-1)


def camera_rays(
    m: mjx.Model, d: mjx.Data, camera_id: int | jax.Array, height: int, width: int
) -> tuple[jax.Array, jax.Array]:
  """World-frame rays of a camera through its pixel centres.

  Returns:
    origin: (3,) camera position, metres.
    dirs: (height, width, 3) unit ray directions; row 0 is the top of the image.
  """
  fovy = jnp.asarray(m.cam_fovy, jnp.float32)[camera_id]
  tan_half = jnp.tan(0.5 * jnp.deg2rad(fovy))
  # Pixel centres in normalized image coordinates: y in [-1, 1] spans the vertical fov.
  cols = (np.arange(width, dtype=np.float32) + 0.5) * (2.0 / height) - width / height
  rows = 1.0 - (np.arange(height, dtype=np.float32) + 0.5) * (2.0 / height)
  x = jnp.broadcast_to(jnp.asarray(cols)[None, :] * tan_half, (height, width))
  y = jnp.broadcast_to(jnp.asarray(rows)[:, None] * tan_half, (height, width))
  cam = jnp.stack([x, y, -jnp.ones_like(x)], axis=-1)
  cam = cam / jnp.linalg.norm(cam, axis=-1, keepdims=True)
  rot = d.cam_xmat[camera_id].astype(jnp.float32)
  dirs = _rotate(rot, cam)
  return d.cam_xpos[camera_id].astype(jnp.float32), dirs


def _cast(m, d, origin, dirs, groups, rgba):
  """Nearest hits of rays (origin (3,) or (R, 3), dirs (R, 3)) and what shading needs.

  Returns (RayHits of shape (R,), world hit points (R, 3), hit points in the hit geom's
  frame (R, 3), hit geom types (R,)).
  """
  visible = rgba[:, 3] > 0
  dist, gid = _nearest(m, d, groups, visible, origin, dirs)
  hit = gid >= 0
  g = jnp.maximum(gid, 0)
  pos = d.geom_xpos[g].astype(jnp.float32)
  rot = d.geom_xmat[g].astype(jnp.float32)
  size = jnp.asarray(m.geom_size, jnp.float32)[g]
  gtype = jnp.asarray(np.asarray(m.geom_type, np.int32))[g]
  t = jnp.where(hit, dist, 0.0)
  point = jnp.broadcast_to(origin, dirs.shape) + t[:, None] * dirs
  local = _rotate(jnp.swapaxes(rot, -1, -2), point - pos)
  nl = _local_normal(gtype, tuple(local[:, k] for k in range(3)),
                     tuple(size[:, k] for k in range(3)))
  n = _rotate(rot, jnp.stack(nl, axis=-1))
  n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
  # Face the viewer: a ray that starts inside a geom sees its inside.
  n = jnp.where(jnp.sum(n * dirs, axis=-1, keepdims=True) > 0, -n, n)
  n = jnp.where(hit[:, None], n, 0.0)
  return RayHits(dist=dist, geom_id=gid, normal=n), point, local, gtype


def cast_rays(
    m: mjx.Model,
    d: mjx.Data,
    origin: jax.Array,
    dirs: jax.Array,
    *,
    geom_groups: Sequence[int] | None = DEFAULT_GEOM_GROUPS,
    geom_ids: Sequence[int] | None = None,
) -> RayHits:
  """Nearest visible geom along arbitrary rays.

  Args:
    m, d: the MJX model and data (geom poses from ``d.geom_xpos`` / ``d.geom_xmat``).
    origin: (3,) shared ray origin or (R, 3) per-ray origins, metres.
    dirs: (R, 3) unit ray directions (the distance is in units of their length).
    geom_groups: geom groups drawn (static); None draws every group.
    geom_ids: if given, only these geoms are drawn (static tuple).

  Returns:
    RayHits with leading shape (R,).
  """
  _geom_groups_by_type(m, _tuple(geom_groups), _tuple(geom_ids))  # bad ids raise here
  origin = jnp.asarray(origin, jnp.float32)
  dirs = jnp.asarray(dirs, jnp.float32)
  if origin.shape[-1:] != (3,) or dirs.ndim != 2 or dirs.shape[-1] != 3:
    raise ValueError(f"cast_rays: want origin (3,) or (R, 3) and dirs (R, 3), got "
                     f"{origin.shape} and {dirs.shape}")
  return _cast_rays(m, d, origin, dirs, _tuple(geom_groups), _tuple(geom_ids))


@functools.partial(jax.jit, static_argnames=("geom_groups", "geom_ids"))
def _cast_rays(m, d, origin, dirs, geom_groups, geom_ids):
  groups = _geom_groups_by_type(m, geom_groups, geom_ids)
  hits, *_ = _cast(m, d, origin, dirs, groups, _effective_rgba(m))
  return hits


def _check_camera(m: mjx.Model, camera_id, height: int, width: int) -> None:
  ncam = int(np.shape(m.cam_fovy)[0])
  if ncam == 0:
    raise ValueError("render: the model has no <camera>")
  if isinstance(camera_id, (int, np.integer)) and not 0 <= camera_id < ncam:
    raise ValueError(f"render: camera_id {camera_id} out of range, the model has {ncam} cameras")
  for name, v in (("height", height), ("width", width)):
    if not isinstance(v, (int, np.integer)) or v <= 0:
      raise ValueError(f"render: {name} must be a positive int, got {v!r}")


_STATIC = ("height", "width", "geom_groups", "geom_ids", "style")


def _cast_camera(m, d, camera_id, height, width, geom_groups, geom_ids):
  origin, dirs = camera_rays(m, d, camera_id, height, width)
  dirs = dirs.reshape(-1, 3)
  groups = _geom_groups_by_type(m, geom_groups, geom_ids)
  rgba = _effective_rgba(m)
  return _cast(m, d, origin, dirs, groups, rgba), dirs, groups, rgba


def cast_camera(
    m: mjx.Model,
    d: mjx.Data,
    camera_id: int | jax.Array,
    height: int,
    width: int,
    *,
    geom_groups: Sequence[int] | None = DEFAULT_GEOM_GROUPS,
    geom_ids: Sequence[int] | None = None,
) -> RayHits:
  """Per-pixel nearest hits of a camera: distance, geom id (a segmentation) and normal.

  Returns:
    RayHits with leading shape (height, width).
  """
  _check_camera(m, camera_id, height, width)
  return _cast_camera_image(m, d, camera_id, height=height, width=width,
                            geom_groups=_tuple(geom_groups), geom_ids=_tuple(geom_ids))


@functools.partial(jax.jit, static_argnames=_STATIC[:4])
def _cast_camera_image(m, d, camera_id, height, width, geom_groups, geom_ids):
  (hits, *_), *_ = _cast_camera(m, d, camera_id, height, width, geom_groups, geom_ids)
  return jax.tree.map(lambda x: x.reshape((height, width) + x.shape[1:]), hits)


def render_depth(
    m: mjx.Model,
    d: mjx.Data,
    camera_id: int | jax.Array,
    height: int,
    width: int,
    **kwargs,
) -> jax.Array:
  """(height, width) float32 distance from the camera along each pixel's ray, metres.

  This is the Euclidean ray length (what ``mj_ray`` returns), not the z-buffer depth;
  ``inf`` where the ray hits nothing. Keyword arguments as for ``cast_camera``.
  """
  return cast_camera(m, d, camera_id, height, width, **kwargs).dist


def _shade(m, d, hits, point, local, gtype, dirs, groups, rgba, style: RenderStyle):
  hit = hits.geom_id >= 0
  g = jnp.maximum(hits.geom_id, 0)
  light = np.asarray(style.light_dir, np.float32)
  light = light / np.linalg.norm(light)
  lambert = jnp.maximum(sum(hits.normal[:, k] * float(light[k]) for k in range(3)), 0.0)
  if style.shadows:
    # Primitives are convex, so a shadow ray can skip the surface it leaves from: no
    # self-shadowing acne and no epsilon offset to tune.
    blocker, _ = _nearest(m, d, groups, rgba[:, 3] > 0, point, jnp.asarray(light),
                          exclude=hits.geom_id, want_id=False)
    lambert = jnp.where(jnp.isfinite(blocker), 0.0, lambert)
  base = rgba[g, :3]
  if style.checker_size > 0:
    cell = jnp.floor(local[:, 0] / style.checker_size) + jnp.floor(local[:, 1] / style.checker_size)
    dark = (jnp.mod(cell, 2.0) != 0) & (gtype == _PLANE)
    base = base * jnp.where(dark, 1.0 - style.checker_contrast, 1.0)[:, None]
  colour = base * (style.ambient + style.diffuse * lambert)[:, None]
  up = jnp.clip(dirs[:, 2], 0.0, 1.0)[:, None]
  sky = (1.0 - up) * jnp.asarray(style.sky_horizon) + up * jnp.asarray(style.sky_zenith)
  colour = jnp.where(hit[:, None], colour, sky)
  return jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8)


# Jitted so that an eager call (a picture grid, a notebook) is one compiled program; inside
# a caller's jit or vmap it is simply inlined.
@functools.partial(jax.jit, static_argnames=_STATIC)
def _render_one(m, d, camera_id, height, width, geom_groups, geom_ids, style):
  (hits, point, local, gtype), dirs, groups, rgba = _cast_camera(
      m, d, camera_id, height, width, geom_groups, geom_ids)
  img = _shade(m, d, hits, point, local, gtype, dirs, groups, rgba, style)
  return img.reshape(height, width, 3)


def render(
    m: mjx.Model,
    d: mjx.Data,
    camera_id: int | jax.Array,
    height: int,
    width: int,
    *,
    geom_groups: Sequence[int] | None = DEFAULT_GEOM_GROUPS,
    geom_ids: Sequence[int] | None = None,
    style: RenderStyle = RenderStyle(),
) -> jax.Array:
  """RGB image of one camera.

  Pure JAX: call it inside jit and vmap over a batch of ``d`` (e.g.
  ``jax.vmap(lambda d: render(m, d, 0, 64, 64))(batched_d)``). ``d`` must have up-to-date
  ``geom_xpos``, ``geom_xmat``, ``cam_xpos`` and ``cam_xmat`` (any ``mjx.forward`` /
  ``mjx.step`` / ``mjx.kinematics`` + ``mjx.camlight`` gives them).

  Args:
    m: MJX model; geoms of types plane, sphere, capsule, ellipsoid, cylinder, box are drawn
      in ``geom_rgba`` (or their material's rgba, MuJoCo's rule); alpha 0 hides a geom.
    d: MJX data of one environment.
    camera_id: camera index, a Python int or a traced int32 scalar.
    height, width: image size in pixels (static).
    geom_groups: geom groups drawn (static tuple); default MuJoCo's visible groups 0-2;
      None draws every group.
    geom_ids: if given, only these geom ids are drawn (static tuple).
    style: shading parameters (static).

  Returns:
    (height, width, 3) uint8 image, row 0 at the top.
  """
  _check_camera(m, camera_id, height, width)
  return _render_one(m, d, camera_id, height=height, width=width,
                     geom_groups=_tuple(geom_groups), geom_ids=_tuple(geom_ids), style=style)


def render_cameras(
    m: mjx.Model,
    d: mjx.Data,
    camera_ids: Sequence[int],
    height: int,
    width: int,
    *,
    geom_groups: Sequence[int] | None = DEFAULT_GEOM_GROUPS,
    geom_ids: Sequence[int] | None = None,
    style: RenderStyle = RenderStyle(),
) -> jax.Array:
  """(len(camera_ids), height, width, 3) uint8 images of several cameras of one ``d``.

  Arguments as for ``render``; camera_ids is a static tuple of ints.
  """
  if len(camera_ids) == 0:
    raise ValueError("render_cameras: camera_ids is empty")
  for c in camera_ids:
    _check_camera(m, int(c), height, width)
  geom_groups, geom_ids = _tuple(geom_groups), _tuple(geom_ids)
  # A vmap over (traced) camera ids traces and compiles the caster once, not once per camera.
  one = lambda c: _render_one(m, d, c, height=height, width=width, geom_groups=geom_groups,
                              geom_ids=geom_ids, style=style)
  return jax.vmap(one)(jnp.asarray(camera_ids, jnp.int32))


def _tuple(x):
  return None if x is None else tuple(int(i) for i in x)


# ----------------------------------------------------------------------------------------
# Picture grids


def save_grid(
    images,
    path: str | os.PathLike,
    ncols: int,
    labels: Sequence[str] | None = None,
    pad: int = 2,
) -> None:
  """Writes images (N, H, W, 3) uint8 as one PNG grid of ``ncols`` columns.

  Args:
    images: (N, H, W, 3) uint8 array (numpy or JAX).
    path: output file; parent directories are created.
    ncols: images per row; rows = ceil(N / ncols).
    labels: optional N strings drawn under each image (Pillow's default font).
    pad: white pixels between images.
  """
  from PIL import Image, ImageDraw, ImageFont  # pylint: disable=g-import-not-at-top

  images = np.asarray(images)
  if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
    raise ValueError(f"save_grid: want (N, H, W, 3) uint8, got {images.shape} {images.dtype}")
  n, h, w, _ = images.shape
  if n == 0 or ncols <= 0:
    raise ValueError(f"save_grid: need N > 0 images and ncols > 0, got N={n}, ncols={ncols}")
  if labels is not None and len(labels) != n:
    raise ValueError(f"save_grid: {len(labels)} labels for {n} images")
  ncols = min(ncols, n)
  nrows = math.ceil(n / ncols)
  font = ImageFont.load_default() if labels is not None else None
  label_h = 0
  if labels is not None:
    label_h = max(font.getbbox(s or " ")[3] for s in labels) + 4
  cell_w, cell_h = w + pad, h + label_h + pad
  canvas = Image.new("RGB", (ncols * cell_w + pad, nrows * cell_h + pad), (255, 255, 255))
  draw = ImageDraw.Draw(canvas)
  for i in range(n):
    x = pad + (i % ncols) * cell_w
    y = pad + (i // ncols) * cell_h
    canvas.paste(Image.fromarray(images[i]), (x, y))
    if labels is not None:
      draw.text((x + 1, y + h + 2), labels[i], fill=(0, 0, 0), font=font)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  canvas.save(path)
