r"""Robustness of the simulator at scale: many episodes of random bounded actions, vmapped, counted for faults.

  python -m benchmarks.robustness                                       # GPU: 10,000 episodes, default env
  python -m benchmarks.robustness --episodes=8 --batch=4 --steps=5 --env=num_particles=256 \
      --env='water_dim_range=(4,4)' --env=settle_steps=10              # CPU, about a minute (compiles)

Each episode samples a task configuration from the env's default ranges (SoftGym PourWater's variation) with
its own key, resets, and runs `--steps` policy steps of random actions: a uniform draw over the env's action
box (`translation_bound`, `rotation_bound` x `action_repeat`), held for `--hold` policy steps and then
redrawn, so the box sweeps, tilts and pours rather than jittering in place. Episodes run `--batch` at a time
(one jitted, vmapped `env.rollout`); per episode and over every policy step it counts

  nan          policy steps whose state held a non-finite particle position or velocity
  outside      the largest number of valid particles that left the world: beyond a face of the fluid domain
               (`PBFParams.domain_lo/hi`) or on its top face, from where water falls back onto the scene
  returned     the largest number of valid particles counted in the target or the pouring box after they met a
               side face of the domain: the only way the side faces, a wall the scene does not have (SoftGym
               collides with the ground plane only), could change a metric of the task
  below        the largest number of valid particles below the ground's top (z < 0), i.e. lost through it
  overflow     neighbour candidates dropped by the fixed-capacity neighbour search, summed over the episode
  rejected     policy steps with a refused move (informational: random actions often hit the rules)
  at_edge      (informational) the largest number of valid particles on a side face within the floor's film
               (z <= FLOOR_FILM): spilled water that slid along the frictionless floor to the simulated floor's
               edge, where the clamp holds it (on SoftGym's unbounded floor it would slide on)
  wall_hits    (informational) the largest number of valid particles on a side face above the film: water
               flung into the face and stopped there in flight (it would fly on in SoftGym)

"On a face": within EDGE = 1.1 mm of it (the clamp's per-particle inset and 0.1 mm). The side faces lie over
0.8 m from the target box, and the move rules keep the pouring box 5 cm inside them and above the ground, so
water held there stays outside both boxes unless something carries it back in, which `returned` counts
(BUILD_NOTES "Simulator": the fluid domain).

and prints a table of the totals (episodes with any fault, and the sums) with the hardware, the sizes and the
seconds (compile apart). Zero episodes with nan, outside, returned, below or overflow is the bar. `--out` writes JSON.
"""

from __future__ import annotations

import json
import platform
import time

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs
from dense6d_jax import overrides
from dense6d_jax.sim import pbf as pbf_lib
from experiments import cli

FAULTS = ("nan", "outside", "returned", "below", "overflow")
INFO = ("at_edge", "wall_hits")
# m: a particle this close to a face of the fluid domain is held there by the solver's clamp (whose per-particle
# inset, sim.pbf.DOMAIN_INSET, is below 1 mm)
EDGE = pbf_lib.DOMAIN_INSET + 1e-4
# m above the ground: the floor's film at a side face of the domain, three rest distances (a puddle three
# particles deep against the edge; water resting on the ground sits one collision radius, 9 mm, up). A particle
# on a side face above it met the face in flight.
FLOOR_FILM = 3 * pbf_lib.PBFParams().rest_distance


def face_masks(state, lo, hi):
  """Per valid particle (P,) bool: (beyond a face of [lo, hi] or on its top face, on a side (x or y) face)."""
  pos, valid = state.fluid.pos, state.fluid.valid
  beyond = jnp.any((pos < lo) | (pos > hi), axis=-1)
  top = pos[:, 2] >= hi[2] - EDGE
  side = jnp.any((pos[:, :2] <= lo[:2] + EDGE) | (pos[:, :2] >= hi[:2] - EDGE), axis=-1)
  return valid & (beyond | top), valid & side & ~beyond & ~top


def state_faults(state, lo, hi):
  """(any non-finite position or velocity, particles that left the world, particles below z = 0, particles on a
  side face within the floor's film, particles on a side face above it) of one state, as () int32 arrays,
  counting valid particles only (see the module docstring)."""
  pos, vel, valid = state.fluid.pos, state.fluid.vel, state.fluid.valid
  finite = jnp.all(jnp.isfinite(pos) & jnp.isfinite(vel), axis=-1) | ~valid
  out, side = face_masks(state, lo, hi)
  film = pos[:, 2] <= FLOOR_FILM
  below = valid & (pos[:, 2] < 0.0)
  count = lambda m: jnp.sum(m, dtype=jnp.int32)
  return ((~jnp.all(finite)).astype(jnp.int32), count(out), count(below), count(side & film),
          count(side & ~film))


def returned_count(env, state, touched):
  """Valid particles in the target or the pouring box (`env.water_in_boxes`) among those `touched` (P,) bool."""
  in_target, in_tool = env.water_in_boxes(state)
  return jnp.sum(state.fluid.valid & touched & (in_target | in_tool), dtype=jnp.int32)


