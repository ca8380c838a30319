"""Uniform-grid neighbour search with fixed capacity (sorted cell ids + binary search).

Cells are cubes of side ``h`` (the kernel radius) over a fixed axis-aligned domain. Cell ids are
x-fastest, so the three cells ``(cx-1..cx+1, cy, cz)`` of one row are consecutive ids and the 27-cell
stencil is 9 contiguous ranges of the sorted particle list. No per-cell table is built (its size would
scale with the domain, not the particle count): the two ends of each range come from
``jnp.searchsorted`` on the sorted ids. Each range is read up to ``row_capacity`` slots, the in-radius
candidates are packed into ``max_neighbours`` slots per particle; everything that does not fit is counted
in ``overflow``, never silently dropped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# (dy, dz) offsets of the 9 rows of the 27-cell stencil.
_ROW_DY = np.array([-1, -1, -1, 0, 0, 0, 1, 1, 1], np.int32)
_ROW_DZ = np.array([-1, 0, 1, -1, 0, 1, -1, 0, 1], np.int32)


def grid_shape(domain_lo, domain_hi, h: float) -> tuple[int, int, int]:
  """Number of cells per axis for a domain ``[lo, hi]`` (metres) and cell side ``h``."""
  n = np.ceil((np.asarray(domain_hi, np.float64) - np.asarray(domain_lo, np.float64)) / h)
  n = tuple(int(max(v, 1)) for v in n)
  if n[0] * n[1] * n[2] >= 2**31 - 2:
    raise ValueError(f"neighbour grid of {n} cells overflows int32 cell ids; shrink the domain")
  return n


def cell_ids(pos: jax.Array, valid: jax.Array, *, h: float, domain_lo, shape):
  """The cell of every particle, (P, 3) int32 (clamped to the grid), and its x-fastest id, (P,) int32;
  invalid particles get the id gx * gy * gz, above every cell's (arguments as ``find_neighbours``)."""
  gx, gy, gz = shape
  lo = jnp.asarray(domain_lo, pos.dtype)
  cell = jnp.floor((pos - lo) / h).astype(jnp.int32)
  cell = jnp.clip(cell, 0, jnp.array([gx - 1, gy - 1, gz - 1], jnp.int32))
  big = jnp.int32(gx * gy * gz)  # sentinel id of invalid particles: never queried
  return cell, jnp.where(valid, cell[:, 0] + gx * (cell[:, 1] + gy * cell[:, 2]), big)


def find_neighbours(pos: jax.Array, valid: jax.Array, *, h: float, domain_lo, shape,
                    row_capacity: int, max_neighbours: int):
  """Neighbours within radius ``h`` of every particle.

  Args:
    pos: (P, 3) float32 particle positions, world frame, metres.
    valid: (P,) bool; invalid particles neither have nor are neighbours.
    h: kernel radius = cell side (m).
    domain_lo: (3,) lower corner of the grid domain (m); positions outside are clamped to edge cells.
    shape: (Gx, Gy, Gz) cells per axis (see ``grid_shape``).
    row_capacity: slots read from each of the 9 stencil rows (3 cells each).
    max_neighbours: K, neighbour slots per particle.

  Returns:
    nbr: (P, K) int32 neighbour indices (0 where unused), self excluded.
    mask: (P, K) bool, True for used slots.
    overflow: () int32, candidates lost (row overflow + in-radius candidates beyond K).
  """
  num = pos.shape[0]
  gx, gy, gz = shape
  cell, cid = cell_ids(pos, valid, h=h, domain_lo=domain_lo, shape=shape)
  cx, cy, cz = cell[:, 0], cell[:, 1], cell[:, 2]
  order = jnp.argsort(cid).astype(jnp.int32)
  sorted_id = cid[order]

  y = cy[:, None] + _ROW_DY[None]  # (P, 9)
  z = cz[:, None] + _ROW_DZ[None]
  row_ok = (y >= 0) & (y < gy) & (z >= 0) & (z < gz) & valid[:, None]
  base = gx * (y + gy * z)
  first = base + jnp.maximum(cx - 1, 0)[:, None]
  last = base + jnp.minimum(cx + 1, gx - 1)[:, None]
  start = jnp.searchsorted(sorted_id, first.reshape(-1), side="left").reshape(num, 9)
  end = jnp.searchsorted(sorted_id, last.reshape(-1), side="right").reshape(num, 9)
  count = jnp.where(row_ok, end - start, 0)
  row_lost = jnp.sum(jnp.maximum(count - row_capacity, 0))

  slots = jnp.arange(row_capacity, dtype=jnp.int32)
  cand_ok = slots[None, None, :] < count[:, :, None]  # (P, 9, R)
  j_sorted = jnp.clip(start[:, :, None] + slots[None, None, :], 0, num - 1)
  cand = order[j_sorted].reshape(num, -1)  # (P, 9R)
  cand_ok = cand_ok.reshape(num, -1)
  px, py, pz = pos[:, 0], pos[:, 1], pos[:, 2]
  d2 = ((px[:, None] - px[cand]) ** 2 + (py[:, None] - py[cand]) ** 2
        + (pz[:, None] - pz[cand]) ** 2)
  inside = cand_ok & (d2 < h * h) & (cand != jnp.arange(num, dtype=jnp.int32)[:, None])

  # Pack the in-radius candidates into K slots: prefix sum gives each its slot, scatter drops the rest.
  slot = jnp.cumsum(inside, axis=1, dtype=jnp.int32) - 1
  slot = jnp.where(inside, slot, max_neighbours)
  rows = jnp.broadcast_to(jnp.arange(num, dtype=jnp.int32)[:, None], slot.shape)
  nbr = jnp.full((num, max_neighbours), -1, jnp.int32).at[rows, slot].set(cand, mode="drop")
  n_in = jnp.sum(inside, axis=1, dtype=jnp.int32)
  packed_lost = jnp.sum(jnp.maximum(n_in - max_neighbours, 0))
  mask = nbr >= 0
  return jnp.maximum(nbr, 0), mask, (row_lost + packed_lost).astype(jnp.int32)
