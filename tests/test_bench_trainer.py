"""benchmarks.bench_trainer: its arithmetic on constructed metrics (the median epoch without the first, TFLOP/s and
the fraction of a card's peak, the ratios to the PyTorch rows and the goals), the card read from jax's device kind,
its readers (a trainer work directory and log, a numerics_check.json), a subprocess that fails or outlives its
timeout, the flags it refuses, and one end-to-end run at the `test` preset (slow: two trainer runs), whose JSON is
checked against the runs' own metrics.jsonl.
"""

import json
import statistics
import sys
from pathlib import Path

import pytest

from benchmarks import bench_trainer as bt
from benchmarks import roofline

ROOT = Path(__file__).resolve().parents[1]
H100_NUMERICS = ROOT / "results/bench/numerics/h100_paper/numerics_check.json"
CPU_NUMERICS = ROOT / "results/bench/numerics/cpu_test_preset/numerics_check.json"


def _train(epoch, ups):
  return {"kind": "train", "epoch": epoch, "updates_per_s": ups, "loss": [0.1]}


def test_epoch_rate_is_the_median_without_the_first_epoch():
  records = [{"kind": "compile", "epoch": 0, "compile_s": 20.3}, _train(3, 136.0), _train(1, 40.0), _train(2, 137.0),
             {"kind": "eval", "epoch": 3}, _train(4, 150.0)]
  r = bt.epoch_rate(records)
  assert r["updates_per_s"] == statistics.median([137.0, 136.0, 150.0]) == 137.0  # epoch 1 (40) left out
  assert r["epochs_timed"] == "2-4" and not r["only_epoch"]
  assert [e["epoch"] for e in r["epochs"]] == [1, 2, 3, 4]
  two = bt.epoch_rate([_train(1, 40.0), _train(2, 139.7)])
  assert two["updates_per_s"] == 139.7 and two["epochs_timed"] == "2"
  one = bt.epoch_rate([_train(1, 195.3)])
  assert one["updates_per_s"] == 195.3 and one["only_epoch"] and one["epochs_timed"] == "1 (the only one)"
  none = bt.epoch_rate([{"kind": "compile", "epoch": 0, "compile_s": 1.0}])
  assert none["updates_per_s"] is None and none["epochs_timed"] == "none"


def test_the_card_is_read_from_the_device_kind():
  assert bt.card_for({"backend": "gpu", "devices": ["NVIDIA H100 80GB HBM3"]}) == ("h100", "")
  assert bt.card_for({"backend": "gpu", "devices": ["NVIDIA H200"]}) == ("h200", "")
  for kind in ("NVIDIA H100 PCIe", "NVIDIA H200 NVL", "NVIDIA A100-SXM4-80GB"):
    key, reason = bt.card_for({"backend": "gpu", "devices": [kind]})
    assert key is None and kind in reason
  key, reason = bt.card_for({"backend": "cpu", "devices": ["cpu"]})
  assert key is None and "backend cpu" in reason
  assert bt.card_for(None)[0] is None


def test_tflops_fraction_of_peak_ratios_and_goals():
  peak = roofline.CARDS["h200"].tf32  # 495 TFLOP/s
  t = bt.throughput(147.4, 203.66, peak)
  assert t["tflops"] == pytest.approx(147.4 * 203.66 / 1e3)  # 30.02 TFLOP/s
  assert t["frac_tf32"] == pytest.approx(147.4 * 203.66e9 / 495e12)  # 6.06%
  assert bt.throughput(147.4, 203.66, None) == {"tflops": pytest.approx(30.019484), "frac_tf32": None}
  assert bt.throughput(None, 203.66, peak) == {"tflops": None, "frac_tf32": None}
  trainer = [{"name": "s1", "seeds": 1, "updates_per_s": 147.4}, {"name": "s3", "seeds": 3, "updates_per_s": 195.3},
             {"name": "dead", "seeds": 1, "updates_per_s": None}]
  torch = [{"name": "torch_recomputed", "updates_per_s": 28.2}, {"name": "torch_plain", "updates_per_s": None}]
  bt.ratios(trainer, torch)
  assert trainer[0]["vs"] == {"torch_recomputed": pytest.approx(147.4 / 28.2), "torch_plain": None}
  assert trainer[1]["vs"]["torch_recomputed"] == pytest.approx(195.3 / 28.2)  # summed over the 3 seeds
  assert trainer[0]["goal"] == 600 and trainer[0]["of_goal"] == pytest.approx(147.4 / 600)
  assert trainer[1]["goal"] == 1000 and trainer[1]["of_goal"] == pytest.approx(0.1953)
  assert trainer[2]["of_goal"] is None and trainer[2]["vs"] == {"torch_recomputed": None, "torch_plain": None}


