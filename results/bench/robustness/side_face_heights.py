import sys, jax, jax.numpy as jnp, numpy as np
from benchmarks import robustness as R
from dense6d_jax import envs
ids = [int(i) for i in sys.argv[1].split(",")]
seed = 4242
env = envs.make("pour_water")
pbf = env.config.pbf_params()
lo, hi = jnp.asarray(pbf.domain_lo), jnp.asarray(pbf.domain_hi)
def probe(st):
  pos, valid = st.fluid.pos, st.fluid.valid
  side = jnp.any((pos[:, :2] <= lo[:2] + R.EDGE) | (pos[:, :2] >= hi[:2] - R.EDGE), axis=-1) & valid
  top = (pos[:, 2] >= hi[2] - R.EDGE) & valid
  zmax = jnp.max(jnp.where(side, pos[:, 2], -1.0))
  high = side & (pos[:, 2] > R.FLOOR_FILM)
  return jnp.sum(side), zmax, jnp.sum(high), jnp.sum(top), jnp.max(jnp.where(valid, pos[:, 2], -1.0))
fn = jax.jit(lambda k: R.random_rollout(env, k, env.config.episode_length, 10, probe)[2])
base = jax.random.PRNGKey(seed)
for i in ids:
  side, zmax, high, top, zall = jax.device_get(fn(jax.random.fold_in(base, i)))
  t_hi = np.flatnonzero(high > 0)
  print(f"episode {i}: max side {side.max()}, max z at a side face {zmax.max():.4f} m, steps with high side {len(t_hi)} "
        f"(first {t_hi[:5].tolist()}), max high {high.max()}, top {top.max()}, highest particle {zall.max():.3f} m")
  for t in t_hi[:8]:
    print(f"  step {t}: side {side[t]} high {high[t]} zmax {zmax[t]:.4f}")
