r"""Gradients through the pour as the horizon grows: their norm, their agreement with central finite differences,
what the remedies do, and the memory of one gradient with and without rematerialisation.

  python -m benchmarks.grad_horizon                                    # quick preset's env, float64, CPU
  python -m benchmarks.grad_horizon --horizons=1,2,5 --modes=all --memory=false   # a minute

The objective is the surrogate (`envs.pour_water.surrogate`, temperature ``--temperature``) of the state after
the first T policy steps of the scripted demonstrator's actions on one validation configuration of the preset
(``diff.replay``'s ``num_active``: one compiled program for every T). For each mode and T, along ``--directions``
random unit directions v in the first T steps' active action components (units: m and rad per policy step):

  grad       |dJ/da|, the gradient's norm (reverse mode through the rollout)
  fd(eps)    (J(a + eps v) - J(a - eps v)) / (2 eps), at eps and at 10 eps (their spread says whether J is smooth
             enough at that scale for finite differences to mean anything)
  rel err    |g.v - fd(eps)| / max(|fd(eps)|, |g.v|), the worst over the directions; sign = the share of
             directions where g.v and fd(eps) agree in sign

Modes: ``all`` (every part of the substep differentiates), ``walls`` (`PBFParams.gradient="walls"`: the
density corrections and XSPH held fixed), ``walls_clip`` (walls, and the cotangent of the state entering each
policy step clipped to global norm ``--max_cotangent``, DaXBench's remedy). The memory table is XLA's own
account of the compiled gradient over all T_max steps (``Compiled.memory_analysis``: temporaries, arguments,
outputs) for one environment, with and without `jax.checkpoint` per policy step. ``--out`` writes the rows as JSON.
"""

from __future__ import annotations

import json
import time

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import diff, envs, hardware, train
from dense6d_jax.data import collect, dataset
from experiments import cli

_PRESET = flags.DEFINE_string("preset", "quick", "training preset whose env and validation seeds to use")
_CONFIG = flags.DEFINE_integer("config", 0, "which validation configuration (index from val_seed_start)")
_HORIZONS = flags.DEFINE_list("horizons", ["1", "2", "5", "10", "25", "50", "100"], "horizons T (policy steps)")
_MODES = flags.DEFINE_list("modes", ["all", "walls", "walls_clip"], "gradient modes (see the docstring)")
_DIRS = flags.DEFINE_integer("directions", 2, "random directions per (mode, T)")
_EPS = flags.DEFINE_float("eps", 1e-6, "finite-difference step (m, rad per policy step)")
_TEMP = flags.DEFINE_float("temperature", 0.02, "surrogate temperature (m)")
_CLIP = flags.DEFINE_float("max_cotangent", 1.0, "walls_clip's cotangent norm bound per policy step")
_X64 = flags.DEFINE_bool("float64", True, "run the rollout in float64 (finite differences need it)")
_MEMORY = flags.DEFINE_bool("memory", True, "also the memory table (two more compiles)")
_OUT = flags.DEFINE_string("out", None, "optional JSON path for the rows")


def _to64(tree):
  return jax.tree.map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _setup():
  """(env config, float32 reset state, the demonstrator's actions (T_max, 6), its final performance)."""
  cfg = train.get_preset(_PRESET.value)
  env_cfg = cfg.data.env.replace(unroll_walls=False)  # bit-identical, about half the CPU compile
  env = envs.pour_water.PourWater(env_cfg)
  seeds = np.array([cfg.data.val_seed_start + _CONFIG.value], np.int32)
  params = dataset.unflatten_params(env, collect.sample_configurations(env, seeds), "validation configuration")
  state0 = jax.jit(jax.vmap(env.reset_from_params))(params)
  actions, perf = diff.demonstrator_actions(env, state0, cfg.data.num_steps)
  state = jax.tree.map(lambda x: x[0], state0)
  return env_cfg, state, np.asarray(actions[0]), float(perf[0]), int(seeds[0])


def _objective(env, state, clip):
  def f(a, t):
    return diff.pour_objective(env, state, a, temperature=_TEMP.value, max_cotangent=clip, num_active=t)[0]
  return jax.jit(f), jax.jit(jax.value_and_grad(f))


def _memory_rows(env, state, actions):
  rows = []
  for checkpoint in (True, False):
    f = lambda a, c=checkpoint: diff.pour_objective(env, state, a, temperature=_TEMP.value, checkpoint=c)[0]
    t0 = time.perf_counter()
    compiled = jax.jit(jax.grad(f)).lower(actions).compile()
    m = compiled.memory_analysis()
    rows.append({"checkpoint": checkpoint, "temp_mb": m.temp_size_in_bytes / 2**20,
                 "argument_mb": m.argument_size_in_bytes / 2**20, "output_mb": m.output_size_in_bytes / 2**20,
                 "compile_s": time.perf_counter() - t0})
  return rows


