"""Small rotation helpers in JAX (matrices, quaternions [w x y z], axis-angle vectors)."""

from __future__ import annotations

import jax.numpy as jnp


def yaw_quat(yaw: jnp.ndarray) -> jnp.ndarray:
  """Quaternion [w, x, y, z] of a rotation by ``yaw`` (rad) about world z."""
  return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], axis=-1)


def quat_yaw(q: jnp.ndarray) -> jnp.ndarray:
  """Yaw (rad) of a quaternion [w, x, y, z] (rotation of the body x axis about world z)."""
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def mat_to_quat(r: jnp.ndarray) -> jnp.ndarray:
  """Rotation matrix (3, 3) -> unit quaternion [w, x, y, z] with w >= 0 (Shepperd's method)."""
  t = jnp.trace(r)
  cands = jnp.stack([
      jnp.array([1 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
      jnp.array([r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - t, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
      jnp.array([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - t, r[1, 2] + r[2, 1]]),
      jnp.array([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - t]),
  ])
  # Pick the numerically largest pivot: trace, or one of the diagonal entries.
  k = jnp.argmax(jnp.array([t, r[0, 0], r[1, 1], r[2, 2]]))
  q = cands[k]
  q = q / jnp.linalg.norm(q)
  return jnp.where(q[0] < 0, -q, q)


def quat_to_axis_angle(q: jnp.ndarray) -> jnp.ndarray:
  """Quaternion [w, x, y, z] -> axis-angle vector (3,), angle in [0, pi] (robosuite convention)."""
  q = jnp.where(q[0] < 0, -q, q)
  v = q[1:]
  s = jnp.linalg.norm(v)
  angle = 2 * jnp.arctan2(s, q[0])
  return jnp.where(s > 1e-8, v / jnp.maximum(s, 1e-8) * angle, 2 * v)


def mat_to_axis_angle(r: jnp.ndarray) -> jnp.ndarray:
  return quat_to_axis_angle(mat_to_quat(r))


def axis_angle_to_mat(v: jnp.ndarray) -> jnp.ndarray:
  """Rodrigues' formula; safe at zero angle."""
  angle = jnp.linalg.norm(v)
  axis = v / jnp.maximum(angle, 1e-9)
  k = jnp.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  return jnp.eye(3) + jnp.sin(angle) * k + (1 - jnp.cos(angle)) * (k @ k)


def rotation_error(r_target: jnp.ndarray, r: jnp.ndarray) -> jnp.ndarray:
  """World-frame axis-angle rotating ``r`` onto ``r_target`` (both (3, 3))."""
  return mat_to_axis_angle(r_target @ r.T)


def rot_z(yaw: jnp.ndarray) -> jnp.ndarray:
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(a: jnp.ndarray) -> jnp.ndarray:
  return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi
