"""Oriented-box colliders and the particle-vs-box projection (swept, so thin moving walls hold)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

OWNER_TOOL = 0
OWNER_TARGET = 1
OWNER_GROUND = 2

_TINY = 1e-6  # m; particles are put this far outside a face so they count as outside next time.


@struct.dataclass
class Walls:
  """Every collider as an oriented box, world frame (metres).

  Attributes:
    center: (W, 3) box centres.
    rot: (W, 3, 3) rotation matrices, columns = box axes in world coordinates (MuJoCo's ``geom_xmat``).
    half_size: (W, 3) half extents along the box axes.
    owner: (W,) int32: 0 = pouring box (tool), 1 = target box, 2 = ground.
    valid: (W,) bool; invalid walls are ignored.
  """
  center: jax.Array
  rot: jax.Array
  half_size: jax.Array
  owner: jax.Array
  valid: jax.Array


def _project_one(x_loc, p_loc, e):
  """Swept projection of one particle against one box, box-local coordinates.

  ``x_loc`` is the particle's start-of-substep position in the box frame *at the start of the substep*,
  ``p_loc`` its current predicted position in the box frame *at the end*. If x started outside and p is
  inside, or the segment x -> p crosses the box (tunnelling), p is put back on the entry face: the face
  of the slab x entered last, among the slabs x started outside of (so round-off on a face a particle
  rests on cannot pick a far face); tangential motion is kept (frictionless). If x was already inside,
  p goes to its nearest face. Shapes: (3,), (3,), (3,).
  """
  d = p_loc - x_loc
  safe = jnp.where(d >= 0, jnp.maximum(d, 1e-12), jnp.minimum(d, -1e-12))
  t1 = (-e - x_loc) / safe
  t2 = (e - x_loc) / safe
  outside = jnp.abs(x_loc) >= e
  t_near = jnp.where(outside, jnp.minimum(t1, t2), -jnp.inf)
  t_far = jnp.maximum(t1, t2)
  t_enter = jnp.max(t_near)
  t_exit = jnp.min(t_far)
  axis_enter = jnp.argmax(t_near)
  start_inside = ~jnp.any(outside)
  p_inside = jnp.all(jnp.abs(p_loc) < e)
  crosses = (t_enter <= t_exit) & (t_enter <= 1.0) & (t_exit >= 0.0)
  entering = (~start_inside) & (p_inside | crosses)
  eye = jnp.eye(3, dtype=p_loc.dtype)
  side_enter = jnp.where(x_loc[axis_enter] >= 0, 1.0, -1.0)
  p_hit = jnp.where(eye[axis_enter] > 0, side_enter * (e + _TINY), p_loc)
  axis_near = jnp.argmin(e - jnp.abs(p_loc))
  side_near = jnp.where(p_loc[axis_near] >= 0, 1.0, -1.0)
  p_near = jnp.where(eye[axis_near] > 0, side_near * (e + _TINY), p_loc)
  return jnp.where(entering, p_hit, jnp.where(p_inside, p_near, p_loc))


def collide(x: jax.Array, p: jax.Array, walls0: Walls, walls1: Walls, margin: float,
            active: jax.Array) -> jax.Array:
  """Project predicted positions out of every wall.

  Args:
    x: (P, 3) positions at the start of the substep (world, m).
    p: (P, 3) predicted positions (world, m).
    walls0, walls1: wall poses at the start / end of the substep (same sizes, owner, valid).
    margin: particle collision radius (m); boxes are inflated by it.
    active: (P,) bool; inactive particles are returned unchanged.

  Returns: (P, 3) projected positions. A ``fori_loop`` over walls keeps compile time flat in W.
  """
  project = jax.vmap(_project_one, in_axes=(0, 0, None))

  def body(w, p):
    c0, r0, c1, r1 = walls0.center[w], walls0.rot[w], walls1.center[w], walls1.rot[w]
    e = walls1.half_size[w] + margin
    x_loc = (x - c0) @ r0  # R^T (x - c) for each row
    p_loc = (p - c1) @ r1
    q_loc = project(x_loc, p_loc, e)
    q = q_loc @ r1.T + c1
    # Only particles the wall moved are written back: the round trip world -> box -> world is not the
    # identity in float32 (nor for a slightly non-orthonormal rot), and 11 walls x 5 passes of that
    # drifted all water toward the moving box at ~0.25 m/s when its poses were blended linearly.
    moved = jnp.any(q_loc != p_loc, axis=-1) & active & walls1.valid[w]
    return jnp.where(moved[:, None], q, p)

  return jax.lax.fori_loop(0, walls1.center.shape[0], body, p)


def inside(points: jax.Array, walls: Walls, margin: float = 0.0) -> jax.Array:
  """(P, W) bool: point i strictly inside wall w inflated by ``margin`` (valid walls only)."""
  loc = jnp.einsum("pwj,wjk->pwk", points[:, None, :] - walls.center[None], walls.rot)
  return jnp.all(jnp.abs(loc) < walls.half_size[None] + margin, axis=-1) & walls.valid[None]