def main(_):
  env_cfg, state32, demo, demo_perf, seed = _setup()
  t_max = demo.shape[0]
  horizons = sorted({min(int(h), t_max) for h in _HORIZONS.value})
  hw = hardware.describe()
  print(f"# gradients through the pour: preset {_PRESET.value} env ({env_cfg.num_particles} particle slots, dof "
        f"{env_cfg.dof}), validation seed {seed} (demonstrator performance {demo_perf:.3f}), "
        f"{'float64' if _X64.value else 'float32'}, temperature {_TEMP.value} m, eps {_EPS.value}")
  print(f"# {hw['cpu']} ({hw['backend']}: {', '.join(sorted(set(hw['devices'])))}), jax {hw['jax']}")
  out = {"preset": _PRESET.value, "seed": seed, "env": env_cfg.overrides(), "hardware": hw,
         "float64": _X64.value, "temperature": _TEMP.value, "eps": _EPS.value, "rows": [], "memory": []}
  with jax.enable_x64(_X64.value):
    if _X64.value:  # the MJX model, the water, the rigid scene and the wall poses in float64
      state = state32.replace(fluid=_to64(state32.fluid), data=_to64(state32.data), params=_to64(state32.params),
                              walls=_to64(state32.walls).replace(half_size=state32.walls.half_size))
    else:
      state = state32
    dtype = jnp.float64 if _X64.value else jnp.float32
    actions = jnp.asarray(demo, dtype)
    base = diff.with_gradient(envs.pour_water.PourWater(env_cfg), "all")  # the XLA solver on a GPU
    mask = np.asarray(diff.action_bound(base) > 0)
    rng = np.random.default_rng(0)
    print("\n| mode | T | J | grad norm | g.v | fd(eps) | fd(10 eps) | rel err | sign | s per grad |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for mode in _MODES.value:
      if mode not in ("all", "walls", "walls_clip"):
        raise app.UsageError(f"--modes: unknown mode {mode!r}; valid: all, walls, walls_clip")
      env = diff.with_gradient(base, "all" if mode == "all" else "walls")
      f, vg = _objective(env, state, _CLIP.value if mode == "walls_clip" else 0.0)
      vg(actions, jnp.int32(1))  # compile
      for t in horizons:
        tt = jnp.int32(t)
        t0 = time.perf_counter()
        value, g = jax.block_until_ready(vg(actions, tt))
        sec = time.perf_counter() - t0
        g = np.asarray(g)
        gv, fd1, fd10 = [], [], []
        for _ in range(_DIRS.value):
          v = rng.normal(size=actions.shape) * mask
          v[t:] = 0.0
          v /= np.linalg.norm(v)
          vj = jnp.asarray(v, dtype)
          e = _EPS.value
          fd1.append((float(f(actions + e * vj, tt)) - float(f(actions - e * vj, tt))) / (2 * e))
          fd10.append((float(f(actions + 10 * e * vj, tt)) - float(f(actions - 10 * e * vj, tt))) / (20 * e))
          gv.append(float(np.sum(g * v)))
        rel = max(abs(a - b) / max(abs(a), abs(b), 1e-30) for a, b in zip(gv, fd1))
        sign = float(np.mean([np.sign(a) == np.sign(b) for a, b in zip(gv, fd1)]))
        row = {"mode": mode, "T": t, "J": float(value), "grad_norm": float(np.linalg.norm(g)), "g_dot_v": gv,
               "fd_eps": fd1, "fd_10eps": fd10, "rel_err": rel, "sign_agreement": sign, "s_per_grad": sec}
        out["rows"].append(row)
        print(f"| {mode} | {t} | {row['J']:.4f} | {row['grad_norm']:.3g} | {gv[0]:.3g} | {fd1[0]:.3g} | "
              f"{fd10[0]:.3g} | {rel:.2g} | {sign:.2f} | {sec:.1f} |", flush=True)
    if _MEMORY.value:
      out["memory"] = _memory_rows(diff.with_gradient(base, "walls"), state, actions)
      print(f"\nmemory of one gradient over T = {t_max} policy steps, one environment (XLA's memory analysis):")
      print("| jax.checkpoint per policy step | temporaries (MiB) | arguments (MiB) | outputs (MiB) | compile s |")
      print("|---|---|---|---|---|")
      for r in out["memory"]:
        print(f"| {'yes' if r['checkpoint'] else 'no'} | {r['temp_mb']:.1f} | {r['argument_mb']:.2f} | "
              f"{r['output_mb']:.3f} | {r['compile_s']:.0f} |")
  if _OUT.value:
    with open(_OUT.value, "w") as fh:
      json.dump(out, fh, indent=1)


if __name__ == "__main__":
  cli.app_run(main)
