"""diff.finetune: the parameters' gradient through a closed-loop rollout equals the chain rule through the
open-loop replay of the actions the policy took (the observation held fixed), and the fine-tuning loop: it ascends
the objective (a problem with a known optimum) and runs on the pour."""

import dataclasses
import importlib
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flax import struct

from dense6d_jax import diff, envs, train
from dense6d_jax.train import evaluate
from dense6d_jax.train._model import build_model

TINY = dict(dof=3, water_dim_range=(2, 2), num_particles=32, settle_steps=5, unroll_walls=False)
N = 64


@pytest.fixture(scope="module")
def setup():
  env = diff.with_gradient(envs.make("pour_water", **TINY), "walls")
  model = build_model(train.apply_overrides(train.get_preset("test"), ["head=rp_dense"]))
  variables = model.init(jax.random.key(0), N)
  policy_fn = evaluate.make_policy_fn(env, model, num_points=N, points_per_wall=8)
  params = jax.vmap(env.sample_params)(jax.random.split(jax.random.key(3), 2))
  # The target 10 cm further away, so that an untrained network's moves toward it are not refused (a refused
  # move has no gradient).
  params = params.replace(target_x=params.target_x + 0.1)
  states = jax.jit(jax.vmap(env.reset_from_params))(params)
  return env, model, variables, policy_fn, states


@pytest.mark.slow
def test_gradient_is_the_chain_rule_through_the_open_loop_replay(setup):
  env, _, variables, policy_fn, states = setup
  state0 = jax.tree.map(lambda x: x[0], states)
  steps, key = 2, jax.random.key(5)
  cfg = diff.FinetuneConfig(max_cotangent=0.0)
  keys = jax.random.split(key, steps)
  # The closed loop forwards, step by step: the states the policy saw and the actions it took.
  st, seen, actions = state0, [], []
  for t in range(steps):
    seen.append(st)
    actions.append(policy_fn(variables, st, keys[t]))
    st = env.step(st, actions[-1])
  actions = jnp.stack(actions)
  g_actions = jax.grad(lambda a: diff.pour_objective(env, state0, a, temperature=cfg.temperature)[0])(actions)
  params, rest = variables["params"], {k: v for k, v in variables.items() if k != "params"}
  want = jax.tree.map(jnp.zeros_like, params)
  for t in range(steps):
    _, vjp = jax.vjp(lambda p: policy_fn({"params": p, **rest}, seen[t], keys[t]), params)
    want = jax.tree.map(jnp.add, want, vjp(g_actions[t])[0])
  (value, aux), got = jax.value_and_grad(
      lambda p: diff.policy_objective(env, policy_fn, {"params": p, **rest}, state0, key, steps, cfg),
      has_aux=True)(params)
  w, g = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)]) for tree in (want, got))
  assert np.linalg.norm(w) > 0
  assert np.linalg.norm(g - w) <= 1e-3 * np.linalg.norm(w)
  np.testing.assert_allclose(float(aux["final"]["performance"]), float(st.metrics["performance"]), atol=1e-6)
  assert float(st.metrics["rejected"]) == 0.0


@struct.dataclass
class _PointState:
  pos: jax.Array       # (3,) m
  metrics: dict


class _PointEnv:
  """A point moved by its actions (pos += action[:3] per step): the known-answer problem of the fine-tuning loop.
  Its config names the XLA solver, which is all `diff.finetune`'s differentiability check reads."""
  config = types.SimpleNamespace(pbf=types.SimpleNamespace(kernels="xla", pallas_walls=False, gradient="all"))

  def step(self, st, action):
    return _point_state(st.pos + action[:3])


def _point_state(pos):
  return _PointState(pos=pos, metrics={k: pos[..., i] for i, k in enumerate(("performance", "spilled", "success"))})


