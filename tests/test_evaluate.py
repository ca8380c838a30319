"""Batched evaluation: one vmapped call == a loop of single rollouts; split losses == a per-sample loop; the
Evaluator's one program for every set and readout == each head's own program, episode for episode.

The fast tests use a toy env with the pour-water env's interface (rigid tool walls that follow the action,
a fixed target wall, water riding in the tool) and the real observation -> PointNet++ -> head policy; the
slow one uses the real (tiny) pour-water env.
"""


import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from dense6d_jax import heads as heads_lib
from dense6d_jax.data import dataset
from dense6d_jax.train import _inputs, config as config_lib, evaluate as eval_lib, evaluator
from dense6d_jax.train._model import build_model
from dense6d_jax.sim import Walls
from test_train import N, synthetic_config, synthetic_dataset


@struct.dataclass
class _Params:
  start: jax.Array  # (3,) initial pivot


@struct.dataclass
class _State:
  pivot: jax.Array
  params: _Params
  metrics: dict


_Walls = Walls  # the simulator's collider type, as the real env returns it


class _ToyEnv:
  """Translation-only rigid 'pour': performance grows with the distance moved towards +x."""

  def sample_params(self, key):
    return _Params(start=jax.random.uniform(key, (3,), minval=-0.05, maxval=0.05))

  def _metrics(self, pivot, params):
    perf = jnp.clip((pivot[0] - params.start[0]) / 0.02, 0.0, 1.0)
    return {"performance": perf, "success": (perf > 0.75).astype(jnp.float32)}

  def reset_from_params(self, params):
    return _State(pivot=params.start, params=params, metrics=self._metrics(params.start, params))

  def step(self, state, action):
    pivot = state.pivot + jnp.clip(action[:3], -0.08, 0.08) + jnp.array([0.005, 0.0, 0.0])
    return state.replace(pivot=pivot, metrics=self._metrics(pivot, state.params))

  def tool_pose(self, state):
    return state.pivot, jnp.eye(3)

  def walls(self, state):
    center = jnp.stack([state.pivot + jnp.array([0.0, 0.0, -0.01]), state.pivot + jnp.array([0.05, 0.0, 0.05]),
                        jnp.array([0.3, 0.0, 0.05])])
    half = jnp.array([[0.05, 0.05, 0.01], [0.01, 0.05, 0.05], [0.01, 0.05, 0.05]])
    return _Walls(center=center, rot=jnp.broadcast_to(jnp.eye(3), (3, 3, 3)), half_size=half,
                  owner=jnp.array([0, 0, 1]), valid=jnp.ones(3, bool))

  def water(self, state):
    offsets = jnp.stack([jnp.linspace(-0.03, 0.03, 6), jnp.zeros(6), jnp.full(6, 0.02)], 1)
    return state.pivot + offsets, jnp.arange(6) < 5


NUM_STEPS, NUM_CONFIGS = 4, 3


@pytest.fixture(scope="module")
def policy():
  cfg = config_lib.apply_overrides(config_lib.get_preset("test"), {"data.num_points": N})
  model = build_model(cfg)
  variables = jax.jit(jax.vmap(lambda k: model.init(k, N)))(jax.random.split(jax.random.PRNGKey(0), 2))  # 2 seeds
  env = _ToyEnv()
  return env, model, variables, eval_lib.make_policy_fn(env, model, N, points_per_wall=16)


@pytest.mark.slow
def test_policy_observes_through_the_datasets_camera(policy):
  """`observe_kwargs` (a camera dataset's meta) reaches the policy's observation: its action is the model's
  action on the camera cloud, not on the surface cloud."""
  from dense6d_jax.data import camera as camera_lib, observation
  env, model, variables, surface_fn = policy
  kw = observation.observe_kwargs_from_meta({"observation": "camera", "camera_width": 16, "camera_height": 12})
  camera_fn = eval_lib.make_policy_fn(env, model, N, 16, kw)
  state = env.reset_from_params(env.sample_params(jax.random.PRNGKey(3)))
  one = jax.tree.map(lambda x: x[0], variables)
  key = jax.random.PRNGKey(4)
  k_obs, k_act = jax.random.split(key)
  obs = observation.observe(env, state, k_obs, N, 16, observation="camera",
                            camera=camera_lib.Camera(width=16, height=12))
  expect = model.act(one, obs.points, obs.classes, obs.mask, k_act)
  got = jax.jit(camera_fn)(one, state, key)
  np.testing.assert_allclose(np.asarray(got), np.asarray(expect), rtol=1e-5, atol=1e-6)
  assert not np.allclose(np.asarray(got), np.asarray(jax.jit(surface_fn)(one, state, key)))


