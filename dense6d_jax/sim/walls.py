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


def _sel(axis, a, b, c):
  """Component ``axis`` (0, 1, 2; an int array) of the triple (a, b, c)."""
  return jnp.where(axis == 0, a, jnp.where(axis == 1, b, c))


def _first_argmax3(a, b, c):
  """Index of the first maximum of (a, b, c), elementwise (``jnp.argmax`` semantics, no NaNs)."""
  return jnp.where((a >= b) & (a >= c), 0, jnp.where(b >= c, 1, 2))


def _first_argmin3(a, b, c):
  return jnp.where((a <= b) & (a <= c), 0, jnp.where(b <= c, 1, 2))


def _project(x_loc, p_loc, e):
  """Swept projection of particles against one box, box-local coordinates, component-wise.

  ``x_loc`` are the particles' start-of-substep positions in the box frame *at the start of the
  substep*, ``p_loc`` their current predicted positions in the box frame *at the end*, each a triple of
  (P,) arrays; ``e`` the box's inflated half extents, a triple of scalars. If x started outside and p
  is inside, or the segment x -> p crosses the box (tunnelling), p is put back on the entry face: the
  face of the slab x entered last, among the slabs x started outside of (so round-off on a face a
  particle rests on cannot pick a far face); tangential motion is kept (frictionless). If x was already
  inside, p goes to its nearest face. Returns the projected triple.

  Written per component with elementwise ops only (no (P, 3) reductions, no small matmuls), so XLA
  fuses all walls of a pass into one loop kernel; ``tests/test_pbf.py`` checks it against a vectorised
  reference of the same rule.
  """
  t_near, t_far, outside = [], [], []
  for xa, pa, ea in zip(x_loc, p_loc, e):
    d = pa - xa
    safe = jnp.where(d >= 0, jnp.maximum(d, 1e-12), jnp.minimum(d, -1e-12))
    t1 = (-ea - xa) / safe
    t2 = (ea - xa) / safe
    out = jnp.abs(xa) >= ea
    outside.append(out)
    t_near.append(jnp.where(out, jnp.minimum(t1, t2), -jnp.inf))
    t_far.append(jnp.maximum(t1, t2))
  t_enter = jnp.maximum(jnp.maximum(t_near[0], t_near[1]), t_near[2])
  t_exit = jnp.minimum(jnp.minimum(t_far[0], t_far[1]), t_far[2])
  axis_enter = _first_argmax3(*t_near)
  start_inside = ~(outside[0] | outside[1] | outside[2])
  p_inside = (jnp.abs(p_loc[0]) < e[0]) & (jnp.abs(p_loc[1]) < e[1]) & (jnp.abs(p_loc[2]) < e[2])
  crosses = (t_enter <= t_exit) & (t_enter <= 1.0) & (t_exit >= 0.0)
  entering = (~start_inside) & (p_inside | crosses)
  side_enter = jnp.where(_sel(axis_enter, *x_loc) >= 0, 1.0, -1.0)
  gap = [ea - jnp.abs(pa) for pa, ea in zip(p_loc, e)]
  axis_near = _first_argmin3(*gap)
  side_near = jnp.where(_sel(axis_near, *p_loc) >= 0, 1.0, -1.0)
  out = []
  for k in range(3):
    hit = jnp.where(axis_enter == k, side_enter * (e[k] + _TINY), p_loc[k])
    near = jnp.where(axis_near == k, side_near * (e[k] + _TINY), p_loc[k])
    out.append(jnp.where(entering, hit, jnp.where(p_inside, near, p_loc[k])))
  return out


def _to_local(q, c, r):
  """R^T (q - c) per component: q a triple of (P,), c (3,), r (3, 3) columns = box axes."""
  d = [q[j] - c[j] for j in range(3)]
  return [d[0] * r[0, k] + d[1] * r[1, k] + d[2] * r[2, k] for k in range(3)]


def _to_world(q, c, r):
  return [q[0] * r[j, 0] + q[1] * r[j, 1] + q[2] * r[j, 2] + c[j] for j in range(3)]


def collide(x: jax.Array, p: jax.Array, walls0: Walls, walls1: Walls, margin: float,
            active: jax.Array, unroll: bool = True, offset: jax.Array | None = None) -> jax.Array:
  """Project predicted positions out of every wall, one wall after the other.

  Args:
    x: (P, 3) positions at the start of the substep (world, m).
    p: (P, 3) predicted positions (world, m).
    walls0, walls1: wall poses at the start / end of the substep (same sizes, owner, valid).
    margin: particle collision radius (m); boxes are inflated by it.
    active: (P,) bool; inactive particles are returned unchanged.
    unroll: True: the loop over the W walls is unrolled (W is static and small: 11 in PourWater) and
      every wall is elementwise, so a whole pass can be one fused kernel on a GPU (the first version, a
      ``fori_loop`` of batched 3x3 matmuls, cost a dozen kernels per wall); False: a ``fori_loop`` over
      the walls with the same elementwise body (one kernel per wall; on the CPU a 2-3x shorter
      compile, BUILD_NOTES). Both give bit-identical results.
    offset: optional (P,) per-particle addition to the collision radius (m): particle i sees every box
      inflated by margin + offset_i (sim.pbf's per-slot wall inset; None = 0).

  Returns: (P, 3) projected positions.
  """
  xs = [x[:, 0], x[:, 1], x[:, 2]]
  ps = [p[:, 0], p[:, 1], p[:, 2]]
  num = walls1.center.shape[0]
  if not unroll:
    def body(w, ps):
      return tuple(_collide_one(xs, list(ps), walls0, walls1, w, margin, active, offset))
    return jnp.stack(jax.lax.fori_loop(0, num, body, tuple(ps)), axis=-1)
  for w in range(num):
    ps = _collide_one(xs, ps, walls0, walls1, w, margin, active, offset)
  return jnp.stack(ps, axis=-1)


def _collide_one(xs, ps, walls0: Walls, walls1: Walls, w, margin: float, active, offset=None):
  """One wall ``w`` (a Python int or a traced index) of ``collide``; xs, ps: triples of (P,) arrays."""
  c0, r0, c1, r1 = walls0.center[w], walls0.rot[w], walls1.center[w], walls1.rot[w]
  e = [walls1.half_size[w, k] + margin for k in range(3)]
  if offset is not None:  # (half size + margin) + offset_i: the Pallas kernel's order of the float32 sums
    e = [ek + offset for ek in e]
  x_loc = _to_local(xs, c0, r0)
  p_loc = _to_local(ps, c1, r1)
  q_loc = _project(x_loc, p_loc, e)
  q = _to_world(q_loc, c1, r1)
  # Only particles the wall moved are written back: the round trip world -> box -> world is not the
  # identity in float32 (nor for a slightly non-orthonormal rot), and 11 walls x 5 passes of that
  # drifted all water toward the moving box at ~0.25 m/s when its poses were blended linearly.
  moved = ((q_loc[0] != p_loc[0]) | (q_loc[1] != p_loc[1]) | (q_loc[2] != p_loc[2])) & active
  moved = moved & walls1.valid[w]
  return [jnp.where(moved, q[k], ps[k]) for k in range(3)]


def inside(points: jax.Array, walls: Walls, margin: float = 0.0) -> jax.Array:
  """(P, W) bool: point i strictly inside wall w inflated by ``margin`` (valid walls only)."""
  loc = jnp.einsum("pwj,wjk->pwk", points[:, None, :] - walls.center[None], walls.rot)
  return jnp.all(jnp.abs(loc) < walls.half_size[None] + margin, axis=-1) & walls.valid[None]
