r"""Simulator throughput of the pour-water env: environment simulator-steps/s and particle-substeps/s.

  python -m benchmarks.bench_sim                                  # CPU default: small, < 3 min
  python -m benchmarks.bench_sim --preset=gpu --out=results/bench_sim_gpu.md   # the issue's full sweep
  python -m benchmarks.bench_sim --batches=1,2 --dims=2 --policy_steps=1 --settle_steps=0   # smoke

What is timed: a jitted ``lax.scan`` rollout of ``--policy_steps`` policy steps (the scripted demonstrator
chooses the actions; each policy step is ``action_repeat`` simulator steps of ``substeps`` PBF substeps)
under ``jax.vmap`` over ``batch`` environments, starting from settled ``reset`` states. Compile time is
measured apart (ahead-of-time ``lower().compile()``), then one warm-up call (not in the CPU preset,
where a call takes seconds), then the best of ``--repeats`` calls, each ending in ``block_until_ready``. The baseline is the same work done by a Python
loop over single environments calling a jitted single-env policy step (demonstrator + ``env.step``); its
rate does not depend on the batch, so it is measured once per particle count on ``--loop_envs`` envs.

Particle counts: ``--dims=d`` makes configs with SoftGym's water block ``d x d x 4d`` (``water_dim_range =
(d, d)``, ``P = 4 d^3`` particle slots; d = 6 -> 864, d = 10 -> 4000, SoftGym's largest). Only sampled
configs whose block fills every slot are kept, so every environment simulates exactly P particles.

The FLOP and byte counts are an analytic model of ``dense6d_jax.sim`` (see ``cost_model``): counted per
particle-substep from the neighbour capacity K, the stencil capacity 9R, the wall count W and the
iteration count. Achieved GFLOP/s and GB/s = model x measured particle-substeps/s; compare with the
device's peak to see what bounds it. Bytes count the neighbour-indexed gathers and index reads (the
traffic that cannot stay in registers); whether they hit cache or DRAM is the device's business.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from dense6d_jax import atomic, envs, hardware, overrides, sim
from dense6d_jax.envs.pour_water import demonstrator
from dense6d_jax.sim import _pallas, _reference
from experiments.cli import app_run, command_line, compiler_options


@dataclasses.dataclass(frozen=True)
class BenchConfig:
  """One benchmark sweep. ``dims``: water block sizes d (P = 4 d^3); ``batches``: env counts."""
  batches: tuple[int, ...] = (1, 25)
  dims: tuple[int, ...] = (6, 10)
  policy_steps: int = 2             # policy steps per timed rollout
  repeats: int = 1                  # timed calls; the best is reported
  loop_envs: int = 2                # envs in the Python-loop baseline (0: skip)
  loop_max_batch: int = 25          # the ratio column is filled for batches up to this
  settle_steps: int | None = 20     # None: the env's default
  seed: int = 0
  breakdown: bool = False           # also time the parts of a substep at the largest batch
  max_env_particles: int = 0        # skip batches with batch x P above this (0: no cap)
  warmup: bool = True               # one untimed call after compiling
  env_overrides: tuple[tuple[str, object], ...] = ()
  searches: tuple[str, ...] = ("auto",)  # neighbour_search modes measured side by side ("auto": env's)
  compiler_options: tuple[tuple[str, object], ...] = ()  # XLA options of the reset, step and rollout compiles


PRESETS = {
    # 2-core CPU: ~3 minutes on an idle machine, most of it XLA compiles; the 4000-particle block at
    # batch 1 only (max_env_particles).
    "cpu": BenchConfig(batches=(1, 25), dims=(6, 10), policy_steps=1, repeats=1, loop_envs=1,
                       settle_steps=10, max_env_particles=25 * 864, warmup=False),
    # The sweep on one GPU: 1, 25, 256, 1024 envs at ~1000 and 4000 particles.
    "gpu": BenchConfig(batches=(1, 25, 256, 1024), dims=(6, 10), policy_steps=10, repeats=3,
                       loop_envs=4, loop_max_batch=1024, settle_steps=None, breakdown=True,
                       searches=("grid", "all_pairs")),
    # Tests: seconds of run time (compiles dominate).
    "smoke": BenchConfig(batches=(1, 2), dims=(2,), policy_steps=1, repeats=1, loop_envs=1,
                         settle_steps=0, warmup=False),
}


# ------------------------------------------------------------------------------------------ cost model
def cost_model(config, num_walls: int) -> dict:
  """Analytic FLOPs and bytes per particle-substep of ``dense6d_jax.sim.substep`` (float32).

  Counted from the code (``sim/pbf.py``, ``sim/_grid.py``, ``sim/walls.py``) per particle, with K =
  ``max_neighbours`` slots, 9R = 9 stencil rows x ``row_capacity`` candidates, W walls, I iterations:

  - density iteration, per neighbour slot: gathers of x, y, z (and lambda) by index; dx, dy, dz (3),
    r^2 (5), radius test (2), sqrt (2), poly6 (5), spiky gradient (5), rho sum (1), grad sums (6),
    |grad|^2 terms (3), s_corr (4), lambda_i + lambda_j + s_corr times g (3), delta-p sums (6): 45 flops;
    bytes: index 4 + mask 1 + 4 gathered floats x 4 = 21.
  - wall projection, per wall per pass (I + 1 passes): two rigid transforms into the box frame (36),
    slab test (~70), transform back (18), select (3): ~130 flops; reads only the particle itself.
  - neighbour search, per candidate: gather of the sorted index and x, y, z (16 B), d^2 + test (11),
    prefix sum and scatter (3); plus 18 binary searches of log2(P) steps (~3 flops each).
  - XSPH, per slot: pair terms (22) + 3 velocity differences, products, sums (9): 31 flops; bytes:
    index 4 + mask 1 + 6 gathered floats x 4 = 29.

  With ``neighbour_search = "all_pairs"`` every particle meets all P slots (K = P pair evaluations per
  pass, the pair mask adds 3 flops each) and there is no search; the partners' x, y, z, lambda (or
  velocity) are the same P-vectors for every particle of an env, so they stream from cache: bytes count
  one read and write of the particle's own data per pass (16 B + 12 B).

  Returns a dict of per-particle-substep counts: ``flops``, ``bytes`` and the parts, plus
  ``flops_per_iteration`` / ``bytes_per_iteration`` (one density iteration incl. its wall pass).
  """
  c = config
  walls = int(num_walls)
  iters = c.pbf.iterations
  if c.neighbour_mode() == "all_pairs":
    k = c.num_particles
    cand = 0
    pair_flops, xsph_flops, pair_bytes, xsph_bytes = 48 * k, 34 * k, 28, 40
    search_flops, search_bytes = 0.0, 0.0
  else:
    k = c.pbf.max_neighbours
    cand = 9 * c.pbf.row_capacity
    log_p = max(math.log2(max(c.num_particles, 2)), 1.0)
    pair_flops, xsph_flops, pair_bytes, xsph_bytes = 45 * k, 31 * k, 21 * k, 29 * k
    search_flops = cand * 14 + 18 * log_p * 3
    search_bytes = cand * 20           # 16 B gathered + 4 B packed write per candidate
  parts_flops = {
      "density_iterations": iters * pair_flops,
      "walls": (iters + 1) * walls * 130,
      "neighbour_search": search_flops,
      "xsph": xsph_flops,
  }
  parts_bytes = {
      "density_iterations": iters * pair_bytes,
      "walls": (iters + 1) * 24,          # read + write the particle's position per pass
      "neighbour_search": search_bytes,
      "xsph": xsph_bytes,
  }
  return {
      "flops": float(sum(parts_flops.values())),
      "bytes": float(sum(parts_bytes.values())),
      "flops_per_iteration": float(pair_flops + walls * 130),
      "bytes_per_iteration": float(pair_bytes + 24),
      "parts_flops": parts_flops,
      "parts_bytes": parts_bytes,
      "K": k, "candidates": cand, "walls": walls, "iterations": iters,
      "search": c.neighbour_mode(),
  }


# ------------------------------------------------------------------------------------------ device
def device_name() -> str:
  """GPU/TPU device kind, or the CPU model (with the core count)."""
  dev = jax.devices()[0]
  if dev.platform != "cpu":
    return f"{dev.device_kind} x{jax.device_count()}"
  return f"{hardware.cpu_model()} ({os.cpu_count()} cores)"


# ------------------------------------------------------------------------------------------ helpers
_LOG = functools.partial(print, flush=True)

def _make_env(cfg: BenchConfig, d: int, search: str = "auto"):
  over = dict(cfg.env_overrides)
  over.update(water_dim_range=(d, d), num_particles=4 * d ** 3)
  if search != "auto":
    over["neighbour_search"] = search
  if cfg.settle_steps is not None:
    over["settle_steps"] = cfg.settle_steps
  return envs.make("pour_water", **over)


def full_params(env, num: int, seed: int):
  """``num`` sampled TaskParams (leading dim ``num``) whose water block fills every particle slot."""
  p_cap = env.config.num_particles
  key = jax.random.key(seed)
  chosen, tries = [], 0
  sample = jax.jit(jax.vmap(env.sample_params))
  while sum(c.num_water.shape[0] for c in chosen) < num:
    if tries > 20:
      raise RuntimeError(f"could not sample {num} configs that fill all {p_cap} particle slots")
    key, sub = jax.random.split(key)
    params = sample(jax.random.split(sub, 4 * num))
    ok = np.flatnonzero(np.asarray(params.num_water) == p_cap)
    chosen.append(jax.tree.map(lambda a: a[ok], params))
    tries += 1
  params = jax.tree.map(lambda *a: jnp.concatenate(a)[:num], *chosen)
  return params


def _policy_step(env):
  def step(state, demo_state):
    action, demo_state = demonstrator.act(state, demo_state)
    return env.step(state, action), demo_state
  return step


def _compile(fn, args, options=()):
  """``fn`` (a jitted function) compiled ahead of time for ``args``, with XLA ``options`` ((key, value)
  pairs, e.g. the test's xla_backend_optimization_level=0 for short CPU compiles) if any."""
  return fn.lower(*args).compile(compiler_options=dict(options) or None)


def _timed(fn, *args, repeats: int):
  """(best seconds over ``repeats`` calls, last output); every call ends in block_until_ready."""
  best, out = math.inf, None
  for _ in range(max(repeats, 1)):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t0)
  return best, out


