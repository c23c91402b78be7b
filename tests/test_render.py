"""Tests for driftjax.envs.render: the analytic primitive ray caster behind the MJX cameras.

A small scene of every supported primitive is posed with MuJoCo on the CPU (mj_forward) and
copied to MJX with put_data, so no MJX physics is compiled here; the renderer compiles a few
times (one shared function for most tests, see the fixtures).
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from driftjax.envs import render as R

H, W = 48, 64  # non-square on purpose: catches aspect-ratio mistakes
FRONT, TOP = 0, 1

_XML = """
<mujoco>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".1 .2 .3"
             width="32" height="32"/>
    <material name="floor" texture="grid" rgba="0.7 0.7 0.7 1"/>
    <material name="blue" rgba="0.1 0.2 0.9 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" material="floor"/>
    <body name="cube" pos="0 0 0.1">
      <freejoint/>
      <geom name="cube" type="box" size="0.1 0.1 0.1" rgba="0.9 0.1 0.1 1"/>
    </body>
    <body name="ball" pos="0.35 0.25 0.08">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.08" rgba="0.1 0.8 0.1 1"/>
    </body>
    <geom name="capsule" type="capsule" size="0.05 0.15" pos="-0.35 0.25 0.05" euler="90 0 30"
          material="blue" contype="0" conaffinity="0"/>
    <geom name="ellipsoid" type="ellipsoid" size="0.15 0.08 0.05" pos="0.3 -0.3 0.05"
          euler="0 0 20" rgba="0.9 0.8 0.1 1" contype="0" conaffinity="0"/>
    <geom name="cylinder" type="cylinder" size="0.06 0.12" pos="-0.3 -0.3 0.12"
          euler="20 10 0" rgba="0.8 0.2 0.8 1" contype="0" conaffinity="0"/>
    <geom name="ghost" type="sphere" size="0.1" pos="0 0.45 0.1" rgba="1 1 1 0"
          contype="0" conaffinity="0"/>
    <geom name="hidden" type="box" size="0.05 0.05 0.05" pos="0.45 -0.05 0.05" group="3"
          rgba="0 1 1 1" contype="0" conaffinity="0"/>
    <camera name="front" pos="0 -1.3 0.8" xyaxes="1 0 0 0 0.34 0.94" fovy="55"/>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="40"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def scene():
  m = mujoco.MjModel.from_xml_string(_XML)
  return m, mjx.put_model(m)


def _gid(m, name):
  return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def _pose(m, cube_xyz=(0, 0, 0.1), ball_xyz=(0.35, 0.25, 0.08)):
  """CPU-posed MjData with the cube and ball at the given centres, unrotated."""
  d = mujoco.MjData(m)
  d.qpos[0:3], d.qpos[3:7] = cube_xyz, (1, 0, 0, 0)
  d.qpos[7:10], d.qpos[10:14] = ball_xyz, (1, 0, 0, 0)
  mujoco.mj_forward(m, d)
  return d


@pytest.fixture(scope="module")
def render_all():
  """(m, d) -> images (2, H, W, 3) and per-camera hits (2, H, W): the one shared compile."""

  @jax.jit
  def f(mx, dx):
    images = R.render_cameras(mx, dx, (FRONT, TOP), H, W)
    hits = jax.vmap(lambda c: R.cast_camera(mx, dx, c, H, W))(jnp.arange(2))
    return images, hits

  return f


def _run(scene, render_all, d, mx=None):
  """Images and hits of both cameras for CPU-posed d (optionally with a modified model)."""
  m, scene_mx = scene
  images, hits = render_all(scene_mx if mx is None else mx, mjx.put_data(m, d))
  return np.asarray(images), jax.tree.map(np.asarray, hits)


def _centroid(mask):
  rows, cols = np.nonzero(mask)
  assert rows.size > 0, "object not visible"
  return rows.mean(), cols.mean()


def _reddish(img):
  r, g, b = (img[..., k].astype(np.int32) for k in range(3))
  return (r > 2 * g + 10) & (r > 2 * b + 10)


