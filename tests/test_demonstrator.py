"""The scripted demonstrator pours: > 75% of the water into the target on several small configs."""

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs
from dense6d_jax.envs.pour_water import demonstrator


def test_demonstrator_pours_small_configs():
  env = envs.make("pour_water", water_dim_range=(3, 4), num_particles=256, settle_steps=50,
                  unroll_walls=False)
  keys = jax.random.split(jax.random.PRNGKey(0), 3)

  def one(key):  # like env.rollout, but also keeps the actions
    st = env.reset(key)
    def body(carry, _):
      st, ds = carry
      action, ds = demonstrator.act(st, ds)
      st = env.step(st, action)
      return (st, ds), (st.metrics, action)
    _, (m, actions) = jax.lax.scan(body, (st, demonstrator.init(st)), None, length=env.config.episode_length)
    return m, actions

  m, actions = jax.jit(jax.vmap(one))(keys)  # pure, jittable and vmappable
  perf = np.asarray(m["performance"][:, -1])
  assert np.all(perf > 0.75), perf
  assert np.all(np.asarray(m["success"][:, -1]) == 1.0)
  assert float(jnp.max(m["nan"])) == 0.0 and float(jnp.sum(m["rejected"])) == 0.0
  actions = np.asarray(actions)
  assert actions.dtype == np.float32 and actions.shape == (3, env.config.episode_length, 6)
  assert np.all(np.abs(actions) <= np.asarray(env._bound) + 1e-6)  # never relies on the env's clipping
  np.testing.assert_array_equal(actions[..., [1, 3, 5]], 0.0)  # 3-DoF: only t_x, t_z, r_y