def _is_oom(err: Exception) -> bool:
  text = str(err)
  return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


# ------------------------------------------------------------------------------------------ benchmark
def bench_dims(cfg: BenchConfig, d: int, log=None, search: str = "auto"
               ) -> tuple[list[dict], list[dict], dict]:
  """All batch sizes of ``cfg`` at water block ``d`` with neighbour search ``search``: (rows, one per
  batch with ``error`` set on an OOM; breakdown rows; the cost model). ``log``: progress lines."""
  log = log or _LOG
  env = _make_env(cfg, d, search)
  c = env.config
  p_cap = c.num_particles
  mode = c.neighbour_mode()
  sim_steps = cfg.policy_steps * c.action_repeat
  batches = [b for b in cfg.batches if not cfg.max_env_particles or b * p_cap <= cfg.max_env_particles]
  batches = batches or [min(cfg.batches)]
  if len(batches) < len(cfg.batches):
    log(f"[d={d} P={p_cap} {mode}] batches {sorted(set(cfg.batches) - set(batches))} skipped "
        f"(batch x P > max_env_particles={cfg.max_env_particles})")
  b_max = max(batches)
  params = full_params(env, b_max, cfg.seed + d)

  t0 = time.perf_counter()
  reset = _compile(jax.jit(jax.vmap(env.reset_from_params)), (params,), cfg.compiler_options)
  states = jax.block_until_ready(reset(params))
  log(f"[d={d} P={p_cap} {mode}] reset of {b_max} envs ({c.settle_steps} settle steps) incl. compile: "
      f"{time.perf_counter() - t0:.1f} s")
  demo0 = jax.vmap(demonstrator.init)(states)
  model = cost_model(c, env.walls(states).center.shape[1])

  loop_rate, loop_compile = None, None
  if cfg.loop_envs > 0:
    step1 = jax.jit(_policy_step(env))
    one = jax.tree.map(lambda a: a[0], (states, demo0))
    t0 = time.perf_counter()
    step1 = _compile(step1, one, cfg.compiler_options)
    loop_compile = time.perf_counter() - t0
    n_loop = min(cfg.loop_envs, b_max)
    singles = [jax.tree.map(lambda a, b=b: a[b], (states, demo0)) for b in range(n_loop)]

    def loop():
      out = []
      for s, ps in singles:
        for _ in range(cfg.policy_steps):
          s, ps = step1(s, ps)
        out.append(s.fluid.pos)
      return out

    if cfg.warmup:
      jax.block_until_ready(loop())
    secs, _ = _timed(loop, repeats=cfg.repeats)
    loop_rate = n_loop * sim_steps / secs
    log(f"[d={d} P={p_cap} {mode}] Python loop over {n_loop} single envs: {loop_rate:,.0f} env-steps/s "
        f"(compile {loop_compile:.1f} s)")

  def rollout(state, demo_state):
    return env.rollout(state, demonstrator.act, demo_state, cfg.policy_steps)

  rows = []
  for batch in batches:
    row = dict(device=device_name(), jax=jax.__version__, batch=batch, particles=p_cap, dims=d, search=mode,
               kernels=sim.resolve_kernels(c.pbf.kernels) if mode == "grid" else "xla",
               substeps=c.substeps, iterations=c.pbf.iterations, action_repeat=c.action_repeat,
               policy_steps=cfg.policy_steps, sim_steps=sim_steps, settle_steps=c.settle_steps,
               K=model["K"], candidates=model["candidates"], walls=model["walls"],
               compiler_options=dict(cfg.compiler_options))
    try:
      s_b, ps_b = jax.tree.map(lambda a: a[:batch], (states, demo0))
      t0 = time.perf_counter()
      compiled = _compile(jax.jit(jax.vmap(rollout)), (s_b, ps_b), cfg.compiler_options)
      row["compile_s"] = time.perf_counter() - t0
      if cfg.warmup:
        jax.block_until_ready(compiled(s_b, ps_b))
      secs, (final, metrics) = _timed(compiled, s_b, ps_b, repeats=cfg.repeats)
    except Exception as err:  # noqa: BLE001 -- an OOM at the largest sizes is a result, not a crash
      if not _is_oom(err):
        raise
      row["error"] = "out of memory"
      log(f"[d={d} P={p_cap} {mode} B={batch}] out of memory")
      rows.append(row)
      continue
    env_steps = batch * sim_steps / secs
    pss = env_steps * c.substeps * p_cap
    row.update(
        run_s=secs, env_steps_per_s=env_steps, particle_substeps_per_s=pss,
        overflow=int(np.sum(np.asarray(metrics["overflow"], np.int64))),
        nan=int(np.sum(np.asarray(metrics["nan"]) > 0)),
        gflops=pss * model["flops"] / 1e9, gbytes=pss * model["bytes"] / 1e9)
    if loop_rate and batch <= cfg.loop_max_batch:
      row["loop_env_steps_per_s"] = loop_rate
      row["vs_loop"] = env_steps / loop_rate
    rows.append(row)
    log(f"[d={d} P={p_cap} {mode} B={batch}] compile {row['compile_s']:.1f} s, run {secs:.3f} s, "
        f"{env_steps:,.0f} env-steps/s, {pss:.3g} particle-substeps/s")
  parts = []
  done = [r["batch"] for r in rows if "error" not in r]
  if cfg.breakdown and done:
    b = max(done)
    try:
      parts = breakdown(env, jax.tree.map(lambda a: a[:b], states), repeats=cfg.repeats)
    except Exception as err:  # noqa: BLE001
      if not _is_oom(err):
        raise
      log(f"[d={d} P={p_cap} {mode} B={b}] breakdown: out of memory")
    for r in parts:
      log(f"[d={d} P={p_cap} {mode} B={b}] {r['part']}: {r['ms']:.3f} ms ({100 * r['share_of_substep']:.0f}%)")
  return rows, parts, model

def breakdown(env, states, repeats: int = 3, calls: int = 10) -> list[dict]:
  """Seconds per call of the parts of one PBF substep on a batch of settled states (vmap + jit each),
  and of one whole policy step per substep: the neighbour search, one wall-projection pass, the whole
  substep, and ``env.step`` / (action_repeat x substeps), which adds the MJX kinematics, the action
  rejection test and the metrics. Each timing: ``calls`` async calls in a Python loop, then one
  ``block_until_ready``; best of ``repeats``; compiled by a first call that is not timed."""
  c = env.config
  pbf = c.pbf_params()
  dt = c.dt / c.substeps
  fluid, walls = states.fluid, states.walls
  batch = fluid.pos.shape[0]

  kernels = sim.resolve_kernels(pbf.kernels)

  def neighbours(f):  # the search the substep runs: XLA's or the Pallas kernel's
    kw = dict(h=pbf.h, domain_lo=pbf.domain_lo, shape=pbf.grid, row_capacity=pbf.row_capacity,
              max_neighbours=pbf.max_neighbours)
    if kernels == "xla":
      return sim.find_neighbours(f.pos, f.valid, **kw)
    return _pallas.neighbour_lists(f.pos, f.valid, config=pbf.kernel_config, interpret=kernels == "interpret",
                                   **kw)

  def wall_pass(f, w):  # as the substep runs it, with the slots' wall insets
    return sim.collide(f.pos, f.pos + jnp.array([0.0, 0.0, -1e-3]), w, w, pbf.margin, f.valid,
                       pbf.unroll_walls, sim.pbf.wall_inset(f.pos.shape[0], f.pos.dtype))

  def ref_wall_pass(f, w):  # the wall pass as first written (fori_loop, per-wall matmuls)
    return _reference.collide(f.pos, f.pos + jnp.array([0.0, 0.0, -1e-3]), w, w, pbf.margin, f.valid,
                              sim.pbf.wall_inset(f.pos.shape[0], f.pos.dtype))

  def substep(f, w):
    return sim.substep(f, w, w, dt, pbf)

  # The substep is compiled once, ahead of time: its memory analysis shows whether P x P pair arrays were
  # materialised, and the same executable is timed.
  whole = jax.jit(jax.vmap(substep)).lower(fluid, walls).compile()
  try:
    mem = whole.memory_analysis()
    _LOG(f"[breakdown B={batch} P={c.num_particles} {pbf.neighbour_search}] substep XLA temp buffers "
         f"{mem.temp_size_in_bytes / 2**20:.1f} MiB")
  except Exception as err:  # noqa: BLE001 -- diagnostics only; not every backend reports it
    _LOG(f"[breakdown] memory_analysis unavailable: {err}")
  actions = jnp.zeros((batch, 6), jnp.float32)
  parts = [
      ("one wall pass (all walls)", jax.jit(jax.vmap(wall_pass)), (fluid, walls), 1.0),
      ("whole substep", whole, (fluid, walls), 1.0),
      ("env.step per substep", jax.jit(jax.vmap(env.step)), (states, actions),
       1.0 / (c.action_repeat * c.substeps)),
      ("(reference) one wall pass, fori_loop + matmuls, not part of the substep",
       jax.jit(jax.vmap(ref_wall_pass)), (fluid, walls), 1.0),
  ]
  if pbf.neighbour_search == "grid":
    parts.insert(0, (f"neighbour search ({kernels})", jax.jit(jax.vmap(neighbours)), (fluid,), 1.0))
  out = []
  for name, fn, args, scale in parts:
    jax.block_until_ready(fn(*args))

    def many(fn=fn, args=args):
      return [fn(*args) for _ in range(calls)]

    secs, _ = _timed(many, repeats=repeats)
    out.append(dict(part=name, batch=batch, particles=c.num_particles, search=pbf.neighbour_search,
                    ms=1e3 * secs / calls * scale))
  if pbf.neighbour_search == "all_pairs":  # no search: the all-pairs mask is fused into the pair passes
    out.insert(0, dict(part="neighbour search (none: all pairs)", batch=batch, particles=c.num_particles,
                       search=pbf.neighbour_search, ms=0.0))
  sub = next(r["ms"] for r in out if r["part"] == "whole substep")
  rest = sub - out[0]["ms"] - (c.pbf.iterations + 1) * out[1]["ms"]
  out.insert(3, dict(part=f"density iterations + XSPH (substep - search - {c.pbf.iterations + 1} wall passes)",
                     batch=batch, particles=c.num_particles, search=pbf.neighbour_search, ms=rest))
  for r in out:
    r["share_of_substep"] = r["ms"] / sub
  return out


