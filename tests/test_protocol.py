"""The paper protocol's guards at small sizes, in the default run (their full-size versions are under -m slow):
FPS starts drawn anew in every update and every policy step, the readout twins training bit for bit alike, the
held-out configurations rolled out only by the final evaluation, the 6-DoF demonstrator pouring, and the flow
label equal to the simulated displacement of the observed tool points.

The learning-side guards train and roll out the test preset's small PointNet++ narrowed after SA2 (one layer of
width 8, no norm, no dropout) on synthetic clouds and test_evaluate's toy env, their programs compiled without
LLVM optimisation; the physical ones share two PourWater6D demonstrator episodes of the real simulator at its
smallest water block.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import envs, ops
from dense6d_jax.data import collect as collect_lib, dataset, labels, observation
from dense6d_jax.envs.pour_water import _geometry, demonstrator
from dense6d_jax.train import config as config_lib, evaluate as eval_lib, loop, step as step_lib
from dense6d_jax.train._model import Model, build_model
from test_evaluate import _ToyEnv
from test_validation_split import _Spy
from test_train import N, _synthetic_split, quiet, synthetic_config

# The test preset's small PointNet++ with one layer of width 8 after SA2, no norm, no dropout: every stage, a
# cheap compile. The same network (and so the same compiled init) in every test of this file.
TINY_SETS = ["backbone_overrides.global_mlp=(8,)", "backbone_overrides.fp3_mlp=(8,)",
             "backbone_overrides.fp2_mlp=(8,)", "backbone_overrides.fp1_mlp=(8,)",
             "backbone_overrides.head_mlp=(8,)", "backbone_overrides.dropout=0.0", "backbone_overrides.norm=none"]
B, M = 4, 8  # clouds per update, clouds in the data
# LLVM optimisation off: ~2.5x shorter CPU compiles. Each comparison below is between programs compiled alike
# (or of integers: indices, keys, host-recorded inputs), never against a number from a program compiled otherwise.
O0 = {"xla_backend_optimization_level": 0}


def _compiled(fn, *args):
  return jax.jit(fn).lower(*args).compile(O0)


@pytest.fixture
def unoptimised_compiles(monkeypatch):
  """Every ahead-of-time compile (`lower(...).compile()`: the trainer's epoch, the Evaluator's programs) at O0."""
  compile_ = jax.stages.Lowered.compile
  monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self, compiler_options=None, **kw: compile_(
      self, {**O0, **(compiler_options or {})}, **kw))


def _config(ds_path="unused", *sets):
  return config_lib.apply_overrides(synthetic_config(ds_path), [*TINY_SETS, *sets])


def _model(head="rp_dense", **backbone):
  return build_model(_config("unused", f"head={head}", *(f"backbone_overrides.{k}={v}" for k, v in backbone.items())))


def _clouds(seed=0, n=N):
  """M clouds of n points, every other one padded after point 40; a tool box around point 0."""
  rng = np.random.default_rng(seed)
  mask = np.ones((M, n), bool)
  mask[::2, 40:] = False
  points = rng.uniform(-0.2, 0.2, (M, n, 3)).astype(np.float32)
  class_id = rng.integers(0, 3, (M, n))
  class_id[:, :12] = 0
  return dict(points=points, classes=np.eye(3, dtype=np.float32)[class_id], mask=mask,
              action=rng.normal(0, 0.01, (M, 6)).astype(np.float32), pivot=points[:, 0].copy())


def _leaves_equal(a, b):
  return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# ------------------------------------------------------------------------------- FPS starts, every update

def test_each_update_draws_its_fps_starts_from_the_seed_s_key():
  """fps_redraw="step": update k's indices are those of the FPS starts drawn from its state's key
  (split(rng, 3)[2], one key per cloud): two updates, against updates given those indices."""
  redraw, given = _model(fps_start="random", fps_redraw="step"), _model(fps_start="random", fps_redraw="sample")
  assert step_lib.redraws_fps(redraw) and not step_lib.redraws_fps(given) and not step_lib.redraws_fps(_model())
  tx = step_lib.make_optimizer(1e-3)
  state = jax.tree.map(lambda x: x[0], step_lib.init_state(redraw, tx, [0], N))
  data = jax.tree.map(jnp.asarray, _clouds())
  batch = jax.tree.map(lambda x: x[:B], data)
  keys = jax.random.split(state.rng, B)
  indices = _compiled(jax.vmap(redraw.precompute_indices), batch["points"], batch["mask"], keys)
  update_redraw = _compiled(step_lib.make_update(redraw, tx), state, batch)
  update_given = _compiled(step_lib.make_update(given, tx), state,
                           dict(batch, indices=indices(batch["points"], batch["mask"], keys)))
  want, starts = state, []
  for k in range(2):
    batch = jax.tree.map(lambda x: x[k * B:(k + 1) * B], data)
    new, loss, _ = update_redraw(state, batch)
    idx = indices(batch["points"], batch["mask"], jax.random.split(jax.random.split(state.rng, 3)[2], B))
    want, want_loss, _ = update_given(want, dict(batch, indices=idx))
    assert float(loss) == float(want_loss)
    assert _leaves_equal(new.params, want.params) and _leaves_equal(new.opt_state, want.opt_state)
    np.testing.assert_array_equal(np.asarray(new.rng), np.asarray(jax.random.split(state.rng, 3)[0]))
    # each start a valid point, drawn uniformly: over the batch they are not all the first valid point
    first = np.asarray(idx.sa1_centers[:, 0])
    assert np.asarray(batch["mask"])[np.arange(B), first].all() and (first != 0).any()
    starts.append(first)
    state = new
  # the second update drew other starts for its clouds than the first's key would have given them
  batch = jax.tree.map(lambda x: x[B:], data)
  first_key = indices(batch["points"], batch["mask"], jax.random.split(jax.random.split(
      jax.tree.map(lambda x: x[0], step_lib.init_state(redraw, tx, [0], N)).rng, 3)[2], B))
  assert not np.array_equal(np.asarray(first_key.sa1_centers[:, 0]), starts[1])


@pytest.mark.slow  # ~20 s on 2 cores; the paper preset sets fps_chunk=25
def test_an_epoch_drawing_its_fps_indices_in_chunks_trains_bit_for_bit_alike():
  """fps_chunk: the indices of several updates computed in one batch before they run, from the keys each
  update would draw, give the very epoch of updates that compute their own (two seeds, two updates)."""
  model = _model(fps_start="random", fps_redraw="step")
  tx = step_lib.make_optimizer(1e-3)
  state = step_lib.init_state(model, tx, [0, 1], N)
  data = jax.tree.map(jnp.asarray, _clouds())
  out = {}
  for chunk in (1, 2):
    epoch = step_lib.make_train_epoch(model, tx, num_samples=M, batch_size=B, fps_chunk=chunk)
    out[chunk] = _compiled(epoch, state, data)(state, data)
  (a, ma), (b, mb) = out[1], out[2]
  assert _leaves_equal(a, b) and _leaves_equal(ma, mb)
  assert int(np.asarray(b.step).min()) == M // B
  assert [step_lib.fps_chunk_for(625, k) for k in (1, 24, 25, 1000)] == [1, 5, 25, 625]
  with pytest.raises(ValueError, match="fps_chunk"):
    config_lib.apply_overrides(config_lib.get_preset("test"), ["fps_chunk=0"])


def test_the_paper_preset_chunks_fps_and_resumes_runs_trained_without():
  paper = config_lib.get_preset("paper")
  assert paper.fps_chunk == 25 and step_lib.fps_chunk_for(10_000 // paper.batch_size, paper.fps_chunk) == 25
  unchunked = config_lib.apply_overrides(paper, ["fps_chunk=1"])
  assert config_lib.diff(unchunked, paper) == {}  # a resumable field: runs trained at 1 go on at 25


# ---------------------------------------------------------------------------- FPS starts, every policy step

@dataclasses.dataclass(frozen=True)
class _StartSpy(Model):
  """The model, recording (host callback, in order) each cloud's mask and first SA1 centre as it acts."""

  def precompute_indices(self, points, mask, key=None):
    idx = super().precompute_indices(points, mask, key)
    jax.debug.callback(lambda c, m: _SEEN.append((int(c), np.asarray(m))), idx.sa1_centers[0], mask, ordered=True)
    return idx


