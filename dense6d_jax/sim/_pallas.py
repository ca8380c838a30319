"""Pallas Triton kernels for the neighbour-indexed parts of the PBF substep (grid search only).

``pbf.substep`` runs these when ``PBFParams.kernels`` is "pallas" (Triton, GPU) or "interpret" (the same
kernels run by the Pallas interpreter: CPU tests); the wall projection, the clip and everything else stay
XLA. All functions work on one environment; under ``jax.vmap`` the pallas_call batching rule adds a grid
axis (one program per environment and particle block).

  neighbour_lists  XLA computes the cells and sorts the particles by cell id (``_grid.cell_ids`` +
                   argsort). One kernel over blocks of particles does the rest: the 9 stencil rows'
                   ranges in the sorted list (branchless binary search on the sorted ids, all rows at
                   once in a (block, 16) tile), then each particle's candidates (the first
                   ``row_capacity`` entries of each row, the rows concatenated in order) ``chunk`` at a
                   time: gather their positions, test d^2 < h^2 and not self, append the hits to the
                   particle's K slots (prefix sum over the chunk + masked scatter store). The lists,
                   their order and the overflow count equal ``_grid.find_neighbours``'s bit for bit,
                   without its (P, 9R) candidate arrays or its searchsorted loops.
  density_lambda   rho_i, the constraint-gradient terms and lambda_i of the density constraint.
  position_delta   delta p_i = sum_j (lambda_i + lambda_j + s_corr) grad W_ij.
  xsph_delta       sum_j W_ij (v_j - v_i) (XSPH viscosity).

Each pair kernel loads its block's (block, Kp) tile of neighbour indices (or (block, pair_chunk) column
tiles in a loop, ``KernelConfig.pair_chunk``) and gathers the partners' values from the environment's
whole (Pp,) arrays (a vector-indexed ``triton.load``: pointer arithmetic + a masked load), so no (P, K)
pair array reaches memory. The formulas are ``pbf.substep``'s (``_pair_terms``, ``_xla_correction``,
``_xla_viscosity``) term by term; only the order of the sums over neighbours differs.

Layout: particle arrays are padded from P to Pp, a whole number of blocks of both kernel kinds (padding
particles are invalid and have no neighbours), and split into x, y, z columns; neighbour lists have Kp
= the power of two above K columns (Triton tiles are powers of two). Column Kp - 1 is never a real
slot: the interpreter writes a masked store's masked-off lanes back (with their old values), so those
lanes are pointed at it instead of at a slot another lane fills.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from dense6d_jax.sim import _grid

from dense6d_jax import _pallas_compat
from dense6d_jax._pallas_compat import pl, pltriton as plt


@dataclasses.dataclass(frozen=True)
class KernelConfig:
  """Launch parameters of the kernels (static; all powers of two).

  block: particles per program of the pair kernels (density, correction, XSPH); tile block x Kp.
  search_block: particles per program of the neighbour search; its tiles are search_block x 16 (rows)
    and search_block x chunk (candidates).
  chunk: candidates per step of the neighbour search.
  pair_chunk: neighbour slots per step of the pair kernels (a loop up to the block's longest list);
    None: all Kp slots in one tile.
  warps: Triton num_warps of every kernel.

  Registers per thread (Triton 3.9 + ptxas for sm_90a, compiled on the CPU from this lowering) grow with
  the tile elements per thread: the defaults take 72 (search) and 80-103 (pair kernels), no spills;
  pair_chunk=16 takes 48 at block 32, 72-90 at block 64; block 64 without pair_chunk 158-179;
  search_block 64 spills.
  """
  block: int = 32
  search_block: int = 16
  chunk: int = 32
  pair_chunk: int | None = 16     # H100, B = 1024: density pass 0.23 ms vs 0.43 with None (BUILD_NOTES)
  warps: int = 4

  def __post_init__(self):
    for name in ("block", "search_block", "chunk", "pair_chunk", "warps"):
      v = getattr(self, name)
      if name == "pair_chunk" and v is None:
        continue
      if not (isinstance(v, int) and v >= 1 and v & (v - 1) == 0):
        raise ValueError(f"pallas KernelConfig.{name} must be a power of two, got {v!r}")


class Coefficients(NamedTuple):
  """The substep's kernel constants (Python floats, baked into the kernels). Lengths in metres.

  h: kernel radius. c_poly, c_spiky: poly6 / spiky-gradient normalisations divided by the rest density
  (W = c_poly (h^2 - r^2)^3, grad_i W_ij = c_spiky (h - r)^2 / r (p_i - p_j)). w_self: W(0). eps: the
  constraint's relaxation. w_dq: W at the s_corr distance; scorr_k (m^2), scorr_n: s_corr = -scorr_k
  (W / w_dq)^scorr_n. cohesion, tension_cap: weight and cap of the tensile side of the constraint.
  """
  h: float
  c_poly: float
  c_spiky: float
  w_self: float
  eps: float
  w_dq: float
  scorr_k: float
  scorr_n: int
  cohesion: float
  tension_cap: float


class Neighbours(NamedTuple):
  """Padded neighbour lists of one environment (``neighbour_lists``).

  nbr: (Pp, Kp) int32 partner indices, in ``_grid.find_neighbours`` order; slots >= ``used`` hold 0.
  used: (Pp,) int32 filled slots, min(in-radius candidates, K).
  lost: () int32 candidates lost (row overflow beyond row_capacity + in-radius hits beyond K).
  """
  nbr: jax.Array
  used: jax.Array
  lost: jax.Array


def _pow2_above(n: int) -> int:
  return 1 << n.bit_length()


def padded_size(num: int, config: KernelConfig) -> int:
  """Pp: ``num`` particles rounded up to whole blocks of both kernel kinds."""
  b = max(config.block, config.search_block)
  return -(-num // b) * b


def columns(a: jax.Array, pp: int) -> tuple[jax.Array, ...]:
  """(P, C) -> C arrays (Pp,), zero-padded."""
  return tuple(jnp.pad(a[:, k], (0, pp - a.shape[0])) for k in range(a.shape[1]))


def _call(kernel, name, args, out_shapes, block: int, warps: int, interpret: bool):
  """One pallas_call over Pp / block programs. ``args``: (array, spec) with spec "all" (the whole
  array: gathered from) or "rows" (the program's block of rows); ``out_shapes``: (shape, dtype) of the
  outputs, blocked by rows; ``block`` particles per program, Triton ``warps``."""
  pp = out_shapes[0][0][0]

  def spec(shape, how):
    nd = len(shape)
    if how == "all":
      return pl.BlockSpec(tuple(shape), lambda i: (0,) * nd)
    return pl.BlockSpec((block,) + tuple(shape[1:]), lambda i: (i,) + (0,) * (nd - 1))

  params = _pallas_compat.compiler_params(warps, 1, interpret)
  return pl.pallas_call(
      kernel, grid=(pp // block,), name=name, interpret=interpret,
      in_specs=[spec(a.shape, how) for a, how in args],
      out_specs=[spec(s, "rows") for s, _ in out_shapes],
      out_shape=[jax.ShapeDtypeStruct(s, d) for s, d in out_shapes], **params)(*(a for a, _ in args))


def available() -> bool:
  """Whether Pallas Triton imported (the kernels can be built)."""
  return pl is not None


def _require_pallas():
  if pl is None:
    raise RuntimeError("jax.experimental.pallas (Triton) is unavailable; use PBFParams(kernels='xla')")


# --------------------------------------------------------------------------------------------------
# Neighbour search
# --------------------------------------------------------------------------------------------------

def _lower_bound(sid_ref, v, pp: int):
  """Number of entries of the sorted (Pp,) ids below each of ``v`` (int32 tile): branchless binary
  search, one gather per halving step."""
  pos = jnp.zeros(v.shape, jnp.int32)
  step = 1 << (pp.bit_length() - 1)
  while step:
    probe = pos + (step - 1)
    below = (probe < pp) & (plt.load(sid_ref.at[jnp.minimum(probe, pp - 1)]) < v)
    pos = jnp.where(below, pos + step, pos)
    step //= 2
  return pos


def _search_kernel(x_ref, y_ref, z_ref, cx_ref, cy_ref, cz_ref, valid_ref, sid_ref, sx_ref, sy_ref, sz_ref,
                   order_ref, nbr_ref, used_ref, lost_ref, *, h2, shape, row_capacity, k, block, chunk):
  """One block of particles: find the 9 stencil rows, append every in-radius candidate to the K slots.

  Inputs: x/y/z (Pp,) positions; cx/cy/cz (block,) own cells, valid (block,); sid (Pp,) cell ids in
  sorted order (invalid and padding: the sentinel), sx/sy/sz (Pp,) positions in sorted order, order
  (Pp,) particle of each sorted position. Outputs: nbr (block, Kp), used (block,) = min(hits, K),
  lost (block,) candidates lost (row overflow + hits beyond K).
  """
  gx, gy, gz = shape
  pp = sid_ref.shape[0]
  kp = nbr_ref.shape[1]
  i0 = pl.program_id(0) * block
  own = pl.ds(i0, block)
  xi, yi, zi = (r[own][:, None] for r in (x_ref, y_ref, z_ref))
  me = i0 + lax.broadcasted_iota(jnp.int32, (block, 1), 0)

  # The rows (dy, dz) in lanes 0..8 of a (block, 16) tile, in _grid's order; lanes 9..15 are unused.
  lane = lax.broadcasted_iota(jnp.int32, (block, 16), 1)
  dy = (lane >= 3).astype(jnp.int32) + (lane >= 6).astype(jnp.int32) - 1
  dz = lane - 3 * dy - 4
  cx, cy, cz = (r[...][:, None] for r in (cx_ref, cy_ref, cz_ref))
  y, z = cy + dy, cz + dz
  row_ok = (lane < 9) & (y >= 0) & (y < gy) & (z >= 0) & (z < gz) & valid_ref[...][:, None]
  base = gx * (y + gy * z)
  start = _lower_bound(sid_ref, base + jnp.maximum(cx - 1, 0), pp)
  count = jnp.where(row_ok, _lower_bound(sid_ref, base + jnp.minimum(cx + 1, gx - 1) + 1, pp) - start, 0)
  take = jnp.minimum(count, row_capacity)
  row_lost = jnp.sum(count - take, axis=1)
  first = jnp.cumsum(take, axis=1) - take  # candidate number of each row's first slot
  total = jnp.sum(take, axis=1, keepdims=True)
  # Row r as one int32 key (fewer live registers than two values per row): its first candidate number
  # in the high bits, the shift from candidate number to sorted position, start - first (in
  # [-9R, Pp]), offset by 9R in the low ``bits``.
  bits = (pp + 9 * row_capacity).bit_length()
  low = (1 << bits) - 1
  key = (first << bits) + (start - first + 9 * row_capacity)
  keys = [jnp.sum(jnp.where(lane == r, key, 0), axis=1, keepdims=True) for r in range(9)]

  cand = lax.broadcasted_iota(jnp.int32, (block, chunk), 1)
  row = lax.broadcasted_iota(jnp.int32, (block, chunk), 0)

  def step(t, found):
    c = t * chunk + cand  # candidate numbers of this chunk, (block, chunk)
    c_key = (c << bits) + low  # >= key_r iff first_r <= c
    sel = keys[0]
    for r in range(1, 9):  # the last row starting at or before c holds it (empty rows are skipped)
      sel = jnp.where(c_key >= keys[r], keys[r], sel)
    ok = c < total
    pos = jnp.where(ok, c + (sel & low) - 9 * row_capacity, 0)
    j = plt.load(order_ref.at[pos], mask=ok, other=0)
    xj, yj, zj = (plt.load(r.at[pos], mask=ok, other=0.0) for r in (sx_ref, sy_ref, sz_ref))
    d2 = (xi - xj) ** 2 + (yi - yj) ** 2 + (zi - zj) ** 2
    inside = ok & (d2 < h2) & (j != me)
    slot = found + jnp.cumsum(inside.astype(jnp.int32), axis=1) - 1
    keep = inside & (slot < k)
    plt.store(nbr_ref.at[row, jnp.where(keep, slot, kp - 1)], j, mask=keep)
    return found + jnp.sum(inside.astype(jnp.int32), axis=1, keepdims=True)

  steps = lax.div(jnp.max(total) + (chunk - 1), jnp.int32(chunk))
  found = lax.fori_loop(0, steps, step, jnp.zeros((block, 1), jnp.int32))
  used = jnp.minimum(found, k)
  col = lax.broadcasted_iota(jnp.int32, (block, kp), 1)
  plt.store(nbr_ref, jnp.zeros((block, kp), jnp.int32), mask=col >= used)  # no slot a hit was stored to
  used_ref[...] = used[:, 0]
  lost_ref[...] = row_lost + (found - used)[:, 0]


def neighbour_lists(pos: jax.Array, valid: jax.Array, *, h: float, domain_lo, shape, row_capacity: int,
                    max_neighbours: int, config: KernelConfig, interpret: bool) -> Neighbours:
  """Neighbours within radius ``h`` of every particle, as padded lists (arguments as
  ``_grid.find_neighbours``; ``config``: launch parameters; ``interpret``: run the Pallas interpreter).

  XLA computes the cells and sorts the particles by cell id; the kernel does the rest (row ranges by
  binary search in the sorted ids, candidates, radius test, packing)."""
  _require_pallas()
  num = pos.shape[0]
  pp = padded_size(num, config)
  if (9 * row_capacity + config.chunk).bit_length() + (pp + 9 * row_capacity).bit_length() > 31:
    raise ValueError(f"pallas neighbour search: {num} particles x row_capacity {row_capacity} do not fit "
                     f"its int32 row keys; use kernels='xla'")
  cell, cid = _grid.cell_ids(pos, valid, h=h, domain_lo=domain_lo, shape=shape)
  order = jnp.argsort(cid).astype(jnp.int32)
  sentinel = shape[0] * shape[1] * shape[2]
  sid = jnp.pad(cid[order], (0, pp - num), constant_values=sentinel)
  x, y, z = columns(pos, pp)
  cx, cy, cz = columns(cell, pp)
  sx, sy, sz = columns(pos[order], pp)
  kern = functools.partial(_search_kernel, h2=h * h, shape=tuple(shape), row_capacity=row_capacity,
                           k=max_neighbours, block=config.search_block, chunk=config.chunk)
  nbr, used, lost = _call(
      kern, "pbf_neighbours",
      [(x, "all"), (y, "all"), (z, "all"), (cx, "rows"), (cy, "rows"), (cz, "rows"),
       (jnp.pad(valid, (0, pp - num)), "rows"), (sid, "all"), (sx, "all"), (sy, "all"), (sz, "all"),
       (jnp.pad(order, (0, pp - num)), "all")],
      [((pp, _pow2_above(max_neighbours)), jnp.int32), ((pp,), jnp.int32), ((pp,), jnp.int32)],
      config.search_block, config.warps, interpret)
  return Neighbours(nbr=nbr, used=used, lost=jnp.sum(lost))


def find_neighbours(pos: jax.Array, valid: jax.Array, *, h: float, domain_lo, shape, row_capacity: int,
                    max_neighbours: int, config: KernelConfig = KernelConfig(), interpret: bool = False):
  """``_grid.find_neighbours`` (same arguments, same (nbr (P, K), mask (P, K), overflow ()) result, bit
  for bit) through ``neighbour_lists``."""
  lists = neighbour_lists(pos, valid, h=h, domain_lo=domain_lo, shape=shape, row_capacity=row_capacity,
                          max_neighbours=max_neighbours, config=config, interpret=interpret)
  num, k = pos.shape[0], max_neighbours
  mask = jnp.arange(k, dtype=jnp.int32)[None, :] < lists.used[:num, None]
  return lists.nbr[:num, :k], mask, lists.lost


# --------------------------------------------------------------------------------------------------
# Pair passes
# --------------------------------------------------------------------------------------------------

def _slot_sums(nbr_ref, used_ref, terms, n: int, chunk: int | None):
  """Sums over each particle's used neighbour slots: ``terms(nb, m)`` maps partner indices and the
  used-slot mask, (block, c) each, to ``n`` (block, c) arrays; returns their n row sums, (block,).

  chunk None (or >= Kp): the whole (block, Kp) tile at once. Else a loop over (block, chunk) column
  tiles up to the block's longest list (fewer idle lanes, fewer registers; more steps)."""
  block, kp = nbr_ref.shape
  used = used_ref[...][:, None]
  if chunk is None or chunk >= kp:
    m = lax.broadcasted_iota(jnp.int32, (block, kp), 1) < used
    return tuple(jnp.sum(t, 1) for t in terms(plt.load(nbr_ref, mask=m, other=0), m))
  col = lax.broadcasted_iota(jnp.int32, (block, chunk), 1)

  def step(t, acc):
    m = t * chunk + col < used
    nb = plt.load(nbr_ref.at[:, pl.ds(t * chunk, chunk)], mask=m, other=0)
    return tuple(a + jnp.sum(x, 1) for a, x in zip(acc, terms(nb, m)))

  steps = lax.div(jnp.max(used) + (chunk - 1), jnp.int32(chunk))
  return lax.fori_loop(0, steps, step, (jnp.zeros((block,), jnp.float32),) * n)


def _gather(ref, nb, m):
  return plt.load(ref.at[nb], mask=m, other=0.0)


def kernel_terms(dx, dy, dz, mask, co: Coefficients):
  """r2, W and the spiky factor g (grad_i W_ij = g (p_i - p_j)) of pairs with offsets dx, dy, dz
  (p_i - p_j, m) and ``mask`` (real partners; the radius test is applied here). Elementwise jnp, so the
  XLA path (pbf._pair_terms) and the kernels (_pair_terms) share the exact formula."""
  h = co.h
  r2 = dx * dx + dy * dy + dz * dz
  near = mask & (r2 < h * h)
  r = jnp.sqrt(jnp.maximum(r2, 1e-20))
  w = jnp.where(near, co.c_poly * (h * h - r2) ** 3, 0.0)
  g = jnp.where(near, co.c_spiky * (h - r) ** 2 / r, 0.0)
  return r2, w, g


def _pair_terms(own, refs, nb, m, co: Coefficients):
  """dx, dy, dz (p_i - p_j), r2, W and g of a tile (pbf._pair_terms): own = the block's x, y, z
  (block, 1), refs = the (Pp,) position columns."""
  dx, dy, dz = (o - _gather(r, nb, m) for o, r in zip(own, refs))
  return (dx, dy, dz) + kernel_terms(dx, dy, dz, m, co)


def _own(refs, block):
  """The program's block of each (Pp,) ref, (block, 1)."""
  own = pl.ds(pl.program_id(0) * block, block)
  return tuple(r[own][:, None] for r in refs)


def _density_kernel(x_ref, y_ref, z_ref, valid_ref, nbr_ref, used_ref, lam_ref, *, co, block, chunk):
  refs = (x_ref, y_ref, z_ref)
  own = _own(refs, block)

  def terms(nb, m):
    dx, dy, dz, r2, w, g = _pair_terms(own, refs, nb, m, co)
    return w, g * dx, g * dy, g * dz, g * g * r2

  sw, gix, giy, giz, sg2r2 = _slot_sums(nbr_ref, used_ref, terms, 5, chunk)
  rho = sw + co.w_self
  c = jnp.maximum(rho - 1.0, 0.0) + co.cohesion * jnp.clip(rho - 1.0, -co.tension_cap, 0.0)
  denom = gix * gix + giy * giy + giz * giz + sg2r2 + co.eps
  lam_ref[...] = jnp.where(valid_ref[...], -c / denom, 0.0)


def _delta_kernel(x_ref, y_ref, z_ref, lam_ref, nbr_ref, used_ref, dx_ref, dy_ref, dz_ref, *, co, block,
                  chunk):
  refs = (x_ref, y_ref, z_ref)
  own = _own(refs, block)
  (lam_i,) = _own((lam_ref,), block)

  def terms(nb, m):
    dx, dy, dz, _, w, g = _pair_terms(own, refs, nb, m, co)
    scorr = -co.scorr_k * (w / co.w_dq) ** co.scorr_n
    coef = (lam_i + _gather(lam_ref, nb, m) + scorr) * g
    return coef * dx, coef * dy, coef * dz

  dx_ref[...], dy_ref[...], dz_ref[...] = _slot_sums(nbr_ref, used_ref, terms, 3, chunk)


def _xsph_kernel(x_ref, y_ref, z_ref, vx_ref, vy_ref, vz_ref, nbr_ref, used_ref, ox_ref, oy_ref, oz_ref,
                 *, co, block, chunk):
  refs, vels = (x_ref, y_ref, z_ref), (vx_ref, vy_ref, vz_ref)
  own, own_v = _own(refs, block), _own(vels, block)

  def terms(nb, m):
    w = _pair_terms(own, refs, nb, m, co)[4]
    return tuple(w * (_gather(v, nb, m) - vi) for v, vi in zip(vels, own_v))

  ox_ref[...], oy_ref[...], oz_ref[...] = _slot_sums(nbr_ref, used_ref, terms, 3, chunk)


def density_lambda(x, y, z, valid, lists: Neighbours, co: Coefficients, config: KernelConfig,
                   interpret: bool) -> jax.Array:
  """lambda_i of the density constraint, (Pp,). x, y, z: (Pp,) predicted positions (m); valid: (Pp,)
  bool (lambda is 0 for invalid particles)."""
  pp = x.shape[0]
  kern = functools.partial(_density_kernel, co=co, block=config.block, chunk=config.pair_chunk)
  (lam,) = _call(kern, "pbf_density",
                 [(x, "all"), (y, "all"), (z, "all"), (valid, "rows"), (lists.nbr, "rows"),
                  (lists.used, "rows")], [((pp,), jnp.float32)], config.block, config.warps, interpret)
  return lam


def position_delta(x, y, z, lam, lists: Neighbours, co: Coefficients, config: KernelConfig,
                   interpret: bool) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Position correction delta p (m) per axis, 3 x (Pp,), from positions and lambda (Pp,)."""
  pp = x.shape[0]
  kern = functools.partial(_delta_kernel, co=co, block=config.block, chunk=config.pair_chunk)
  return tuple(_call(kern, "pbf_delta",
                     [(x, "all"), (y, "all"), (z, "all"), (lam, "all"), (lists.nbr, "rows"),
                      (lists.used, "rows")], [((pp,), jnp.float32)] * 3, config.block, config.warps,
                     interpret))


def xsph_delta(x, y, z, vx, vy, vz, lists: Neighbours, co: Coefficients, config: KernelConfig,
               interpret: bool) -> tuple[jax.Array, jax.Array, jax.Array]:
  """sum_j W_ij (v_j - v_i) per axis, 3 x (Pp,) (m/s): positions x, y, z and velocities vx, vy, vz (Pp,)."""
  pp = x.shape[0]
  kern = functools.partial(_xsph_kernel, co=co, block=config.block, chunk=config.pair_chunk)
  return tuple(_call(kern, "pbf_xsph",
                     [(x, "all"), (y, "all"), (z, "all"), (vx, "all"), (vy, "all"), (vz, "all"),
                      (lists.nbr, "rows"), (lists.used, "rows")], [((pp,), jnp.float32)] * 3,
                     config.block, config.warps, interpret))


def passes(p: jax.Array, valid: jax.Array, params, co: Coefficients, interpret: bool = False):
  """The substep's neighbour-indexed work through the kernels: (delta, viscosity, lost).

  Neighbour lists are built once, from the predicted positions ``p`` (P, 3). ``delta(q)`` maps positions
  (P, 3) to the density-constraint correction (P, 3) (lambda pass + correction pass);
  ``viscosity(q, v)`` to the XSPH sum (P, 3); ``lost`` () int32 neighbour overflow. ``params`` is the
  substep's PBFParams (grid settings and kernel_config read from it); ``interpret``: the Pallas
  interpreter instead of Triton.
  """
  config = params.kernel_config
  num = p.shape[0]
  pp = padded_size(num, config)
  lists = neighbour_lists(p, valid, h=params.h, domain_lo=params.domain_lo, shape=params.grid,
                          row_capacity=params.row_capacity, max_neighbours=params.max_neighbours,
                          config=config, interpret=interpret)
  valid_p = jnp.pad(valid, (0, pp - num))

  def delta(q):
    x, y, z = columns(q, pp)
    lam = density_lambda(x, y, z, valid_p, lists, co, config, interpret)
    return jnp.stack(position_delta(x, y, z, lam, lists, co, config, interpret), -1)[:num]

  def viscosity(q, v):
    return jnp.stack(xsph_delta(*columns(q, pp), *columns(v, pp), lists, co, config, interpret), -1)[:num]

  return delta, viscosity, lists.lost