def breakdown_markdown(rows: list[dict]) -> str:
  lines = ["| part | batch | particles | ms per call | share of a substep |", "|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r['part']} | {r['batch']} | {r['particles']} | {r['ms']:.3f} | "
                 f"{100 * r['share_of_substep']:.0f}% |")
  return "\n".join(lines) + "\n"


def run(cfg: BenchConfig, log=None) -> dict:
  """The whole sweep: ``bench_dims`` for every ``cfg.dims``. Returns {"rows": one dict per (dims,
  batch), "breakdown": part timings (if ``cfg.breakdown``), "cost_models": {dims: cost_model}}."""
  for b in cfg.batches:
    if b < 1:
      raise ValueError(f"batch sizes must be >= 1, got {cfg.batches}")
  for d in cfg.dims:
    if d < 2:
      raise ValueError(f"water block dims must be >= 2, got {cfg.dims}")
  if cfg.policy_steps < 1 or cfg.repeats < 1 or cfg.loop_envs < 0:
    raise ValueError(f"policy_steps and repeats must be >= 1 and loop_envs >= 0, got {cfg}")
  for m in cfg.searches:
    if m not in ("auto", *sim.NEIGHBOUR_SEARCHES):
      raise ValueError(f"unknown neighbour search {m!r}; valid: {('auto', *sim.NEIGHBOUR_SEARCHES)}")
  out = {"rows": [], "breakdown": [], "cost_models": {}}
  for d in cfg.dims:
    for search in cfg.searches:
      rows, parts, model = bench_dims(cfg, d, log=log, search=search)
      out["rows"] += rows
      out["breakdown"] += parts
      out["cost_models"][f"{d}/{model['search']}"] = model
  return out


