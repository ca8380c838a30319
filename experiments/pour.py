r"""Scripted demonstrator on N sampled PourWater configs, batched with ``vmap``.

  python -m experiments.pour --num_configs=100                      # SoftGym ranges (<= 4000 particles)
  python -m experiments.pour --num_configs=4 --set=water_dim_range=3,4 --set=num_particles=256   # CPU
  python -m experiments.pour --demo_style=rise_first ...            # another demonstrator style

Prints per-config performance, the success rate, compile time and run time (apart), and one JSON line.
"""

from __future__ import annotations

import dataclasses
import json
import time

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs
from dense6d_jax.envs.pour_water import demonstrator
from dense6d_jax import overrides
from experiments import cli

_NUM = flags.DEFINE_integer("num_configs", 25, "configs to pour")
_SEED = flags.DEFINE_integer("seed", 0, "seed of the config sampling")
_CHUNK = flags.DEFINE_integer("chunk", 0, "configs per vmap batch (0: all at once)")
_STYLE = flags.DEFINE_enum("demo_style", "default", list(demonstrator.STYLES), "demonstrator style")
_SET = flags.DEFINE_multi_string("set", [], "env config override FIELD=VALUE (python literal; a,b -> tuple)")


def main(argv):
  del argv
  env = envs.make("pour_water", **overrides.parse(_SET.value))
  num = _NUM.value
  chunk = _CHUNK.value or num
  keys = jax.random.split(jax.random.PRNGKey(_SEED.value), num)
  demo = demonstrator.get(_STYLE.value)

  def one(key):
    state = env.reset(key)
    state, metrics = env.rollout(state, demo.act, demo.init(state), env.config.episode_length)
    return {"performance": metrics["performance"][-1], "spilled": metrics["spilled"][-1],
            "success": metrics["success"][-1], "overflow": jnp.sum(metrics["overflow"]),
            "rejected": jnp.sum(metrics["rejected"]), "nan": jnp.max(metrics["nan"]),
            "num_water": state.params.num_water}

  batched = jax.jit(jax.vmap(one))
  t0 = time.perf_counter()
  compiled = batched.lower(keys[:chunk]).compile()
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  results = []
  for start in range(0, num, chunk):
    part = keys[start:start + chunk]
    if part.shape[0] < chunk:  # pad the last chunk to the compiled size
      part = jnp.concatenate([part, jnp.repeat(part[-1:], chunk - part.shape[0], 0)])
    results.append(jax.tree.map(np.asarray, jax.block_until_ready(compiled(part))))
  run_s = time.perf_counter() - t0
  res = {k: np.concatenate([r[k] for r in results])[:num] for k in results[0]}
  for i in range(num):
    print(f"config {i:3d}  particles {int(res['num_water'][i]):5d}  performance {res['performance'][i]:.3f}  "
          f"spilled {res['spilled'][i]:.3f}  overflow {int(res['overflow'][i])}  rejected {int(res['rejected'][i])}"
          f"  nan {int(res['nan'][i])}")
  c = env.config
  sim_steps = num * (c.episode_length * c.action_repeat + c.settle_steps)
  summary = {
      "num_configs": num, "seed": _SEED.value, "demo_style": _STYLE.value, "success_rate": float(np.mean(res["success"])),
      "mean_performance": float(np.mean(res["performance"])), "compile_s": round(compile_s, 2),
      "run_s": round(run_s, 2), "env_sim_steps_per_s": round(sim_steps / run_s, 1),
      "device": str(jax.devices()[0].device_kind), "config": dataclasses.asdict(c),
  }
  print(f"success rate {summary['success_rate']:.3f}  mean performance {summary['mean_performance']:.3f}  "
        f"compile {compile_s:.1f} s  run {run_s:.1f} s ({summary['env_sim_steps_per_s']} env-sim-steps/s)")
  print(json.dumps(summary))


if __name__ == "__main__":
  cli.app_run(main)