_SEEN: list = []


def test_each_policy_step_draws_its_fps_start_from_the_step_s_key():
  """An episode of the evaluation's policy (observation -> network -> head) on the toy env: step t's first
  FPS centre is the uniform valid point drawn by its key's chain (the rollout's split(key, T)[t] -> k_act
  (make_policy_fn) -> k_fps (Model.act) -> SA1's half (precompute_indices)). (A fixed start ignores any key:
  test_pointnet2.)"""
  m = _model(fps_start="random")
  spy = _StartSpy(net=m.net, head=m.head, backbone_config=m.backbone_config)
  env, steps = _ToyEnv(), 6
  state = step_lib.init_state(m, step_lib.make_optimizer(1e-3), [0], N)  # the compiled init of the tests above
  variables = {"params": jax.tree.map(lambda x: x[0], state.params)}
  policy_fn = eval_lib.make_policy_fn(env, spy, N, points_per_wall=16)
  params = env.sample_params(jax.random.PRNGKey(1))
  key = jax.random.PRNGKey(2)
  run = _compiled(lambda v, p, k: eval_lib.rollout(env, policy_fn, v, p, k, steps), variables, params, key)
  _SEEN.clear()
  jax.block_until_ready(run(variables, params, key))
  assert len(_SEEN) == steps
  for t, (k, (first, mask)) in enumerate(zip(jax.random.split(key, steps), _SEEN)):
    k_act = jax.random.split(k)[1]
    k_fps = jax.random.split(k_act)[1]
    assert first == int(ops.random_start_index(jax.random.split(k_fps)[0], jnp.asarray(mask))), t
    assert mask[first]
  firsts = {f for f, _ in _SEEN}
  assert len(firsts) > 1, firsts  # redrawn: not one start for the episode


