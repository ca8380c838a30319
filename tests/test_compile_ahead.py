"""TrainConfig.eval_compile_ahead: the evaluation's programs compiled by a background thread while the trainer
trains give the same evaluation as compiling them in it (bit for bit on a CPU), and the evaluation then
compiles nothing; the time budget's reserve for an evaluation counts its compile only while it is not done."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from dense6d_jax.train import config as config_lib, loop
from test_train import synthetic_config, synthetic_dataset


def _eval_records(workdir):
  lines = (workdir / "metrics.jsonl").read_text().splitlines()
  return [r for r in map(json.loads, lines) if r.get("kind") == "eval"]


def _train_both(tmp_path, cfg):
  runs = {}
  for setting in ("off", "on"):
    logs = []
    summary = loop.train_and_evaluate(dataclasses.replace(cfg, eval_compile_ahead=setting), tmp_path / setting,
                                      log=logs.append)
    runs[setting] = (summary, _eval_records(tmp_path / setting), logs)
  return runs


@pytest.mark.slow  # ~35 s on 2 cores: two trainings with their compiles
def test_split_losses_compiled_ahead_equal_and_the_evaluation_compiles_nothing(tmp_path):
  ds = synthetic_dataset(tmp_path / "ds")
  runs = _train_both(tmp_path, synthetic_config(ds, epochs=2))
  (off, off_evals, _), (on, on_evals, logs) = runs["off"], runs["on"]
  assert on["train_loss"] == off["train_loss"] and on["test_loss"] == off["test_loss"]  # bit for bit
  assert len(off_evals) == len(on_evals) == 1
  assert set(off_evals[0]["eval_compile_s"]) == {"train_loss", "test_loss"}
  assert "eval_compile_ahead_s" not in off_evals[0]
  assert on_evals[0]["eval_compile_s"] == {} and on_evals[0]["eval_compile_ahead_s"] > 0
  assert on_evals[0]["first_eval_includes_compile"] is False
  assert any("compiling the evaluation's programs in the background" in l for l in logs)
  assert any("the evaluation's programs compiled ahead in" in l for l in logs)


def test_auto_is_off_on_the_cpu_and_bad_values_are_refused(tmp_path):
  assert jax.default_backend() == "cpu" and not loop._compile_ahead_on("auto")
  assert loop._compile_ahead_on("on") and not loop._compile_ahead_on("off")
  with pytest.raises(ValueError, match="eval_compile_ahead' must be one of auto, on, off, got 'yes'"):
    config_lib.TrainConfig(eval_compile_ahead="yes")
  # a speed setting: a run resumes under another value
  assert "eval_compile_ahead" in config_lib.RESUMABLE_FIELDS


def test_eval_cost_with_and_without_its_compile():
  # compiled in the evaluation: 100 s of 105; ahead: a 130 s compile, 20 s of it waited for inside eval_s = 25
  inside = {"eval_s": 105.0, "eval_compile_s": {"validation": 90.0, "train_loss": 10.0}, "rollout_sets": 2}
  ahead = {"eval_s": 25.0, "eval_compile_s": {}, "eval_compile_ahead_s": 130.0, "eval_ahead_wait_s": 20.0,
           "rollout_sets": 2}
  assert loop._eval_cost(inside, 2, compiled=False) == 105.0 and loop._eval_cost(inside, 2, compiled=True) == 5.0
  assert loop._eval_cost(ahead, 2, compiled=False) == 135.0 and loop._eval_cost(ahead, 2, compiled=True) == 5.0
  assert loop._eval_cost(inside, 4, compiled=True) == 10.0  # scaled to twice the rollout batches
  assert loop._eval_cost({"eval_s": 7.0}, 1, compiled=True) == 7.0  # a record of an earlier version


@pytest.mark.slow
def test_rollouts_compiled_ahead_equal_those_compiled_in_the_evaluation(tmp_path):
  # The real env at its cheapest (as test_train's hand-rolled check), two held-out and validation configurations.
  from dense6d_jax import envs
  tiny = {"water_dim_range": (2, 2), "num_particles": 32, "settle_steps": 0, "action_repeat": 1, "substeps": 1,
          "iterations": 1, "neighbour_search": "all_pairs"}
  env = envs.make("pour_water", **tiny)
  configs = jax.vmap(env.sample_params)(jax.random.split(jax.random.key(7), 2))
  ds_path = tmp_path / "ds"
  base = synthetic_config(ds_path, epochs=2)
  cfg = dataclasses.replace(base, data=dataclasses.replace(base.data, num_eval=2, num_steps=2, env=env.config))
  synthetic_dataset(ds_path, configs=configs, env_config=env.config.overrides(), data=cfg.data)
  runs = _train_both(tmp_path, cfg)
  (off, off_evals, _), (on, on_evals, _) = runs["off"], runs["on"]
  for name in ("validation", "heldout"):
    assert on[name] == off[name]  # success, performance and every per-configuration metric, bit for bit
  assert "validation" in off_evals[0]["eval_compile_s"] and on_evals[0]["eval_compile_s"] == {}
  np.testing.assert_array_equal(on["train_loss"], off["train_loss"])
