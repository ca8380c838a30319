"""Checkpoints: round trip to identical actions, resume == uninterrupted (and the record of which process trained
which epochs), a workdir of another config."""

import dataclasses
import json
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
from dense6d_jax.report import assembly as report_assembly
from dense6d_jax.train import checkpoint as ckpt_lib, fingerprint, loop, metrics_log, step as step_lib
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
    np.testing.assert_array_equal(np.asarray(policy.act(*obs, key)), np.asarray(a_mem))  # jitted: same program


def check_resume_equals_uninterrupted(cfg, tmp_path):
  """Trains `cfg` (3 epochs) straight into tmp_path/straight and as 1 epoch + the same command again into
  tmp_path/resumed; asserts the resume and equal final states; returns the straight run's summary and state."""
  summary = loop.train_and_evaluate(cfg, tmp_path / "straight", log=quiet)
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
  return summary, a


def test_resume_equals_uninterrupted(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "ds")
  check_resume_equals_uninterrupted(synthetic_config(ds_path, epochs=3), tmp_path)
  epochs = [r["epoch"] for r in metrics_log.MetricsLog(tmp_path / "resumed").read() if r["kind"] == "train"]
  assert epochs == [1, 2, 3]


def test_a_resumed_run_names_each_process_and_the_final_evaluation(tmp_path, monkeypatch):
  ds = synthetic_dataset(tmp_path / "ds")
  run = tmp_path / "run"
  monkeypatch.setenv("DENSE6D_COMMIT", "aaaaaaa")
  loop.train_and_evaluate(synthetic_config(ds, epochs=1), run, log=quiet)
  monkeypatch.setenv("DENSE6D_COMMIT", "bbbbbbb")
  summary = loop.train_and_evaluate(synthetic_config(ds, epochs=3), run, log=quiet)  # resumes at epoch 1
  assert summary["commit"] == "bbbbbbb"
  hist = report_assembly.training_history(run)
  assert [(h["first"], h["last"], h["commit"]) for h in hist] == [(1, 1, "aaaaaaa"), (2, 3, "bbbbbbb")]
  # each call evaluated its last epoch (the 1-epoch run's final evaluation, then the 3-epoch run's)
  assert hist[0]["eval_by"]["commit"] == "aaaaaaa" and hist[-1]["eval_by"]["commit"] == "bbbbbbb"
  line = report_assembly.history_line(hist)
  device = summary["hardware"]["devices"][0]
  assert line.startswith(f"epochs 1 on {device} at aaaaaaa (") and f"; 2-3 on {device} at bbbbbbb (" in line
  assert line.endswith(f"; final evaluation on {device} at bbbbbbb")


def test_time_budget_stops_off_grid_and_resuming_equals_uninterrupted(tmp_path, capsys):
  """max_train_seconds: a stop after epoch 1 and one after epoch 2 (both off the ckpt_every=5 grid), each
  with a checkpoint, no final evaluation and "complete": false; the same command without a budget then
  finishes exactly as an uninterrupted run."""
  from experiments import train as train_cli
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path, epochs=4, ckpt_every=5, max_to_keep=5)
  straight = loop.train_and_evaluate(cfg, tmp_path / "straight", log=quiet)
  assert straight["complete"] is True and straight["epoch"] == 4
  work = tmp_path / "chunked"
  tiny = dataclasses.replace(cfg, max_train_seconds=1e-3)  # already over budget after the first epoch
  first = loop.train_and_evaluate(tiny, work, log=quiet)
  assert (first["complete"], first["epoch"], first["epochs"]) == (False, 1, 4)
  assert "train_loss" not in first and "success" not in first  # the final evaluation was skipped
  assert json.loads((work / loop.SUMMARY_FILE).read_text())["complete"] is False
  assert ckpt_lib.Checkpointer(work).all_epochs() == [1]
  # The CLI says it stopped on its budget and how to resume; the budget is a resumable field.
  argv = ["--preset=test", f"--workdir={work}", f"--set=dataset={ds_path}", "--set=collect=False",
          "--set=data.num_eval=0", f"--set=data.num_points={N}", "--set=batch_size=4", "--set=epochs=4",
          "--set=ckpt_every=5", "--set=max_to_keep=5", "--set=max_train_seconds=0.001"]
  assert train_cli.main(argv) == 0
  out = capsys.readouterr().out
  assert "STOPPED ON ITS TIME BUDGET" in out and "at epoch 2/4" in out and "run the same command again" in out
  assert ckpt_lib.Checkpointer(work).all_epochs() == [1, 2]
  done = loop.train_and_evaluate(cfg, work, log=quiet)  # no budget: runs to the end
  assert done["complete"] is True and done["epoch"] == 4
  _, _, a, _ = ckpt_lib.load_state(tmp_path / "straight")
  _, _, b, _ = ckpt_lib.load_state(work)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(done["train_loss"], straight["train_loss"], rtol=1e-6)
  epochs = [r["epoch"] for r in metrics_log.MetricsLog(work).read() if r["kind"] == "train"]
  assert epochs == [1, 2, 3, 4]


def test_resume_on_other_demos_is_refused(tmp_path):
  ds_path = synthetic_dataset(tmp_path / "ds")
  cfg = synthetic_config(ds_path, epochs=1)
  loop.train_and_evaluate(cfg, tmp_path / "run", log=quiet)
  assert json.loads((tmp_path / "run" / fingerprint.DATASET_FILE).read_text())["sha256"] == \
      fingerprint.dataset_fingerprint(dataset.load(ds_path))
  again = synthetic_dataset(tmp_path / "again")  # the same demos written again (another `created` date)
  assert fingerprint.dataset_fingerprint(dataset.load(again)) == fingerprint.dataset_fingerprint(dataset.load(ds_path))
  record = json.loads((tmp_path / "run" / fingerprint.DATASET_FILE).read_text())
  assert record["arrays"] == fingerprint.dataset_array_hashes(dataset.load(ds_path))
  assert "train/points" in record["arrays"] and "eval/" in " ".join(record["arrays"])
  synthetic_dataset(ds_path, seed=1, overwrite=True)  # "re-collected", other demos
  from dense6d_jax.train._inputs import DataError
  with pytest.raises(DataError, match=r"is not the one the checkpoints in .* were trained on .*arrays that "
                                      r"differ: .*train/points.*refusing to resume from epoch 1"):
    loop.train_and_evaluate(dataclasses.replace(cfg, epochs=2), tmp_path / "run", log=quiet)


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
          "--set=collect=False", "--set=data.num_eval=0", f"--set=data.num_points={N}", "--set=batch_size=4",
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