# ------------------------------------------------------------------------------------ the readout twins

def test_twins_train_bit_identically():
  """Same seed, same batches: the updates of sfp_dense are those of rp_dense, bit for bit, with the paper
  preset's FPS starts drawn in every update (rp_dense's update is the first test's program)."""
  data = jax.tree.map(jnp.asarray, _clouds())
  tx = step_lib.make_optimizer(1e-3)
  params, losses = {}, {}
  for head in ("rp_dense", "sfp_dense"):
    model = _model(head, fps_start="random", fps_redraw="step")
    state = jax.tree.map(lambda x: x[0], step_lib.init_state(model, tx, [0], N))
    init = state.params
    update = _compiled(step_lib.make_update(model, tx), state, jax.tree.map(lambda x: x[:B], data))
    losses[head] = []
    for k in range(2):
      state, loss, _ = update(state, jax.tree.map(lambda x: x[k * B:(k + 1) * B], data))
      losses[head].append(float(loss))
    assert int(state.step) == 2 and not _leaves_equal(state.params, init)  # both updates applied
    params[head] = state.params
  assert _leaves_equal(params["rp_dense"], params["sfp_dense"])
  assert losses["rp_dense"] == losses["sfp_dense"]


# ----------------------------------------------------------------- held-out configurations only at the end

