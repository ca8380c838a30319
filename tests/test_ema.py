"""The parameters' moving average (`TrainConfig.ema_decay`): the update against a float64 reference, skipped
steps, checkpoints (with and without one), resume, and the evaluation's "raw" part."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import heads
from dense6d_jax.data import dataset
from dense6d_jax.train import _inputs, checkpoint as ckpt_lib, config as config_lib, evaluator, metrics_log, step as step_lib
from dense6d_jax.train._model import Model
from experiments import compare_runs
from test_checkpoint import check_resume_equals_uninterrupted
from test_train import N, quiet, synthetic_config, synthetic_dataset

DECAY = 0.75  # far from 1, so a few updates move the average measurably


def _one_seed(state):
  return jax.tree.map(lambda x: x[0], state)


class _TinyNet(nn.Module):
  """A per-point linear layer with the backbone's call signature: the update's arithmetic, not PointNet++'s
  compile time, is what the first test checks."""
  out_dim: int

  @nn.compact
  def __call__(self, points, classes, mask, indices=None, train=False):
    del mask, indices, train
    return nn.Dense(self.out_dim)(jnp.concatenate([points, classes], -1))


def _tiny_model():
  head = heads.get("rp_dense")
  return Model(net=_TinyNet(out_dim=head.out_dim), head=head, backbone_config=None)


def test_ema_follows_the_formula_and_holds_on_a_skipped_step(tmp_path):
  """Four updates, the third on a batch with a huge action (non-finite gradients: skipped); the average against
  ema <- d ema + (1 - d) params in float64 from the parameters after each update, and unchanged on the skip."""
  ds_path = synthetic_dataset(tmp_path / "ds", poison=True)  # sample 3 of the training split is poisoned
  cfg = synthetic_config(ds_path)
  model = _tiny_model()
  data = _inputs.device_split(model, dataset.load(ds_path).train, with_indices=False)
  tx = step_lib.make_optimizer(1e-2)
  state = _one_seed(step_lib.init_state(model, tx, cfg.seeds, N, ema=True))
  assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(state.ema_params)))
  update = jax.jit(step_lib.make_update(model, tx, DECAY))
  ref = [np.asarray(x, np.float64) for x in jax.tree.leaves(state.params)]
  batches = [np.array([0, 1, 2, 4]), np.array([5, 6, 7, 8]), np.array([3, 9, 10, 11]), np.array([12, 13, 14, 15])]
  for i, idx in enumerate(batches):
    before = state
    state, _, _ = update(state, jax.tree.map(lambda x: x[idx], data))
    if i == 2:  # the poisoned batch (non-finite gradients): nothing is applied, the average included
      assert int(state.bad_step) == 2 and int(state.step) == 2
      for a, b in zip(jax.tree.leaves(state.ema_params), jax.tree.leaves(before.ema_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
      continue
    ref = [DECAY * r + (1 - DECAY) * np.asarray(p, np.float64) for r, p in zip(ref, jax.tree.leaves(state.params))]
    for got, want in zip(jax.tree.leaves(state.ema_params), ref):
      np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=1e-5, atol=1e-7)
  assert int(state.step) == 3
  # the average lags the parameters: after 3 applied updates it is not equal to them
  assert any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(state.ema_params), jax.tree.leaves(state.params)))


def test_without_ema_the_state_and_checkpoint_hold_no_average(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path)
  model = _tiny_model()
  tx = step_lib.make_optimizer(cfg.lr)
  plain = step_lib.init_state(model, tx, cfg.seeds, N)
  with_ema = step_lib.init_state(model, tx, cfg.seeds, N, ema=True)
  assert plain.ema_params is None and plain.eval_params() is plain.params
  assert len(jax.tree.leaves(with_ema)) == len(jax.tree.leaves(plain)) + len(jax.tree.leaves(plain.params))
  with pytest.raises(ValueError, match="ema_params"):
    step_lib.make_update(model, tx, 0.9)(_one_seed(plain), {})
  for name, state in (("plain", plain), ("ema", with_ema)):
    ckpt = ckpt_lib.Checkpointer(tmp_path / name)
    ckpt.save(1, state, cfg)
    restored, _ = ckpt.restore(1, state)
    ckpt.close()
    assert (restored.ema_params is None) == (name == "plain")
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # A checkpoint without the average restores into a state without one only: the field is not stored at all.
  ckpt = ckpt_lib.Checkpointer(tmp_path / "plain")
  with pytest.raises(Exception):
    ckpt.restore(1, with_ema)
  ckpt.close()


@pytest.mark.slow
def test_training_with_ema_resumes_exactly_and_evaluates_both(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path, epochs=3, ema_decay=DECAY, eval_every=1)
  summary, a = check_resume_equals_uninterrupted(cfg, tmp_path)  # the average included in the equal states
  assert a.ema_params is not None
  # The run evaluates the average and reports the trained parameters under "raw"; load_policy follows it.
  assert set(summary["raw"]) == {"train_loss", "test_loss"} and summary["raw"]["test_loss"] != summary["test_loss"]
  assert list(summary["eval_parts_s"]) == ["train_loss", "test_loss", "raw/train_loss", "raw/test_loss"]
  evals = [r for r in metrics_log.MetricsLog(tmp_path / "straight").read() if r["kind"] == "eval"]
  assert [r["epoch"] for r in evals] == [1, 2, 3] and all("raw" in r for r in evals)
  one = _one_seed(a)
  for raw, want in ((False, one.ema_params), (True, one.params)):
    got = ckpt_lib.load_policy(tmp_path / "straight", raw=raw).variables["params"]
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # evaluate_workdir gives the training's own figures, "raw" included.
  out = evaluator.evaluate_workdir(tmp_path / "straight", log=quiet)
  np.testing.assert_allclose(out["test_loss"], summary["test_loss"], rtol=1e-6)
  np.testing.assert_allclose(out["raw"]["test_loss"], summary["raw"]["test_loss"], rtol=1e-6)


@pytest.mark.parametrize("value", [1.0, -0.1, 1.5, True, "x"])
def test_bad_ema_decay_names_the_field(value):
  with pytest.raises(ValueError, match="ema_decay"):
    config_lib.apply_overrides(config_lib.get_preset("test"), {"ema_decay": value})


def test_compare_runs_selects_a_part_of_the_evaluation(tmp_path):
  """DIR#raw pairs a run's trained parameters with its moving average (DIR); a missing part names those there."""
  import json
  path = tmp_path / "run"
  path.mkdir()
  avg = {"success": [[1, 1, 0, 1]], "performance": [[0.9, 0.8, 0.1, 0.9]]}
  raw = {"success": [[1, 0, 0, 0]], "performance": [[0.9, 0.2, 0.1, 0.3]]}
  rec = {"kind": "eval", "epoch": 40, "per_config": avg, "raw": {"per_config": raw},
         "twins": {"sfp_dense": {"per_config": raw}}}
  (path / "metrics.jsonl").write_text(json.dumps(rec) + "\n")
  (path / "dataset.json").write_text(json.dumps({"arrays": {"eval/.box_size": "h"}}))
  runs_a, runs_b = compare_runs.parse_runs(f"{path}@40#raw"), compare_runs.parse_runs(str(path))
  assert runs_a == [(path, 40, "raw")] and runs_b == [(path, None, None)]
  summary, lines = compare_runs.compare_seeds(runs_a, runs_b, split="heldout")
  assert (summary["only_a"], summary["only_b"], summary["both"], summary["neither"]) == (0, 2, 1, 1)
  assert f"A {path}@40#raw vs B {path}@40" in lines[0]
  twin = compare_runs.load_outcomes(path, None, "twins.sfp_dense", split="heldout")
  np.testing.assert_array_equal(twin["success"], np.asarray(raw["success"], float))
  with pytest.raises(compare_runs.CompareError, match=r"no part 'ema'.*parts there: per_config, raw, twins"):
    compare_runs.load_outcomes(path, None, "ema", split="heldout")
  with pytest.raises(compare_runs.CompareError, match="name the part"):
    compare_runs.parse_runs(f"{path}#")
