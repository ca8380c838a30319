"""Training: config system, the jitted epoch, tiny end-to-end training, bad input (each with a clear error).

The loop-level tests train on a small synthetic dataset written in the real dataset format
(`dense6d_jax.data.dataset.save`) with no rollouts (num_eval=0), so they need no simulator; all share one
compiled epoch (`step.jitted_train_epoch` is memoised on model and shapes).
"""

import dataclasses
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax.data import dataset
from dense6d_jax.train import _inputs, config as config_lib, loop, step as step_lib
from dense6d_jax.train._model import build_model
from experiments import train as train_cli

N = 64
STEPS = 6  # pairs per synthetic episode


# ------------------------------------------------------------------------------------- synthetic dataset

def _synthetic_split(rng, episodes: int, seeds, poison: bool = False) -> dict:
  """Clouds of a small tool box around a random pivot, a target box and water; the action is a smooth
  function of the pivot (learnable). `poison` puts a huge (finite) action in one sample."""
  m = episodes * STEPS
  pivot = rng.uniform(-0.1, 0.1, (m, 3)).astype(np.float32)
  n_tool, n_target = 24, 16
  pts = np.empty((m, N, 3), np.float32)
  pts[:, 0] = pivot
  pts[:, 1:n_tool] = pivot[:, None] + rng.uniform(-0.05, 0.05, (m, n_tool - 1, 3))
  pts[:, n_tool:n_tool + n_target] = np.array([0.3, 0.0, 0.05]) + rng.uniform(-0.05, 0.05, (m, n_target, 3))
  pts[:, n_tool + n_target:] = pivot[:, None] + rng.uniform(-0.03, 0.03, (m, N - n_tool - n_target, 3))
  class_id = np.full((m, N), 2, np.uint8)
  class_id[:, :n_tool] = 0
  class_id[:, n_tool:n_tool + n_target] = 1
  class_id[::2, -4:] = dataset.PAD_CLASS  # some masked slots
  pts[::2, -4:] = pivot[::2, None]
  action = np.concatenate([-0.2 * pivot, np.stack([0 * pivot[:, 0], 0.5 * pivot[:, 0], 0 * pivot[:, 0]], 1)],
                          1).astype(np.float32)
  if poison:
    action[3] = 1e38
  return {"points": pts, "class_id": class_id, "action": action, "pivot": pivot.copy(),
          "episode": np.repeat(np.arange(episodes, dtype=np.int32), STEPS),
          "step": np.tile(np.arange(STEPS, dtype=np.int32), episodes),
          "rejected": np.zeros(m, bool), "episode_seed": np.asarray(seeds, np.int64),
          "episode_success": np.ones(episodes, bool), "episode_performance": np.ones(episodes, np.float32)}


def synthetic_dataset(path, seed: int = 0, poison: bool = False, overwrite: bool = False,
                      test_episodes: int = 2) -> Path:
  """A 4-episode train / `test_episodes`-episode test dataset of N=64 points, no eval configurations."""
  rng = np.random.default_rng(seed)
  train = _synthetic_split(rng, 4, range(4), poison)
  test = _synthetic_split(rng, test_episodes, range(100, 100 + test_episodes))
  meta = {"num_points": N, "num_steps": STEPS, "env_name": "pour_water", "env_config": {},
          "seeds": {"train": list(range(4)), "test": list(range(100, 100 + test_episodes)), "eval": []}}
  return dataset.save(path, train, test, {"none": np.zeros((0,), np.float32)}, meta, overwrite=overwrite)


def synthetic_config(ds_path, **changes) -> config_lib.TrainConfig:
  """The `test` preset on a synthetic dataset: no rollouts, no collection."""
  base = config_lib.get_preset("test")
  fields = dict(dataset=str(ds_path), collect=False, num_eval=0, num_points=N, batch_size=4, epochs=2)
  return dataclasses.replace(base, **{**fields, **changes})


def quiet(_):
  pass


# ------------------------------------------------------------------------------------------------ config

def test_paper_preset_is_the_paper_protocol():
  c = config_lib.get_preset("paper")
  assert (c.lr, c.batch_size, c.epochs, c.num_demos, c.num_points, c.eval_every, c.num_eval, c.num_steps) == \
      (1e-4, 16, 500, 100, 2000, 25, 25, 100)
  assert c.backbone == "default" and dict(c.env) == {}
  assert dict(c.backbone_overrides) == {"fused": True}  # the same network, through the fused SA1 kernels
  assert dict(c.collect_overrides) == {"demo_style": "rise_first"}  # demos that clear the target rim first


