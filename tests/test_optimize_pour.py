"""experiments.optimize_pour's defaults and console: the default direction is the best-measured record's, the run
names its direction, and the table and summaries give both of the demonstrator's references."""

import json
import pathlib

import pytest
from absl import flags

from dense6d_jax import diff
from experiments import optimize_pour

RECORD = pathlib.Path(__file__).parents[1] / "results" / "optimize_pour" / "gpu_demonstrator_smoothed" / "record.json"


def _rows():
  """Three configurations of one group whose demonstrator's replay (0.777 / 0.55 / 0.97) and closed loop (0.951 /
  0.60 / 0.98) disagree, so the counts above them differ: after 0.90 / 0.50 / 0.96, best 0.96 / 0.60 / 0.97."""
  closed, replay = [0.951, 0.60, 0.98], [0.777, 0.55, 0.97]
  after, best = [0.90, 0.50, 0.96], [0.96, 0.60, 0.97]
  return [{"config": i, "seed": 3000000 + i, "start": "demonstrator", "learning_rate": 0.001, "num_water": 256,
           "demonstrator_closed_loop": closed[i], "demonstrator": replay[i], "before": replay[i],
           "after": after[i], "best": best[i], "best_iteration": 3, "surrogate_before": 0.7, "surrogate_after": 0.8,
           "success_after": after[i] > 0.75, "success_best": best[i] > 0.75} for i in range(3)]


def test_the_default_direction_is_the_best_measured_records():
  fv = flags.FlagValues()
  fl = optimize_pour.define_flags(fv)
  fv(["optimize_pour"])
  rec = json.loads(RECORD.read_text())["trajectory_config"]
  assert fl["direction"].value == "smoothed" == rec["direction"]
  for name in ("num_samples", "sigma", "knots", "smoothed_objective"):
    assert fl[name].value == rec[name], name
  assert float(fl["learning_rate"].value[0]) == rec["learning_rate"]
  assert optimize_pour.DEFAULTS.validate() == optimize_pour.DEFAULTS


def test_the_run_names_its_direction_and_what_it_is_good_for():
  d = optimize_pour.DEFAULTS
  smoothed = optimize_pour.describe_direction(d, "walls", ["demonstrator"])
  assert smoothed.startswith("randomised smoothing of the real performance, 8 antithetic pairs")
  assert "gpu_demonstrator_smoothed" in smoothed and "tilt start" not in smoothed
  # the real performance is flat from the tilt start: the line says what to run there instead
  assert "--smoothed_objective=surrogate" in optimize_pour.describe_direction(d, "walls", ["demonstrator", "tilt"])
  walls = optimize_pour.describe_direction(diff.TrajectoryConfig(direction="gradient"), "walls", ["demonstrator"])
  assert "biased" in walls and "0.909 -> 0.848" in walls
  exact = optimize_pour.describe_direction(diff.TrajectoryConfig(direction="gradient"), "all", ["demonstrator"])
  assert "exact" in exact and "overflows" in exact
  assert "baseline" in optimize_pour.describe_direction(diff.TrajectoryConfig(direction="random"), "walls", [])


def test_table_explains_its_columns_and_shows_both_references():
  lines = optimize_pour.table_lines(_rows(), replayed=True)
  legend, header, first = lines[0], lines[1], lines[2]
  for column in ("before", "after", "best", "@it", "surr0", "surrK", "demo_cl", "demo_rp"):
    assert column in header.split(), column
    assert column in legend, column
  assert "closed-loop" in legend and "replayed open loop" in legend
  cells = first.split()
  assert cells[header.split().index("demo_cl")] == "0.951" and cells[header.split().index("demo_rp")] == "0.777"
  assert cells[header.split().index("surrK")] == "0.800"
  assert "no replay" in optimize_pour.table_lines(_rows(), replayed=False)[0]


def test_summary_counts_above_each_of_the_demonstrators_references():
  s = optimize_pour.summarise(_rows(), 0.75, robust=False)
  assert (s["above_demonstrator_after"], s["above_demonstrator_closed_loop_after"]) == (1, 0)
  assert (s["above_demonstrator_best"], s["above_demonstrator_closed_loop_best"]) == (2, 1)
  assert s["mean_demonstrator"] == pytest.approx((0.777 + 0.55 + 0.97) / 3)
  assert s["mean_demonstrator_closed_loop"] == pytest.approx((0.951 + 0.60 + 0.98) / 3)
  assert (s["success_before"], s["success_after"], s["success_best"]) == (2, 2, 2)
  line, = optimize_pour.summary_lines("demonstrator, lr 0.001", s, 3, replayed=True, replicas=0)
  assert "replayed here (mean 0.766): above on 1/3 (best: 2/3)" in line
  assert "closed-loop pour (mean 0.844): above on 0/3 (best: 1/3)" in line
  line, = optimize_pour.summary_lines("tilt, lr 0.001", s, 3, replayed=False, replicas=0)
  assert "replayed" not in line and "closed-loop pour" in line
