"""Pallas Triton kernel for one wall pass (``walls.collide``), opt-in through ``PBFParams.pallas_walls``.

XLA runs the pass as one fused elementwise loop, but on an H100 at 1024 envs x 864 particles it took
~0.40 ms (5 passes: half of the Pallas substep) where its bytes and FLOPs ask for ~0.03 ms. Here one
kernel does the whole pass: each program takes ``block`` particles, gathers their start and predicted
positions x, p (P, 3) from the flat (3P,) arrays (stride-3 loads of the x, y, z components: no column
split, no padding, no stack afterwards; lanes past P are masked), runs the W walls one after the other
in registers and stores the projected p once. The walls' poses come as one flat table (``wall_table``),
read by scalar loads.

The per-wall rule is ``walls._collide_one``'s, through the same helpers (``walls._to_local``,
``walls._project``, ``walls._to_world``) fed scalars instead of (3,)/(3, 3) slices, so the float32
expressions are the same operation for operation. In the Pallas interpreter the result equals
``walls.collide``'s but for ~1% of coordinates 1 ulp apart: XLA's CPU backend contracts a * b + c into
FMAs within a fusion, and the interpreter's fusions are not collide's (tests/test_pallas_walls.py).
Triton may likewise contract, or round a division, differently from XLA on a GPU;
benchmarks/check_pbf_kernels_gpu.py --pallas_walls measures it.

Works on one environment; under ``jax.vmap`` the pallas_call batching rule adds a grid axis.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from dense6d_jax import _pallas_compat
from dense6d_jax._pallas_compat import pl, pltriton as plt
from dense6d_jax.sim import _pallas, walls as walls_lib

# One row of the wall table, in order: c0 (3), r0 (9, row-major: r[j, k] at 3 j + k), c1 (3), r1 (9),
# e = half_size1 + margin (3), valid (1: 1.0 or 0.0).
_FIELDS = 28
BLOCK = 128  # particles per program (default; a power of two)
WARPS = 4    # Triton num_warps (default)


def wall_table(walls0: walls_lib.Walls, walls1: walls_lib.Walls, margin: float, dtype) -> jax.Array:
  """(W * 28,) ``dtype``: every wall's start pose, end pose, inflated half extents (m) and valid flag,
  world frame, rows of ``_FIELDS`` values (see there)."""
  num = walls1.center.shape[0]
  e = walls1.half_size + margin  # the same float32 sum as walls._collide_one's
  cols = [walls0.center, walls0.rot.reshape(num, 9), walls1.center, walls1.rot.reshape(num, 9), e,
          walls1.valid.astype(dtype)[:, None]]
  return jnp.concatenate([c.astype(dtype) for c in cols], axis=1).reshape(-1)


def _kernel(x_ref, p_ref, active_ref, offset_ref, table_ref, out_ref, *, num: int, num_walls: int,
            block: int, unroll: bool):
  """One block of particles against every wall.

  x_ref, p_ref: (3P,) start / predicted positions, world frame (m), particle-major (x, y, z of particle
  i at 3i, 3i + 1, 3i + 2); active_ref: (P,) bool; offset_ref: (P,) each particle's addition to the
  collision radius (zeros for none); table_ref: (W * 28,) ``wall_table``; out_ref: (3P,) projected p,
  same layout. ``num`` = P; ``unroll``: the walls unrolled (static indices into the
  table) or a ``fori_loop`` (dynamic scalar loads; shorter compiles, same result).
  """
  i = pl.program_id(0) * block + lax.broadcasted_iota(jnp.int32, (block,), 0)
  ok = i < num
  xs = [plt.load(x_ref.at[3 * i + k], mask=ok, other=0.0) for k in range(3)]
  ps = tuple(plt.load(p_ref.at[3 * i + k], mask=ok, other=0.0) for k in range(3))
  active = plt.load(active_ref.at[i], mask=ok, other=False)
  offset = plt.load(offset_ref.at[i], mask=ok, other=0.0)

  def one_wall(w, ps):
    row = [table_ref[w * _FIELDS + f] for f in range(_FIELDS)]
    c0, c1 = row[0:3], row[12:15]
    e = [ek + offset for ek in row[24:27]]  # (half size + margin) + offset_i, as walls._collide_one
    r0 = {(j, k): row[3 + 3 * j + k] for j in range(3) for k in range(3)}
    r1 = {(j, k): row[15 + 3 * j + k] for j in range(3) for k in range(3)}
    x_loc = walls_lib._to_local(xs, c0, r0)
    p_loc = walls_lib._to_local(ps, c1, r1)
    q_loc = walls_lib._project(x_loc, p_loc, e)
    q = walls_lib._to_world(q_loc, c1, r1)
    # written back only where the wall moved the particle (walls._collide_one says why)
    moved = ((q_loc[0] != p_loc[0]) | (q_loc[1] != p_loc[1]) | (q_loc[2] != p_loc[2])) & active
    moved = moved & (row[27] != 0.0)
    return tuple(jnp.where(moved, q[k], ps[k]) for k in range(3))

  if unroll:
    for w in range(num_walls):
      ps = one_wall(w, ps)
  else:
    ps = lax.fori_loop(0, num_walls, one_wall, ps)
  for k in range(3):
    plt.store(out_ref.at[3 * i + k], ps[k], mask=ok)


def collide_pallas(x: jax.Array, p: jax.Array, walls0: walls_lib.Walls, walls1: walls_lib.Walls,
                   margin: float, active: jax.Array, unroll: bool = True, offset: jax.Array | None = None, *,
                   block: int = BLOCK, warps: int = WARPS, interpret: bool = False) -> jax.Array:
  """``walls.collide`` (same arguments and (P, 3) result) as one Pallas kernel.

  Args:
    x: (P, 3) positions at the start of the substep (world, m).
    p: (P, 3) predicted positions (world, m).
    walls0, walls1: wall poses at the start / end of the substep (W walls each).
    margin: particle collision radius (m).
    active: (P,) bool; inactive particles are returned unchanged.
    unroll: the loop over the W walls unrolled in the kernel (True) or a ``fori_loop`` in it (False:
      shorter compiles, notably the interpreter's; bit-identical results).
    offset: optional (P,) per-particle addition to the collision radius (m), as walls.collide's.
    block: particles per program (a power of two); warps: Triton num_warps.
    interpret: run the Pallas interpreter (CPU) instead of Triton.
  """
  _pallas._require_pallas()
  if not (block >= 1 and block & (block - 1) == 0):
    raise ValueError(f"collide_pallas: block must be a power of two, got {block!r}")
  num = p.shape[0]
  table = wall_table(walls0, walls1, margin, p.dtype)
  kern = functools.partial(_kernel, num=num, num_walls=walls1.center.shape[0], block=block,
                           unroll=unroll)
  whole = lambda n: pl.BlockSpec((n,), lambda g: (0,))
  params = _pallas_compat.compiler_params(warps, 1, interpret)
  out = pl.pallas_call(
      kern, grid=(-(-num // block),), name="pbf_walls", interpret=interpret,
      in_specs=[whole(3 * num), whole(3 * num), whole(num), whole(num), whole(table.shape[0])],
      out_specs=whole(3 * num), out_shape=jax.ShapeDtypeStruct((3 * num,), p.dtype), **params)(
          x.astype(p.dtype).reshape(-1), p.reshape(-1), active,
          jnp.zeros(num, p.dtype) if offset is None else offset.astype(p.dtype), table)
  return out.reshape(num, 3)
