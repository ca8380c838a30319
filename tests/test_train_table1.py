"""Table I: mean +- standard error against NumPy, and a one-head table end to end on synthetic data."""

import numpy as np
import pytest

from dense6d_jax import report
from experiments import table1
from test_train import N, synthetic_dataset


def test_mean_and_standard_error_match_numpy():
  v = [0.2, 0.5, 0.9]
  m, se = report.mean_se(v)
  assert np.isclose(m, np.mean(v)) and np.isclose(se, np.std(v, ddof=1) / np.sqrt(3))
  assert np.isnan(report.mean_se([0.4])[1])


def test_table_and_figure_are_written(tmp_path, capsys):
  """One head end to end; with eval_twins on, SFP-Dense (after RP-Dense in --heads) gets no run of its own:
  its row is the RP-Dense networks (same losses), and the table says so."""
  ds = synthetic_dataset(tmp_path / "ds")
  argv = ["--preset=test", "--heads=rp_dense,sfp_dense", "--seeds=1", f"--workdir={tmp_path}/runs",
          f"--results={tmp_path}/results", f"--set=dataset={ds}", "--set=collect=False", "--set=data.num_eval=0",
          f"--set=data.num_points={N}", "--set=batch_size=4", "--set=epochs=1", "--set=eval_twins=true"]
  assert table1.main(argv) == 0
  assert ("===== sfp_dense: not trained apart, the rp_dense networks read out with sfp_dense"
          in capsys.readouterr().out)
  assert not (tmp_path / "runs" / "sfp_dense").exists() and (tmp_path / "runs" / "rp_dense").is_dir()
  md = (tmp_path / "results" / "table1.md").read_text()
  assert "| RP-Dense |" in md and "| 0.68 | 0.77 |" in md  # the paper's success / percentage beside ours
  rows = {l.split(" | ")[0]: l.split(" | ")[1:3] for l in md.splitlines() if l.startswith(("| RP-Dense |",
                                                                                            "| SFP-Dense |"))}
  assert len(rows) == 2 and rows["| RP-Dense"] == rows["| SFP-Dense"]  # same networks: same losses
  assert "SFP-Dense was not trained apart" in md
  assert "command: `python -m experiments.table1 --preset=test" in md and "jax " in md
  assert "NOT the paper's protocol" in md and "Not finished" not in md
  png = (tmp_path / "results" / "fig4.png").read_bytes()
  assert png[:8] == b"\x89PNG\r\n\x1a\n"
  assert not [p for p in (tmp_path / "results").iterdir() if p.name.startswith(".")]  # no temp files left


def test_unknown_head_is_refused(capsys):
  assert table1.main(["--heads=flow,cnn"]) == 1
  assert "unknown head(s) ['cnn']" in capsys.readouterr().err


def test_an_unfinished_table_lists_the_pending_heads():
  hw = {"devices": ["cpu"], "backend": "cpu", "num_devices": 1, "cpu": "x", "cpu_count": 2, "jax": "0"}
  s = {"train_loss": [0.5, 0.7], "test_loss": [0.6, 0.8], "success": [0.2, 0.4], "performance": [0.3, 0.5],
       "seeds": [0, 1], "epoch": 3, "reading": "ours: weighting=softmax", "validation": {"success": [0.5, 1.0]}}
  md = report.render_table({"flow": s}, "cmd", hw, "cfg", pending=["rp_dense", "lwp_dense"])
  m, se = report.mean_se([0.2, 0.4])
  assert (f"| ToolFlowNet | ours: weighting=softmax | 0.6000 ± 0.1000 | 0.7000 ± 0.1000 | 0.75 ± 0.25 | "
          f"{m:.2f} ± {se:.2f} |") in md
  assert "Not finished (yet): rp_dense, lwp_dense." in md and "RP-Dense" not in md