def test_the_table_prints_each_rows_figures():
  trainer = [{"name": "s1_chunk25", "what": "experiments.train, 1 seed", "seeds": 1, "fps_chunk": 25,
              "epochs_timed": "2-6", "updates_per_s": 147.4, "compile_s": 22.0, "status": "ok: stopped",
              **bt.throughput(147.4, 203.66, roofline.CARDS["h200"].tf32)}]
  torch = [{"name": "torch_recomputed", "what": "PyTorch", "updates_per_s": 28.2, "status": "ok",
            **bt.throughput(28.2, 203.66, roofline.CARDS["h200"].tf32)},
           {"name": "torch_plain", "what": "PyTorch", "updates_per_s": None, "status": "skipped: torch not installed",
            "tflops": None, "frac_tf32": None}]
  bt.ratios(trainer, torch)
  numerics = {**bt.read_numerics(H100_NUMERICS), "status": "read from"}
  lines = bt.render_table(trainer, torch, numerics)
  assert lines[0].startswith("| run | what | seeds | fps_chunk | epochs timed | updates/s | TFLOP/s | of TF32 peak |")
  assert "| x torch_recomputed | x torch_plain | epoch compile s | status |" in lines[0]
  assert lines[2] == ("| s1_chunk25 | experiments.train, 1 seed | 1 | 25 | 2-6 | 147.4 | 30.0 | 6.1% | 25% of 600 | "
                      "5.23x |  | 22.0 | ok: stopped |")
  assert lines[3].startswith("| torch_recomputed | PyTorch | 1 |  |  | 28.2 | 5.74 | 1.2% |")
  assert lines[4].endswith("| skipped: torch not installed |")
  assert "within the seed spread: **no** (6 of 7 rows inside; outside at train (epoch mean) at 2500)" in lines[5]
  assert "commit cc61b62" in lines[5] and "NVIDIA H100 80GB HBM3" in lines[5]
  assert len({line.count("|") for line in lines}) == 1  # every row has every column


