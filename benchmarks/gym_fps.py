r"""Frames per second of a random-action loop through the Gymnasium API beside the JAX rollout's, in one run.

  python -m benchmarks.gym_fps                                   # 8 envs, 256 particles, water (4, 4), N = 256
  python -m benchmarks.gym_fps --num_envs 25 --num_particles 4000 --water_dim 10 --num_points 2000   # paper sizes

A frame is one policy step of one environment (``action_repeat`` simulator steps). Rows, all on the same
configurations (one `reset(seed)`) and sizes:
  gymnasium (numpy)    `PourWaterVectorEnv.step` in a Python loop, actions from ``action_space.sample()``, the
                       observation (N-point cloud) and infos handed back as NumPy arrays every step;
  gymnasium (jax)      the same with ``array_backend="jax"`` (no host conversion; still one call per step);
  gymnasium (torch)    the same with ``array_backend="torch"`` (DLPack), when torch is installed;
  jax rollout + obs    `env.rollout` under one jit (``lax.scan`` over steps, ``vmap`` over envs), uniform random
                       actions drawn inside, and the same observation computed every step, as a policy would;
  jax rollout          the same without the observation (the simulator alone).
Each row runs ``--repeats`` episodes of ``--steps`` policy steps after a first call that compiles; the best
repeat is reported (the machine may be shared), compile time apart. Columns: frames/s, simulator steps/s
(frames x action_repeat), wall ms per batched policy step, the process's CPU seconds over the timed episode
(beside the wall time it tells a loaded machine from a slow program), compile s (first call, warm-up included).
"""

from __future__ import annotations

import json
import os
import sys
import time
import types

import gymnasium
import jax
import jax.numpy as jnp
from absl import flags

from dense6d_jax import hardware
from dense6d_jax.data import observation
from dense6d_jax.envs import gym as pour_gym
from experiments import cli


def _gym_row(vec, steps, repeats, seed):
  t0 = time.perf_counter()
  vec.reset(seed=seed)
  vec.step(vec.action_space.sample())  # compiles reset and step
  _block(vec.state)
  compile_s = time.perf_counter() - t0
  best = (float("inf"), 0.0)
  for _ in range(repeats):
    vec.reset(seed=seed)
    _block(vec.state)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
      out = vec.step(vec.action_space.sample())
    _block(out)
    best = min(best, (time.perf_counter() - t0, time.process_time() - c0))
  return (compile_s, *best)


def _block(tree):
  for leaf in jax.tree.leaves(tree):
    if isinstance(leaf, jax.Array):
      leaf.block_until_ready()


def _rollout_row(vec, steps, repeats, seed, observe: bool):
  env = vec.env
  c = env.config
  low = jnp.asarray(vec.single_action_space.low)
  high = jnp.asarray(vec.single_action_space.high)
  n, ppw = vec.num_points, vec.points_per_wall

  def policy(state, key):
    key, k_act, k_obs = jax.random.split(key, 3)
    a = jax.random.uniform(k_act, low.shape, minval=low, maxval=high)
    if observe:  # the cloud a policy would read; its sum keeps it live
      obs = observation.observe(env, state, k_obs, n, ppw)
      a = a + 0.0 * jnp.sum(obs.points)
    return (pour_gym.full_action(a) if c.dof == 3 else a), key

  run = jax.jit(jax.vmap(lambda st, k: env.rollout(st, policy, k, steps)[1]["performance"][-1]))
  vec.reset(seed=seed)
  states = vec.state
  keys = jax.random.split(jax.random.PRNGKey(seed), vec.num_envs)
  t0 = time.perf_counter()
  run(states, keys).block_until_ready()
  compile_s = time.perf_counter() - t0
  best = (float("inf"), 0.0)
  for _ in range(repeats):
    t0, c0 = time.perf_counter(), time.process_time()
    run(states, keys).block_until_ready()
    best = min(best, (time.perf_counter() - t0, time.process_time() - c0))
  return (compile_s, *best)


