"""bench_eval at the test preset, shrunk further with --set: the CLI prints a consistent table and writes
every stage to the JSON, its clock replaced by one of known readings so that every figure it derives is checked
against the durations that clock gives; its two timers against a scripted clock; bad flags are named."""

import itertools
import json
import types

import pytest
from absl import flags

from benchmarks import bench_eval

# The test preset with the cheapest simulator and network shapes that still run every stage, compiled with
# LLVM optimisation off (CPU compiles dominate: ~17 s of the ~22 s on 2 cores).
_TINY = ["--preset=test", "--batches=2", "--steps=2", "--repeats=2", "--split_samples=6", "--evaluator_samples=5,3",
         "--compiler_option=xla_backend_optimization_level=0",
         "--set=data.num_points=32", "--set=eval_batch_size=4", "--set", "data.env.settle_steps=0",
         "--set=data.env.action_repeat=1", "--set=data.env.substeps=1", "--set=data.env.pbf.iterations=1",
         "--set=data.env.pbf.neighbour_search=all_pairs", "--set=data.env.water_dim_range=(2, 2)",
         "--set=data.env.num_particles=32",
         "--set=backbone_overrides.norm=none", "--set=backbone_overrides.global_mlp=(8,)",
         "--set=backbone_overrides.fp3_mlp=(8,)", "--set=backbone_overrides.fp2_mlp=(8,)",
         "--set=backbone_overrides.fp1_mlp=(8,)", "--set=backbone_overrides.head_mlp=(8,)"]


def _run_main(argv):
  fv = flags.FlagValues()
  fl = bench_eval.define_flags(fv)
  fv(["bench_eval"] + argv)
  bench_eval.main(["bench_eval"], fl)


DT = 0.25  # seconds between two readings of the fixed-step clock (exact in binary, so are its sums)


def _scripted_clock(readings):
  it = iter(readings)
  return types.SimpleNamespace(perf_counter=lambda: next(it))


def test_timers_read_the_clock_as_documented(monkeypatch):
  """_timed: (best, first) of the calls, each between two readings; _compile: (lower, lower + compile)."""
  calls = []
  monkeypatch.setattr(bench_eval, "time", _scripted_clock([0.0, 3.0, 10.0, 11.5, 20.0, 22.0]))
  assert bench_eval._timed(lambda *a: calls.append(a), (1, 2), 3) == (1.5, 3.0)
  assert calls == [(1, 2)] * 3

  class _Fn:
    def lower(self, *args):
      calls.append(("lower", args))
      return types.SimpleNamespace(compile=lambda compiler_options=None: ("compiled", compiler_options))

  monkeypatch.setattr(bench_eval, "time", _scripted_clock([5.0, 5.5, 7.0]))
  assert bench_eval._compile(_Fn(), (4,), (("xla_backend_optimization_level", 0),)) == (
      ("compiled", {"xla_backend_optimization_level": 0}), 0.5, 2.0)
  assert calls[-1] == ("lower", (4,))