def random_rollout(env, key, steps: int, hold: int, probe, probe_init=None):
  """Episode ``key``: reset from sampled params, then `steps` policy steps of uniform random actions over the
  action box, each held `hold` steps. Returns (reset state, final state, ``probe(state)`` after every step, stacked
  over steps). Episode i of `run` is this with key fold_in(PRNGKey(seed), i). With ``probe_init(reset state)``,
  the probe carries a state of its own: ``probe(state, carry) -> (out, carry)``."""
  cfg = env.config
  bound = jnp.asarray([cfg.translation_bound] * 3 + [cfg.rotation_bound] * 3, jnp.float32) * cfg.action_repeat
  k_params, k_act = jax.random.split(key)
  state0 = env.reset(k_params)

  carried = probe_init is not None

  def body(carry, t):
    st, key, action, pc = carry
    k_new, key = jax.random.split(key)
    fresh = jax.random.uniform(k_new, (6,), minval=-1.0, maxval=1.0) * bound
    action = jnp.where(t % hold == 0, fresh, action)
    st = env.step(st, action)
    out, pc = probe(st, pc) if carried else (probe(st), pc)
    return (st, key, action, pc), out

  pc0 = probe_init(state0) if carried else ()
  (state, _, _, _), out = jax.lax.scan(body, (state0, k_act, jnp.zeros(6, jnp.float32), pc0), jnp.arange(steps))
  return state0, state, out


def make_episode(env, steps: int, hold: int, domain=None):
  """key -> per-episode fault counts (dict of () arrays): reset from sampled params, `steps` random actions.

  domain: ((3,), (3,)) world box a particle must stay in; default the fluid domain of the env's PBFParams.
  """
  if domain is None:
    pbf = env.config.pbf_params()
    domain = (pbf.domain_lo, pbf.domain_hi)
  lo, hi = jnp.asarray(domain[0], jnp.float32), jnp.asarray(domain[1], jnp.float32)
  faults = lambda state: state_faults(state, lo, hi)
  touched_now = lambda state: face_masks(state, lo, hi)[1]

  def probe(st, touched):  # touched: (P,) particles that have met a side face so far
    touched = touched | touched_now(st)
    m = st.metrics
    return (*faults(st), returned_count(env, st, touched), m["overflow"], m["rejected"], m["performance"]), touched

  def episode(key):
    state0, state, (n, o, b, e, w, r, overflow, rejected, perf) = random_rollout(
        env, key, steps, hold, probe, touched_now)
    n0, o0, b0, e0, w0 = faults(state0)  # after the settle steps of reset
    r0 = returned_count(env, state0, touched_now(state0))
    mx = lambda a0, a: jnp.maximum(a0, jnp.max(a))
    return {"nan": n0 + jnp.sum(n), "outside": mx(o0, o), "returned": mx(r0, r), "below": mx(b0, b),
            "overflow": jnp.sum(overflow), "at_edge": mx(e0, e), "wall_hits": mx(w0, w),
            "rejected": jnp.sum(rejected > 0), "performance": perf[-1], "num_water": state.params.num_water}

  return episode