# ------------------------------------------------------------------------------------------ output
_COLUMNS = [
    ("batch", "batch", "{}"), ("particles", "particles", "{}"), ("search", "search", "{}"),
    ("substeps x iters", None, None), ("compile s", "compile_s", "{:.1f}"), ("run s", "run_s", "{:.3f}"),
    ("env-steps/s", "env_steps_per_s", "{:,.0f}"),
    ("particle-substeps/s", "particle_substeps_per_s", "{:.3g}"),
    ("vs Python loop", "vs_loop", "{:.1f}x"), ("overflow", "overflow", "{}"),
    ("GFLOP/s", "gflops", "{:.1f}"), ("GB/s", "gbytes", "{:.1f}"), ("kernels", "kernels", "{}"),
]


def markdown(rows: list[dict], env_model: dict | None = None) -> str:
  """The result table (one line per row) with a header naming device, jax version and the setup."""
  if not rows:
    return "(no rows)\n"
  r0 = rows[0]
  lines = [
      f"device: {r0['device']}; jax {r0['jax']} ({jax.default_backend()}); "
      f"{r0['policy_steps']} policy steps x {r0['action_repeat']} simulator steps timed per call "
      f"(demonstrator actions, vmap + lax.scan); reset settled {r0['settle_steps']} steps; "
      f"neighbour search {r0['search']}: pair slots K={r0['K']}, stencil candidates {r0['candidates']}"
      + (f"; XLA compiler options {r0['compiler_options']}" if r0.get("compiler_options") else ""),
  ]
  if env_model:
    lines.append(
        f"cost model per particle-substep: {env_model['flops']:.0f} flop, {env_model['bytes']:.0f} B "
        f"(per density iteration incl. walls: {env_model['flops_per_iteration']:.0f} flop, "
        f"{env_model['bytes_per_iteration']:.0f} B); parts (flop): "
        + ", ".join(f"{k} {v:.0f}" for k, v in env_model["parts_flops"].items()))
  lines += ["", "| " + " | ".join(name for name, _, _ in _COLUMNS) + " |",
            "|" + "---|" * len(_COLUMNS)]
  for r in rows:
    cells = []
    for name, key, fmt in _COLUMNS:
      if name == "substeps x iters":
        cells.append(f"{r['substeps']} x {r['iterations']}")
      elif "error" in r and key not in r:
        cells.append(r["error"] if key == "compile_s" else "-")
      elif key in r:
        cells.append(fmt.format(r[key]))
      else:
        cells.append("-")
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def write_atomic(path: str, text: str) -> None:
  """Write ``text`` to ``path`` via a temporary file in the same folder and a rename (readable by all)."""
  atomic.write_with(path, lambda tmp: open(tmp, "w").write(text), mode=0o644)


