"""benchmarks.robustness: its per-episode counts equal a step-by-step recount in NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import robustness
from dense6d_jax import envs

TINY = dict(num_particles=108, water_dim_range=(3, 3), settle_steps=10, unroll_walls=False)


def _recount(env, key, steps, hold, lo, hi):
  """The same episode as `make_episode`, stepped one policy step at a time, counted in float64 NumPy."""
  cfg = env.config
  bound = np.array([cfg.translation_bound] * 3 + [cfg.rotation_bound] * 3, np.float32) * cfg.action_repeat
  k_params, key = jax.random.split(key)
  state = env.reset(k_params)
  step = jax.jit(env.step)
  action = jnp.zeros(6, jnp.float32)
  counts = {"nan": 0, "outside": 0, "below": 0, "overflow": 0, "rejected": 0, "at_edge": 0, "wall_hits": 0,
            "returned": 0}
  touched = np.zeros(env.config.num_particles, bool)

  def count(st):
    pos, vel, valid = (np.asarray(a, np.float64) for a in (st.fluid.pos, st.fluid.vel, st.fluid.valid))
    valid = valid.astype(bool)
    finite = np.all(np.isfinite(pos) & np.isfinite(vel), axis=-1) | ~valid
    counts["nan"] += int(not finite.all())
    e, film = robustness.EDGE, robustness.FLOOR_FILM
    in_target, in_tool = (np.asarray(m) for m in env.water_in_boxes(st))
    per = {"outside": 0, "at_edge": 0, "wall_hits": 0, "returned": 0}
    for i in np.flatnonzero(valid):  # particle by particle, as the docstring words it
      x = pos[i]
      beyond = any(x[d] < lo[d] or x[d] > hi[d] for d in range(3))
      top = x[2] >= hi[2] - e
      side = (not beyond and not top) and any(x[d] <= lo[d] + e or x[d] >= hi[d] - e for d in range(2))
      touched[i] |= side
      per["outside"] += int(beyond or top)
      per["at_edge"] += int(side and x[2] <= film)
      per["wall_hits"] += int(side and x[2] > film)
      per["returned"] += int(touched[i] and (in_target[i] or in_tool[i]))
    for k, v in per.items():
      counts[k] = max(counts[k], v)

  count(state)
  for t in range(steps):
    k_new, key = jax.random.split(key)
    if t % hold == 0:
      action = jax.random.uniform(k_new, (6,), minval=-1.0, maxval=1.0) * bound
    state = step(state, action)
    count(state)
    counts["overflow"] += int(state.metrics["overflow"])
    counts["rejected"] += int(state.metrics["rejected"] > 0)
  return counts, float(state.metrics["performance"])


@pytest.mark.slow
def test_counts_match_a_stepwise_recount():
  env = envs.make("pour_water", **TINY)
  # A domain whose top cuts through the settled water, so "outside" counts a known, nonzero number.
  lo, hi = np.array([-1.0, -1.0, -0.05]), np.array([2.5, 1.0, 0.05])
  steps, hold = 3, 2
  fn = jax.jit(jax.vmap(robustness.make_episode(env, steps, hold, domain=(lo, hi))))
  keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
  out = jax.device_get(fn(keys))
  for i in range(2):
    want, perf = _recount(env, keys[i], steps, hold, lo, hi)
    assert want["outside"] > 0
    for k, v in want.items():
      assert int(out[k][i]) == v, (k, i)
    np.testing.assert_allclose(out["performance"][i], perf, atol=1e-6)


def test_run_totals_and_bad_input():
  env = envs.make("pour_water", **TINY)
  res = robustness.run(env, episodes=3, batch=2, steps=2, hold=1, seed=0, log=lambda s: None)
  assert res["episodes"] == 3 and res["batch"] == 2
  assert res["ok"] is True  # the default fluid domain: no particle leaves it in 2 steps of a tiny box
  assert "| nan | 0 | 0 |" in robustness.render(res)
  with pytest.raises(ValueError, match="positive"):
    robustness.run(env, episodes=0, batch=2, steps=2, hold=1, seed=0)


def test_episode_ids_replay_the_same_episodes():
  env = envs.make("pour_water", **TINY)
  full = robustness.run(env, episodes=2, batch=2, steps=2, hold=1, seed=0, log=lambda s: None)
  again = robustness.run(env, episodes=0, batch=2, steps=2, hold=1, seed=0, log=lambda s: None, episode_ids=[1, 0])
  assert again["episodes"] == 2
  np.testing.assert_allclose(again["mean_final_performance"], full["mean_final_performance"], atol=1e-6)
  assert again["faulty_episodes"] == {k: [] for k in robustness.FAULTS}
  with pytest.raises(ValueError, match="non-negative"):
    robustness.run(env, episodes=0, batch=2, steps=2, hold=1, seed=0, episode_ids=[-1])


@pytest.mark.slow  # > 12 s on the 2-core CI machine
def test_a_particle_held_on_a_face_of_the_domain_is_classified_by_where_it_is_held():
  env = envs.make("pour_water", **TINY)
  state = env.reset(jax.random.PRNGKey(0))
  pbf = env.config.pbf_params()
  lo, hi = jnp.asarray(pbf.domain_lo, jnp.float32), jnp.asarray(pbf.domain_hi, jnp.float32)
  faults = lambda st: [int(v) for v in robustness.state_faults(st, lo, hi)]  # nan, outside, below, at_edge, wall_hits
  assert faults(state) == [0, 0, 0, 0, 0]
  i = int(np.argmax(np.asarray(state.fluid.valid)))
  moved = lambda xyz: state.replace(fluid=state.fluid.replace(pos=state.fluid.pos.at[i].set(jnp.asarray(xyz))))
  assert faults(moved([hi[0], 0.0, 0.01])) == [0, 0, 0, 1, 0]   # on the +x face where the clamp holds it, on the floor
  assert faults(moved([hi[0], 0.0, 0.5])) == [0, 0, 0, 0, 1]    # on it 0.5 m up: stopped in flight
  assert faults(moved([0.3, 0.0, hi[2]])) == [0, 1, 0, 0, 0]    # on the top face: left the world
  assert faults(moved([hi[0] - 2 * robustness.EDGE, 0.0, 0.01])) == [0, 0, 0, 0, 0]  # near a face, not on it
  bad = state.replace(fluid=state.fluid.replace(vel=state.fluid.vel.at[i, 2].set(jnp.nan)))
  assert faults(bad)[0] == 1
def test_state_faults_classify_placed_particles():
  # One particle in each class of the module docstring, placed by hand in the default fluid domain.
  class Fluid:  # the fields state_faults reads
    pass

  lo, hi = jnp.array([-1.0, -1.0, -0.05]), jnp.array([2.5, 1.0, 2.0])
  e, film = robustness.EDGE, robustness.FLOOR_FILM
  pos = np.array([
      [0.3, 0.0, 0.2],                 # inside: nothing
      [-1.5, 0.0, 0.1],                # beyond the -x face: outside
      [0.0, 1.5, 0.0],                 # beyond the +y face at floor height: outside, not at the edge
      [0.2, 0.1, 2.0 - e / 2],         # on the top face: outside
      [0.5, 1.0 - e / 2, 0.3],         # on the +y face, 0.3 m up (stopped in flight): outside
      [-1.0 + e / 2, 0.2, film / 2],   # on the -x face in the floor's film: at the edge
      [0.4, -1.0 + e / 2, film + 1e-3],  # on the -y face just above the film: outside
      [0.1, 0.1, -0.01],               # below the ground
      [0.5, 1.0, 1.0],                 # on a face but not a valid slot: ignored
      [np.nan, 0.0, 0.5],              # non-finite
  ], np.float32)
  valid = np.ones(len(pos), bool)
  valid[8] = False
  fluid = Fluid()
  fluid.pos, fluid.vel, fluid.valid = jnp.asarray(pos), jnp.zeros_like(jnp.asarray(pos)), jnp.asarray(valid)
  state = type("S", (), {"fluid": fluid})()
  nan, outside, below, at_edge, wall_hits = (int(v) for v in robustness.state_faults(state, lo, hi))
  assert (nan, outside, below, at_edge, wall_hits) == (1, 3, 1, 1, 2)


@pytest.mark.slow  # ~21 s on 2 cores; a benchmark's bookkeeping
def test_returned_counts_touched_particles_in_either_box():
  env = envs.make("pour_water", **TINY)
  state = env.reset(jax.random.PRNGKey(5))
  valid = np.asarray(state.fluid.valid)
  in_target, in_tool = (np.asarray(m) for m in env.water_in_boxes(state))
  assert not in_target[valid].any() and in_tool[valid].all()  # at reset all water is in the pouring box
  a, b, c, d = np.flatnonzero(valid)[:4]
  p = state.params
  pos = np.asarray(state.fluid.pos).copy()
  pos[b] = [float(p.target_x), 0.0, float(p.target_size[2]) / 2]  # moved into the target box
  pos[c] = [-0.9, 0.9, 0.01]                                       # moved onto the floor, far from both boxes
  state = state.replace(fluid=state.fluid.replace(pos=jnp.asarray(pos)))
  touched = np.zeros(len(valid), bool)
  touched[[a, b, c]] = True  # d untouched, in the pouring box: not counted
  assert int(robustness.returned_count(env, state, jnp.asarray(touched))) == 2  # a (pouring box), b (target)