def test_every_preset_is_valid_and_round_trips_through_json():
  for name in config_lib.PRESETS:
    c = config_lib.get_preset(name)
    assert config_lib.TrainConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_overrides_set_fields_and_nested_env_entries():
  c = config_lib.apply_overrides(config_lib.get_preset("quick"),
                                 ["lr=3e-4", "config.batch_size=8", "env.water_dim_range=(4,6)", "head=flow"])
  assert (c.lr, c.batch_size, c.head, c.env["water_dim_range"]) == (3e-4, 8, "flow", (4, 6))
  assert c.env["num_particles"] == config_lib.get_preset("quick").env["num_particles"]  # the preset's other env entries survive


@pytest.mark.parametrize("override, message", [
    ("nope=1", "unknown config field 'nope'"),
    ("batch_size=abc", "'batch_size' expects an integer"),
    ("batch_size=0", "'batch_size' must be a positive integer"),
    ("head=cnn", "unknown head 'cnn'; valid heads: flow, sfp_single, rp_dense, sfp_dense, lwp_dense"),
    ("lr", "not of the form key=value"),
])
def test_bad_overrides_name_the_problem(override, message):
  with pytest.raises(ValueError, match=message):
    config_lib.apply_overrides(config_lib.get_preset("test"), [override])


def test_head_options_reach_the_head_and_survive_the_stored_config(tmp_path):
  from dense6d_jax import heads
  from dense6d_jax.train import checkpoint as ckpt_lib
  c = config_lib.apply_overrides(config_lib.get_preset("test"),
                                 ["head=lwp_dense", "head_options.mode=decoupled", "head_options.temperature=0.2"])
  assert dict(c.head_options) == {"mode": "decoupled", "temperature": 0.2}
  assert build_model(c).head == heads.get("lwp_dense", mode="decoupled", temperature=0.2)
  ckpt_lib.claim_workdir(tmp_path, c)  # the config.json a run (and load_policy) rebuilds its model from
  stored = ckpt_lib.read_config(tmp_path)
  assert stored == c and build_model(stored).head == build_model(c).head
  other = config_lib.apply_overrides(c, ["head_options.mode=paper"])
  with pytest.raises(ckpt_lib.WorkdirError, match="head_options"):
    ckpt_lib.claim_workdir(tmp_path, other)


@pytest.mark.parametrize("overrides, message", [
    (["head=rp_dense", "head_options.mode=decoupled"],
     "head 'rp_dense': unknown option(s) ['mode']; valid options: ['dense_points', 'rot_scale', 'trans_scale']"),
    (["head=lwp_dense", "head_options.mode=sideways"], "lwp_dense: mode must be one of"),
    (["head_options=3"], "'head_options' expects a mapping"),
])
def test_bad_head_options_name_the_problem(overrides, message):
  with pytest.raises(ValueError, match=re.escape(message)):
    config_lib.apply_overrides(config_lib.get_preset("test"), overrides)


def test_cosine_schedule_follows_the_formula_and_pins_epochs():
  lr, k = 1e-3, 10
  tx = step_lib.make_optimizer(lr, "cosine", k)
  params = {"w": jnp.zeros(3)}
  opt_state = tx.init(params)
  got = []
  for _ in range(k + 3):  # a constant gradient: Adam's m_hat / sqrt(v_hat) = 1 / (1 + eps), so |update| = lr_t
    updates, opt_state = tx.update({"w": jnp.ones(3)}, opt_state, params)
    got.append(-float(updates["w"][0]))
  t = np.minimum(np.arange(k + 3, dtype=np.float64), k)
  want = lr * (0.01 + 0.99 * 0.5 * (1 + np.cos(np.pi * t / k)))
  # float32 bias correction 1 - 0.999^t cancels: relative error ~ 6e-8 / 0.002 = 3e-5 at t = 2
  np.testing.assert_allclose(got, want, rtol=1e-4)
  with pytest.raises(ValueError, match="lr_schedule' must be one of constant, cosine"):
    config_lib.apply_overrides(config_lib.get_preset("test"), ["lr_schedule=linear"])
  const = config_lib.get_preset("test")
  cos = config_lib.apply_overrides(const, ["lr_schedule=cosine"])
  assert config_lib.diff(const, config_lib.apply_overrides(const, ["epochs=9"])) == {}  # a longer run resumes
  assert set(config_lib.diff(cos, config_lib.apply_overrides(cos, ["epochs=9"]))) == {"epochs"}  # not here


def test_unknown_preset_lists_presets():
  with pytest.raises(ValueError, match="valid presets: paper, quick, test"):
    config_lib.get_preset("huge")


def test_cli_unknown_head_lists_heads_and_exits_nonzero(capsys, tmp_path):
  assert train_cli.main(["--head=pointnet", f"--workdir={tmp_path}/w"]) == 1
  err = capsys.readouterr().err
  assert "unknown head 'pointnet'" in err and "rp_dense" in err and "lwp_dense" in err
  assert not (tmp_path / "w").exists()


def test_cli_rejects_flags_that_are_not_config_overrides():
  with pytest.raises(SystemExit):
    train_cli.main(["--head=flow", "--lr=3"])


# ------------------------------------------------------------------------------------------- update step

