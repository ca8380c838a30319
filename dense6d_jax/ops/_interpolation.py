"""k-nearest-neighbour search and PointNet++ feature propagation (inverse squared distance)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dense6d_jax.ops import _checks
from dense6d_jax.ops._grouping import gather

_MIN_SQ_DIST = 1e-16  # PyG's clamp in knn_interpolate


def knn_indices(src_points: jax.Array, dst_points: jax.Array, k: int,
                src_mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
  """The k nearest valid source points of every destination point.

  Args:
    src_points: (M, 3) float; dst_points: (N, 3) float, same units.
    k: static Python int, 1 <= k <= M.
    src_mask: (M,) bool, True for real sources; masked sources are never chosen while valid ones
      remain.

  Returns:
    indices: (N, k) int32 into `src_points`, nearest first; ties go to the lowest index.
    valid: (N, k) bool, False for slots beyond the number of valid sources; those repeat
      `indices[:, 0]` and must get zero weight.

  k rounds of (argmin, knock out) over the (N, M) distance matrix: for PointNet++'s k = 3 that is
  three fused reductions. (`lax.top_k` was 2x faster on the CPU in isolation, but XLA turned it back
  into a full sort of every row as soon as its indices fed further ops: 15x slower.)
  """
  _checks.points("src_points", src_points)
  _checks.points("dst_points", dst_points)
  k = _checks.positive_int("k", k)
  m = src_points.shape[0]
  if k > m:
    raise ValueError(f"k = {k} exceeds the number of source points M = {m}")
  src_mask = _checks.mask("src_mask", src_mask, m)
  d2 = jnp.sum(jnp.square(jnp.asarray(dst_points, jnp.float32)[:, None, :]
                          - jnp.asarray(src_points, jnp.float32)[None, :, :]), axis=-1)
  d2 = jnp.where(src_mask[None, :], d2, jnp.inf)
  cols = jnp.arange(m, dtype=jnp.int32)
  idx = []
  for _ in range(k):  # static, k is tiny
    j = jnp.argmin(d2, axis=1).astype(jnp.int32)  # ties: lowest index
    idx.append(j)
    d2 = jnp.where(cols[None, :] == j[:, None], jnp.inf, d2)
  idx = jnp.stack(idx, axis=1)
  valid = jnp.arange(k)[None, :] < jnp.sum(src_mask, dtype=jnp.int32)
  valid = jnp.broadcast_to(valid, idx.shape)
  return jnp.where(valid, idx, idx[:, :1]), valid


def interpolation_weights(src_points: jax.Array, dst_points: jax.Array, indices: jax.Array,
                          valid: jax.Array) -> jax.Array:
  """Normalised inverse-squared-distance weights (N, k) for given kNN `indices`/`valid` (N, k).

  w_j = 1 / max(|dst - src_j|^2, 1e-16), zero for invalid slots, divided by their sum (PyG's
  `knn_interpolate`). A row with no valid slot gets all-zero weights. Positions are data: the
  weights are not differentiated (stop_gradient).
  """
  src = gather(jax.lax.stop_gradient(src_points), indices)  # (N, k, 3)
  d2 = jnp.sum(jnp.square(jax.lax.stop_gradient(dst_points)[:, None, :] - src), axis=-1)
  w = jnp.where(valid, 1.0 / jnp.maximum(d2, _MIN_SQ_DIST), 0.0)
  total = jnp.sum(w, axis=1, keepdims=True)
  return w / jnp.where(total > 0, total, 1.0)


def knn_interpolate(src_points: jax.Array, src_feats: jax.Array, dst_points: jax.Array, k: int = 3,
                    src_mask: jax.Array | None = None) -> jax.Array:
  """PointNet++ feature propagation: dst features as the inverse-squared-distance weighted mean of
  the features of the k nearest valid source points.

  Args:
    src_points: (M, 3); src_feats: (M, C); dst_points: (N, 3); k: static int; src_mask: (M,) bool.

  Returns:
    (N, C) in `src_feats`' dtype; rows with no valid source are 0.
  """
  if jnp.ndim(src_feats) != 2 or jnp.shape(src_feats)[0] != jnp.shape(src_points)[0]:
    raise ValueError(f"src_feats must have shape (M, C) with M = {jnp.shape(src_points)[0]}, "
                     f"got {jnp.shape(src_feats)}")
  idx, valid = knn_indices(src_points, dst_points, k, src_mask)
  w = interpolation_weights(src_points, dst_points, idx, valid)
  return jnp.einsum("nk,nkc->nc", w.astype(src_feats.dtype), gather(src_feats, idx))