def test_readers_of_a_work_directory_and_a_numerics_result(tmp_path):
  wd = tmp_path / "s3_chunk25"
  wd.mkdir()
  records = [{"kind": "compile", "epoch": 0, "compile_s": 37.2}, _train(1, 150.0), _train(2, 195.3), _train(3, 195.9)]
  (wd / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
  (wd / "summary.json").write_text(json.dumps({"complete": False, "epoch": 3, "epochs": 500}))
  log = tmp_path / "s3_chunk25.log"
  log.write_text("dataset data/demos_x is absent: collecting 100 demos ...\ncollected the dataset in 196.6s\n"
                 "compiled the epoch (625 updates x 3 seed(s)) in 37.2s\n")
  r = bt.read_trainer_run(wd, log)
  assert r["updates_per_s"] == pytest.approx(195.6) and r["epochs_timed"] == "2-3"
  assert (r["compile_s"], r["collect_s"], r["updates_per_epoch"]) == (37.2, 196.6, 625)
  assert r["ended"] == "stopped on its time budget after epoch 3"
  empty = bt.read_trainer_run(tmp_path / "absent", tmp_path / "absent.log")
  assert empty["updates_per_s"] is None and empty["compile_s"] is None and empty["ended"] is None
  n = bt.read_numerics(CPU_NUMERICS)
  assert n["within_seed_spread"] is True and (n["rows_inside"], n["rows"]) == (7, 7) and n["commit"] == "bcb1fb0"


def test_a_failed_or_timed_out_subprocess_is_a_status(tmp_path):
  log = tmp_path / "slow.log"
  res = bt.run_logged("slow", [sys.executable, "-c", "import time; print('started', flush=True); time.sleep(60)"],
                      1.0, log, echo=False)
  assert res["timed_out"] and res["rc"] != 0 and res["wall_s"] < 30
  assert "started" in log.read_text() and bt.status_of(res, 1.0, log).startswith("timed out: killed after 1 s")
  log = tmp_path / "bad.log"
  res = bt.run_logged("bad", [sys.executable, "-c", "import sys; print('error: no dataset'); sys.exit(3)"], 60.0, log,
                      echo=False)
  assert not res["timed_out"] and res["rc"] == 3
  assert bt.status_of(res, 60.0, log) == "failed: exit status 3 (error: no dataset)"
  assert res["command"].startswith("python -c ")
  ok = bt.run_logged("ok", [sys.executable, "-c", "pass"], 60.0, tmp_path / "ok.log", echo=False)
  assert bt.status_of(ok, 60.0, tmp_path / "ok.log") is None


def test_import_failures_name_the_module():
  assert bt.import_failure("torch", None) is None
  assert bt.import_failure("torch", {"type": "ModuleNotFoundError", "name": "torch", "message": "x"}) == \
      "torch not installed"
  assert bt.import_failure("torch_geometric", {"type": "ModuleNotFoundError", "name": "torch", "message": "x"}) == \
      "torch not installed (needed by torch_geometric)"
  assert bt.import_failure("torch_cluster", {"type": "OSError", "name": None, "message": "undefined symbol"}) == \
      "torch_cluster does not import (OSError: undefined symbol)"


def test_the_paper_config_and_its_count():
  c = bt.bench_config({"preset": "paper", "head": "rp_dense", "set": []})
  assert (c["batch"], c["num_points"], c["out_dim"], c["backbone"]) == (16, 2000, 6, "default")
  assert c["fps_redrawn"] and c["torch_sizes"] == "default" and c["norm"] == "layer"
  assert c["gflop"] == pytest.approx(203.66, abs=0.01)  # roofline's 204 GFLOP per update, out_dim 6
  other = bt.bench_config({"preset": "test", "head": None, "set": ["backbone_overrides.fp1_mlp=(16,)"]})
  assert other["torch_sizes"] is None and "with other sizes" in other["torch_reason"]
  assert bt.bench_config({"preset": "test", "head": None, "set": []})["torch_sizes"] == "small"


@pytest.mark.parametrize("argv, message", [
    (["--runs=s1,x2"], "--runs: 'x2' is not s<seeds>"),
    (["--runs=s1,s1"], "a run is named twice"),
    (["--runs=s0"], "--runs: 's0' is not"),
    (["--torch=plain,cuda"], "--torch: plain,cuda: each of recomputed, precomputed, plain at most once"),
    (["--budget_s=0"], "--budget_s must be a positive number"),
    (["--first_budget_s=-5"], "--first_budget_s must be a positive number"),
    (["--numerics=/no/such.json"], "--numerics: no such file"),
    (["--numerics_args=--updates=10"], "--numerics_args needs --numerics=run"),
    (["--set", "fps_chunk=25"], "fps_chunk is set by each run"),
    (["--set", "no_such_field=1"], "no_such_field"),
    (["--preset=nope"], "unknown preset"),
    (["--nosuchflag"], "nosuchflag"),
])
def test_bad_flags_are_refused(argv, message, capsys):
  assert bt.main(argv) == 1
  assert message in capsys.readouterr().err


def test_an_existing_run_directory_is_refused(tmp_path, capsys):
  (tmp_path / "s3_chunk25").mkdir()
  assert bt.main([f"--workdir={tmp_path}"]) == 1
  assert f"{tmp_path / 's3_chunk25'} exists (the trainer would resume it)" in capsys.readouterr().err


@pytest.mark.slow  # two trainer subprocesses at the test preset: 40-55 s on 2 CPU cores (their compiles)
def test_end_to_end_at_the_test_preset(tmp_path):
  from test_train import synthetic_dataset  # pylint: disable=g-import-not-at-top
  from experiments.cli import git_commit  # pylint: disable=g-import-not-at-top
  ds = synthetic_dataset(tmp_path / "ds", test_episodes=4)  # test split as large as train: one split-loss compile
  sets = [f"dataset={ds}", "collect=False", "data.num_eval=0", "data.num_points=64", "epochs=3",
          *(f"backbone_overrides.{m}=(16,)" for m in ("global_mlp", "fp3_mlp", "fp2_mlp", "fp1_mlp")),
          "backbone_overrides.head_mlp=()"]
  out, work = tmp_path / "out", tmp_path / "work"
  # s1 stops on its budget after its first epoch; s1_chunk3 (the same program: FPS starts fixed) runs all 3.
  argv = ["--preset=test", "--runs=s1,s1_chunk3", "--first_budget_s=0.001", "--budget_s=600",
          "--torch=recomputed,precomputed,plain", f"--numerics={CPU_NUMERICS}", f"--out={out}", f"--workdir={work}",
          *(f"--set={s}" for s in sets)]
  before = git_commit()
  assert bt.main(argv) == 0
  rec = json.loads((out / bt.JSON_FILE).read_text())
  assert rec["commit"] in (before, git_commit())  # a commit made meanwhile is not the code it ran
  assert rec["command"].startswith("python -m benchmarks.bench_trainer --preset=test")
  assert rec["hardware"]["backend"] == "cpu" and rec["card"] is None and "backend cpu" in rec["card_reason"]
  c = rec["config"]
  assert (c["batch"], c["num_points"], c["out_dim"]) == (4, 64, 6)
  from dense6d_jax.models import pointnet2  # pylint: disable=g-import-not-at-top
  bb = pointnet2.PRESETS["small"].replace(global_mlp=(16,), fp3_mlp=(16,), fp2_mlp=(16,), fp1_mlp=(16,), head_mlp=())
  gflop = sum(m.flops("fwd") + m.flops("bwd") for m in roofline.build(bb, 4, 64, 6)) / 1e9
  assert c["gflop"] == pytest.approx(gflop, rel=1e-12)

  s1, chunk = rec["trainer"]
  for row in (s1, chunk):
    records = [json.loads(ln) for ln in (work / row["name"] / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in records if r["kind"] == "train"]
    assert row["compile_s"] == next(r["compile_s"] for r in records if r["kind"] == "compile")
    assert [e["updates_per_s"] for e in row["epochs"]] == [r["updates_per_s"] for r in train]
    assert row["rc"] == 0 and not row["timed_out"] and row["collect_s"] is None and row["updates_per_epoch"] == 6
    assert row["tflops"] == pytest.approx(row["updates_per_s"] * gflop / 1e3) and row["frac_tf32"] is None
    assert row["of_goal"] == pytest.approx(row["updates_per_s"] / 600) and row["vs"] == {
        "torch_recomputed": None, "torch_precomputed": None, "torch_plain": None}
    log = (out / f"{row['name']}.log").read_text()
    assert log.startswith(f"$ python -m experiments.train --preset=test --workdir={work / row['name']} --set "
                          f"num_seeds=1 --set max_train_seconds={row['budget_s']:g} --set eval_every=0")
  assert len(s1["epochs"]) == 1 and s1["only_epoch"] and s1["epochs_timed"] == "1 (the only one)"
  assert s1["updates_per_s"] == s1["epochs"][0]["updates_per_s"] and s1["fps_chunk"] == 1
  assert s1["status"] == "ok: stopped on its time budget after epoch 1"
  assert chunk["updates_per_s"] == statistics.median(e["updates_per_s"] for e in chunk["epochs"][1:])
  assert chunk["epochs_timed"] == "2-3" and chunk["fps_chunk"] == 3 and "--set fps_chunk=3" in chunk["command"]
  assert chunk["status"] == "ok: complete (epoch 3/3)"

  import importlib.util  # pylint: disable=g-import-not-at-top
  if importlib.util.find_spec("torch") is None:
    assert [t["status"] for t in rec["torch"]] == ["skipped: torch not installed"] * 3
    assert all(t["updates_per_s"] is None and t["rc"] is None for t in rec["torch"])
  numerics = json.loads(CPU_NUMERICS.read_text())
  assert rec["numerics"]["within_seed_spread"] is numerics["within_seed_spread"] is True
  assert rec["numerics"]["command"] == numerics["command"]
  md = (out / bt.MD_FILE).read_text()
  assert rec["command"] in md and "\n".join(rec["table"]) in md
  assert f"| s1_chunk3 | experiments.train, 1 seed | 1 | 3 | 2-3 | {chunk['updates_per_s']:.1f} |" in md
  assert not list(out.glob("*.tmp*"))