def report(results: dict, command: str) -> str:
  """Markdown: the command, then per water block size the table (and the breakdown if measured)."""
  text = [f"`{command}`\n"]
  for key, model in results["cost_models"].items():
    d, search = str(key).split("/")
    d = int(d)
    text.append(markdown([r for r in results["rows"] if r["dims"] == d and r["search"] == search], model))
    parts = [r for r in results["breakdown"] if r["particles"] == 4 * d ** 3 and r["search"] == search]
    if parts:
      text.append("where the time goes:\n\n" + breakdown_markdown(parts))
  return "\n".join(text)


def write_results(path: str, results: dict, command: str) -> None:
  """``.json``: {command, rows, breakdown, cost_models}; ``.md``: ``report``. Written atomically."""
  if path.endswith(".json"):
    models = {str(k): v for k, v in results["cost_models"].items()}
    data = {"command": command, **results, "cost_models": models}
    write_atomic(path, json.dumps(data, indent=1) + "\n")
  elif path.endswith(".md"):
    write_atomic(path, report(results, command))
  else:
    raise ValueError(f"--out must end in .json or .md, got {path!r}")


# ------------------------------------------------------------------------------------------ CLI
def define_flags(flag_values=None):
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called: the
  script calls it, so importing this module (tests, other scripts) defines none."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "preset": flags.DEFINE_enum("preset", "cpu", sorted(PRESETS),
                                  "Sweep preset; the flags below override it.", **fv),
      "batches": flags.DEFINE_list("batches", None, "Batch sizes, e.g. 1,25,256,1024.", **fv),
      "dims": flags.DEFINE_list("dims", None, "Water block sizes d (P = 4 d^3), e.g. 6,10.", **fv),
      "policy_steps": flags.DEFINE_integer("policy_steps", None, "Policy steps per timed rollout.", **fv),
      "repeats": flags.DEFINE_integer("repeats", None, "Timed calls (best reported).", **fv),
      "loop_envs": flags.DEFINE_integer("loop_envs", None,
                                        "Envs in the Python-loop baseline (0: skip).", **fv),
      "settle_steps": flags.DEFINE_integer("settle_steps", None,
                                           "Settle steps in reset (default: preset's).", **fv),
      "seed": flags.DEFINE_integer("seed", None, "Config sampling seed.", **fv),
      "max_env_particles": flags.DEFINE_integer("max_env_particles", None,
                                                "Skip batches with batch x P above this (0: no cap).", **fv),
      "breakdown": flags.DEFINE_bool("breakdown", None, "Time the parts of a substep (default: preset's).",
                                     **fv),
      "env": flags.DEFINE_string("env", "", "Env config overrides key=value,... (e.g. iterations=3).", **fv),
      "searches": flags.DEFINE_list("searches", None, "Neighbour searches measured side by side: "
                                    "auto, grid, all_pairs (default: preset's).", **fv),
      "compiler_option": flags.DEFINE_multi_string(
          "compiler_option", [], "XLA option key=value for the reset, step and rollout compiles "
          "(repeatable), e.g. xla_backend_optimization_level=0 (the test's, for short CPU compiles).", **fv),
      "out": flags.DEFINE_string("out", None, "Also write the table to FILE.json or FILE.md.", **fv),
  }