def test_shapes_dtypes_and_sky(scene, render_all):
  m, _ = scene
  images, hits = _run(scene, render_all, _pose(m))
  assert images.shape == (2, H, W, 3) and images.dtype == np.uint8
  assert hits.dist.shape == (2, H, W) and hits.geom_id.shape == (2, H, W)
  assert hits.normal.shape == (2, H, W, 3)
  # The front camera pitches 20 deg down with a 55 deg fov: its top row sees the sky, whose
  # colour is the style's gradient, bluish and bright; every lower-half pixel sees geometry.
  assert (hits.geom_id[FRONT, 0] == -1).all() and np.isinf(hits.dist[FRONT, 0]).all()
  sky = images[FRONT, 0].astype(np.int32)
  assert (sky[:, 2] > sky[:, 0]).all() and (sky.min() > 80)
  assert (hits.geom_id[FRONT, H // 2:] >= 0).all()
  assert (hits.geom_id[TOP] >= 0).all()  # looking straight down at an infinite floor
  hit = hits.geom_id >= 0
  np.testing.assert_allclose(np.linalg.norm(hits.normal[hit], axis=-1), 1.0, atol=1e-4)


def test_moving_an_object_moves_its_pixels(scene, render_all):
  m, _ = scene
  images0, _ = _run(scene, render_all, _pose(m, cube_xyz=(0, 0, 0.1)))
  images1, _ = _run(scene, render_all, _pose(m, cube_xyz=(0.2, 0.1, 0.1)))
  r0, c0 = _centroid(_reddish(images0[TOP]))
  r1, c1 = _centroid(_reddish(images1[TOP]))
  # Top camera: world +x is image right, world +y is image up. Pinhole projection of the
  # cube's top face (1.8 m below the camera): shift in pixels = metres * f / 1.8.
  f = (H / 2) / math.tan(math.radians(40) / 2)
  assert c1 - c0 == pytest.approx(0.2 * f / 1.8, abs=1.0)
  assert r0 - r1 == pytest.approx(0.1 * f / 1.8, abs=1.0)
  # In the front camera, moving the cube away (+y) raises it in the image and shrinks it.
  images2, _ = _run(scene, render_all, _pose(m, cube_xyz=(0, 0.3, 0.1)))
  red0, red2 = _reddish(images0[FRONT]), _reddish(images2[FRONT])
  assert _centroid(red2)[0] < _centroid(red0)[0] - 2
  assert red2.sum() < red0.sum()


def test_occlusion(scene, render_all):
  m, _ = scene
  ball = _gid(m, "ball")
  cam = np.array([0, -1.3, 0.8])
  # The ball (radius 0.08) sits on the line from the camera through the cube (half size
  # 0.1, held in the air), 0.4 m behind it: the cube hides it entirely.
  cube = np.array([0, 0, 0.3])
  behind = cube + 0.4 * (cube - cam) / np.linalg.norm(cube - cam)
  assert behind[2] > 0.08  # above the floor
  _, hits = _run(scene, render_all, _pose(m, cube_xyz=cube, ball_xyz=behind))
  assert not (hits.geom_id[FRONT] == ball).any()
  # Move the cube out of the way: the ball appears where the cube was.
  images, hits = _run(scene, render_all, _pose(m, cube_xyz=(-0.4, 0.4, 0.1), ball_xyz=behind))
  seen = hits.geom_id[FRONT] == ball
  assert seen.sum() > 5
  px = images[FRONT][seen].astype(np.int32)
  assert (px[:, 1] > px[:, 0]).all() and (px[:, 1] > px[:, 2]).all()  # it is the green one


def test_out_of_view_and_hidden_geoms_are_absent(scene, render_all):
  m, mx = scene
  cube, ghost, hidden = _gid(m, "cube"), _gid(m, "ghost"), _gid(m, "hidden")
  images, hits = _run(scene, render_all, _pose(m))
  assert (hits.geom_id == cube).any() and _reddish(images).any()
  # Alpha 0 and group 3 (hidden by default, like MuJoCo's viewer) are never drawn.
  assert not np.isin(hits.geom_id, (ghost, hidden)).any()
  # Behind the front camera and far outside the top camera's view: gone from both images.
  images, hits = _run(scene, render_all, _pose(m, cube_xyz=(3.0, -2.0, 0.1)))
  assert not (hits.geom_id == cube).any()
  assert not _reddish(images).any()
  # Alpha is read from the (traced) model at run time: zeroing it hides the cube too.
  rgba = mx.geom_rgba.at[cube, 3].set(0.0)
  _, hits = _run(scene, render_all, _pose(m), mx=mx.replace(geom_rgba=rgba))
  assert not (hits.geom_id == cube).any()


def test_colours_follow_rgba_and_material_under_the_light(scene, render_all):
  m, _ = scene
  images, hits = _run(scene, render_all, _pose(m))
  style = R.RenderStyle()
  light = np.asarray(style.light_dir) / np.linalg.norm(style.light_dir)
  # The cube's top face, seen from above, faces +z with nothing above it: exactly
  # rgba * (ambient + diffuse * cos(light, +z)).
  expected = np.array([0.9, 0.1, 0.1]) * (style.ambient + style.diffuse * light[2]) * 255
  np.testing.assert_allclose(images[TOP, H // 2, W // 2], expected, atol=1.0)
  assert hits.geom_id[TOP, H // 2, W // 2] == _gid(m, "cube")
  # Every pixel of a geom is its colour scaled by one brightness (hue preserved); the
  # capsule's colour comes from its material, the floor's from its material too.
  colours = {
      "cube": (0.9, 0.1, 0.1), "ball": (0.1, 0.8, 0.1), "capsule": (0.1, 0.2, 0.9),
      "ellipsoid": (0.9, 0.8, 0.1), "cylinder": (0.8, 0.2, 0.8), "floor": (0.7, 0.7, 0.7),
  }
  for name, rgb in colours.items():
    sel = hits.geom_id == _gid(m, name)
    px = images[sel].astype(np.float64)
    px = px[px.max(-1) > 60]  # dark shadowed pixels are too coarsely quantized
    assert px.shape[0] > 3, name
    ref = np.asarray(rgb) / np.linalg.norm(rgb)
    cos = px @ ref / np.linalg.norm(px, axis=-1)
    assert cos.min() > 0.995, (name, cos.min())
    brightness = np.linalg.norm(px, axis=-1) / (255 * np.linalg.norm(rgb))
    assert brightness.max() <= 1.0 + 1e-2 and brightness.min() >= style.ambient * 0.7, name


def test_shadow_darkens_the_floor_beside_the_cube(scene, render_all):
  m, _ = scene
  floor = _gid(m, "floor")
  style = R.RenderStyle()
  light = np.asarray(style.light_dir) / np.linalg.norm(style.light_dir)
  # The cube (0.2 m tall) casts its shadow away from the light, toward (-x, +y). The floor
  # point `shadowed` sees the light through the cube (its light ray is inside the cube at
  # z = 0.15); `lit` is its mirror image through the cube's axis, on the light side.
  shadowed = np.array([-0.13, 0.15, 0.0])
  q = shadowed + (0.15 / light[2]) * light
  assert (np.abs(q[:2]) < 0.1).all()
  lit = np.array([0.13, -0.15, 0.0])
  f = (H / 2) / math.tan(math.radians(40) / 2)

  def pixel(p):
    return int(H / 2 - p[1] * f / 2.0), int(W / 2 + p[0] * f / 2.0)

  images, hits = _run(scene, render_all, _pose(m))
  (rs, cs), (rl, cl) = pixel(shadowed), pixel(lit)
  assert hits.geom_id[TOP, rs, cs] == floor and hits.geom_id[TOP, rl, cl] == floor
  dark, bright = images[TOP, rs, cs].astype(int), images[TOP, rl, cl].astype(int)
  # Checker squares differ by 25%, light vs shadow by ~2.5x: the shadow wins either way.
  assert dark.sum() * 1.5 < bright.sum()


def test_vmap_over_datas_matches_per_item_renders(scene, render_all):
  m, mx = scene
  poses = [_pose(m, cube_xyz=(x, y, 0.1)) for x, y in ((0, 0), (0.15, -0.1), (-0.2, 0.2))]
  batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[mjx.put_data(m, d) for d in poses])
  # Static camera id here; render_all uses traced ids (vmap over cameras).
  batched = np.asarray(jax.jit(jax.vmap(lambda d: R.render(mx, d, TOP, H, W)))(batch))
  assert batched.shape == (3, H, W, 3)
  for i, d in enumerate(poses):
    single = _run(scene, render_all, d)[0][TOP]
    diff = np.abs(batched[i].astype(int) - single.astype(int))
    # Separately compiled programs may round differently: allow 1 level, and a stray
    # silhouette pixel.
    assert (diff.max(-1) > 1).mean() < 0.002, i
  assert not np.array_equal(batched[0], batched[1])


def test_depth_ids_and_normals_match_mujoco_mj_ray(scene, render_all):
  m, _ = scene
  d = _pose(m, cube_xyz=(0.05, 0.02, 0.1))
  hits = jax.tree.map(lambda x: x[FRONT], _run(scene, render_all, d)[1])
  groups = np.zeros(6, np.uint8)
  groups[list(R.DEFAULT_GEOM_GROUPS)] = 1
  # Ray directions derived independently: pinhole camera looking along -z, +y up.
  tan = math.tan(math.radians(m.cam_fovy[FRONT]) / 2)
  rot = d.cam_xmat[FRONT].reshape(3, 3)
  agree = total = 0
  for i in range(H):
    for j in range(W):
      x = ((j + 0.5) / W * 2 - 1) * tan * W / H
      y = (1 - (i + 0.5) / H * 2) * tan
      v = rot @ np.array([x, y, -1.0])
      v /= np.linalg.norm(v)
      gid, normal = np.array([-1], np.int32), np.zeros(3)
      dist = mujoco.mj_ray(m, d, d.cam_xpos[FRONT], v, groups, 1, -1, gid, normal)
      total += 1
      if gid[0] != hits.geom_id[i, j]:
        continue  # a silhouette pixel decided differently in float32
      agree += 1
      if gid[0] == -1:
        continue
      assert hits.dist[i, j] == pytest.approx(dist, rel=1e-4, abs=1e-5), (i, j, gid[0])
      assert hits.normal[i, j] @ normal > 0.999, (i, j, gid[0])
  assert agree / total > 0.99
  # Every primitive type shows up in this view, so every intersection routine was checked.
  seen = set(np.unique(hits.geom_id).tolist())
  for name in ("floor", "cube", "ball", "capsule", "ellipsoid", "cylinder"):
    assert _gid(m, name) in seen, name


def test_geom_ids_selects_geoms_and_bad_input_raises(scene):
  m, mx = scene
  dx = mjx.put_data(m, _pose(m))
  cam = jnp.asarray([0.0, 0.0, 2.0])
  dirs = jnp.asarray([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
  cube = _gid(m, "cube")
  # Straight down from the top camera the cube (top face at z = 0.2) is hit first; with
  # only the floor drawn the same ray goes on to z = 0.
  hits = R.cast_rays(mx, dx, cam, dirs, geom_ids=(_gid(m, "floor"), cube))
  assert hits.geom_id.tolist() == [cube, -1]
  assert float(hits.dist[0]) == pytest.approx(1.8, abs=1e-5)
  hits = R.cast_rays(mx, dx, cam, dirs, geom_ids=(_gid(m, "floor"),))
  assert hits.geom_id.tolist() == [_gid(m, "floor"), -1]
  assert float(hits.dist[0]) == pytest.approx(2.0, abs=1e-5)
  with pytest.raises(ValueError, match="camera_id"):
    R.render(mx, dx, 2, H, W)
  with pytest.raises(ValueError, match="height"):
    R.render(mx, dx, 0, 0, W)
  with pytest.raises(ValueError, match="geom_ids"):
    R.cast_rays(mx, dx, cam, dirs, geom_ids=(99,))


def test_save_grid(tmp_path):
  from PIL import Image

  rng = np.random.default_rng(0)
  images = rng.integers(0, 255, (5, 16, 20, 3), dtype=np.uint8)
  path = tmp_path / "sub" / "grid.png"
  R.save_grid(images, path, ncols=3, pad=2)
  grid = np.asarray(Image.open(path))
  assert grid.shape == (2 * (16 + 2) + 2, 3 * (20 + 2) + 2, 3)
  np.testing.assert_array_equal(grid[2:18, 2:22], images[0])  # first cell, top-left
  np.testing.assert_array_equal(grid[20:36, 24:44], images[4])  # fifth: row 1, column 1
  R.save_grid(images, tmp_path / "labelled.png", ncols=5, labels=list("abcde"))
  assert np.asarray(Image.open(tmp_path / "labelled.png")).shape[0] > 16 + 4
  with pytest.raises(ValueError):
    R.save_grid(images.astype(np.float32), path, ncols=2)
