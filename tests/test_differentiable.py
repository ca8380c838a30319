"""Gradients through the pour (dense6d_jax.diff, envs.pour_water.surrogate): the surrogate's limit, gradients
against central finite differences in float64, checkpointed against plain, and the trajectory optimiser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import diff, envs
from dense6d_jax.envs.pour_water import surrogate

# The smallest water block (2 x 2 x 8 = 32 particles), 3-DoF, upright start; a short settle.
TINY = dict(dof=3, water_dim_range=(2, 2), num_particles=32, settle_steps=5, unroll_walls=False)


@pytest.fixture(scope="module")
def tiny():
  """(env, reset state) of the tiny config (one jitted reset for the module)."""
  env = envs.make("pour_water", **TINY)
  return env, jax.jit(env.reset_from_params)(env.sample_params(jax.random.key(3)))


def _to64(tree):
  return jax.tree.map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _float64(state):
  """(env, state) of the tiny config in float64; call under ``jax.enable_x64(True)``. The env's MJX model, the
  water, the rigid scene and the wall poses in float64 (the walls' half sizes and the metrics stay the float32
  the env builds them in: constants of the configuration, and reports)."""
  env = envs.make("pour_water", **TINY)
  return env, state.replace(fluid=_to64(state.fluid), data=_to64(state.data), params=_to64(state.params),
                            walls=_to64(state.walls).replace(half_size=state.walls.half_size))


def _actions(num_steps):
  """Moves the env does not reject from the tiny config's upright start (its target is 1 mm beyond the gap, so
  no move toward +x): up, toward -x, tilting away from the target (units: m, rad per policy step)."""
  t = np.arange(num_steps)[:, None]
  return np.concatenate([-0.01 - 0.002 * t, 0 * t, 0.03 + 0.001 * t, 0 * t, -0.02 - 0.01 * t, 0 * t], 1)


# ------------------------------------------------------------------------------------ the surrogate

def _np_box_depth(local, half):
  """Reference: inside, the distance to the nearest face; outside, minus the distance to the clamped point."""
  inside = np.all(np.abs(local) <= half, -1)
  to_face = np.min(half - np.abs(local), -1)
  to_box = np.linalg.norm(local - np.clip(local, -half, half), axis=-1)
  return np.where(inside, to_face, -to_box)


def test_box_depth_matches_the_clamp_formula_and_has_finite_gradients():
  rng = np.random.default_rng(0)
  half = np.array([0.1, 0.05, 0.2])
  local = rng.uniform(-0.4, 0.4, (500, 3))
  with jax.enable_x64(True):
    d = np.asarray(surrogate.box_depth(jnp.asarray(local), jnp.asarray(half)))
    g = jax.grad(lambda p: jnp.sum(surrogate.box_depth(p, jnp.asarray(half))))(jnp.asarray(local))
  np.testing.assert_allclose(d, _np_box_depth(local, half), rtol=0, atol=1e-15)
  assert np.all(np.isfinite(np.asarray(g)))
  # |grad d| = 1 wherever d is differentiable (a distance function); away from the box's medial planes
  away = np.abs(d) > 1e-9
  np.testing.assert_allclose(np.linalg.norm(np.asarray(g), axis=-1)[away], 1.0, atol=1e-12)


def test_surrogate_tends_to_performance_as_temperature_goes_to_zero(tiny):
  env, state = tiny
  p = state.params
  rng = np.random.default_rng(1)
  pivot, rot = (np.asarray(v) for v in env.tool_pose(state))
  hc, he = (np.asarray(v) for v in surrogate._geometry.hull(p.box_size, p.box_wall))  # pylint: disable=protected-access
  t_half = np.array([float(p.target_size[0]) / 2 + float(p.target_wall), float(p.target_size[1]) / 2
                     + float(p.target_wall), (float(p.target_size[2]) + float(p.target_wall)) / 2])
  t_center = np.array([float(p.target_x), 0.0, t_half[2]])
  n = env.config.num_particles
  # a third in the target's hull, a third in the pouring box's, a third around them (0.05-0.2 m below the ground
  # level counts as outside both), each uniform in its box
  u = rng.uniform(-0.9, 0.9, (n, 3))
  pos = np.concatenate([t_center + u[: n // 3] * t_half, pivot + (hc + u[n // 3: 2 * n // 3] * he) @ rot.T,
                        np.array([0.5, 0.0, -0.1]) + u[2 * n // 3:] * 0.1])
  state = state.replace(fluid=state.fluid.replace(pos=jnp.asarray(pos, jnp.float32), valid=jnp.ones(n, bool)))
  real = env._metrics(state, rejected=False, nan_action=False)  # pylint: disable=protected-access
  errors = []
  for tau in (1e-1, 1e-2, 1e-3, 1e-6):
    m = surrogate.smooth_metrics(env, state, tau)
    errors.append(abs(float(m["performance"]) - float(real["performance"])))
    if tau == 1e-6:  # every particle is >= 5% of a half extent from every face: each sigmoid is 0 or 1
      for k in ("performance", "spilled", "in_tool"):
        assert float(m[k]) == pytest.approx(float(real[k]), abs=1e-6), k
  assert [float(real[k]) for k in ("performance", "in_tool", "spilled")] == [10 / 32, 11 / 32, 11 / 32]
  assert errors[0] > errors[-1] and errors[-1] < 1e-6
  # with a spill weight the objective is performance - w spilled in the limit
  obj = surrogate.objective(env, state, 1e-6, spill_weight=0.5)
  assert float(obj) == pytest.approx(float(real["performance"]) - 0.5 * float(real["spilled"]), abs=1e-6)


# ------------------------------------------------------------------------------------ gradients

def test_gradient_matches_central_differences_float64(tiny):
  """Exact gradient (gradient="all") through 2 policy steps (16 simulator steps) of the tiny config in float64
  against central differences along 3 random directions. The objective is smooth but stiff here (the walls'
  projections): along one direction the central difference at eps = 1e-3 has the gradient's opposite sign, and
  its error falls from 3.3e-5 at eps = 1e-6 to 3.2e-7 at eps = 1e-7, as eps^2 (a truncation error, measured
  2026-12-19). So the check is at eps = 1e-7, where round-off is ~1e-16 |f| / eps ~ 1e-11, to 1e-4 of the
  largest derivative, and where the error at eps = 1e-6 is visible (over 1e-3 of it) it must shrink at least
  tenfold at 1e-7: the error of a wrong gradient does not shrink."""
  _, state = tiny
  num_steps = 2
  with jax.enable_x64(True):
    env, state = _float64(state)
    actions = jnp.asarray(_actions(num_steps), jnp.float64)
    f = jax.jit(lambda a: diff.pour_objective(env, state, a, temperature=0.02, spill_weight=0.5)[0])
    g = jax.jit(jax.grad(lambda a: diff.pour_objective(env, state, a, temperature=0.02, spill_weight=0.5)[0]))(
        actions)
    assert g.dtype == jnp.float64
    mask = jnp.asarray(diff.action_bound(env) > 0)
    rng = np.random.default_rng(num_steps)
    rows = []  # (g.v, fd at 1e-6, fd at 1e-7) per direction
    for _ in range(3):
      v = jnp.asarray(rng.normal(size=actions.shape)) * mask
      v = v / jnp.linalg.norm(v)
      fd = [(float(f(actions + eps * v)) - float(f(actions - eps * v))) / (2 * eps) for eps in (1e-6, 1e-7)]
      rows.append((float(jnp.sum(g * v)), *fd))
  scale = max(abs(r[2]) for r in rows)
  assert scale > 1e-4  # the objective does depend on the actions
  for gv, fd6, fd7 in rows:
    assert abs(gv - fd7) <= 1e-4 * scale, rows
    if abs(gv - fd6) > 1e-3 * scale:  # a visible truncation error shrinks as eps^2
      assert abs(gv - fd7) <= abs(gv - fd6) / 10, rows


@pytest.mark.slow
def test_checkpointed_gradient_equals_plain_and_walls_mode_keeps_the_forward(tiny):
  """Rematerialised and plain reverse mode, in float64: the two programs are fused differently by XLA and round
  differently, and this stiff rollout amplifies rounding (in float32 they differ by ~1e-3 of the gradient; in
  float64 by 5e-9, measured 2026-12-19), so they are held to 1e-7 relative."""
  _, state = tiny
  with jax.enable_x64(True):
    env, state = _float64(state)
    actions = jnp.asarray(_actions(2), jnp.float64)

    def grad(e, checkpoint):
      return jax.jit(jax.value_and_grad(lambda a: diff.pour_objective(e, state, a, checkpoint=checkpoint)[0]))(
          actions)

    (v1, g1), (v2, g2) = grad(env, True), grad(env, False)
    assert float(v1) == pytest.approx(float(v2), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=1e-7, atol=1e-10 * float(jnp.max(jnp.abs(g2))))
  env, state = tiny
  actions = jnp.asarray(_actions(2), jnp.float32)
  walls = diff.with_gradient(env, "walls")
  final_all, _ = jax.jit(lambda a: diff.replay(env, state, a))(actions)
  final_walls, _ = jax.jit(lambda a: diff.replay(walls, state, a))(actions)
  np.testing.assert_array_equal(np.asarray(final_all.fluid.pos), np.asarray(final_walls.fluid.pos))


@pytest.mark.slow
def test_replay_with_num_active_equals_the_shorter_rollout(tiny):
  env, state = tiny
  actions = jnp.asarray(_actions(3), jnp.float32)
  short, _ = jax.jit(lambda a: diff.replay(env, state, a))(actions[:2])
  masked, metrics = jax.jit(lambda a, n: diff.replay(env, state, a, num_active=n))(actions, jnp.int32(2))
  np.testing.assert_array_equal(np.asarray(short.fluid.pos), np.asarray(masked.fluid.pos))
  assert int(masked.step) == 2 and float(metrics["performance"][2]) == float(metrics["performance"][1])


def test_clip_cotangent_bounds_the_cotangent_norm():
  x = {"a": jnp.array([3.0, 4.0]), "n": jnp.int32(2)}
  g = jax.grad(lambda x: jnp.sum(diff.clip_cotangent(x, jnp.float32(1.0))["a"] * jnp.array([30.0, 40.0])),
               allow_int=True)(x)
  np.testing.assert_allclose(np.asarray(g["a"]), [0.6, 0.8], rtol=1e-6)
  g = jax.grad(lambda x: jnp.sum(diff.clip_cotangent(x, jnp.float32(100.0))["a"] * jnp.array([3.0, 4.0])),
               allow_int=True)(x)
  np.testing.assert_allclose(np.asarray(g["a"]), [3.0, 4.0], rtol=1e-6)


# ------------------------------------------------------------------------------------ the optimiser

@pytest.mark.slow
def test_optimiser_keeps_actions_in_bounds_and_raises_the_surrogate(tiny):
  env, state = tiny
  env = diff.with_gradient(env, "walls")
  bound = diff.action_bound(env)
  # start at the bound on some components, so the projection has work to do
  actions = jnp.asarray(np.clip(_actions(3) * 4, -bound, bound), jnp.float32)
  batched = jax.tree.map(lambda x: x[None], state)
  cfg = diff.TrajectoryConfig(iterations=3, learning_rate=0.2, temperature=0.05)
  res = diff.optimize(env, batched, actions[None], cfg, log=None)
  a = res["actions"]
  assert a.shape == (4, 1, 3, 6) and res["iterations"] == 3
  assert np.all(np.abs(a) <= bound * (1 + 1e-6))
  assert np.all(a[..., [1, 3, 5]] == 0)  # 3-DoF: t_y, r_x, r_z stay 0
  obj = res["history"]["objective"][:, 0]
  assert obj[-1] > obj[0]
  np.testing.assert_array_equal(a[0, 0], np.asarray(actions))



@pytest.mark.slow
def test_random_direction_baseline_takes_seeded_adam_sign_steps(tiny):
  """direction="random": Adam's first step from a zero moment is lr * sign of the direction on every active
  component (|step| = lr exactly, to float32 and Adam's eps), the same for one seed, another for another."""
  env, state = tiny
  env = diff.with_gradient(env, "walls")
  actions = jnp.asarray(_actions(3), jnp.float32)
  batched = jax.tree.map(lambda x: x[None], state)
  run = lambda seed: diff.optimize(env, batched, actions[None], diff.TrajectoryConfig(
      iterations=1, learning_rate=0.01, direction="random", seed=seed), log=None)["actions"]
  a, b, c = run(0), run(0), run(1)
  np.testing.assert_array_equal(a, b)
  bound = diff.action_bound(env)
  active = bound > 0
  step = (a[1, 0] - a[0, 0])[:, active] / bound[active]
  np.testing.assert_allclose(np.abs(step), 0.01, rtol=1e-4)
  assert np.all(a[1, 0][:, ~active] == 0)
  assert not np.array_equal(np.sign(step), np.sign((c[1, 0] - c[0, 0])[:, active]))

def test_optimize_pour_names_bad_flags_before_any_work(tmp_path, capsys):
  from experiments import optimize_pour
  out = tmp_path / "op"
  assert optimize_pour.main(["--starts=demonstrator,spin", f"--out={out}"]) == 1
  assert "unknown start 'spin'" in capsys.readouterr().err
  assert optimize_pour.main(["--learning_rate=0.01,-1", f"--out={out}"]) == 1
  assert "positive" in capsys.readouterr().err
  assert optimize_pour.main(["--learning_rate=fast", f"--out={out}"]) == 1
  assert "--learning_rate" in capsys.readouterr().err
  assert optimize_pour.main(["--direction=smoothed", "--knots=1", f"--out={out}"]) == 1
  assert "TrajectoryConfig.knots=1" in capsys.readouterr().err
  assert optimize_pour.main([f"--recheck={out}"]) == 1
  assert "no readable record.json" in capsys.readouterr().err
  assert not out.exists()


@pytest.mark.slow
def test_optimize_pour_smoothed_run_and_its_recheck(tmp_path, capsys):
  """End to end at the test preset: one smoothed iteration from the demonstrator's actions, its record, and the
  record's recheck in another program (a batch of another size) with the same configurations and actions."""
  import json
  from experiments import optimize_pour
  out = tmp_path / "op"
  assert optimize_pour.main(["--preset=test", "--num_configs=2", "--iterations=1", "--starts=demonstrator",
                             "--direction=smoothed", "--num_samples=1", "--knots=2", f"--out={out}"]) == 0
  rec = json.loads((out / "record.json").read_text())
  assert rec["trajectory_config"]["direction"] == "smoothed" and len(rec["rows"]) == 2
  assert optimize_pour.main([f"--recheck={out}"]) == 0
  check = json.loads((out / "recheck_cpu.json").read_text())
  assert [r["seed"] for r in check["rows"]] == [r["seed"] for r in rec["rows"]]
  for r, c in zip(rec["rows"], check["rows"]):
    # Iterate 0 is the demonstrator's actions: replayed here its performance is the demonstrator's closed loop
    # up to round-off (the test preset's short pour moves no water: both 0), and the surrogate of the start and
    # of the last iterate are the record's up to the round-off of another batch size over a short horizon.
    assert c["here_before"] == c["here_demonstrator"] == r["before"]
    assert c["here_surrogate_before"] > 1e-6  # a few particles near the target's hull
    np.testing.assert_allclose([c["here_surrogate_before"], c["here_surrogate_after"]],
                               [r["surrogate_before"], r["surrogate_after"]], rtol=1e-3)
  assert "| config | start | lr |" in (out / "recheck_cpu.md").read_text()
  # --replicas on a recheck: a file of its own, every sequence also over the jittered copies (the test preset's
  # short pour moves no water, so 0 there as in the one replay)
  assert optimize_pour.main([f"--recheck={out}", "--replicas=2"]) == 0
  rep = json.loads((out / "recheck_cpu_replicas2.json").read_text())
  assert rep["replicas"] == 2 and (out / "recheck_cpu.json").exists()
  assert all(r["here_replicas_before"] == r["here_demonstrator_replicas"] == 0 for r in rep["rows"])


def test_reverse_mode_needs_the_xla_solver_and_with_gradient_picks_it():
  """The Pallas kernels (a GPU's default, "interpret" on the CPU) have no VJP: the optimiser names the fix,
  `with_gradient` switches to the XLA solver and keeps every other setting."""
  env = envs.make("pour_water", **TINY, kernels="interpret")
  with pytest.raises(ValueError, match="needs the XLA solver.*with_gradient"):
    diff.make_update(env, diff.TrajectoryConfig())
  g = diff.with_gradient(env, "walls")
  assert (g.config.pbf.kernels, g.config.pbf.gradient, g.config.pbf.pallas_walls) == ("xla", "walls", False)
  assert g.config.replace(kernels="interpret", gradient="all") == env.config
  diff.make_update(g, diff.TrajectoryConfig())  # no error
  plain = envs.make("pour_water", **TINY, kernels="xla")
  assert diff.with_gradient(plain, "all") is plain


def test_smoothed_gradient_is_exact_for_a_quadratic():
  """The antithetic estimate: for f(x) = x'Ax/2 + b'x the central difference along e is exactly e'grad f(x), so
  the estimate is mean_i e_i e_i' grad f(x) (float64 NumPy); with the N = d coordinate directions it is grad f."""
  rng = np.random.default_rng(0)
  d = 5
  m = rng.normal(size=(d, d))
  a, b, x = m @ m.T, rng.normal(size=d), rng.normal(size=d)
  f = lambda xs: 0.5 * jnp.einsum("ni,ij,nj->n", xs, a, xs) + xs @ b
  e = rng.normal(size=(7, d))
  with jax.enable_x64(True):
    est, values = diff.smoothed_gradient(f, jnp.asarray(x), jnp.asarray(e), 0.3)
    grad = a @ x + b
    np.testing.assert_allclose(np.asarray(est), (e.T @ (e @ grad)) / 7, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(values[:7]), [0.5 * v @ a @ v + b @ v for v in x + 0.3 * e], rtol=1e-12)
    est, _ = diff.smoothed_gradient(f, jnp.asarray(x), jnp.eye(d) * np.sqrt(d), 0.3)
    np.testing.assert_allclose(np.asarray(est), grad, rtol=1e-12)


def test_knot_basis_interpolates_linearly_between_evenly_spaced_knots():
  rng = np.random.default_rng(1)
  v = rng.normal(size=4)
  basis = diff.knot_basis(10, 4)
  np.testing.assert_allclose(basis @ v, np.interp(np.arange(10), np.linspace(0, 9, 4), v), rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(basis.sum(1), 1.0, rtol=1e-6)
  np.testing.assert_array_equal(diff.knot_basis(10, 0), np.eye(10))
  np.testing.assert_array_equal(diff.knot_basis(10, 12), np.eye(10))
  for field, value in (("knots", 1), ("sigma", 0.0), ("num_samples", 0), ("smoothed_objective", "spill")):
    with pytest.raises(ValueError, match=f"TrajectoryConfig.{field}="):
      diff.TrajectoryConfig(**{field: value}).validate()


@pytest.mark.slow
def test_smoothed_direction_takes_adam_sign_steps_of_the_antithetic_estimate(tiny):
  """direction="smoothed": the first iterate is x0 + lr sign(g) on the active components, g the antithetic
  estimate recomputed here from the same seeded perturbations and separate rollouts of x0 +- sigma e."""
  env, state = tiny
  env = diff.with_gradient(env, "walls")
  actions = jnp.asarray(_actions(3), jnp.float32)
  cfg = diff.TrajectoryConfig(iterations=1, learning_rate=0.01, direction="smoothed", num_samples=2, sigma=0.1,
                              knots=2, seed=4)
  a = diff.optimize(env, jax.tree.map(lambda x: x[None], state), actions[None], cfg, log=None)["actions"]
  key = jax.random.split(jax.random.fold_in(jax.random.key(4), 0), 1)[0]  # `optimize`'s key of iteration 0
  bound = diff.action_bound(env)
  active = bound > 0
  e = jax.random.normal(key, (2, 2, 6), jnp.float32)
  e = np.asarray(jnp.einsum("tk,nkd->ntd", diff.knot_basis(3, 2), e)) * active
  x0 = np.asarray(diff.to_unit(env, actions))
  j = lambda x: float(diff.pour_objective(env, state, diff.from_unit(env, jnp.clip(jnp.asarray(x), -1, 1)),
                                          temperature=cfg.temperature)[0])
  g = sum((j(x0 + 0.1 * ei) - j(x0 - 0.1 * ei)) / 0.2 * ei for ei in e) / 2
  assert np.count_nonzero(g[:, active]) == g[:, active].size  # every active component moves
  step = (a[1, 0] - a[0, 0])[:, active] / bound[active]
  ga = g[:, active]
  np.testing.assert_allclose(step, 0.01 * ga / (np.abs(ga) + 1e-8), rtol=1e-4)  # Adam's first step, eps 1e-8
  assert np.all(a[1, 0][:, ~active] == 0)


def test_step_size_schedules_and_the_replicas_options():
  assert [diff.step_size_factor("constant", k, 4) for k in range(4)] == [1.0] * 4
  np.testing.assert_allclose([diff.step_size_factor("cosine", k, 4) for k in range(4)],
                             [1.0, (1 + np.sqrt(0.5)) / 2, 0.5, (1 - np.sqrt(0.5)) / 2], rtol=1e-12)
  with pytest.raises(ValueError, match="schedule='linear'"):
    diff.step_size_factor("linear", 0, 4)
  for field, value in (("replicas", -1), ("jitter", 0.0), ("schedule", "linear")):
    with pytest.raises(ValueError, match=f"TrajectoryConfig.{field}="):
      diff.TrajectoryConfig(**{field: value}).validate()


def test_jitter_moves_the_valid_water_only_and_replica_keys_follow_the_configuration(tiny):
  _, state = tiny
  st = state.replace(fluid=state.fluid.replace(valid=state.fluid.valid.at[-4:].set(False)))
  moved = diff.jitter_water(st, jax.random.key(0), 1e-3)
  d = np.asarray(moved.fluid.pos - st.fluid.pos)
  valid = np.asarray(st.fluid.valid)
  assert np.all(d[~valid] == 0) and np.all(d[valid] != 0)
  assert 0.7e-3 < d[valid].std() < 1.3e-3  # 84 normal draws of std 1e-3
  np.testing.assert_array_equal(np.asarray(moved.fluid.vel), np.asarray(st.fluid.vel))
  k = jax.random.key_data(diff.replica_keys(0, [0, 1, 0]))
  np.testing.assert_array_equal(k[0], k[2])
  assert not np.array_equal(k[0], k[1])


@pytest.mark.slow
def test_replica_metrics_are_the_mean_over_separately_jittered_pours(tiny):
  """replicas = 2: each iterate's "objective_replicas" is the mean surrogate of its actions poured from the two
  jittered copies of the reset state that `replica_keys` names, recomputed here by separate rollouts; iterate
  0's and the last's copies are the same (the replicas do not change with the iterate)."""
  env, state = tiny
  env = diff.with_gradient(env, "walls")
  actions = jnp.asarray(_actions(3), jnp.float32)
  cfg = diff.TrajectoryConfig(iterations=1, learning_rate=0.01, direction="smoothed", num_samples=1, sigma=0.1,
                              knots=2, replicas=2, jitter=2e-3, seed=5)
  res = diff.optimize(env, jax.tree.map(lambda x: x[None], state), actions[None], cfg, log=None, config_ids=[7])
  keys = jax.random.split(diff.replica_keys(5, [7])[0], 2)
  for k, a in enumerate(res["actions"][:, 0]):
    values = [float(diff.pour_objective(env, diff.jitter_water(state, key, 2e-3), jnp.asarray(a),
                                        temperature=cfg.temperature)[0]) for key in keys]
    # The two copies' pours differ by a few percent (4 % and 13 % for iterates 0 and 1 at 842cf2e), well beyond the
    # recomputation's round-off (another program: ~1e-3 relative over 3 steps), so a mean over the wrong copies
    # would fail the comparison below.
    assert abs(values[0] - values[1]) > 4 * 5e-3 * np.mean(values)
    np.testing.assert_allclose(res["history"]["objective_replicas"][k, 0], np.mean(values), rtol=5e-3)
    assert abs(res["history"]["objective"][k, 0] - np.mean(values)) > 0.01 * np.mean(values)
