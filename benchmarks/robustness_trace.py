r"""Per policy step, what happens in named episodes of `benchmarks.robustness`: its neighbour overflow, the
particles held at each face of the fluid domain, the performance and the spilled fraction.

  python -m benchmarks.robustness_trace --episode_ids=3943,5933          # CPU: minutes (default env, 4000 slots)

Episode i is `benchmarks.robustness`'s episode i (key fold_in(PRNGKey(seed), i), the same random bounded actions
held ``--hold`` steps), so the episodes a GPU run names can be traced on a CPU; the pour amplifies round-off, so
another backend or batch can differ in detail. Prints one line every ``--every`` policy steps per episode, with
the densest particle (most valid partners within the kernel radius h, counted by brute force: what the
neighbour search must hold, ``max_neighbours`` of them) and where it is.
"""

from __future__ import annotations

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs, overrides
from benchmarks import robustness
from experiments import cli

_IDS = flags.DEFINE_list("episode_ids", None, "episodes to trace (indices as benchmarks.robustness names them)")
_SEED = flags.DEFINE_integer("seed", 0, "benchmarks.robustness's --seed")
_HOLD = flags.DEFINE_integer("hold", 10, "benchmarks.robustness's --hold")
_EVERY = flags.DEFINE_integer("every", 5, "print every this many policy steps")
_ENV = flags.DEFINE_multi_string("env", [], "env config override key=value, as benchmarks.robustness's --env")


def trace(env, keys, hold: int):
  """Per episode and policy step: overflow (T,), particles within robustness.EDGE of each face (T, 6: x-, y-,
  z-, x+, y+, z+), performance and spilled (T,), the densest particle's partner count (T,) and position (T, 3);
  and the water count. `robustness.random_rollout`'s actions."""
  pbf = env.config.pbf_params()
  lo, hi = jnp.asarray(pbf.domain_lo, jnp.float32), jnp.asarray(pbf.domain_hi, jnp.float32)

  def probe(st):
    p, v = st.fluid.pos, st.fluid.valid
    faces = jnp.stack([jnp.sum(v & (p[:, d] <= lo[d] + robustness.EDGE)) for d in range(3)]
                      + [jnp.sum(v & (p[:, d] >= hi[d] - robustness.EDGE)) for d in range(3)])
    d2 = jnp.sum((p[:, None] - p[None]) ** 2, -1)
    partners = jnp.sum(v[None] & (d2 < pbf.h ** 2), 1) - 1
    partners = jnp.where(v, partners, -1)
    densest = jnp.argmax(partners)
    m = st.metrics
    return m["overflow"], faces, m["performance"], m["spilled"], partners[densest], p[densest]

  def episode(key):
    state0, _, out = robustness.random_rollout(env, key, env.config.episode_length, hold, probe)
    return out, state0.params.num_water

  return jax.device_get(jax.jit(jax.vmap(episode))(keys))


def main(_):
  if not _IDS.value:
    raise app.UsageError("--episode_ids: name at least one episode")
  ids = [int(i) for i in _IDS.value]
  env = envs.make("pour_water", **overrides.parse(list(_ENV.value)))
  base = jax.random.PRNGKey(_SEED.value)
  (ov, faces, perf, spill, most, where), num_water = trace(env, jnp.stack([jax.random.fold_in(base, i) for i in ids]), _HOLD.value)
  print(f"{jax.devices()[0].device_kind} ({jax.default_backend()}, jax {jax.__version__}); faces within "
        f"{robustness.EDGE * 1e3:.1f} mm of the fluid domain's")
  for j, i in enumerate(ids):
    first = int(np.argmax(ov[j] > 0)) if ov[j].any() else -1
    print(f"episode {i}: water {num_water[j]}, overflow total {ov[j].sum()}, first overflow step {first}, "
          f"steps with overflow {(ov[j] > 0).sum()}")
    for t in range(0, len(ov[j]), _EVERY.value):
      print(f"  t={t:3d} overflow {ov[j][t]:7d} faces(x-,y-,z-,x+,y+,z+) {faces[j][t].tolist()} "
            f"perf {perf[j][t]:.3f} spilled {spill[j][t]:.3f} densest {most[j][t]:3d} partners at "
            f"{np.round(where[j][t], 3).tolist()}")


if __name__ == "__main__":
  cli.app_run(main)