def define_flags(fv: flags.FlagValues) -> dict:
  return {
      "num_envs": flags.DEFINE_integer("num_envs", 8, "environments, vmapped", flag_values=fv),
      "num_particles": flags.DEFINE_integer("num_particles", 256, "particle slots per env", flag_values=fv),
      "water_dim": flags.DEFINE_integer("water_dim", 4, "water_dim_range = (d, d)", flag_values=fv),
      "num_points": flags.DEFINE_integer("num_points", 256, "N, observation points", flag_values=fv),
      "steps": flags.DEFINE_integer("steps", 100, "policy steps per timed episode", flag_values=fv),
      "repeats": flags.DEFINE_integer("repeats", 3, "timed episodes per row (the best is reported)",
                                      flag_values=fv),
      "seed": flags.DEFINE_integer("seed", 0, "reset seed (and the jax rows' action key)", flag_values=fv),
      "rows": flags.DEFINE_list("rows", ["numpy", "jax", "torch", "rollout_obs", "rollout"],
                                "subset of numpy, jax, torch, rollout_obs, rollout", flag_values=fv),
  }


def run(fl: dict) -> int:
  args = types.SimpleNamespace(**{name: holder.value for name, holder in fl.items()})
  rows = args.rows
  env_kw = dict(num_points=args.num_points, num_particles=args.num_particles,
                water_dim_range=(args.water_dim, args.water_dim), episode_length=args.steps)
  base = pour_gym.PourWaterVectorEnv(args.num_envs, **env_kw)
  c = base.env.config
  frames = args.steps * args.num_envs
  results = []

  def add(name, compile_s, run_s, cpu_s):
    results.append({"row": name, "compile_s": round(compile_s, 2), "run_s": round(run_s, 3),
                    "cpu_s": round(cpu_s, 3),
                    "frames_per_s": round(frames / run_s, 1),
                    "sim_steps_per_s": round(frames * c.action_repeat / run_s, 1),
                    "ms_per_batch_step": round(1e3 * run_s / args.steps, 2)})
    r = results[-1]
    print(f"  {name:<20} {r['frames_per_s']:>10.1f} {r['sim_steps_per_s']:>12.1f} {r['ms_per_batch_step']:>10.2f} "
          f"{r['cpu_s']:>8.2f} {r['compile_s']:>9.1f}", flush=True)

  hw = {"cpu": hardware.cpu_model(), "cpu_count": os.cpu_count(), "device": jax.devices()[0].device_kind,
        "backend": jax.default_backend(), "jax": jax.__version__, "gymnasium": gymnasium.__version__,
        "load_avg_1min": round(os.getloadavg()[0], 2)}
  sizes = {"num_envs": args.num_envs, "num_particles": c.num_particles, "water_dim_range": c.water_dim_range,
           "num_points": args.num_points, "steps": args.steps, "action_repeat": c.action_repeat,
           "substeps": c.substeps, "neighbour_search": c.neighbour_mode(), "repeats": args.repeats}
  print(f"hardware: {hw}", flush=True)
  print(f"sizes: {sizes}", flush=True)
  print(f"  {'row':<20} {'frames/s':>10} {'sim steps/s':>12} {'ms/step':>10} {'cpu s':>8} {'compile s':>9}",
        flush=True)
  for row in rows:
    if row in ("numpy", "jax", "torch"):
      if row == "torch":
        try:
          import torch  # noqa: F401  optional
        except ImportError:
          print("  gymnasium (torch)    skipped: torch not installed", flush=True)
          continue
      vec = base if row == "numpy" else pour_gym.PourWaterVectorEnv(args.num_envs, array_backend=row, **env_kw)
      add(f"gymnasium ({row})", *_gym_row(vec, args.steps, args.repeats, args.seed))
    elif row in ("rollout_obs", "rollout"):
      add("jax rollout + obs" if row == "rollout_obs" else "jax rollout",
          *_rollout_row(base, args.steps, args.repeats, args.seed, observe=row == "rollout_obs"))
    else:
      raise SystemExit(f"unknown row {row!r}; valid: numpy, jax, torch, rollout_obs, rollout")
  print(json.dumps({"hardware": hw, "sizes": sizes, "results": results}))
  return 0


def main(argv=None) -> int:
  return cli.run_main(define_flags, "benchmarks.gym_fps", run, argv)


if __name__ == "__main__":
  sys.exit(main())
