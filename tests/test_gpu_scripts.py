"""tools/gpu_queue.sh + gpu_chunk.sh end to end on the CPU (the `test` preset): two runs in one call,
their packs, a complete run skipped, a budget too small to start one, and the tabulation of the result."""

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _queue(cwd: Path, out: Path, *args: str) -> str:
  env = dict(os.environ, PRESET="test", NO_WHEELS="1", PY="python", OUT=str(out), PYTHONPATH=str(REPO),
             JAX_COMPILATION_CACHE_DIR=str(cwd / ".jax_cache"))
  proc = subprocess.run(["bash", str(REPO / "tools" / "gpu_queue.sh"), *args], cwd=cwd, env=env,
                        capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  return (out / "queue.log").read_text()


@pytest.mark.slow
def test_queue_runs_chunks_in_order_and_skips_complete_ones(tmp_path):
  out = tmp_path / "out"
  log = _queue(tmp_path, out, "400", "flow:1:0", "flow:2:1", "--", "--set", "epochs=2")
  for tag, seeds in (("flow", [0]), ("flow_s1", [1, 2])):
    manifest = json.loads((out / f"ckpt_{tag}" / f"{tag}.manifest.json").read_text())
    assert manifest["complete"] is True and manifest["epoch"] == 2
    summary = json.loads((tmp_path / "runs" / "table1_test" / tag / "summary.json").read_text())
    assert summary["complete"] and summary["seeds"] == seeds
  assert "== training with max_train_seconds=" in log and "flow_s1: " in log
  # One log for both runs, and JAX's compilation cache for the next machine.
  assert sorted(p.name for p in out.iterdir()) == ["ckpt_flow", "ckpt_flow_s1", "jax_cache.tar", "queue.log"]
  assert "saved the compilation cache" in log

  # The packs recorded in the repository (tools.chunk record) and not carried: a second call skips
  # both runs instead of restarting them from scratch; a run that cannot get MIN_RUN_S seconds is not started.
  from experiments import table1
  from tools import chunk
  records = tmp_path / "results" / "runs" / "table1_test"
  for tag in ("flow", "flow_s1"):
    assert chunk.main(["record", f"--src={out}/ckpt_{tag}", f"--dest={records}"]) == 0
  for p in sorted(out.rglob("*"), reverse=True):
    p.rmdir() if p.is_dir() else p.unlink()
  log = _queue(tmp_path, out, "100", "flow:1:0", "flow:2:1", "rp_dense:1:0")
  assert "flow is complete already: skipped" in log and "flow_s1 is complete already: skipped" in log
  assert "rp_dense and the rest wait for the next call" in log and not (out / "ckpt_rp_dense").exists()

  env = dict(os.environ, PRESET="test", NO_WHEELS="1", PY="python", OUT=str(out), PYTHONPATH=str(REPO))
  proc = subprocess.run(["bash", str(REPO / "tools" / "gpu_chunk.sh"), "flow", "2", "300", "1"], cwd=tmp_path,
                        env=env, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 0 and "flow_s1 is complete (recorded in" in proc.stdout
  assert not (out / "ckpt_flow_s1").exists()  # nothing trained, nothing packed

  # Tabulated from the committed records alone (no checkpoint, no work directory).
  assert table1.main(["--preset=test", "--seeds=3", "--heads=flow", "--assemble", "--set=epochs=2",
                      f"--workdir={records}", f"--results={tmp_path}/tables"]) == 0
  md = (tmp_path / "tables" / "table1.md").read_text()
  assert "| ToolFlowNet |" in md and "{'flow': [0, 1, 2]}" in md
  assert "| ToolFlowNet | `" in md  # per-configuration outcomes (2 configs x 3 seeds) from the records


def test_a_milestone_run_is_complete_only_up_to_its_epochs(tmp_path):
  """A run recorded complete at epoch 2 (`--set epochs=2`): asked for epochs=2 it is done; asked for epochs=4
  without its pack it refuses to start from scratch; with its pack carried, complete at 2, the same."""
  rec = tmp_path / "results" / "runs" / "table1_test" / "flow"
  rec.mkdir(parents=True)
  (rec / "pack.manifest.json").write_text(json.dumps({"complete": True, "epoch": 2}))
  env = dict(os.environ, PRESET="test", NO_WHEELS="1", PY="python", OUT=str(tmp_path / "out"),
             PYTHONPATH=str(REPO))

  def chunk(*sets: str) -> subprocess.CompletedProcess:
    args = [a for s in sets for a in ("--set", s)]
    return subprocess.run(["bash", str(REPO / "tools" / "gpu_chunk.sh"), "flow", "1", "300", "0", *args],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)

  done = chunk("epochs=2")
  assert done.returncode == 0 and "flow is complete (recorded in" in done.stdout
  more = chunk("epochs=4")
  assert "is recorded at epoch 2" in more.stdout and "carry its pack" in more.stdout
  assert "is complete" not in more.stdout and not (tmp_path / "runs").exists()  # nothing trained
  pack = tmp_path / "carry" / "ckpt_flow"
  pack.mkdir(parents=True)
  (pack / "flow.manifest.json").write_text(json.dumps({"complete": True, "epoch": 2}))
  again = chunk("epochs=2")
  assert again.returncode == 0 and "the carried pack is complete (epoch >= 2)" in again.stdout


def _epoch_log(ups: list[float]) -> str:
  return "".join(f"I1225 {i} loop.py] epoch {i}/500 | loss 0.10000 | {u:.1f} updates/s | epoch 4.6s | ETA 1h\n"
                 for i, u in enumerate(ups, 1))


def test_fps_pick_takes_chunking_only_when_faster_than_both_baselines(tmp_path):
  from tools import fps_pick
  (tmp_path / "fps_chunk1_s1.log").write_text(_epoch_log([40.0, 137.0, 136.0, 138.0]))
  (tmp_path / "fps_chunk1_s1_again.log").write_text(_epoch_log([40.0, 150.0, 151.0]))
  # the first epoch is left out; the medians are 137, 150.5 and 160 / 152
  (tmp_path / "fps_chunk25_s1.log").write_text(_epoch_log([200.0, 160.0, 159.0, 161.0]))
  assert fps_pick.pick(tmp_path) == "--set fps_chunk=25"
  (tmp_path / "fps_chunk25_s1.log").write_text(_epoch_log([200.0, 152.0, 152.0]))
  assert fps_pick.pick(tmp_path) == ""  # within 3% of the faster baseline
  (tmp_path / "fps_chunk25_s1.log").unlink()
  assert fps_pick.pick(tmp_path) == ""  # not timed: nothing changes
  # tools/gpu_common.sh's pack_out moves the logs into logs.tgz: they are read from there
  import tarfile
  (tmp_path / "fps_chunk25_s1.log").write_text(_epoch_log([200.0, 160.0, 159.0, 161.0]))
  with tarfile.open(tmp_path / "logs.tgz", "w:gz") as tar:
    for name in ("fps_chunk1_s1.log", "fps_chunk1_s1_again.log", "fps_chunk25_s1.log"):
      tar.add(tmp_path / name, arcname=name)
      (tmp_path / name).unlink()
  assert fps_pick.pick(tmp_path) == "--set fps_chunk=25"


@pytest.mark.slow
def test_profile_part_summarises_both_index_modes_against_the_roofline(tmp_path):
  # tools/gpu_figures.sh's `profile` part on the CPU at a tiny size: each mode's summary is a profile that
  # benchmarks.roofline reads, and its report names the mode.
  from benchmarks import roofline
  out = tmp_path / "out"
  env = dict(os.environ, OUT=str(out), NO_WHEELS="1", PARTS="profile", PYTHONPATH=str(REPO),
             PROFILE_ARGS="--preset small --batch 2 --num_points 64 --scan 2 --repeats 1",
             ROOFLINE_ARGS="--train_preset=quick --batch=2 --num_points=64")
  proc = subprocess.run(["bash", str(REPO / "tools" / "gpu_figures.sh")], cwd=REPO, env=env, capture_output=True,
                        text=True, timeout=300)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  for mode in ("inside", "precomputed"):
    assert f"[profile_{mode}] rc=0" in proc.stdout and f"[roofline_{mode}] rc=0" in proc.stdout
    prof = roofline.parse_profile(str(out / f"profile_{mode}.md"))
    assert ("sa1", "fwd") in prof["rows"] and ("sa1", "bwd") in prof["rows"]
    assert prof["total_ms"] == pytest.approx(sum(prof["rows"].values()), rel=0.01)
    report = (out / f"roofline_{mode}.md").read_text()
    assert f"indices {mode}" in report and "**Update roofline:" in report
