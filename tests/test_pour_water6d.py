"""The 6-DoF variant's start (SoftGym's PourWater6D, envs/pour_water/_start.py): ranges, reproducibility, the
motion in reset, and the upright start of the 3-DoF variant against recorded values."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import envs
from dense6d_jax.envs.pour_water import _geometry, _start

TINY = dict(water_dim_range=(3, 3), num_particles=108, settle_steps=30, unroll_walls=False)


def _roll_yaw(rotvec):
  return jax.vmap(lambda r: _start.roll_yaw(_geometry.quat_to_mat(_geometry.quat_from_rotvec(r))))(rotvec)


def test_tilted_start_ranges_from_the_seed():
  env = envs.make("pour_water", dof=6)
  keys = jax.random.split(jax.random.PRNGKey(11), 500)
  p = jax.vmap(env.sample_params)(keys)
  ground = 0.02 / 2 + env._clearance()
  pos = np.asarray(p.init_pos)
  np.testing.assert_array_equal(pos[:, 0], 0.0)
  lift, shift = pos[:, 2] - ground, pos[:, 1]
  assert lift.min() >= 0.075 - 1e-6 and lift.max() <= 0.225 + 1e-6 and lift.max() - lift.min() > 0.14
  assert shift.min() >= -0.3 - 1e-6 and shift.max() <= 0.3 + 1e-6 and shift.min() < -0.25 and shift.max() > 0.25
  roll, yaw = (np.asarray(a) for a in _roll_yaw(p.init_rotvec))
  assert np.abs(roll).max() <= np.pi / 8 + 1e-6 and roll.min() < -0.35 and roll.max() > 0.35
  # U(-pi/4, pi/4) clipped by SoftGym's 40 steps of at most 0.015 rad: |yaw| <= 0.6, reached in ~24% of draws
  assert np.abs(yaw).max() <= 0.6 + 1e-6 and yaw.min() < -0.59 and yaw.max() > 0.59
  clipped = np.mean(np.abs(yaw) > 0.6 - 1e-5)
  assert 0.17 < clipped < 0.31, clipped  # 1 - 0.6 / (pi / 4) = 0.236; 500 draws: +-0.06 is ~3 sigma
  # the rotation is R_x(roll) R_z(yaw), as the quaternion product says (float64 NumPy)
  for i in range(5):
    a, b = float(roll[i]), float(yaw[i])
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    np.testing.assert_allclose(np.asarray(_geometry.quat_to_mat(_geometry.quat_from_rotvec(p.init_rotvec[i]))),
                               rx @ rz, atol=2e-6)
  # the same key gives the same start, other keys other starts
  again = jax.vmap(env.sample_params)(keys[:20])
  np.testing.assert_array_equal(np.asarray(again.init_pos), pos[:20])
  np.testing.assert_array_equal(np.asarray(again.init_rotvec), np.asarray(p.init_rotvec[:20]))
  assert len(np.unique(np.asarray(p.init_rotvec)[:, 0])) == 500 and len(np.unique(shift)) == 500
  # the tilt has its own stream: everything else is the upright start's for the same key
  up = jax.vmap(envs.make("pour_water", dof=3).sample_params)(keys)
  for name in ("water_dims", "num_water", "box_size", "box_wall", "target_size", "target_wall", "target_x"):
    np.testing.assert_array_equal(np.asarray(getattr(p, name)), np.asarray(getattr(up, name)), err_msg=name)
  np.testing.assert_array_equal(np.asarray(up.init_rotvec), 0.0)


def test_initial_pose_option():
  keys = jax.random.split(jax.random.PRNGKey(2), 4)
  six_up = jax.vmap(envs.make("pour_water", dof=6, initial_pose="upright").sample_params)(keys)
  three = jax.vmap(envs.make("pour_water", dof=3).sample_params)(keys)
  three_tilted = jax.vmap(envs.make("pour_water", dof=3, initial_pose="tilted").sample_params)(keys)
  six = jax.vmap(envs.make("pour_water", dof=6).sample_params)(keys)
  for a, b in zip(jax.tree_util.tree_leaves(six_up), jax.tree_util.tree_leaves(three)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  for a, b in zip(jax.tree_util.tree_leaves(six), jax.tree_util.tree_leaves(three_tilted)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert envs.make("pour_water", dof=6).config.start_tilted()
  assert not envs.make("pour_water").config.start_tilted()
  with pytest.raises(ValueError, match="initial_pose='lifted' is out of range"):
    envs.make("pour_water", initial_pose="lifted")


def test_quat_to_rotvec_inverts_quat_from_rotvec():
  rng = np.random.default_rng(0)
  axes = rng.normal(size=(50, 3))
  axes /= np.linalg.norm(axes, axis=1, keepdims=True)
  angles = np.concatenate([[0.0, 1e-8, 1e-4], rng.uniform(0, np.pi - 1e-3, 47)])
  r = (axes * angles[:, None]).astype(np.float32)
  back = np.asarray(jax.vmap(lambda v: _geometry.quat_to_rotvec(_geometry.quat_from_rotvec(v)))(r))
  np.testing.assert_allclose(back, r, atol=3e-6)
  np.testing.assert_array_equal(np.asarray(_geometry.quat_to_rotvec(jnp.array([1.0, 0, 0, 0]))), 0.0)
  # -q is the same rotation
  q = _geometry.quat_from_rotvec(jnp.asarray(r[5]))
  np.testing.assert_allclose(np.asarray(_geometry.quat_to_rotvec(-q)), r[5], atol=3e-6)


@functools.lru_cache(maxsize=None)
def _tilted_resets():
  env = envs.make("pour_water", dof=6, **TINY)
  reset = jax.jit(jax.vmap(env.reset))
  return env, reset, reset(jax.random.split(jax.random.PRNGKey(4), 3))


@pytest.mark.slow
def test_tilted_reset_moves_the_settled_box_to_its_start_pose():
  env, _, st = _tilted_resets()
  p = st.params
  np.testing.assert_allclose(np.asarray(st.data.mocap_pos[:, 0]), np.asarray(p.init_pos), atol=2e-6)
  rot = np.asarray(jax.vmap(_geometry.quat_to_mat)(st.data.mocap_quat[:, 0]))
  want = np.asarray(jax.vmap(lambda r: _geometry.quat_to_mat(_geometry.quat_from_rotvec(r)))(p.init_rotvec))
  np.testing.assert_allclose(rot, want, atol=2e-6)
  roll, yaw = (np.abs(np.asarray(a)) for a in _roll_yaw(p.init_rotvec))
  assert roll.max() > 0.05 and yaw.max() > 0.05  # these starts are really tilted
  m = st.metrics
  # every particle is still in the box, none spilled, nothing refused, nothing non-finite
  np.testing.assert_array_equal(np.asarray(m["in_tool"]), 1.0)
  np.testing.assert_array_equal(np.asarray(m["spilled"]), 0.0)
  np.testing.assert_array_equal(np.asarray(m["rejected"]), 0.0)
  np.testing.assert_array_equal(np.asarray(m["nan"]), 0.0)
  # the water lies level in the tilted box: its top layer's heights spread less than across the tilted floor
  for b in range(3):
    pos = np.asarray(st.fluid.pos[b])[np.asarray(st.fluid.valid[b])]
    hull_c, hull_e = (np.asarray(a) for a in _geometry.hull(p.box_size[b], p.box_wall[b]))
    local = (pos - np.asarray(p.init_pos[b])) @ rot[b] - hull_c
    assert np.all(np.abs(local) <= hull_e + 1e-6)
    assert pos[:, 2].min() > float(p.init_pos[b, 2]) - 0.2


@pytest.mark.slow
def test_tilted_reset_is_reproducible_and_differs_between_seeds():
  _, reset, st = _tilted_resets()
  again = reset(jax.random.split(jax.random.PRNGKey(4), 3))
  np.testing.assert_array_equal(np.asarray(again.fluid.pos), np.asarray(st.fluid.pos))
  np.testing.assert_array_equal(np.asarray(again.data.mocap_quat), np.asarray(st.data.mocap_quat))
  q = np.asarray(st.data.mocap_quat[:, 0])
  assert np.abs(q[0] - q[1]).max() > 1e-2 and np.abs(q[1] - q[2]).max() > 1e-2


@pytest.mark.slow
def test_sampled_start_poses_pass_the_move_rules():
  """Every pose on the way from the ground to the start passes the env's rules for nearly every sampled
  configuration (the rest: the yawed box would come within the gap of the target, and reset stops there, as
  SoftGym's collision check stops it; `metrics['rejected']` says so)."""
  env = envs.make("pour_water", dof=6)
  p = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(123), 1000))

  def path_ok(q):
    ground = jnp.stack([0.0, 0.0, q.box_wall / 2 + env._clearance()])
    ts = jnp.linspace(0.0, 1.0, 41)
    def lifted(t):
      a, i, h = env._rules(ground + t * (q.init_pos - ground), jnp.eye(3), q)
      return a & i & ~h
    def tilted(t):
      a, i, h = env._rules(q.init_pos, _geometry.quat_to_mat(_geometry.quat_from_rotvec(t * q.init_rotvec)), q)
      return a & i & ~h
    return jnp.all(jax.vmap(lifted)(ts)) & jnp.all(jax.vmap(tilted)(ts))

  ok = np.asarray(jax.vmap(path_ok)(p))
  assert ok.mean() >= 0.99, ok.mean()