@pytest.mark.slow
def test_main_prints_every_stage_and_writes_json(tmp_path, capsys, monkeypatch):
  # every reading DT after the one before: each call timed between two readings lasts DT, a compile (lowering,
  # then compiling, three readings) 2 DT; the Evaluator keeps its own clock
  ticks = itertools.count()
  monkeypatch.setattr(bench_eval, "time", types.SimpleNamespace(perf_counter=lambda: DT * next(ticks)))
  out = tmp_path / "sub" / "bench_eval.json"
  _run_main(_TINY + [f"--out={out}"])
  text = capsys.readouterr().out
  table = [ln for ln in text.splitlines() if ln.startswith("| ")]
  assert table[0] == "| C | episodes | stage | compile s | run s | ms/step | +ms/step | share of policy |"
  rows = [ln.split(" | ") for ln in table[1:6]]
  assert [r[2] for r in rows] == list(bench_eval.ROLLOUT_STAGES)
  assert all(r[0] == "| 2" and r[1] == "2" for r in rows)
  assert table[6] == "| M | seeds | compile s | run s | ms/sample | samples/s |"
  assert table[7].startswith("| 6 | 1 | ")
  # the whole evaluation: test preset, 2 validation + 2 held-out configurations, no twins
  assert table[8] == "| part | first call s | warm s | share of warm |"
  assert [ln.split(" | ")[0] for ln in table[9:]] == [
      "| train_loss", "| test_loss", "| validation", "| heldout", "| whole evaluation (2 rollout sets)",
      "| validation only (as during training; sum of its parts)"]
  assert "2 validation + 2 held-out configurations x 1 seed(s), split losses over 5 train + 3 test" in text
  assert "device: cpu" in text and "jax " in text and "preset test" in text and "N = 32 points" in text
  assert "P = 32 particle slots per env" in text and "2 policy steps x 1 simulator steps" in text

  data = json.loads(out.read_text())
  assert data["command"].startswith("python -m benchmarks.bench_eval --preset=test")
  assert "--set=data.env.settle_steps=0" in data["command"]
  su = data["setup"]
  assert su["particles"] == 32 and su["num_points"] == 32 and su["steps"] == 2 and su["seeds"] == 1
  assert su["jax"] and su["backend"] == "cpu" and su["config"]["data"]["num_points"] == 32
  assert su["compiler_options"] == {"xla_backend_optimization_level": 0}
  assert su["config"]["data"]["env"]["water_dim_range"] == [2, 2] and su["config"]["backbone_overrides"]["norm"] == "none"
  assert [r["stage"] for r in data["rows"]] == list(bench_eval.STAGES)
  ev = data["rows"][6]
  assert (ev["stage"], ev["train_samples"], ev["test_samples"], ev["rollout_sets"]) == ("evaluator", 5, 3, 2)
  assert list(ev["parts_s"]) == ["train_loss", "test_loss", "validation", "heldout"]
  assert 0 < sum(ev["parts_s"].values()) <= ev["run_s"] and ev["first_s"] >= ev["run_s"]
  assert ev["periodic_s"] == pytest.approx(sum(ev["parts_s"][k] for k in ("train_loss", "test_loss", "validation")))
  for r in data["rows"][:6]:
    assert "error" not in r
    assert (r["lower_s"], r["compile_s"], r["run_s"], r["first_s"]) == (DT, 2 * DT, DT, DT), r["stage"]
  rollouts = data["rows"][:5]
  for i, r in enumerate(rollouts):  # equal stage times: the whole increment is the first stage's
    assert r["batch"] == 2 and r["episodes"] == 2 and r["steps"] == 2
    assert r["ms_per_step"] == 1e3 * DT / 2
    assert r["increment_ms_per_step"] == (1e3 * DT / 2 if i == 0 else 0.0)
    assert r["share_of_policy"] == (1.0 if i == 0 else 0.0)
  assert [r["increment_over"] for r in rollouts] == [None, *bench_eval.ROLLOUT_STAGES[:4]]
  split = data["rows"][5]
  assert split["samples"] == 6 and split["chunk"] == 4
  assert split["indices_s"] == 4 * DT  # around the synthetic split's indices compile (three readings)
  assert split["ms_per_sample"] == 1e3 * DT / 6
  assert ev["splits_s"] == 7 * DT  # around the two splits' (three readings each)
  # the printed table: the JSON's figures at its precision
  for r, cells in zip(rollouts, rows):
    assert cells[3:7] == [f"{2 * DT:.1f}", f"{DT:.3f}", f"{1e3 * DT / 2:.3f}", f"{r['increment_ms_per_step']:+.3f}"]
  assert table[7] == f"| 6 | 1 | {2 * DT:.1f} | {DT:.3f} | {1e3 * DT / 6:.4f} | {6 / DT:,.0f} |"


def test_bad_head_set_and_stage_are_named():
  with pytest.raises(bench_eval.UsageError, match="unknown head 'nope'; valid heads: flow"):
    _run_main(["--preset=test", "--head=nope"])
  with pytest.raises(bench_eval.UsageError, match="unknown config field 'no_such_field'"):
    _run_main(["--preset=test", "--set=no_such_field=3"])
  with pytest.raises(bench_eval.UsageError, match="not of the form key=value"):
    _run_main(["--preset=test", "--set=num_steps"])
  with pytest.raises(bench_eval.UsageError, match="'data.num_points' expects an integer"):
    _run_main(["--preset=test", "--set=data.num_points=abc"])
  with pytest.raises(bench_eval.UsageError, match="unknown stage"):
    _run_main(["--preset=test", "--stages=sim,physics"])
  with pytest.raises(bench_eval.UsageError, match="--batches must be integers"):
    _run_main(["--preset=test", "--batches=2,x"])
  with pytest.raises(bench_eval.UsageError, match="--evaluator_samples must be two positive integers"):
    _run_main(["--preset=test", "--evaluator_samples=5"])
  with pytest.raises(bench_eval.UsageError, match="must end in .json"):
    _run_main(["--preset=test", "--out=x.md"])
  with pytest.raises(bench_eval.UsageError, match="--compiler_option: override 'O0' is not of the form"):
    _run_main(["--preset=test", "--compiler_option=O0"])
  with pytest.raises(bench_eval.UsageError, match="unknown preset|not one of"):
    bench_eval.run(bench_eval.BenchConfig(preset="huge"))
