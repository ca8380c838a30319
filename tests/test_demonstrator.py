"""The scripted demonstrator pours: > 75% of the water into the target on several small configs."""

import jax
import numpy as np

from dense6d_jax import envs
from dense6d_jax.envs.pour_water import demonstrator


def test_demonstrator_pours_small_configs():
  env = envs.make("pour_water", water_dim_range=(3, 4), num_particles=256, settle_steps=50)
  keys = jax.random.split(jax.random.PRNGKey(0), 3)

  def one(key):
    st = env.reset(key)
    st, m = env.rollout(st, demonstrator.act, demonstrator.init(st), env.config.episode_length)
    return m

  m = jax.jit(jax.vmap(one))(keys)
  perf = np.asarray(m["performance"][:, -1])
  assert np.all(perf > 0.75), perf
  assert np.all(np.asarray(m["success"][:, -1]) == 1.0)
  assert float(np.max(m["nan"])) == 0.0 and float(np.sum(m["rejected"])) == 0.0


def test_demonstrator_is_pure_and_vmappable():
  env = envs.make("pour_water", water_dim_range=(3, 3), num_particles=108, settle_steps=0)
  states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), 2))
  ds = jax.vmap(demonstrator.init)(states)
  a1, d1 = jax.jit(jax.vmap(demonstrator.act))(states, ds)
  a2, d2 = jax.vmap(demonstrator.act)(states, ds)
  np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
  assert a1.shape == (2, 6) and a1.dtype == np.float32
  bound = np.asarray(env._bound)
  assert np.all(np.abs(np.asarray(a1)) <= bound + 1e-6)
  # 3-DoF: only t_x, t_z, r_y are used
  np.testing.assert_array_equal(np.asarray(a1)[:, [1, 3, 5]], 0.0)
