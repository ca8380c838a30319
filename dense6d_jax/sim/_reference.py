"""Reference forms of solver rules: plain, vectorised, slow. Tests check the fused code against them and
``benchmarks/bench_sim.py --breakdown`` times them beside it (the speed-up is measured in one run).

``collide`` is the wall projection as first written: per wall a ``fori_loop`` iteration with (P, 3) x
(3, 3) matmuls into and out of the box frame and `argmax`/`argmin` over the axes; ``walls.collide``
applies the same rule component-wise with the walls unrolled.
"""

import jax
import jax.numpy as jnp

from dense6d_jax.sim.walls import _TINY


def project_one(x_loc, p_loc, e):
  """Swept projection of one particle against one box, box-local coordinates ((3,), (3,), (3,))."""
  d = p_loc - x_loc
  safe = jnp.where(d >= 0, jnp.maximum(d, 1e-12), jnp.minimum(d, -1e-12))
  t1, t2 = (-e - x_loc) / safe, (e - x_loc) / safe
  outside = jnp.abs(x_loc) >= e
  t_near = jnp.where(outside, jnp.minimum(t1, t2), -jnp.inf)
  t_far = jnp.maximum(t1, t2)
  t_enter, t_exit = jnp.max(t_near), jnp.min(t_far)
  axis_enter = jnp.argmax(t_near)
  p_inside = jnp.all(jnp.abs(p_loc) < e)
  crosses = (t_enter <= t_exit) & (t_enter <= 1.0) & (t_exit >= 0.0)
  entering = jnp.any(outside) & (p_inside | crosses)
  eye = jnp.eye(3, dtype=p_loc.dtype)
  p_hit = jnp.where(eye[axis_enter] > 0, jnp.where(x_loc[axis_enter] >= 0, 1.0, -1.0) * (e + _TINY), p_loc)
  axis_near = jnp.argmin(e - jnp.abs(p_loc))
  p_near = jnp.where(eye[axis_near] > 0, jnp.where(p_loc[axis_near] >= 0, 1.0, -1.0) * (e + _TINY), p_loc)
  return jnp.where(entering, p_hit, jnp.where(p_inside, p_near, p_loc))


def collide(x, p, walls0, walls1, margin, active, offset=None):
  """Same contract as ``walls.collide``; a ``fori_loop`` over the walls."""
  project = jax.vmap(project_one, in_axes=(0, 0, 0))
  offset = jnp.zeros(p.shape[0], p.dtype) if offset is None else offset

  def body(w, p):
    e = (walls1.half_size[w] + margin)[None] + offset[:, None]  # (P, 3): each particle's inflated box
    x_loc = (x - walls0.center[w]) @ walls0.rot[w]
    p_loc = (p - walls1.center[w]) @ walls1.rot[w]
    q_loc = project(x_loc, p_loc, e)
    moved = jnp.any(q_loc != p_loc, axis=-1) & active & walls1.valid[w]
    return jnp.where(moved[:, None], q_loc @ walls1.rot[w].T + walls1.center[w], p)

  return jax.lax.fori_loop(0, walls1.center.shape[0], body, p)
