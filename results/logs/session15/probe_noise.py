"""Success of the noisy rise_first demonstrator at the quick scale, per noise std (train seeds 0..24)."""
import sys, time
import jax, jax.numpy as jnp, numpy as np
from dense6d_jax import envs
from dense6d_jax.data import collect
from dense6d_jax.envs.pour_water import demonstrator as demo_lib
env = envs.make("pour_water", water_dim_range=(4, 4), num_particles=256)
demo = demo_lib.get("rise_first")
for sig in [float(x) for x in sys.argv[1:]]:
  cfg = collect.CollectConfig(num_points=256, action_noise=sig, batch_size=25)
  f = jax.jit(jax.vmap(collect._episode_fn(env, demo, cfg)))
  t0 = time.perf_counter()
  rec = jax.device_get(f(jnp.arange(25, dtype=jnp.int32)))
  d = rec["executed"] - rec["action"]
  print(f"std {sig}: success {rec['success'].mean():.2f} perf {rec['performance'].mean():.3f} "
        f"rejected steps {rec['rejected'].mean():.3f} noise std x/z {d[...,0].std():.4f}/{d[...,2].std():.4f} "
        f"({time.perf_counter()-t0:.0f}s)", flush=True)
