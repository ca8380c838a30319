"""bench_backbone's entry point on the CPU at a toy size, its clock replaced by one of known readings: every
figure it reports is checked against the durations that clock gives (best and median of the timed calls, per
update, the compile), and the --fps_impl override reaches the FPS that the 'inside' mode runs in each update
(the GPU call that times the FPS kernel inside the step must not fail on a flag)."""

import json
import statistics
import types

import jax
import pytest
from absl import flags
from absl.testing import flagsaver

from benchmarks import bench_backbone
from dense6d_jax import ops

SCAN, REPEATS = 2, 3


class _Clock:
  """perf_counter() that reads (k^2) ms on its k-th call: the interval between reads k and k + 1 is 2k + 1 ms."""

  def __init__(self):
    self.calls = 0

  def __call__(self):
    k, self.calls = self.calls, self.calls + 1
    return 1e-3 * k * k


def _interval(k):
  return 1e-3 * (2 * k + 1)


@pytest.mark.slow  # ~20 s of CPU compiles (the interpreted FPS kernel in the update)
def test_inside_mode_reports_the_clock_s_durations_with_the_fps_kernel_interpreted(tmp_path, monkeypatch, capsys):
  clock, impls = _Clock(), []
  monkeypatch.setattr(bench_backbone, "time", types.SimpleNamespace(perf_counter=clock))
  fps = ops.farthest_point_sample

  def spy(*args, impl="xla", **kw):  # records the impl of every FPS the network traces
    impls.append(impl)
    return fps(*args, impl=impl, **kw)

  monkeypatch.setattr(ops, "farthest_point_sample", spy)
  # LLVM optimisation off: a shorter CPU compile; no computed number is checked here.
  compile_ = jax.stages.Lowered.compile
  monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self, compiler_options=None, **kw: compile_(
      self, {"xla_backend_optimization_level": 0, **(compiler_options or {})}, **kw))
  out = tmp_path / "bb.json"
  argv = ["bench_backbone", "--batch=2", "--num_points=64", "--preset=small", f"--scan={SCAN}",
          f"--repeats={REPEATS}", "--modes=inside", "--out_dims=3", "--fps_impl=interpret", f"--out={out}"]
  with flagsaver.flagsaver():
    flags.FLAGS(argv)
    bench_backbone.main([])
  text = capsys.readouterr().out
  assert impls and set(impls) == {"interpret"}  # SA1's and SA2's sampling, at init and in the timed step

  # The measurement as documented: the precompute, the compile, then REPEATS timed calls (after a warm-up), each
  # between two clock reads, in that order; the best of the calls is the figure, the median the second one.
  assert clock.calls == 2 * (2 + REPEATS)
  calls = [_interval(4 + 2 * i) for i in range(REPEATS)]
  best, median = min(calls), statistics.median(calls)
  data = json.loads(out.read_text())
  assert "fps_impl='interpret'" in data["config"] and data["scan"] == SCAN and data["num_points"] == 64
  (row,) = data["rows"]
  assert (row["mode"], row["out_dim"], row["precompute_s"]) == ("inside", 3, None)
  assert row["compile_s"] == pytest.approx(_interval(2), rel=1e-9)
  assert row["updates_per_s"] == pytest.approx(SCAN / best, rel=1e-9)
  assert row["updates_per_s_median"] == pytest.approx(SCAN / median, rel=1e-9)
  assert row["ms_per_update"] == pytest.approx(1e3 * best / SCAN, rel=1e-9)
  # the printed table: the same figures; S1 = ceil(0.5 x 64), S2 = ceil(0.25 x 32) and the small preset's K = 16
  assert "fps_impl=interpret) fwd+bwd+Adam, batch 2, N = 64 (S1 = 32, S2 = 8, K = 16/16)" in text
  assert (f"| 3 | inside | {SCAN / best:.3g} | {SCAN / median:.3g} | {1e3 * best / SCAN:.4g} | "
          f"{_interval(2):.1f} | - | ") in text