def test_finetune_ascends_the_objective_toward_its_known_optimum(monkeypatch):
  """The loop on a problem with a known answer: a policy that outputs its parameter w (3,) as the action, T = 4
  steps of a point from x0, the objective -|x0 + T w - goal|^2 in place of the pour's surrogate, mean over a batch
  of two starts: its optimum is w* = (goal - mean x0) / T. From 0.1 off w* on every component, Adam's first step
  is lr sign(w* - w0) (ascent: a sign-flipped update steps away from w*), and over 8 steps of lr = 0.01 (too few
  to overshoot) the batch's objective rises at every step and every component closes on w* by over half of 8 lr
  (float64 NumPy)."""
  goal = np.array([0.3, -0.2, 0.1])
  fake = types.SimpleNamespace(smooth_metrics=lambda env, st, tau: {
      "performance": -jnp.sum(jnp.square(st.pos - jnp.asarray(goal, jnp.float32))), "spilled": jnp.float32(0.0)})
  monkeypatch.setattr(importlib.import_module("dense6d_jax.diff.finetune"), "surrogate", fake)
  x0 = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, -0.1]])
  steps, lr, iterations = 4, 0.01, 8
  w_star = (goal - x0.mean(0)) / steps
  w0 = w_star + 0.1 * np.array([1.0, -1.0, 1.0])
  states = _point_state(jnp.asarray(x0, jnp.float32))
  policy_fn = lambda variables, st, key: jnp.concatenate([variables["params"]["w"], jnp.zeros(3)])
  cfg = diff.FinetuneConfig(iterations=1, batch=2, learning_rate=lr, max_cotangent=0.0, max_grad_norm=0.0)
  run = lambda k: diff.finetune(_PointEnv(), policy_fn, {"params": {"w": jnp.asarray(w0, jnp.float32)}}, states,
                                steps, dataclasses.replace(cfg, iterations=k), jax.random.key(0), log=None)
  w1 = np.asarray(run(1)["variables"]["params"]["w"], np.float64)
  np.testing.assert_allclose(w1 - w0, lr * np.sign(w_star - w0), rtol=1e-3)
  res = run(iterations)
  mean_objective = res["history"]["objective"].mean(1)  # (iterations,) each before its step
  assert mean_objective[0] == pytest.approx(-np.mean(np.sum((x0 + steps * w0 - goal) ** 2, 1)), rel=1e-5)
  assert np.all(np.diff(mean_objective) > 0), mean_objective
  w = np.asarray(res["variables"]["params"]["w"], np.float64)
  assert np.all(np.abs(w - w_star) < np.abs(w0 - w_star) - 0.5 * iterations * lr), (w, w_star)


@pytest.mark.slow
def test_finetune_steps_the_parameters_and_records_its_history(setup):
  env, _, variables, policy_fn, states = setup
  cfg = diff.FinetuneConfig(iterations=2, batch=2, learning_rate=1e-3)
  res = diff.finetune(env, policy_fn, variables, states, 2, cfg, jax.random.key(1), log=None)
  assert res["history"]["objective"].shape == (2, 2) and res["history"]["grad_norm"].shape == (2,)
  assert bool(np.all(res["history"]["finite"])) and np.all(res["history"]["grad_norm"] > 0)
  moved = [float(jnp.max(jnp.abs(a - b))) for a, b in
           zip(jax.tree.leaves(res["variables"]["params"]), jax.tree.leaves(variables["params"]))]
  assert max(moved) > 0


def test_bad_finetune_input_is_refused_before_any_compile():
  env = diff.with_gradient(envs.make("pour_water", **TINY), "walls")
  few = {"x": jnp.zeros((2, 3))}
  with pytest.raises(ValueError, match="batch of 3"):
    diff.finetune(env, None, {"params": {}}, few, 2, diff.FinetuneConfig(batch=3), jax.random.key(1), log=None)
  for field, bad in (("learning_rate", 0.0), ("batch", 0), ("max_grad_norm", -1.0)):
    with pytest.raises(ValueError, match=field):
      diff.FinetuneConfig(**{field: bad}).validate()


def test_finetune_pour_names_a_missing_run(tmp_path, capsys):
  from experiments import finetune_pour
  assert finetune_pour.main([f"--workdir={tmp_path / 'none'}"]) == 1
  assert "no training run's work directory" in capsys.readouterr().err