def test_vmapped_evaluation_equals_a_loop_of_single_rollouts(policy):
  env, _, variables, policy_fn = policy
  params = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(1), NUM_CONFIGS))
  key = jax.random.PRNGKey(2)
  batched = jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(env, policy_fn, v, p, k, NUM_STEPS,
                                                               stacked_seeds=True))
  final, perf = batched(variables, params, key)
  assert perf.shape == (2, NUM_CONFIGS, NUM_STEPS) and final["success"].shape == (2, NUM_CONFIGS)

  single = jax.jit(lambda v, p, k: eval_lib.rollout(env, policy_fn, v, p, k, NUM_STEPS))
  keys = jax.random.split(key, (2, NUM_CONFIGS))
  for s in range(2):
    for c in range(NUM_CONFIGS):
      f1, p1 = single(jax.tree.map(lambda x: x[s], variables), jax.tree.map(lambda x: x[c], params), keys[s, c])
      np.testing.assert_allclose(np.asarray(perf[s, c]), np.asarray(p1), rtol=1e-5, atol=1e-6)
      for name in ("performance", "success"):
        np.testing.assert_allclose(np.asarray(final[name][s, c]), np.asarray(f1[name]), rtol=1e-5, atol=1e-6)
  # The policy really acted: the tool moved by more than the env's constant drift in some rollout.
  assert not np.allclose(np.asarray(perf), np.clip(0.005 * np.arange(1, NUM_STEPS + 1) / 0.02, 0, 1))
  summary = eval_lib.summarize_rollouts(jax.device_get(final))
  np.testing.assert_allclose(summary["success"], np.asarray(final["success"], np.float64).mean(-1))
  per = eval_lib.per_config_metrics(jax.device_get(final))  # what summary.json keeps per (seed, config)
  assert set(per) == set(final)
  for name, v in final.items():
    np.testing.assert_allclose(np.asarray(per[name]), np.asarray(v, np.float64), atol=1e-6)
  assert np.asarray(per["success"]).shape == (2, NUM_CONFIGS)


def test_split_loss_equals_the_mean_of_per_sample_losses(tmp_path, policy):
  _, model, variables, _ = policy
  ds = dataset.load(synthetic_dataset(tmp_path / "ds"))
  data = _inputs.device_split(model, ds.test)
  m = int(data["action"].shape[0])  # 12 samples: chunks of 5 leave a padded last chunk
  losses = jax.jit(jax.vmap(eval_lib.make_split_loss(model, 5), in_axes=(0, None)))(variables, data)
  one = jax.jit(lambda v, b: model.head.loss(model.apply(v, b, train=False)[0], b)[0])
  for s in range(2):
    v = jax.tree.map(lambda x: x[s], variables)
    ref = np.mean([float(one(v, jax.tree.map(lambda x: x[i:i + 1], data))) for i in range(m)],
                  dtype=np.float64)
    np.testing.assert_allclose(float(losses["loss"][s]), ref, rtol=1e-5)


@pytest.mark.slow
def test_vmapped_evaluation_equals_loop_on_the_real_env():
  from dense6d_jax import envs
  cfg = config_lib.get_preset("test")
  env = envs.make("pour_water", cfg.data.env)
  model = build_model(cfg)
  variables = jax.jit(lambda k: model.init(k, cfg.data.num_points))(jax.random.PRNGKey(0))
  policy_fn = eval_lib.make_policy_fn(env, model, cfg.data.num_points, points_per_wall=16)
  params = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(1), 2))
  key = jax.random.PRNGKey(2)
  final, perf = jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(env, policy_fn, v, p, k, 2))(
      variables, params, key)
  single = jax.jit(lambda v, p, k: eval_lib.rollout(env, policy_fn, v, p, k, 2))
  for c, k in enumerate(jax.random.split(key, 2)):
    f1, p1 = single(variables, jax.tree.map(lambda x: x[c], params), k)
    np.testing.assert_allclose(np.asarray(perf[c]), np.asarray(p1), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(final["performance"][c]), np.asarray(f1["performance"]),
                               rtol=1e-4, atol=1e-5)


def test_evaluate_cli_reproduces_the_final_evaluation(tmp_path, capsys):
  import json
  from dense6d_jax.train import loop
  from experiments import evaluate as evaluate_cli
  from test_train import quiet
  ds = synthetic_dataset(tmp_path / "ds")
  summary = loop.train_and_evaluate(synthetic_config(ds, epochs=1), tmp_path / "run", log=quiet)
  assert evaluate_cli.main([f"--workdir={tmp_path}/run"]) == 0  # validation only, the default
  out = json.loads((tmp_path / "run" / "eval_1_validation.json").read_text())
  assert out["epoch"] == 1 and out["train_loss"] == summary["train_loss"] and out["test_loss"] == summary["test_loss"]
  assert not (tmp_path / "run" / "eval_1.json").exists()
  assert evaluate_cli.main([f"--workdir={tmp_path}/empty"]) == 1
  assert "holds no checkpoint" in capsys.readouterr().err