def run(env, episodes: int, batch: int, steps: int, hold: int, seed: int, log=print,
        episode_ids=None) -> dict:
  """Rolls out `episodes` random-action episodes, `batch` at a time; returns totals and timings.

  Episode i is the one keyed fold_in(PRNGKey(seed), i), so any episode can be replayed alone: `episode_ids`
  (a sequence of ints) runs those episodes instead of 0 .. episodes - 1, and the result names the faulty
  episodes by this index (`faulty_episodes`, the first 50 of each fault).
  """
  ids = np.arange(episodes) if episode_ids is None else np.asarray(list(episode_ids), np.int64)
  episodes = len(ids)
  if episodes < 1 or batch < 1 or steps < 1 or hold < 1 or np.any(ids < 0):
    raise ValueError(f"episodes, batch, steps and hold must be positive and episode ids non-negative, got "
                     f"{episodes}, {batch}, {steps}, {hold}, ids {ids[:5].tolist()}...")
  batch = min(batch, episodes)
  fn = jax.jit(jax.vmap(make_episode(env, steps, hold)))
  base = jax.random.PRNGKey(seed)
  padded = np.concatenate([ids, np.full(batch, ids[-1])])  # the last call computes a full batch
  keys_of = lambda start: jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(padded[start:start + batch]))
  t0 = time.perf_counter()
  compiled = fn.lower(keys_of(0)).compile()
  compile_s = time.perf_counter() - t0
  per_ep = {k: [] for k in (*FAULTS, *INFO, "rejected", "performance", "num_water")}
  t0 = time.perf_counter()
  done = 0
  while done < episodes:
    out = jax.device_get(compiled(keys_of(done)))
    take = min(batch, episodes - done)  # the last call computes a full batch; the extra episodes are dropped
    for k in per_ep:
      per_ep[k].append(np.asarray(out[k])[:take])
    done += take
    el = time.perf_counter() - t0
    faulty = ", ".join(f"{k} {int(sum((np.asarray(v) > 0).sum() for v in per_ep[k]))}" for k in FAULTS)
    log(f"{done}/{episodes} episodes | {done / el:.1f} episodes/s | elapsed {el:.1f}s | episodes with {faulty}")
  run_s = time.perf_counter() - t0
  per_ep = {k: np.concatenate(v) for k, v in per_ep.items()}
  res = {
      "episodes": episodes, "batch": batch, "steps": steps, "hold": hold, "seed": seed,
      "num_particles": env.config.num_particles, "water_dim_range": list(env.config.water_dim_range),
      "mean_water": float(per_ep["num_water"].mean()), "compile_s": round(compile_s, 2),
      "run_s": round(run_s, 2), "episodes_per_s": round(episodes / run_s, 2),
      "env_steps_per_s": round(episodes * steps / run_s, 1),
      "mean_final_performance": float(per_ep["performance"].mean()),
      "episodes_with_rejection": int((per_ep["rejected"] > 0).sum()),
      **{f"episodes_with_{k}": int((per_ep[k] > 0).sum()) for k in INFO},
      **{f"max_{k}": int(per_ep[k].max()) for k in INFO},
      "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
      "jax": jax.__version__, "host": platform.processor() or platform.machine(),
  }
  for k in FAULTS:
    res[f"episodes_with_{k}"] = int((per_ep[k] > 0).sum())
    res.setdefault("faulty_episodes", {})[k] = [int(i) for i in ids[per_ep[k] > 0][:50]]
    res[f"total_{k}"] = int(per_ep[k].sum()) if k in ("nan", "overflow") else int(per_ep[k].max(initial=0))
  res["ok"] = all(res[f"episodes_with_{k}"] == 0 for k in FAULTS)
  return res


def render(res: dict) -> str:
  rows = [f"| {k} | {res[f'episodes_with_{k}']} | {res[f'total_{k}']} |" for k in FAULTS]
  head = (f"{res['episodes']} episodes x {res['steps']} policy steps (actions held {res['hold']}), "
          f"{res['num_particles']} particle slots (mean {res['mean_water']:.0f} water), batch {res['batch']}, "
          f"{res['device']} ({res['backend']}, jax {res['jax']}): compile {res['compile_s']} s, run "
          f"{res['run_s']} s ({res['episodes_per_s']} episodes/s); "
          f"{res['episodes_with_rejection']} episodes had a refused move; informational: "
          f"{res['episodes_with_at_edge']} had spilled water at the floor's edge (at most {res['max_at_edge']} "
          f"particles), {res['episodes_with_wall_hits']} water stopped by a side face in flight (at most "
          f"{res['max_wall_hits']})")
  return "\n".join([head, "", "| fault | episodes with it | total (nan, overflow: sum; outside, returned, below: max) |",
                    "|---|---|---|", *rows, "",
                    *[f"episodes with {k}: {v}" for k, v in res.get("faulty_episodes", {}).items() if v],
                    "PASS: no faults" if res["ok"] else "FAIL: faults above"])


def define_flags() -> dict:
  """The CLI's flags on absl's global FLAGS, defined only when run as a program (so importing this module, as
  the tests do beside other entry points, defines none)."""
  return {
      "episodes": flags.DEFINE_integer("episodes", 10_000, "episodes in all"),
      "batch": flags.DEFINE_integer("batch", 1000, "episodes per jitted, vmapped call"),
      "steps": flags.DEFINE_integer("steps", None, "policy steps per episode (default: the env's episode_length)"),
      "hold": flags.DEFINE_integer("hold", 10, "policy steps each random action is held before it is redrawn"),
      "seed": flags.DEFINE_integer("seed", 0, "episode i uses fold_in(PRNGKey(seed), i)"),
      "env": flags.DEFINE_multi_string("env", [], "env config override key=value (repeatable; Python literal "
                                       "values; `pbf.<name>` or a PBF field's own name for the fluid's)"),
      "episode_ids": flags.DEFINE_list("episode_ids", None, "run only these episodes (indices as the result's "
                                       "faulty_episodes names them), e.g. to replay them on a CPU"),
      "out": flags.DEFINE_string("out", None, "optional JSON path for the results"),
  }


def main(fl: dict):
  env = envs.make("pour_water", **overrides.parse(fl["env"].value))
  steps = fl["steps"].value or env.config.episode_length
  ids = None if fl["episode_ids"].value is None else [int(i) for i in fl["episode_ids"].value]
  res = run(env, fl["episodes"].value, fl["batch"].value, steps, fl["hold"].value, fl["seed"].value,
            episode_ids=ids)
  print(render(res), flush=True)
  if fl["out"].value:
    with open(fl["out"].value, "w") as f:
      json.dump(res, f, indent=1)


if __name__ == "__main__":
  _FLAGS = define_flags()
  cli.app_run(lambda argv: main(_FLAGS))