def test_training_rolls_out_validation_and_the_held_out_set_only_at_the_end(tmp_path, monkeypatch,
                                                                            unoptimised_compiles):
  """A 3-epoch run of the trainer evaluating every epoch (synthetic demos, the toy env, the real Evaluator):
  the validation configurations at epochs 1 and 2, at epoch 3 (the final evaluation) the validation
  configurations and then the held-out ones; the records and the summary say the same."""
  env = _ToyEnv()
  held = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(5), 2))
  val = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(6), 2))
  cfg = _config(tmp_path / "ds", "data.num_eval=2", "data.num_val=2", "eval_every=1", "epochs=3")
  rng = np.random.default_rng(0)
  meta = {**collect_lib.data_description(cfg.data), "num_points": N, "num_steps": 6, "env_name": "pour_water",
          "env_config": {}, "seeds": {"train": list(range(4)), "test": list(range(100, 104)), "eval": [200, 201]},
          "val_seeds": [300, 301]}
  dataset.save(tmp_path / "ds", _synthetic_split(rng, 4, range(4)), _synthetic_split(rng, 4, range(100, 104)),
               dataset.flatten_params(held), meta, val_params=dataset.flatten_params(val))
  seen: list[float] = []
  monkeypatch.setattr(envs, "make", lambda *a, **k: _Spy(_ToyEnv(), seen, lambda params: params.start[0]))
  # The epoch itself is test_train's: here one that counts an update and keeps the parameters.
  monkeypatch.setattr(step_lib, "jitted_train_epoch", lambda *a, **k: jax.jit(
      lambda st, data: (st.replace(step=st.step + 1), {"loss": jnp.zeros(st.step.shape)})))
  summary = loop.train_and_evaluate(cfg, tmp_path / "run", log=quiet)
  val_x, held_x = (sorted(np.asarray(p.start[:, 0]).tolist()) for p in (val, held))
  assert len(set(val_x + held_x)) == 4
  assert [sorted(seen[i:i + 2]) for i in range(0, len(seen), 2)] == [val_x, val_x, val_x, held_x]
  evals = [r for r in loop.MetricsLog(tmp_path / "run").read() if r["kind"] == "eval"]
  assert [r["epoch"] for r in evals] == [1, 2, 3]
  for r in evals[:2]:  # no held-out rollout before the end
    assert not {"heldout", "success", "per_config"} & set(r)
    assert np.shape(r["validation"]["per_config"]["success"]) == (1, 2)
  final = evals[2]
  for k in ("validation", "heldout"):
    assert summary[k] == final[k] and np.shape(summary[k]["per_config"]["success"]) == (1, 2)
  for k in ("success", "performance", "per_config"):  # the top-level keys: the held-out readout
    assert summary[k] == summary["heldout"][k]


# ---------------------------------------------------- the real simulator: the 6-DoF demonstrator's episodes

NUM_OBS, PER_WALL = 129, 16  # pivot + 128 of 10 walls x 16 surface points and the water


@pytest.fixture(scope="module")
def demo_episodes():
  """Two PourWater6D episodes of the default demonstrator at the smallest water block (3 x 3 x 9-12, settled
  as laid), one compiled program. Per policy step: the demonstrator's phase and righted flag, the box's tilt
  and pivot before the step, the env's metrics after it, and for the flow labels the observation before the
  step with the same box-local points recomputed after it (`observation.observe` = the pivot + a subsample of
  `observation.candidates` under the same key)."""
  env = envs.make("pour_water", dof=6, water_dim_range=(3, 3), num_particles=108, settle_steps=0,
                  unroll_walls=False)
  demo = demonstrator.get("default")

  def one(key):
    st = env.reset(key)

    def body(carry, k):
      st, ds = carry
      action, ds_next = demo.act(st, ds)
      obs = observation.observe(env, st, k, NUM_OBS, PER_WALL)
      index, _ = observation.subsample(k, observation.candidates(env, st, PER_WALL).valid, NUM_OBS - 1)
      nxt = env.step(st, action)
      after = observation.candidates(env, nxt, PER_WALL).points[index]
      tilt = jnp.linalg.norm(_geometry.quat_to_rotvec(st.data.mocap_quat[0]))
      return (nxt, ds_next), dict(metrics=nxt.metrics, action=action, phase=ds.phase, righted=ds_next.righted,
                                  tilt=tilt, pivot=st.data.mocap_pos[0], pivot_after=nxt.data.mocap_pos[0],
                                  obs=obs, after=after)

    steps = jax.random.split(jax.random.fold_in(key, 1), env.config.episode_length)
    _, out = jax.lax.scan(body, (st, demo.init(st)), steps)
    return out, st.params.init_rotvec, st.metrics

  keys = jax.random.split(jax.random.PRNGKey(0), 2)
  out, rotvec, start_metrics = jax.device_get(jax.jit(jax.vmap(one))(keys))
  return env, out, np.asarray(rotvec), start_metrics


