"""Ball query (PointNet++ grouping) and gathers."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dense6d_jax.ops import _checks


def gather(values: jax.Array, indices: jax.Array) -> jax.Array:
  """`values[indices]` along the first axis: values (N, ...) and indices (...) int -> (..., ...).

  Indices must be in range (the ops here only produce in-range indices, padding included).
  """
  return jnp.asarray(values).at[indices].get(mode="promise_in_bounds")


def ball_query(points: jax.Array, centers: jax.Array, radius: float, max_neighbors: int,
               mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
  """The first `max_neighbors` points (by index) within `radius` of each centre, PointNet++ style.

  Args:
    points: (N, 3) float positions.
    centers: (S, 3) float query positions, same units as `points`.
    radius: ball radius, same units; a point is inside when its squared distance is < radius**2
      (strict, as PointNet++'s CUDA `query_ball_point`).
    max_neighbors: K, static Python int.
    mask: (N,) bool, True for real points; masked points are never neighbours.

  Returns:
    indices: (S, K) int32 into `points`: the in-radius valid points in increasing index order;
      empty slots repeat the first one found (so a max over the K slots equals the max over the real
      neighbours). A centre with no neighbour at all gets index 0 everywhere.
    valid: (S, K) bool, True for real neighbour slots.

  Memory is O(S x N) per cloud (one distance matrix, one cumulative count); `vmap` over clouds.
  """
  _checks.points("points", points)
  _checks.points("centers", centers)
  k = _checks.positive_int("max_neighbors", max_neighbors)
  n = points.shape[0]
  mask = _checks.mask("mask", mask, n)
  if not isinstance(radius, (int, float)) and jnp.ndim(radius) != 0:
    raise ValueError(f"radius must be a scalar, got shape {jnp.shape(radius)}")
  points = jnp.asarray(points, jnp.float32)
  centers = jnp.asarray(centers, jnp.float32)
  d2 = jnp.sum(jnp.square(centers[:, None, :] - points[None, :, :]), axis=-1)  # (S, N)
  inside = (d2 < jnp.square(jnp.asarray(radius, jnp.float32))) & mask[None, :]
  count = jnp.cumsum(inside, axis=1, dtype=jnp.int32)  # (S, N), non-decreasing per row
  # slot k holds the first index whose running count reaches k + 1
  targets = jnp.arange(1, k + 1, dtype=jnp.int32)
  idx = jax.vmap(lambda row: jnp.searchsorted(row, targets, side="left"))(count)  # (S, K)
  idx = idx.astype(jnp.int32)
  valid = targets[None, :] <= count[:, -1:]
  first = jnp.where(valid[:, :1], idx[:, :1], 0)
  return jnp.where(valid, idx, first), valid