def test_per_configuration_outcomes_are_tabulated():
  hw = {"devices": ["cpu"], "backend": "cpu", "num_devices": 1, "cpu": "x", "cpu_count": 2, "jax": "0"}
  pc = {"success": [[1, 0, 1], [1, 1, 0]], "spilled": [[0.1, 0.3, 0.0], [0.0, 0.3, 0.0]],
        "rejected": [[0, 0, 0], [0, 0, 1]], "performance": [[0.9, 0.1, 0.8], [0.9, 0.8, 0.2]]}
  s = {"train_loss": [0.5, 0.7], "test_loss": [0.6, 0.8], "success": [2 / 3, 2 / 3], "seeds": [0, 1], "epoch": 3,
       "per_config": pc}
  md = report.render_table({"flow": s, "sfp_dense": {**s, "per_config": None}}, "cmd", hw, "cfg")
  # seeds succeeding per config; failed episodes: (0, 1) spilled 0.3, (1, 2) stuck (its last move rejected)
  assert ("| ToolFlowNet | `211` | reference | spilled 0.117, rejected 0.167; failures: 1 stuck, 1 spilled, "
          "0 under-poured of 6 episodes |") in md
  assert "| SFP-Dense | `" not in md  # no per-configuration record: no row
  # Recorded with pour_water's Config.rejection_rules: the stuck episodes by the rule that refused the move.
  # Keys in another order (a pytree's sorted one, as eval_<epoch>.json has them): counts in the env's.
  by_rule = {"rejected_domain": [[0, 0, 0], [0, 0, 0]], "rejected_ground": [[0, 0, 0], [0, 0, 0]],
             "rejected_target": [[0, 0, 0], [0, 0, 1]]}
  assert report.failure_kinds({**pc, **by_rule}) == (
      "; failures: 1 stuck (0 ground, 0 domain, 1 target), 1 spilled, 0 under-poured of 6 episodes")
  rp = {**s, "per_config": {"success": [[0, 0, 1], [0, 1, 1]]}}
  md = report.render_table({"flow": s, "rp_dense": rp}, "cmd", hw, "cfg")
  d = np.array([1, 0.5, 0.5]) - np.array([0, 0.5, 1])  # flow's seed-mean success minus RP-Dense's, per config
  assert f"| ToolFlowNet | `211` | {d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(3):.2f} |" in md
  assert "| RP-Dense | `012` | reference |" in md and "success - RP-Dense (paired)" in md


def test_a_head_stopped_on_its_time_budget_ends_the_call_and_resumes(tmp_path, capsys):
  """With max_train_seconds, a head that stops early ends table1's call (exit 0, nothing claimed for it);
  the same command again resumes it and then writes the table."""
  ds = synthetic_dataset(tmp_path / "ds")
  base = ["--preset=test", "--heads=rp_dense", "--seeds=1", f"--workdir={tmp_path}/runs",
          f"--results={tmp_path}/results", f"--set=dataset={ds}", "--set=collect=False", "--set=data.num_eval=0",
          f"--set=data.num_points={N}", "--set=batch_size=4", "--set=epochs=3"]
  assert table1.main(base + ["--set=max_train_seconds=1e-3"]) == 0
  out = capsys.readouterr().out
  assert "rp_dense stopped on its time budget at epoch 1/3" in out
  assert not (tmp_path / "results" / "table1.md").exists()  # no finished head: no table
  assert table1.main(base) == 0
  md = (tmp_path / "results" / "table1.md").read_text()
  assert "| RP-Dense |" in md and "Not finished" not in md and "'rp_dense': 3" in md


