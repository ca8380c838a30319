r"""Simulator throughput of the pour-water env: environment simulator-steps/s and particle-substeps/s.

  python -m experiments.bench_sim                                  # CPU default: small, < 3 min
  python -m experiments.bench_sim --preset=gpu --out=results/bench_sim_gpu.md   # the issue's full sweep
  python -m experiments.bench_sim --batches=1,2 --dims=2 --policy_steps=1 --settle_steps=0   # smoke

What is timed: a jitted ``lax.scan`` rollout of ``--policy_steps`` policy steps (the scripted demonstrator
chooses the actions; each policy step is ``action_repeat`` simulator steps of ``substeps`` PBF substeps)
under ``jax.vmap`` over ``batch`` environments, starting from settled ``reset`` states. Compile time is
measured apart (ahead-of-time ``lower().compile()``), then one warm-up call, then the best of
``--repeats`` calls, each ending in ``block_until_ready``. The baseline is the same work done by a Python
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
import json
import math
import os
import platform
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs
from dense6d_jax.envs.pour_water import demonstrator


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
  env_overrides: tuple[tuple[str, object], ...] = ()


PRESETS = {
    # 2-core CPU: ~2-3 minutes, most of it XLA compiles.
    "cpu": BenchConfig(batches=(1, 25), dims=(6, 10), policy_steps=2, repeats=1, loop_envs=2,
                       settle_steps=20),
    # The sweep on one GPU: 1, 25, 256, 1024 envs at ~1000 and 4000 particles.
    "gpu": BenchConfig(batches=(1, 25, 256, 1024), dims=(6, 7, 10), policy_steps=10, repeats=3,
                       loop_envs=4, loop_max_batch=1024, settle_steps=None),
    # Tests: seconds of run time (compiles dominate).
    "smoke": BenchConfig(batches=(1, 2), dims=(2,), policy_steps=1, repeats=1, loop_envs=1,
                         settle_steps=0),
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

  Returns a dict of per-particle-substep counts: ``flops``, ``bytes`` and the parts, plus
  ``flops_per_iteration`` / ``bytes_per_iteration`` (one density iteration incl. its wall pass).
  """
  c = config
  k = c.max_neighbours
  cand = 9 * c.row_capacity
  walls = int(num_walls)
  iters = c.iterations
  log_p = max(math.log2(max(c.num_particles, 2)), 1.0)
  parts_flops = {
      "density_iterations": iters * 45 * k,
      "walls": (iters + 1) * walls * 130,
      "neighbour_search": cand * 14 + 18 * log_p * 3,
      "xsph": 31 * k,
  }
  parts_bytes = {
      "density_iterations": iters * 21 * k,
      "walls": (iters + 1) * 24,          # read + write the particle's position per pass
      "neighbour_search": cand * 20,      # 16 B gathered + 4 B packed write per candidate
      "xsph": 29 * k,
  }
  return {
      "flops": float(sum(parts_flops.values())),
      "bytes": float(sum(parts_bytes.values())),
      "flops_per_iteration": float(45 * k + walls * 130),
      "bytes_per_iteration": float(21 * k + 24),
      "parts_flops": parts_flops,
      "parts_bytes": parts_bytes,
      "K": k, "candidates": cand, "walls": walls, "iterations": iters,
  }


# ------------------------------------------------------------------------------------------ device
def device_name() -> str:
  """GPU/TPU device kind, or the CPU model from /proc/cpuinfo (with the core count)."""
  dev = jax.devices()[0]
  if dev.platform != "cpu":
    return f"{dev.device_kind} x{jax.device_count()}"
  model = platform.processor() or "CPU"
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          model = line.split(":", 1)[1].strip()
          break
  except OSError:
    pass
  return f"{model} ({os.cpu_count()} cores)"


# ------------------------------------------------------------------------------------------ helpers
def _make_env(cfg: BenchConfig, d: int):
  over = dict(cfg.env_overrides)
  over.update(water_dim_range=(d, d), num_particles=4 * d ** 3)
  if cfg.settle_steps is not None:
    over["settle_steps"] = cfg.settle_steps
  return envs.make("pour_water", **over)