def _twin_evaluation(env, num_configs: int, num_steps: int, n: int = N):
  """An rp_dense Evaluator with its sfp_dense twin (2 random-init seeds, random FPS starts) on
  validation and held-out sets of `num_configs` configurations each; (evaluator, state, config, sets)."""
  cfg = dataclasses.replace(config_lib.apply_overrides(config_lib.get_preset("test"), {
      "data.num_points": n, "data.num_steps": num_steps, "head": "rp_dense", "eval_twins": True,
      "backbone_overrides.fps_start": "random"}), num_seeds=2)
  model = build_model(cfg)
  params = jax.jit(jax.vmap(lambda k: model.init(k, n)))(jax.random.split(jax.random.PRNGKey(0), 2))["params"]
  sets = {name: jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(seed), num_configs))
          for name, seed in (("validation", 6), ("heldout", 5))}
  lines: list[str] = []
  ev = evaluator.Evaluator(env, model, cfg, sets["heldout"], {}, points_per_wall=16, val_params=sets["validation"],
                           log=lines.append)
  return ev, types.SimpleNamespace(params=params, model_state={}), cfg, sets, lines


def _own_programs(env, state, cfg, sets, num_steps: int, n: int = N):
  """Each readout's own evaluation as a program of its own (`evaluate_rollouts` with that head's
  `make_policy_fn`, one jit per head): {(readout, set): final metrics (S, C)}."""
  model = build_model(cfg)
  out = {}
  for readout, head in ((cfg.head, model.head), *heads_lib.readout_twins(cfg.head).items()):
    policy_fn = eval_lib.make_policy_fn(env, dataclasses.replace(model, head=head), n, 16)
    run = jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(env, policy_fn, v, p, k, num_steps, stacked_seeds=True))
    for name, configs in sets.items():
      out[readout, name] = jax.device_get(run({"params": state.params}, configs, evaluator.evaluation_key(cfg, name))[0])
  return out


def _check_same_episodes(ev, state, cfg, own, out):
  """The Evaluator's episodes (`ev.rollout`, and the record `out` of `ev(state)`) are each readout's own,
  bit for bit."""
  variables = {"params": state.params}
  for r, readout in enumerate(ev.readouts):
    for name in ("validation", "heldout"):
      got = ev.rollout(variables, name, r)
      assert set(got) == set(own[readout, name])
      for k, v in own[readout, name].items():
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(v), err_msg=f"{readout} {name} {k}")
      block = out[name] if r == 0 else out["twins"][readout][name]
      assert block["per_config"] == eval_lib.per_config_metrics(own[readout, name]), (readout, name)


@pytest.mark.slow  # > 12 s on the 2-core CI machine
def test_one_program_rolls_out_every_set_and_readout_as_its_own_program():
  """rp_dense and its sfp_dense twin, validation and held-out: one compiled rollout program (the readout
  an argument) gives, episode for episode and bit for bit, what each head's own program gives; it is
  compiled once, at the first part, and never again; the progress lines count the episodes part by part."""
  env = _ToyEnv()
  ev, state, cfg, sets, lines = _twin_evaluation(env, NUM_CONFIGS, NUM_STEPS)
  assert ev.readouts == ("rp_dense", "sfp_dense")
  out, again = ev(state), ev(state)
  assert list(out["eval_compile_s"]) == ["validation"] and again["eval_compile_s"] == {}
  assert list(out["eval_parts_s"]) == ["validation", "sfp_dense/validation", "heldout", "sfp_dense/heldout"]
  _check_same_episodes(ev, state, cfg, _own_programs(env, state, cfg, sets, NUM_STEPS), out)
  assert again["per_config"] == out["per_config"] and again["twins"] == out["twins"]
  assert out["per_config"] != out["twins"]["sfp_dense"]["per_config"]  # the readouts do act differently
  done = [ln.split(": ")[0] + ": " + ln.split(": ")[2].split(" |")[0] for ln in lines if " episodes | part " in ln]
  assert done[:4] == ["[eval] validation, rp_dense: 6/24 episodes", "[eval] validation, sfp_dense: 12/24 episodes",
                      "[eval] held-out (report), rp_dense: 18/24 episodes",
                      "[eval] held-out (report), sfp_dense: 24/24 episodes"] and done[4:] == done[:4]
  assert sum("compiled in" in ln for ln in lines) == 1