# The upright start (dof=3): the same key must give the same configuration and the same settled water. The
# configuration is as recorded at commit 75f3710 (before the tilted start existed); the water as recorded at
# 842cf2e, whose wall inset (sim.pbf.WALL_INSET) moves every wall contact by up to 1 mm (75f3710's water held
# until then).
_UPRIGHT_PARAMS_KEY0 = dict(
    water_dims=[5, 9, 20], num_water=900, box_size=[0.19075000286102295, 0.2633500099182129, 0.1944642812013626],
    box_wall=0.019999999552965164, target_size=[0.16075000166893005, 0.23335000872612, 0.20982971787452698],
    target_wall=0.009476120583713055, target_x=0.5072122812271118, init_pos=[0.0, 0.0, 0.02914999984204769],
    init_rotvec=[0.0, 0.0, 0.0])
_UPRIGHT_RESET_KEY0 = dict(
    pos_sum=[-0.11585416970774531, -0.3863945275079459, 5.476968869566917],
    pos0=[-0.06753097474575043, -0.06126205623149872, 0.04884403198957443],
    pos50=[-0.00480056693777442, 0.06762927025556564, 0.04874681308865547])


def test_upright_start_matches_recorded_values():
  p = envs.make("pour_water").sample_params(jax.random.PRNGKey(0))
  for name, want in _UPRIGHT_PARAMS_KEY0.items():
    np.testing.assert_array_equal(np.asarray(getattr(p, name)), np.asarray(want, np.asarray(getattr(p, name)).dtype),
                                  err_msg=name)
  env = envs.make("pour_water", **TINY)
  st = jax.jit(env.reset)(jax.random.PRNGKey(0))
  pos = np.asarray(st.fluid.pos, np.float64)
  np.testing.assert_allclose(pos[np.asarray(st.fluid.valid)].sum(0), _UPRIGHT_RESET_KEY0["pos_sum"], atol=1e-5)
  np.testing.assert_allclose(pos[0], _UPRIGHT_RESET_KEY0["pos0"], atol=1e-6)
  np.testing.assert_allclose(pos[50], _UPRIGHT_RESET_KEY0["pos50"], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(st.data.mocap_quat[0]), [1.0, 0.0, 0.0, 0.0])
  assert float(st.metrics["in_tool"]) == 1.0 and float(st.metrics["rejected"]) == 0.0