def _full_params(env, num: int, seed: int):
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
def bench_dims(cfg: BenchConfig, d: int, log=print) -> list[dict]:
  """All batch sizes of ``cfg`` at water block ``d``; one row per batch (``error`` set on failure)."""
  env = _make_env(cfg, d)
  c = env.config
  p_cap = c.num_particles
  sim_steps = cfg.policy_steps * c.action_repeat
  b_max = max(cfg.batches)
  params = _full_params(env, b_max, cfg.seed + d)

  t0 = time.perf_counter()
  reset = jax.jit(jax.vmap(env.reset_from_params))
  states = jax.block_until_ready(reset(params))
  log(f"[d={d} P={p_cap}] reset of {b_max} envs ({c.settle_steps} settle steps) incl. compile: "
      f"{time.perf_counter() - t0:.1f} s")
  demo0 = jax.vmap(demonstrator.init)(states)
  model = cost_model(c, env.walls(states).center.shape[1])

  loop_rate, loop_compile = None, None
  if cfg.loop_envs > 0:
    step1 = jax.jit(_policy_step(env))
    one = jax.tree.map(lambda a: a[0], (states, demo0))
    t0 = time.perf_counter()
    step1 = step1.lower(*one).compile()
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

    jax.block_until_ready(loop())  # warm-up
    secs, _ = _timed(loop, repeats=cfg.repeats)
    loop_rate = n_loop * sim_steps / secs
    log(f"[d={d} P={p_cap}] Python loop over {n_loop} single envs: {loop_rate:,.0f} env-steps/s "
        f"(compile {loop_compile:.1f} s)")

  def rollout(state, demo_state):
    return env.rollout(state, demonstrator.act, demo_state, cfg.policy_steps)

  rows = []
  for batch in cfg.batches:
    row = dict(device=device_name(), jax=jax.__version__, batch=batch, particles=p_cap, dims=d,
               substeps=c.substeps, iterations=c.iterations, action_repeat=c.action_repeat,
               policy_steps=cfg.policy_steps, sim_steps=sim_steps, settle_steps=c.settle_steps,
               K=model["K"], candidates=model["candidates"], walls=model["walls"])
    try:
      s_b, ps_b = jax.tree.map(lambda a: a[:batch], (states, demo0))
      t0 = time.perf_counter()
      compiled = jax.jit(jax.vmap(rollout)).lower(s_b, ps_b).compile()
      row["compile_s"] = time.perf_counter() - t0
      jax.block_until_ready(compiled(s_b, ps_b))  # warm-up
      secs, (final, metrics) = _timed(compiled, s_b, ps_b, repeats=cfg.repeats)
    except Exception as err:  # noqa: BLE001 -- an OOM at the largest sizes is a result, not a crash
      if not _is_oom(err):
        raise
      row["error"] = "out of memory"
      log(f"[d={d} P={p_cap} B={batch}] out of memory")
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
    log(f"[d={d} P={p_cap} B={batch}] compile {row['compile_s']:.1f} s, run {secs:.3f} s, "
        f"{env_steps:,.0f} env-steps/s, {pss:.3g} particle-substeps/s")
  return rows


def run(cfg: BenchConfig, log=print) -> list[dict]:
  """The whole sweep: ``bench_dims`` for every ``cfg.dims``."""
  for b in cfg.batches:
    if b < 1:
      raise ValueError(f"batch sizes must be >= 1, got {cfg.batches}")
  for d in cfg.dims:
    if d < 2:
      raise ValueError(f"water block dims must be >= 2, got {cfg.dims}")
  if cfg.policy_steps < 1 or cfg.repeats < 1 or cfg.loop_envs < 0:
    raise ValueError(f"policy_steps and repeats must be >= 1 and loop_envs >= 0, got {cfg}")
  rows = []
  for d in cfg.dims:
    rows += bench_dims(cfg, d, log=log)
  return rows