def test_the_6dof_demonstrator_rights_the_tilted_box_then_pours(demo_episodes):
  """The tilted start is righted (upright, back at y = 0) before the pour's tilt starts, by rotation and y
  alone at most RIGHT_RATE a step, then the 3-DoF pour puts > 75% of the water in the target."""
  env, out, rotvec, start = demo_episodes
  np.testing.assert_array_equal(start["rejected"], 0.0)  # the start pose was reached
  actions, phase, righted, tilt, pivot = (np.asarray(out[k]) for k in ("action", "phase", "righted", "tilt", "pivot"))
  start_angle = np.linalg.norm(rotvec, axis=1)
  assert start_angle.min() > 0.2  # these starts are tilted
  np.testing.assert_allclose(tilt[:, 0], start_angle, atol=1e-5)
  rows = np.arange(len(start_angle))
  done = np.argmax(righted, axis=1)  # the first step that starts upright at y = 0: righting's actions end there
  pour = np.argmax(phase > 0, axis=1)  # the first step of the pour's tilt
  assert np.all(done >= 1) and np.all(pour > done)
  assert np.all(tilt[rows, pour] < 1e-3) and np.all(np.abs(pivot[rows, pour, 1]) < 1e-3)
  for b in rows:  # while righting: no x or z motion, rotation at most RIGHT_RATE toward upright; then about y only
    a = actions[b, :done[b]]
    np.testing.assert_array_equal(a[:, [0, 2]], 0.0)
    assert np.all(np.linalg.norm(a[:, 3:], axis=1) <= demonstrator.RIGHT_RATE + 1e-6)
    np.testing.assert_array_equal(actions[b, done[b]:][:, [3, 5]], 0.0)
  assert np.all(np.abs(actions) <= np.asarray(env._bound) + 1e-6)
  m = out["metrics"]
  assert float(np.max(m["rejected"])) == 0.0 and float(np.max(m["nan"])) == 0.0
  perf = np.asarray(m["performance"][:, -1])
  assert np.all(perf > 0.75), perf
  np.testing.assert_array_equal(np.asarray(m["success"][:, -1]), 1.0)


def test_flow_labels_equal_the_simulated_displacement(demo_episodes):
  """At every policy step of both episodes (righting: rotations about x and z, moves in y; the pour: moves in x
  and z, rotations about y), each observed tool point's flow label equals its displacement in the simulator
  over that step, and the pivot moves by the action's translation, to float32 tolerance."""
  env, out, _, _ = demo_episodes
  obs, after, actions = out["obs"], np.asarray(out["after"]), np.asarray(out["action"])
  flow = jax.jit(jax.vmap(jax.vmap(labels.flow_labels)))(jnp.asarray(actions), jnp.asarray(obs.points),
                                                jnp.asarray(obs.classes), jnp.asarray(obs.mask),
                                                jnp.asarray(obs.points[:, :, 0, :]))
  flow = np.asarray(flow)[:, :, 1:]
  classes, mask = np.asarray(obs.classes)[:, :, 1:], np.asarray(obs.mask)[:, :, 1:]
  tool, water = mask & (classes[..., 0] > 0.5), mask & (classes[..., 2] > 0.5)
  assert tool.sum(-1).min() > 20 and water.sum(-1).min() > 20  # tool and water both observed at every step
  disp = after - np.asarray(obs.points)[:, :, 1:]
  np.testing.assert_allclose(disp[tool], flow[tool], atol=2e-5)
  np.testing.assert_array_equal(flow[~tool], 0.0)
  np.testing.assert_allclose(np.asarray(out["pivot_after"]) - np.asarray(out["pivot"]), actions[..., :3], atol=2e-6)
  np.testing.assert_array_equal(np.asarray(out["metrics"]["rejected"]), 0.0)
  # every motion the label covers occurred: translations along x, y, z and rotations about x, y, z
  moved = np.abs(actions).reshape(-1, 6).max(0)
  assert np.all(moved > 1e-3), moved
  assert np.abs(disp[tool]).max() > 0.02  # displacements well above the tolerance