@pytest.mark.slow
def test_assemble_tabulates_per_seed_and_vmapped_runs_and_lists_the_rest(tmp_path, capsys):
  """--assemble trains nothing: RP-Dense's seeds in two work directories (gpu_chunk.sh's layout), flow's in
  one vmapped job; SFP-Dense's seed 1 stopped on its budget and LWP-Dense never started are listed."""
  import dataclasses
  import json
  from dense6d_jax.train import fingerprint, loop
  from test_train import quiet, synthetic_config
  # A test split as large as the train split: the Evaluator's split loss then runs on one shape (compiled
  # once per head) instead of two.
  ds = synthetic_dataset(tmp_path / "ds", test_episodes=4)
  runs = tmp_path / "runs"
  cfg = synthetic_config(ds, epochs=2)

  def train(head, tag, seed, num_seeds=1, **kw):
    return loop.train_and_evaluate(dataclasses.replace(cfg, head=head, seed=seed, num_seeds=num_seeds, **kw),
                                   runs / tag, log=quiet)

  rp0, rp1 = train("rp_dense", "rp_dense", 0), train("rp_dense", "rp_dense_s1", 1)
  fl = train("flow", "flow", 0, num_seeds=2)
  train("sfp_dense", "sfp_dense", 0)
  assert train("sfp_dense", "sfp_dense_s1", 1, max_train_seconds=1e-3)["complete"] is False
  argv = ["--preset=test", "--heads=rp_dense,flow,sfp_dense,lwp_dense", "--seeds=2", f"--workdir={runs}",
          f"--results={tmp_path}/results", f"--set=dataset={ds}", "--set=collect=False", "--set=data.num_eval=0",
          f"--set=data.num_points={N}", "--set=batch_size=4", "--set=epochs=2", "--assemble"]
  before = sorted(p.name for p in runs.iterdir())
  assert table1.main(argv) == 0
  out = capsys.readouterr().out
  assert sorted(p.name for p in runs.iterdir()) == before  # nothing trained, no work directory made
  assert "sfp_dense (seed 1 at epoch 1/2 in" in out and "lwp_dense (seed(s) [1, 0] not started)" not in out
  assert "lwp_dense (seed(s) [0, 1] not started)" in out
  md = (tmp_path / "results" / "table1.md").read_text()
  cell = lambda v: "{:.4f} ± {:.4f}".format(*report.mean_se(v))
  # Each row names its reading: the test preset's differences from the paper protocol.
  read = "ours: fps_start=fixed, dof=3, observation=surface"
  assert f"| RP-Dense | {read} | {cell([rp0['train_loss'][0], rp1['train_loss'][0]])} | " \
         f"{cell([rp0['test_loss'][0], rp1['test_loss'][0]])} |" in md
  assert f"| ToolFlowNet | {read} | {cell(fl['train_loss'])} | {cell(fl['test_loss'])} |" in md
  assert "SFP-Dense |" not in md and "Not finished (yet): sfp_dense" in md and "lwp_dense" in md
  from dense6d_jax.data import dataset as dataset_lib
  assert "trained on cpu" in md and f"demos sha256 {fingerprint.dataset_fingerprint(dataset_lib.load(ds))[:16]}" in md
  assert (tmp_path / "results" / "fig4.png").read_bytes()[:4] == b"\x89PNG"

  # A run of another config under the root is named, not averaged in.
  json_cfg = json.loads((runs / "rp_dense_s1" / "config.json").read_text())
  (runs / "rp_dense_s1" / "config.json").write_text(json.dumps({**json_cfg, "lr": 0.5}))
  assert table1.main(argv) == 1
  err = capsys.readouterr().err
  assert "rp_dense_s1 holds a run of another config" in err and "lr: stored 0.5 != requested 0.001" in err


def test_a_twin_run_is_read_out_with_the_other_head():
  """`readout_summary`: the twin's final evaluation of this head's readout replaces the rollout results;
  the losses stay (the same networks); no readout on record while rollouts exist -> None."""
  summ = {"head": "rp_dense", "seeds": [0, 1], "train_loss": [0.1, 0.2], "success": [0.4, 0.6],
          "performance": [0.5, 0.7], "per_config": {"success": [[1, 0], [1, 1]]},
          "twins": {"sfp_dense": {"success": [0.2, 0.8], "performance": [0.3, 0.9],
                                  "per_config": {"success": [[0, 0], [1, 1]]}}}}
  assert report.readout_summary(summ, "sfp_dense", "rp_dense") == {
      "head": "sfp_dense", "readout_of": "rp_dense", "seeds": [0, 1], "train_loss": [0.1, 0.2],
      "success": [0.2, 0.8], "performance": [0.3, 0.9], "per_config": {"success": [[0, 0], [1, 1]]}}
  no_readout = {k: v for k, v in summ.items() if k != "twins"}
  assert report.readout_summary(no_readout, "sfp_dense", "rp_dense") is None
  losses_only = {"head": "rp_dense", "seeds": [0], "train_loss": [0.1]}  # num_eval=0: no rollouts at all
  assert report.readout_summary(losses_only, "sfp_dense", "rp_dense")["train_loss"] == [0.1]


def test_head_options_are_checked_against_the_heads_asked_for(tmp_path, capsys):
  """`--heads=lwp_dense --set head_options.weighting=softmax` is a valid table (the preset's own head, RP-Dense,
  has no such option); the same option for a head without it is refused, naming it."""
  argv = ["--preset=test", "--seeds=1", f"--workdir={tmp_path}/none", f"--results={tmp_path}/res", "--assemble"]
  assert table1.main(argv + ["--heads=lwp_dense", "--set=head_options.weighting=softmax"]) == 1
  err = capsys.readouterr().err
  assert "no head has finished" in err and "unknown option" not in err
  assert table1.main(argv + ["--heads=rp_dense", "--set=head_options.weighting=softmax"]) == 1
  assert "unknown option(s) ['weighting']" in capsys.readouterr().err
