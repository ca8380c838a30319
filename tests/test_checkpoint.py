"""Checkpoints: round trip to identical actions, resume == uninterrupted, a workdir of another config."""

import dataclasses
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax.data import dataset
from dense6d_jax.train import checkpoint as ckpt_lib, loop, step as step_lib
from test_train import N, _device_data, quiet, synthetic_config, synthetic_dataset


def _leaves_equal(a, b):
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_round_trip_rebuilds_the_policy_and_gives_identical_actions(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path)
  model, data = _device_data(cfg, ds_path)
  mesh = step_lib.make_mesh()
  state = jax.device_put(step_lib.init_state(model, step_lib.make_optimizer(cfg.lr), cfg.seeds, N),
                         step_lib.replicated(mesh))
  epoch = step_lib.jitted_train_epoch(model, cfg.lr, int(data["action"].shape[0]), cfg.batch_size, mesh)
  state, _ = epoch(state, data)
  state = jax.device_get(state)
  work = tmp_path / "run"
  ckpt_lib.claim_workdir(work, cfg)
  ckpt = ckpt_lib.Checkpointer(work)
  ckpt.save(1, state, cfg)
  ckpt.close()

  policy = ckpt_lib.load_policy(work)  # rebuilt from the stored config alone
  assert policy.config == cfg and policy.epoch == 1 and policy.seed == cfg.seed
  assert policy.model == model  # same backbone config and head
  one = jax.tree.map(lambda x: x[0], state)
  assert _leaves_equal(policy.variables["params"], one.params)

  ds = dataset.load(ds_path)
  act = jax.jit(lambda v, p, c, m, k: model.act(v, p, c, m, k))
  for i, key in zip((0, 5, 9), jax.random.split(jax.random.PRNGKey(3), 3)):
    obs = [jnp.asarray(ds.test[f][i]) for f in ("points", "classes", "mask")]
    a_mem = act({"params": one.params, **one.model_state}, *obs, key)
    a_ckpt = act(policy.variables, *obs, key)
    assert a_mem.shape == (6,) and np.all(np.isfinite(a_mem))
    np.testing.assert_array_equal(np.asarray(a_ckpt), np.asarray(a_mem))
    # Policy.act runs op by op (no jit): same function, XLA-vs-eager rounding only.
    np.testing.assert_allclose(np.asarray(policy.act(*obs, key)), np.asarray(a_mem), rtol=1e-4, atol=1e-8)


def test_resume_equals_uninterrupted(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path, epochs=3)
  loop.train_and_evaluate(cfg, tmp_path / "straight", log=quiet)
  # "Killed" after the checkpoint of epoch 1: the same command again continues from it.
  loop.train_and_evaluate(dataclasses.replace(cfg, epochs=1), tmp_path / "resumed", log=quiet)
  logs = []
  loop.train_and_evaluate(cfg, tmp_path / "resumed", log=logs.append)
  assert any("resumed from the checkpoint of epoch 1" in line for line in logs)
  _, _, a, ea = ckpt_lib.load_state(tmp_path / "straight")
  _, _, b, eb = ckpt_lib.load_state(tmp_path / "resumed")
  assert ea == eb == 3
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-7)
  epochs = [r["epoch"] for r in loop.MetricsLog(tmp_path / "resumed").read() if r["kind"] == "train"]
  assert epochs == [1, 2, 3]


def test_workdir_of_another_config_says_what_differs(tmp_path):
  cfg = synthetic_config(tmp_path / "ds")
  ckpt_lib.claim_workdir(tmp_path / "run", cfg)
  ckpt_lib.claim_workdir(tmp_path / "run", dataclasses.replace(cfg, epochs=9))  # longer run: allowed
  other = dataclasses.replace(cfg, lr=0.5, head="flow")
  with pytest.raises(ckpt_lib.WorkdirError, match=r"head: stored 'rp_dense' != requested 'flow', "
                                                  r"lr: stored 0.001 != requested 0.5"):
    ckpt_lib.claim_workdir(tmp_path / "run", other)


def test_cli_workdir_of_another_config_exits_nonzero(tmp_path, capsys):
  from experiments import train as train_cli
  ckpt_lib.claim_workdir(tmp_path / "run", synthetic_config(tmp_path / "ds"))
  assert train_cli.main(["--preset=test", "--head=flow", f"--workdir={tmp_path}/run"]) == 1
  assert "holds a run of another config" in capsys.readouterr().err


def test_load_policy_without_checkpoint_is_an_error(tmp_path):
  ckpt_lib.claim_workdir(tmp_path / "run", synthetic_config(tmp_path / "ds"))
  with pytest.raises(ckpt_lib.WorkdirError, match="holds no checkpoint"):
    ckpt_lib.load_policy(tmp_path / "run")


@pytest.mark.slow
def test_sigkill_and_rerun_equals_uninterrupted(tmp_path):
  """A real kill (SIGKILL mid-run, after the first checkpoint) and the same command again."""
  ds_path = synthetic_dataset(tmp_path / "ds")
  argv = [sys.executable, "-m", "experiments.train", "--preset=test", f"--set=dataset={ds_path}",
          "--set=collect=False", "--set=num_eval=0", f"--set=num_points={N}", "--set=batch_size=4",
          "--set=epochs=6", "--set=ckpt_every=2"]
  env = dict(os.environ, PYTHONPATH=os.getcwd())
  subprocess.run(argv + [f"--workdir={tmp_path}/straight"], check=True, env=env, capture_output=True)
  proc = subprocess.Popen(argv + [f"--workdir={tmp_path}/killed"], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
  ckdir = tmp_path / "killed" / ckpt_lib.CHECKPOINT_DIR
  while proc.poll() is None and not (ckdir / "2").exists():
    time.sleep(0.05)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  subprocess.run(argv + [f"--workdir={tmp_path}/killed"], check=True, env=env, capture_output=True)
  _, _, a, _ = ckpt_lib.load_state(tmp_path / "straight")
  _, _, b, _ = ckpt_lib.load_state(tmp_path / "killed")
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-7)