def _device_data(cfg, ds_path):
  ds = dataset.load(ds_path)
  model = build_model(cfg)
  # Placed as the loop places them, so the memoised jitted epoch compiled here serves the loop tests too.
  return model, _inputs.device_split(model, ds.train, step_lib.replicated(step_lib.make_mesh()))


def test_nonfinite_step_is_skipped_and_recorded(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "poisoned", poison=True)
  cfg = synthetic_config(ds_path)
  model, data = _device_data(cfg, ds_path)
  m = data["action"].shape[0]
  state = step_lib.init_state(model, step_lib.make_optimizer(cfg.lr), cfg.seeds, N)
  state = jax.device_put(state, step_lib.replicated(step_lib.make_mesh()))
  before = jax.tree.map(np.asarray, state.params)
  epoch = step_lib.jitted_train_epoch(model, cfg.lr, m, cfg.batch_size, step_lib.make_mesh())
  state, _ = epoch(state, data)
  bad = int(state.bad_step[0])
  assert 0 <= bad < m // cfg.batch_size
  # Reference: the steps before the bad one were applied, the bad one was not (step counts good updates).
  assert int(state.step[0]) == m // cfg.batch_size - 1
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.params))
  assert any(not np.array_equal(a, np.asarray(b)) for a, b in zip(jax.tree.leaves(before),
                                                                   jax.tree.leaves(state.params)))


# --------------------------------------------------------------------------------------- end to end (loop)

def test_tiny_training_lowers_the_loss(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path, epochs=4, eval_every=1)
  summary = loop.train_and_evaluate(cfg, tmp_path / "run", log=quiet)
  records = loop.MetricsLog(tmp_path / "run").read()
  train = [r for r in records if r["kind"] == "train"]
  evals = [r for r in records if r["kind"] == "eval"]
  assert [r["epoch"] for r in train] == [1, 2, 3, 4] and [r["epoch"] for r in evals] == [1, 2, 3, 4]
  assert train[-1]["loss"][0] < train[0]["loss"][0]
  assert evals[-1]["train_loss"][0] < evals[0]["train_loss"][0]
  assert summary["epoch"] == 4 and np.isfinite(summary["test_loss"][0])
  assert json.loads((tmp_path / "run" / loop.SUMMARY_FILE).read_text())["train_loss"] == summary["train_loss"]
  assert all(k in train[0] for k in ("updates_per_s", "epoch_s", "step"))
  assert [r["kind"] for r in records].count("compile") == 1


def test_nan_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path, epochs=1)
  work = tmp_path / "run"
  loop.train_and_evaluate(cfg, work, log=quiet)  # a good checkpoint at epoch 1
  synthetic_dataset(tmp_path / "ds", poison=True, overwrite=True)  # the data go bad between runs
  (work / loop.DATASET_FILE).unlink()  # else the resume is refused first: other demos than epoch 1's
  argv = ["--preset=test", f"--workdir={work}", f"--set=dataset={ds_path}", "--set=collect=False",
          "--set=num_eval=0", f"--set=num_points={N}", "--set=batch_size=4", "--set=epochs=2"]
  assert train_cli.main(argv) == 1
  err = capsys.readouterr().err
  assert "non-finite loss" in err and "update step" in err and "last good checkpoint is epoch 1" in err
  from dense6d_jax.train.checkpoint import Checkpointer
  assert Checkpointer(work).all_epochs() == [1]


def test_missing_dataset_names_the_path(tmp_path, capsys):
  argv = ["--preset=test", f"--workdir={tmp_path}/run", f"--set=dataset={tmp_path}/absent",
          "--set=collect=False"]
  assert train_cli.main(argv) == 1
  assert f"dataset {tmp_path}/absent does not exist" in capsys.readouterr().err


def test_malformed_dataset_names_the_field(tmp_path, capsys):
  ds_path = synthetic_dataset(tmp_path / "ds")
  np.savez(ds_path / "train.npz", **{k: v for k, v in np.load(ds_path / "train.npz").items() if k != "action"})
  argv = ["--preset=test", f"--workdir={tmp_path}/run", f"--set=dataset={ds_path}", "--set=collect=False",
          f"--set=num_points={N}"]
  assert train_cli.main(argv) == 1
  assert "missing field 'action'" in capsys.readouterr().err


def test_dataset_of_another_point_count_names_the_field(tmp_path):
  ds = dataset.load(synthetic_dataset(tmp_path / "ds"))
  with pytest.raises(_inputs.DataError, match="'num_points' is 64, the config has num_points=32"):
    _inputs.check_dataset(ds, dataclasses.replace(synthetic_config(tmp_path / "ds"), num_points=32))
  bad = dict(ds.train, mask=ds.train["mask"][:, :10])
  with pytest.raises(_inputs.DataError, match=r"'train.mask' has shape \(24, 10\)"):
    _inputs.check_split("train", bad, N)
