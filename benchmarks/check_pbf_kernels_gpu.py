r"""One GPU call for the PBF Pallas kernels (dense6d_jax.sim._pallas): agreement with XLA and timings.

  python -m benchmarks.check_pbf_kernels_gpu                          # B = 256, 1024 at P = 864 (~3 min)
  python -m benchmarks.check_pbf_kernels_gpu --blocks=32,16,64 --pair_chunks=0,16 \
      --search_blocks=16,8,32 --chunks=32,16 --warps=4,2,8             # + a kernel-only sweep at B = 1024
  python -m benchmarks.check_pbf_kernels_gpu --impl=interpret --batches=2 --dims=3      # CPU smoke
  python -m benchmarks.check_pbf_kernels_gpu --batches=1024 --pallas_walls --wall_blocks=128,64,256 \
      --wall_warps=4,2,8                                               # + the Pallas wall pass

Per batch size B (envs made as benchmarks/bench_sim.py makes them: ``envs.make("pour_water",
water_dim_range=(d, d), num_particles=4 d^3, settle_steps=...)``, reset by ``jax.jit(jax.vmap(
env.reset_from_params))`` on configs that fill every particle slot, with the XLA path), for
kernels="xla" and for kernels=--impl with the first value of each of --blocks, --pair_chunks,
--search_blocks, --chunks, --warps (the KernelConfig), side by side:

  substep   jit(vmap(sim.substep)) on the settled states (walls at rest);
  search    the neighbour search alone, as the substep runs it (XLA: sim.find_neighbours; kernels:
            _pallas.neighbour_lists);
  density   one density iteration's pair work alone, given the neighbour lists: lambda + delta p
            (XLA: pbf._xla_correction; kernels: density_lambda + position_delta); no wall pass.

Each is compiled ahead of time (compile seconds: the substep's, reported apart), called once, then timed:
the substep as the best of --repeats calls, each ending in block_until_ready; the parts as the best of
--repeats runs of 10 back-to-back calls ending in block_until_ready, per call (dispatch hidden).
"env-steps/s (substep bound)" = B / (substeps x substep time): the rate if an env step cost only its
substeps. Agreement: max |pos_kernels - pos_xla| after one substep, and the share of particles whose
neighbour lists (nbr + mask) differ from XLA's (on a GPU, float contraction may flip a pair at distance
~h, whose weights are ~0).

--pallas_walls: the kernels' substep also runs its 5 wall passes as the Pallas kernel
(PBFParams.pallas_walls, sim/_pallas_walls.py, at collide_pallas' default block and warps), and per B one
wall pass alone is timed (best of --repeats runs of 10 calls,
per call) on the predicted positions x + dt (v + g dt) of the settled states: XLA (sim.collide) vs
collide_pallas at every --wall_blocks x --wall_warps, with max |dp| against XLA's.

If any of those flags has several values: a sweep at the largest B of the search alone over
search_blocks x chunks x warps, and of the density pass alone over blocks x pair_chunks x warps (no
substep compiles),
fastest first. Exit status 1 if a measurement failed, max |dpos| > --tol or more than --max_list_diff of
the lists differ.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
import time
import traceback

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs, sim
from dense6d_jax.sim import _pallas, _pallas_walls, pbf
from benchmarks.bench_sim import full_params, device_name
from experiments import cli

_IMPL = flags.DEFINE_enum("impl", "pallas", ["pallas", "interpret"], "kernels under test")
_BATCHES = flags.DEFINE_list("batches", ["256", "1024"], "batch sizes B")
_DIMS = flags.DEFINE_integer("dims", 6, "water block d (P = 4 d^3 particles)")
_SETTLE = flags.DEFINE_integer("settle_steps", 40, "settle steps of the reset")
_REPEATS = flags.DEFINE_integer("repeats", 10, "timed calls per measurement (the best is reported)")
_BLOCKS = flags.DEFINE_list("blocks", ["32"], "KernelConfig.block values (pair-kernel particles/program)")
_SEARCH_BLOCKS = flags.DEFINE_list("search_blocks", ["16"], "KernelConfig.search_block values")
_CHUNKS = flags.DEFINE_list("chunks", ["32"], "KernelConfig.chunk values (search candidates per step)")
_PAIR_CHUNKS = flags.DEFINE_list("pair_chunks", ["0"], "KernelConfig.pair_chunk values (0: None, whole tile)")
_WARPS = flags.DEFINE_list("warps", ["4"], "KernelConfig.warps values (Triton num_warps)")
_TOL = flags.DEFINE_float("tol", 1e-5, "max |dpos| (m) after one substep, kernels vs XLA")
_MAX_LIST_DIFF = flags.DEFINE_float("max_list_diff", 1e-3, "max share of particles whose lists differ")
_PALLAS_WALLS = flags.DEFINE_bool("pallas_walls", False, "substep with PBFParams.pallas_walls, and time one "
                                  "wall pass alone, XLA vs the Pallas kernel")
_WALL_BLOCKS = flags.DEFINE_list("wall_blocks", ["128"], "--pallas_walls: collide_pallas blocks timed")
_WALL_WARPS = flags.DEFINE_list("wall_warps", ["4"], "--pallas_walls: collide_pallas Triton warps timed")
_SEED = flags.DEFINE_integer("seed", 0, "config sampling seed")
_PART_CALLS = 10  # back-to-back calls per timing of the search / density pass alone


def _timed(fn, *args, repeats: int, calls: int = 1):
  """(compile s, best s per call, output) of jit(fn)(*args): AOT compile, one warm-up call, then the
  best of ``repeats`` timings of ``calls`` back-to-back calls ending in block_until_ready (calls > 1
  hides the per-call dispatch, ~0.1 ms, from sub-millisecond parts)."""
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  out = jax.block_until_ready(compiled(*args))
  best = math.inf
  for _ in range(max(repeats, 1)):
    t0 = time.perf_counter()
    for _ in range(calls):
      out = compiled(*args)
    jax.block_until_ready(out)
    best = min(best, (time.perf_counter() - t0) / calls)
  return compile_s, best, out


def _guard(what, f, *args, **kwargs):
  try:
    return f(*args, **kwargs)
  except Exception as e:  # noqa: BLE001 -- report and carry on (GPU time is paid per minute)
    msg = "".join(traceback.format_exception_only(type(e), e)).strip()
    print(f"  !! {what} failed: {msg[:1500]}", flush=True)
    return None


def _parts(params: sim.PBFParams, dt: float):
  """The functions (each vmapped over envs) for ``params``: substep, search (as the substep runs it:
  its output feeds density), density pass, and the lists in find_neighbours' form (nbr (B, P, K), mask,
  overflow (B,)), for the comparison."""
  kw = dict(h=params.h, domain_lo=params.domain_lo, shape=params.grid, row_capacity=params.row_capacity,
            max_neighbours=params.max_neighbours)
  co = pbf.coefficients(params)
  interpret = params.kernels == "interpret"
  cfg = params.kernel_config

  def substep(f, w):
    return sim.substep(f, w, w, dt, params)

  if params.kernels == "xla":
    def search(f):
      return sim.find_neighbours(f.pos, f.valid, **kw)

    def density(f, lists):
      nbr, mask, _ = lists
      return pbf._xla_correction(f.pos, lambda a: a[nbr], mask, f.valid, co)[1]

    comparable = search
  else:
    def search(f):
      return _pallas.neighbour_lists(f.pos, f.valid, config=cfg, interpret=interpret, **kw)

    def density(f, lists):
      pp = lists.nbr.shape[0]
      cols = _pallas.columns(f.pos, pp)
      valid = jnp.pad(f.valid, (0, pp - f.valid.shape[0]))
      lam = _pallas.density_lambda(*cols, valid, lists, co, cfg, interpret)
      return _pallas.position_delta(*cols, lam, lists, co, cfg, interpret)

    def comparable(f):
      return _pallas.find_neighbours(f.pos, f.valid, config=cfg, interpret=interpret, **kw)

  return tuple(jax.vmap(fn) for fn in (substep, search, density, comparable))


def measure(params, fluid, walls, dt, repeats):
  """One PBF setting on a batch: (dict of compile s and ms per call, positions after one substep,
  neighbour lists in find_neighbours' form)."""
  substep, search, density, comparable = _parts(params, dt)
  row = {}
  row["compile_s"], sub_s, out = _timed(substep, fluid, walls, repeats=repeats)
  row["substep_ms"] = 1e3 * sub_s
  _, search_s, lists = _timed(search, fluid, repeats=repeats, calls=_PART_CALLS)
  row["search_ms"] = 1e3 * search_s
  _, dens_s, _ = _timed(density, fluid, lists, repeats=repeats, calls=_PART_CALLS)
  row["density_ms"] = 1e3 * dens_s
  return row, jax.device_get(out.pos), jax.device_get(jax.jit(comparable)(fluid))


def wall_pass(params, fluid, walls, dt, repeats):
  """One wall pass alone on B envs (walls at rest; the pass costs the same whatever it hits): XLA
  (sim.collide with params.unroll_walls) vs collide_pallas at every --wall_blocks x --wall_warps.
  Prints a table; returns (max |dp| (m) of the kernels against XLA, whether all ran)."""
  interpret = params.kernels == "interpret"
  p = fluid.pos + dt * (fluid.vel + jnp.asarray([0.0, 0.0, params.gravity]) * dt)
  args = (fluid.pos, p, walls, fluid.valid)
  off = sim.pbf.wall_inset(p.shape[-2], p.dtype)  # the slots' wall insets, as the substep passes them
  xla = jax.vmap(lambda x, q, w, a: sim.collide(x, q, w, w, params.margin, a, params.unroll_walls, off))
  _, xla_s, want = _timed(xla, *args, repeats=repeats, calls=_PART_CALLS)
  rows, worst, ok = [("xla", xla_s, 0.0)], 0.0, True
  for block, warps in itertools.product(map(int, _WALL_BLOCKS.value), map(int, _WALL_WARPS.value)):
    fn = jax.vmap(lambda x, q, w, a, block=block, warps=warps: _pallas_walls.collide_pallas(
        x, q, w, w, params.margin, a, params.unroll_walls, off, block=block, warps=warps, interpret=interpret))
    got = _guard(f"wall pass block={block} warps={warps}", _timed, fn, *args, repeats=repeats,
                 calls=_PART_CALLS)
    ok &= got is not None
    if got is not None:
      dp = float(jnp.max(jnp.abs(got[2] - want)))
      worst = max(worst, dp)
      rows.append((f"pallas block={block} warps={warps}", got[1], dp))
  print(f"\none wall pass alone, B = {fluid.pos.shape[0]}, W = {walls.center.shape[1]}, unroll_walls = "
        f"{params.unroll_walls}:\n\n| impl | ms | max abs dp vs xla (m) |\n|---|---|---|")
  for label, secs, dp in rows:
    print(f"| {label} | {1e3 * secs:.4f} | {dp:.2e} |")
  return worst, ok


def _list_diff(a, b) -> float:
  """Share of particles whose (nbr, mask) lists differ between two find_neighbours results."""
  (na, ma, _), (nb, mb, _) = a, b
  differ = np.any(np.where(ma, na, -1) != np.where(mb, nb, -1), axis=-1) | np.any(ma != mb, axis=-1)
  return float(np.mean(differ))


def _config_name(cfg: _pallas.KernelConfig) -> str:
  return (f"block={cfg.block} pair_chunk={cfg.pair_chunk} search_block={cfg.search_block} "
          f"chunk={cfg.chunk} warps={cfg.warps}")


def _pair_chunk(text: str) -> int | None:
  return int(text) or None


def sweep(xla_params, fluid, dt, repeats):
  """Kernel-only timings (no substep compile) of every --search_blocks x --chunks x --warps (search)
  and --blocks x --pair_chunks x --warps (density pass); prints two tables, fastest first. Returns False
  if any failed."""
  ok = True
  for what, grid in (("search", itertools.product(_SEARCH_BLOCKS.value, _CHUNKS.value, _WARPS.value)),
                     ("density pass", itertools.product(_BLOCKS.value, _PAIR_CHUNKS.value, _WARPS.value))):
    timed = []
    for combo in grid:
      if what == "search":
        cfg = _pallas.KernelConfig(search_block=int(combo[0]), chunk=int(combo[1]), warps=int(combo[2]))
        label = f"search_block={cfg.search_block} chunk={cfg.chunk} warps={cfg.warps}"
      else:
        cfg = _pallas.KernelConfig(block=int(combo[0]), pair_chunk=_pair_chunk(combo[1]), warps=int(combo[2]))
        label = f"block={cfg.block} pair_chunk={cfg.pair_chunk} warps={cfg.warps}"
      params = dataclasses.replace(xla_params, kernels=_IMPL.value, kernel_config=cfg)
      _, search, density, _ = _parts(params, dt)

      def run(search=search, density=density):
        if what == "search":
          return _timed(search, fluid, repeats=repeats, calls=_PART_CALLS)[1]
        return _timed(density, fluid, jax.jit(search)(fluid), repeats=repeats, calls=_PART_CALLS)[1]

      secs = _guard(f"sweep {what} {label}", run)
      ok &= secs is not None
      if secs is not None:
        timed.append((secs, label))
    print(f"\nsweep, {what} alone, B = {fluid.pos.shape[0]}:\n\n| config | ms |\n|---|---|")
    for secs, label in sorted(timed):
      print(f"| {label} | {1e3 * secs:.3f} |")
  return ok


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  d = _DIMS.value
  p_cap = 4 * d ** 3
  batches = [int(b) for b in _BATCHES.value]
  cfg = _pallas.KernelConfig(block=int(_BLOCKS.value[0]), pair_chunk=_pair_chunk(_PAIR_CHUNKS.value[0]),
                             search_block=int(_SEARCH_BLOCKS.value[0]), chunk=int(_CHUNKS.value[0]),
                             warps=int(_WARPS.value[0]))
  print(f"device: {device_name()} ({jax.default_backend()}), jax {jax.__version__}; P = {p_cap}, "
        f"kernels under test: {_IMPL.value} ({_config_name(cfg)}), pallas_walls={_PALLAS_WALLS.value}",
        flush=True)
  env = envs.make("pour_water", water_dim_range=(d, d), num_particles=p_cap, settle_steps=_SETTLE.value)
  c = env.config
  dt = c.dt / c.substeps
  t0 = time.perf_counter()
  states = jax.block_until_ready(jax.jit(jax.vmap(env.reset_from_params))(
      full_params(env, max(batches), _SEED.value)))
  print(f"reset of {max(batches)} envs ({c.settle_steps} settle steps, XLA) incl. compile: "
        f"{time.perf_counter() - t0:.1f} s", flush=True)
  xla_params = dataclasses.replace(c.pbf_params(), kernels="xla")  # the env default "auto" is Pallas on a GPU
  kernel_params = dataclasses.replace(xla_params, kernels=_IMPL.value, kernel_config=cfg,
                                      pallas_walls=_PALLAS_WALLS.value)
  failed = False
  rows = []
  for batch in batches:
    fluid, walls = jax.tree.map(lambda a: a[:batch], (states.fluid, states.walls))
    if _PALLAS_WALLS.value:
      walls_dp, walls_ok = _guard(f"B={batch} wall pass", wall_pass, kernel_params, fluid, walls, dt,
                                  _REPEATS.value) or (math.inf, False)
      failed |= not walls_ok or walls_dp > _TOL.value
    got = {}
    for impl, params in (("xla", xla_params), (_IMPL.value, kernel_params)):
      got[impl] = _guard(f"B={batch} {impl}", measure, params, fluid, walls, dt, _REPEATS.value)
      if got[impl] is not None:
        print(f"[B={batch} {impl}] {got[impl][0]}", flush=True)
    if got["xla"] is None or got[_IMPL.value] is None:
      failed = True
      continue
    (row_x, pos_x, lists_x), (row_k, pos_k, lists_k) = got["xla"], got[_IMPL.value]
    dpos = float(np.max(np.abs(pos_k - pos_x)))
    diff = _list_diff(lists_k, lists_x)
    bad = dpos > _TOL.value or diff > _MAX_LIST_DIFF.value
    failed |= bad
    print(f"[B={batch}] max |dpos| {dpos:.3g} m, lists differing {100 * diff:.3f}%"
          + ("  <-- DISAGREES" if bad else ""), flush=True)
    rows.append(dict(row_x, batch=batch, impl="xla", config="-", dpos=0.0, list_diff=0.0,
                     overflow=int(np.sum(lists_x[2])), ref_ms=row_x["substep_ms"]))
    rows.append(dict(row_k, batch=batch, impl=_IMPL.value, config=_config_name(cfg), dpos=dpos,
                     list_diff=diff, overflow=int(np.sum(lists_k[2])), ref_ms=row_x["substep_ms"]))

  print(f"\ndevice: {device_name()}; jax {jax.__version__}; P = {p_cap}, {c.substeps} substeps x "
        f"{c.pbf.iterations} iterations, K = {c.pbf.max_neighbours}, row capacity {c.pbf.row_capacity}; best of "
        f"{_REPEATS.value} calls\n")
  print("| B | kernels | config | compile s | substep ms | search ms | density pass ms | "
        "env-steps/s (substep bound) | speed-up | max abs dpos (m) | lists differing | overflow |")
  print("|---|---|---|---|---|---|---|---|---|---|---|---|")
  for r in rows:
    rate = r["batch"] / (c.substeps * r["substep_ms"] * 1e-3)
    print(f"| {r['batch']} | {r['impl']} | {r['config']} | {r['compile_s']:.1f} | {r['substep_ms']:.3f} | "
          f"{r['search_ms']:.3f} | {r['density_ms']:.3f} | {rate:,.0f} | "
          f"{r['ref_ms'] / r['substep_ms']:.2f}x | {r['dpos']:.2e} | {100 * r['list_diff']:.3f}% | "
          f"{r['overflow']} |")
  if any(len(v.value) > 1 for v in (_BLOCKS, _PAIR_CHUNKS, _SEARCH_BLOCKS, _CHUNKS, _WARPS)):
    fluid = jax.tree.map(lambda a: a[:max(batches)], states.fluid)
    failed |= not sweep(xla_params, fluid, dt, _REPEATS.value)
  print(f"\n{'FAILED' if failed else 'ok'}: tolerance max |dpos| <= {_TOL.value:g} m, lists differing <= "
        f"{100 * _MAX_LIST_DIFF.value:g}%", flush=True)
  sys.exit(1 if failed else 0)


if __name__ == "__main__":
  cli.app_run(main)