# ------------------------------------------------------------------------------------------ output
_COLUMNS = [
    ("batch", "batch", "{}"), ("particles", "particles", "{}"),
    ("substeps x iters", None, None), ("compile s", "compile_s", "{:.1f}"), ("run s", "run_s", "{:.3f}"),
    ("env-steps/s", "env_steps_per_s", "{:,.0f}"), ("particle-substeps/s", "particle_substeps_per_s", "{:.3g}"),
    ("vs Python loop", "vs_loop", "{:.1f}x"), ("overflow", "overflow", "{}"),
    ("GFLOP/s", "gflops", "{:.1f}"), ("GB/s", "gbytes", "{:.1f}"),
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
      f"neighbour slots K={r0['K']}, stencil candidates {r0['candidates']}",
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
  """Write ``text`` to ``path`` via a temporary file in the same folder and a rename."""
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=os.path.basename(path))
  try:
    with os.fdopen(fd, "w") as f:
      f.write(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def write_results(path: str, rows: list[dict], model: dict, argv: list[str]) -> None:
  """``.json``: {command, rows, cost_model}; ``.md``: the markdown table with the command."""
  command = "python -m experiments.bench_sim " + " ".join(argv)
  if path.endswith(".json"):
    write_atomic(path, json.dumps({"command": command, "cost_model": model, "rows": rows}, indent=1) + "\n")
  elif path.endswith(".md"):
    write_atomic(path, f"`{command}`\n\n" + markdown(rows, model))
  else:
    raise ValueError(f"--out must end in .json or .md, got {path!r}")


def parse_overrides(text: str) -> dict:
  """``"a=1,b=(4, 4),c=x"`` -> ``{"a": 1, "b": (4, 4), "c": "x"}``: Python literals, or bare strings."""
  import ast
  try:
    call = ast.parse(f"f({text})", mode="eval").body
  except SyntaxError as err:
    raise ValueError(f"overrides {text!r} are not of the form key=value,...") from err
  if not isinstance(call, ast.Call) or call.args or any(k.arg is None for k in call.keywords):
    raise ValueError(f"overrides {text!r} are not of the form key=value,...")
  out = {}
  for k in call.keywords:
    try:
      out[k.arg] = ast.literal_eval(k.value)
    except ValueError:
      out[k.arg] = ast.get_source_segment(f"f({text})", k.value)
  return out


# ------------------------------------------------------------------------------------------ CLI
def define_flags(flag_values=None):
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called: the
  script calls it, so importing this module (tests, other scripts) defines none."""
  from absl import flags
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
      "env": flags.DEFINE_string("env", "", "Env config overrides key=value,... (e.g. iterations=3).", **fv),
      "out": flags.DEFINE_string("out", None, "Also write the table to FILE.json or FILE.md.", **fv),
  }


def config_from_flags(fl) -> BenchConfig:
  cfg = PRESETS[fl["preset"].value]
  up = {}
  if fl["batches"].value:
    up["batches"] = tuple(int(b) for b in fl["batches"].value)
  if fl["dims"].value:
    up["dims"] = tuple(int(d) for d in fl["dims"].value)
  for name in ("policy_steps", "repeats", "loop_envs", "settle_steps", "seed"):
    if fl[name].value is not None:
      up[name] = fl[name].value
  if fl["env"].value:
    up["env_overrides"] = tuple(parse_overrides(fl["env"].value).items())
  return dataclasses.replace(cfg, **up)


def main(argv, fl) -> None:
  if len(argv) > 1:
    raise ValueError(f"unexpected arguments {argv[1:]}")
  cfg = config_from_flags(fl)
  if fl["out"].value and not fl["out"].value.endswith((".json", ".md")):
    raise ValueError(f"--out must end in .json or .md, got {fl['out'].value!r}")
  rows = run(cfg)
  text = []
  models = {}
  for d in cfg.dims:
    sub = [r for r in rows if r["dims"] == d]
    models[d] = cost_model(_make_env(cfg, d).config, sub[0]["walls"])
    text.append(markdown(sub, models[d]))
  print("\n" + "\n".join(text), flush=True)
  if fl["out"].value:
    model = models[cfg.dims[0]]
    path = fl["out"].value
    if path.endswith(".md"):
      write_atomic(path, "`python -m experiments.bench_sim " + " ".join(sys.argv[1:]) + "`\n\n"
                   + "\n".join(text))
    else:
      write_results(path, rows, model, sys.argv[1:])
    print(f"wrote {path}")


if __name__ == "__main__":
  from absl import app
  _FL = define_flags()
  app.run(lambda argv: main(argv, _FL))
