r"""Scripted demonstrator on N sampled PourWater configs, batched with ``vmap``.

  python -m experiments.pour --num_configs=100                      # SoftGym ranges (<= 4000 particles)
  python -m experiments.pour --num_configs=4 --set=water_dim_range=3,4 --set=num_particles=256   # CPU
  python -m experiments.pour --demo_style=rise_first ...            # another demonstrator style
  python -m experiments.pour --preset=quick --split=heldout         # the configurations a preset's tables use

With `--preset`, the configurations are that training preset's held-out or validation ones (`--split`; its data
config's seeds, sampled as the collection samples them, `dense6d_jax.data.collect.sample_configurations`), the env
its own (`data.env`, no `--set`), the first `--num_configs` of them; each line also gives the start (the pouring
box's height z and tilt), as a policy's per-configuration outcomes are read against it.

Prints per-config performance, the success rate, compile time and run time (apart), and one JSON line.
"""

from __future__ import annotations

import dataclasses
import json
import time

from absl import app, flags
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
_PRESET = flags.DEFINE_string("preset", None, "training preset whose held-out / validation configurations to pour")
_SPLIT = flags.DEFINE_enum("split", "heldout", ["heldout", "validation"], "with --preset: which configurations")


def main(argv):
  del argv
  num = _NUM.value
  chunk = _CHUNK.value or num
  demo = demonstrator.get(_STYLE.value)
  if _PRESET.value:  # the preset's own configurations: seeds -> params as the collection samples them
    from dense6d_jax.train import config as config_lib
    if _SET.value:
      raise app.UsageError("--set changes the env; with --preset the env is the preset's own (data.env)")
    data = config_lib.get_preset(_PRESET.value).data
    first, count = ((data.eval_seed_start, data.num_eval) if _SPLIT.value == "heldout"
                    else (data.val_seed_start, data.num_val))
    if num > count:
      raise app.UsageError(f"--num_configs={num}: the {_PRESET.value} preset has {count} {_SPLIT.value} configurations")
    from dense6d_jax.data import collect, dataset
    env = envs.make(data.env_name, data.env)
    seeds = np.arange(first, first + num, dtype=np.int32)
    inputs = jax.tree.map(jnp.asarray, dataset.unflatten_params(env, collect.sample_configurations(env, seeds)))
    reset = env.reset_from_params
  else:
    env = envs.make("pour_water", **overrides.parse(_SET.value))
    inputs = jax.random.split(jax.random.PRNGKey(_SEED.value), num)
    reset = env.reset

  def one(x):
    state = reset(x)
    start_pos, start_rot = env.tool_pose(state)
    state, metrics = env.rollout(state, demo.act, demo.init(state), env.config.episode_length)
    return {"performance": metrics["performance"][-1], "spilled": metrics["spilled"][-1],
            "success": metrics["success"][-1], "overflow": jnp.sum(metrics["overflow"]),
            "rejected": jnp.sum(metrics["rejected"]), "nan": jnp.max(metrics["nan"]),
            "num_water": state.params.num_water, "start_z": start_pos[2],
            "start_tilt_deg": jnp.degrees(jnp.arccos(jnp.clip(start_rot[2, 2], -1.0, 1.0)))}

  batched = jax.jit(jax.vmap(one))
  t0 = time.perf_counter()
  take = lambda lo, hi: jax.tree.map(lambda x: x[lo:hi], inputs)
  compiled = batched.lower(take(0, chunk)).compile()
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  results = []
  for start in range(0, num, chunk):
    part = take(start, start + chunk)
    if len(jax.tree.leaves(part)[0]) < chunk:  # pad the last chunk to the compiled size
      part = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], chunk - x.shape[0], 0)]), part)
    results.append(jax.tree.map(np.asarray, jax.block_until_ready(compiled(part))))
  run_s = time.perf_counter() - t0
  res = {k: np.concatenate([r[k] for r in results])[:num] for k in results[0]}
  for i in range(num):
    print(f"config {i:3d}  particles {int(res['num_water'][i]):5d}  performance {res['performance'][i]:.3f}  "
          f"spilled {res['spilled'][i]:.3f}  overflow {int(res['overflow'][i])}  rejected {int(res['rejected'][i])}"
          f"  nan {int(res['nan'][i])}  start z {res['start_z'][i]:.3f} m  tilt {res['start_tilt_deg'][i]:.1f} deg")
  c = env.config
  sim_steps = num * (c.episode_length * c.action_repeat + c.settle_steps)
  summary = {
      "num_configs": num, "seed": _SEED.value, "preset": _PRESET.value, "split": _SPLIT.value if _PRESET.value else None,
      "demo_style": _STYLE.value, "success_rate": float(np.mean(res["success"])),
      "performance": res["performance"].tolist(), "start_z": res["start_z"].tolist(),
      "mean_performance": float(np.mean(res["performance"])), "compile_s": round(compile_s, 2),
      "run_s": round(run_s, 2), "env_sim_steps_per_s": round(sim_steps / run_s, 1),
      "device": str(jax.devices()[0].device_kind), "config": dataclasses.asdict(c),
  }
  print(f"success rate {summary['success_rate']:.3f}  mean performance {summary['mean_performance']:.3f}  "
        f"compile {compile_s:.1f} s  run {run_s:.1f} s ({summary['env_sim_steps_per_s']} env-sim-steps/s)")
  print(json.dumps(summary))


if __name__ == "__main__":
  cli.app_run(main)