def config_from_flags(fl) -> BenchConfig:
  cfg = PRESETS[fl["preset"].value]
  up = {}
  if fl["batches"].value:
    up["batches"] = tuple(int(b) for b in fl["batches"].value)
  if fl["dims"].value:
    up["dims"] = tuple(int(d) for d in fl["dims"].value)
  for name in ("policy_steps", "repeats", "loop_envs", "settle_steps", "seed", "breakdown",
               "max_env_particles"):
    if fl[name].value is not None:
      up[name] = fl[name].value
  if fl["searches"].value:
    up["searches"] = tuple(fl["searches"].value)
  if fl["env"].value:
    up["env_overrides"] = tuple(overrides.parse(fl["env"].value).items())
  if fl["compiler_option"].value:
    up["compiler_options"] = compiler_options(fl["compiler_option"].value)
  return dataclasses.replace(cfg, **up)


def main(argv, fl) -> None:
  if len(argv) > 1:
    raise ValueError(f"unexpected arguments {argv[1:]}")
  cfg = config_from_flags(fl)
  out = fl["out"].value
  if out and not out.endswith((".json", ".md")):
    raise ValueError(f"--out must end in .json or .md, got {out!r}")
  command = command_line("benchmarks.bench_sim", fl, ("compiler_option",))
  results = run(cfg)
  print("\n" + report(results, command), flush=True)
  if out:
    write_results(out, results, command)
    print(f"wrote {out}")


if __name__ == "__main__":
  _FL = define_flags()
  app_run(lambda argv: main(argv, _FL))