@pytest.mark.slow
def test_one_program_rolls_out_the_real_env_as_each_heads_own_program():
  """As above on the pour-water env at its cheapest (a 2x2 water block of 32 particles, one substep, one
  density iteration, no settling), 3 policy steps on 2 configurations a set."""
  from dense6d_jax import envs
  env = envs.make("pour_water", water_dim_range=(2, 2), num_particles=32, settle_steps=0, action_repeat=1,
                  substeps=1, iterations=1, neighbour_search="all_pairs")
  ev, state, cfg, sets, _ = _twin_evaluation(env, 2, 3, n=32)
  out = ev(state)
  _check_same_episodes(ev, state, cfg, _own_programs(env, state, cfg, sets, 3, n=32), out)
  assert list(out["eval_compile_s"]) == ["validation"]


@pytest.mark.slow
def test_rejection_rules_leave_the_policy_rollouts_unchanged():
  """evaluate_workdir(rejection_rules=True)'s env: the same rollouts, plus which rule refused a move."""
  from dense6d_jax import envs
  from dense6d_jax.envs import pour_water
  cfg = config_lib.get_preset("test")
  model = build_model(cfg)
  variables = jax.jit(lambda k: model.init(k, cfg.data.num_points))(jax.random.PRNGKey(0))
  params = jax.vmap(envs.make("pour_water", cfg.data.env).sample_params)(
      jax.random.split(jax.random.PRNGKey(1), 2))
  finals = []
  for rules in (False, True):
    env = envs.make("pour_water", cfg.data.env, rejection_rules=rules)
    policy_fn = eval_lib.make_policy_fn(env, model, cfg.data.num_points, points_per_wall=16)
    final, _ = jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(env, policy_fn, v, p, k, 3))(
        variables, params, jax.random.PRNGKey(2))
    finals.append(jax.device_get(final))
  plain, ruled = finals
  names = [f"rejected_{r}" for r in pour_water.REJECTION_RULES]
  assert set(ruled) == set(plain) | set(names)
  for k, v in plain.items():
    np.testing.assert_array_equal(np.asarray(ruled[k]), np.asarray(v), err_msg=k)
  np.testing.assert_array_equal(np.max([ruled[n] for n in names], axis=0), ruled["rejected"])


@pytest.mark.slow  # ~19 s on 2 cores
def test_readout_variants_roll_out_as_their_own_programs():
  """`Evaluator(readouts=("tool_mean",))`: RP-Dense's networks read out by the mean over the tool points, as a
  third readout of the one rollout program, episode for episode what that head's own program gives."""
  env = _ToyEnv()
  cfg = dataclasses.replace(config_lib.apply_overrides(config_lib.get_preset("test"), {
      "data.num_points": N, "data.num_steps": NUM_STEPS, "head": "rp_dense", "eval_twins": True}), num_seeds=2)
  model = build_model(cfg)
  params = jax.jit(jax.vmap(lambda k: model.init(k, N)))(jax.random.split(jax.random.PRNGKey(0), 2))["params"]
  configs = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(6), NUM_CONFIGS))
  ev = evaluator.Evaluator(env, model, cfg, None, {}, points_per_wall=16, val_params=configs, readouts=("tool_mean",))
  assert ev.readouts == ("rp_dense", "sfp_dense", "rp_dense[select=tool_mean]")
  head = dataclasses.replace(model.head, name="rp_dense[select=tool_mean]", select="tool_mean")
  policy_fn = eval_lib.make_policy_fn(env, dataclasses.replace(model, head=head), N, 16)
  own = jax.device_get(jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(
      env, policy_fn, v, p, k, NUM_STEPS, stacked_seeds=True))({"params": params}, configs,
                                                               evaluator.evaluation_key(cfg, "validation"))[0])
  got = ev.rollout({"params": params}, "validation", 2)
  for k, v in own.items():
    np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(v), err_msg=k)
  out = ev(types.SimpleNamespace(params=params, model_state={}))
  assert out["twins"]["rp_dense[select=tool_mean]"]["validation"]["per_config"] == eval_lib.per_config_metrics(own)


def test_readout_variants_refuse_what_they_cannot_read():
  from dense6d_jax import heads as heads_lib
  with pytest.raises(ValueError, match="only the dense heads"):
    evaluator.readout_variants(heads_lib.get("flow"), ("mean",))
  with pytest.raises(ValueError, match="own rule"):
    evaluator.readout_variants(heads_lib.get("rp_dense"), ("random",))
  with pytest.raises(ValueError, match="select must be one of"):
    evaluator.readout_variants(heads_lib.get("rp_dense"), ("median",))
  assert list(evaluator.readout_variants(heads_lib.get("sfp_dense"), ("tool_mean", "random"))) == [
      "sfp_dense[select=tool_mean]", "sfp_dense[select=random]"]
