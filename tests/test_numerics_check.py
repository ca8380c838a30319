"""benchmarks.numerics_check: the table and verdict on constructed per-seed values (differences inside and
outside the reference's seed range, the boundary, the rows chosen), and one tiny run of the whole check, the
`test` preset on a synthetic dataset, 2 seeds, 12 updates, whose fast path is resolved to the XLA reference of the
same maths (fused=True with fused_impl="xla", fps_impl="xla"), so its answer is known: per seed the two paths'
losses agree to float tolerance, and the verdict is "yes".

Tolerance of the tiny run (measured on the CPU, jax 0.10.2): fused=True on XLA computes the unfused flax layers'
float32 maths in another order, ~1e-7 relative per evaluation (the first epoch's mean losses: 1.2e-7 apart), which
Adam amplifies over the updates (a gradient entry made of rounding error can flip its update's sign): <= 4e-5
relative on the final split losses after 12 updates (5e-7 on the second epoch's mean). Asserted: 1e-4 relative per
seed, every epoch and both final losses; a wrong layer or gradient moves the losses by far more (training itself
moves them by ~30% over these 12 updates). The whole run costs ~40 s of CPU compiles (the trainer's init, epoch and
split-loss programs of each path), the price of checking the check end to end.
"""

import json

import numpy as np
import pytest

from benchmarks import numerics_check as nc
from test_train import synthetic_dataset

RTOL = 1e-4


def test_compare_inside_outside_and_boundary():
  ref = [1.0, 1.2, 1.1]  # mean 1.1, range 0.2
  inside = nc.compare("train", 8, ref, [1.25, 1.15, 1.2])  # mean 1.2: 0.1 <= 0.2
  assert inside["within"] and inside["difference"] == pytest.approx(0.1)
  assert inside["spread"] == pytest.approx(0.2) and inside["max_seed_abs_difference"] == pytest.approx(0.25)
  assert inside["reference"] == pytest.approx({"mean": 1.1, "min": 1.0, "max": 1.2, "std": 0.1})
  outside = nc.compare("train", 8, ref, [1.5, 1.4, 1.45])  # mean 1.45: 0.35 > 0.2
  assert not outside["within"] and outside["difference"] == pytest.approx(0.35)
  below = nc.compare("test", 8, ref, [0.7, 0.8, 0.9])  # mean 0.8: |-0.3| > 0.2
  assert not below["within"] and below["difference"] == pytest.approx(-0.3)
  edge = nc.compare("test", 8, [0.0, 1.0], [1.0, 2.0])  # |1.5 - 0.5| == 1.0 == the range: inside (<=)
  assert edge["within"] and edge["difference"] == 1.0 and edge["spread"] == 1.0
  with pytest.raises(ValueError, match="shapes"):
    nc.compare("train", 8, [1.0, 2.0], [1.0, 2.0, 3.0])


def test_table_rows_and_verdict():
  assert nc.checkpoint_epochs(10, 5) == [1, 3, 6, 8, 10]
  assert nc.checkpoint_epochs(3, 5) == [1, 2, 3] and nc.checkpoint_epochs(7, 1) == [7]
  ref = np.array([[2.0, 2.2], [1.0, 1.4], [0.5, 0.7]])  # (epochs, seeds)
  finals = {"reference": {"train": [0.4, 0.6], "test": [0.9, 1.1]},
            "fast": {"train": [0.45, 0.65], "test": [0.95, 1.15]}}
  fast = ref + 0.1  # inside every range (0.2, 0.4, 0.2)
  rows = nc.table_rows({"reference": ref, "fast": fast}, finals, steps_per_epoch=4, rows=2)
  assert [(r["loss"], r["updates"]) for r in rows] == [("train (epoch mean)", 4), ("train (epoch mean)", 12),
                                                       ("train (final, eval)", 12), ("test (final, eval)", 12)]
  assert nc.verdict(rows)
  text = nc.table(rows)
  assert text.splitlines()[-1] == "within the seed spread: yes"
  assert "| train (epoch mean) | 12 | 0.6 | 0.5..0.7 |" in text
  fast[1] += 1.0  # epoch 2 is no row (rows=2: epochs 1 and 3): the verdict reads the rows only
  assert nc.verdict(nc.table_rows({"reference": ref, "fast": fast}, finals, 4, 2))
  fast[2] += 0.25  # epoch 3: 0.35 > 0.2
  rows = nc.table_rows({"reference": ref, "fast": fast}, finals, 4, 2)
  assert [r["within"] for r in rows] == [True, False, True, True] and not nc.verdict(rows)
  assert nc.table(rows).splitlines()[-1] == "within the seed spread: no (outside at: train (epoch mean) at 12)"


def test_paths_differ_only_in_the_backbone_kernels():
  from dense6d_jax.train import config as config_lib
  base = config_lib.get_preset("paper")
  configs, epochs, steps = nc.path_configs(base, num_samples=1000, updates=5000, fused_impl="pallas",
                                           fps_impl="pallas")
  assert (steps, epochs) == (62, 81)  # 1000 // 16 updates an epoch; 81 x 62 >= 5000
  ref, fast = (dict(configs[p].backbone_overrides) for p in nc.PATHS)
  assert ref == {**dict(base.backbone_overrides), "fused": False, "fps_impl": "xla"}
  assert fast == {**dict(base.backbone_overrides), "fused": True, "fused_impl": "pallas", "fps_impl": "pallas"}
  diff = config_lib.diff(configs["reference"], configs["fast"], ignore=frozenset())
  assert set(diff) == {"backbone_overrides"}
  assert configs["fast"].data.num_eval == 0 and configs["fast"].epochs == epochs
  assert configs["fast"].dataset == base.dataset_path() and not configs["fast"].collect
  assert nc.kernels("xla") == "xla" and nc.kernels("") in ("pallas", "interpret")


@pytest.mark.slow  # ~40 s on the 2-core CI machine (compiles the trainer twice); the table logic stays fast
def test_tiny_check_with_the_xla_fast_path_agrees_per_seed(tmp_path, capsys):
  ds = synthetic_dataset(tmp_path / "ds", test_episodes=4)  # test split as large as train: one compile each
  out = tmp_path / "out"
  sets = [f"dataset={ds}", "collect=False", "data.num_eval=0", "backbone_overrides.dropout=0.0",
          *(f"backbone_overrides.{m}=(16,)" for m in ("global_mlp", "fp3_mlp", "fp2_mlp", "fp1_mlp")),
          "backbone_overrides.head_mlp=()"]
  argv = ["--preset=test", "--updates=12", "--seeds=2", "--rows=2", "--fused_impl=xla", "--fps_impl=xla",
          f"--out={out}", *(f"--set={s}" for s in sets)]
  assert nc.main(argv) == 0
  text = capsys.readouterr().out
  record = json.loads((out / nc.JSON_FILE).read_text())
  assert record["epochs"] == 2 and record["steps_per_epoch"] == 6 and record["seeds"] == [0, 1]
  assert record["within_seed_spread"] is True and record["rule"] == nc.RULE
  assert record["hardware"]["backend"] and record["hardware"]["cpu"] and record["commit"] and record["date"]
  assert record["command"].startswith("python -m benchmarks.numerics_check --preset=test")
  assert record["configs"]["fast"]["backbone_overrides"]["fused"] is True
  assert record["configs"]["reference"]["backbone_overrides"]["fused"] is False
  paths = record["paths"]
  for p in nc.PATHS:
    assert np.asarray(paths[p]["curve"]).shape == (2, 2)  # (epochs, seeds)
  ref, fast = (np.asarray(paths[p]["curve"], np.float64) for p in nc.PATHS)
  np.testing.assert_allclose(fast, ref, rtol=RTOL, atol=0)
  for split in ("train", "test"):
    np.testing.assert_allclose(paths["fast"]["final"][split], paths["reference"]["final"][split], rtol=RTOL, atol=0)
  assert not np.allclose(ref[:, 0], ref[:, 1], rtol=1e-3)  # the seeds do differ: the spread is not 0
  assert ref[1].mean() < ref[0].mean()  # it trained
  md = (out / nc.MD_FILE).read_text()
  assert "within the seed spread: yes" in md and "within the seed spread: yes" in text
  assert record["command"] in md and nc.RULE in md
  assert not list(out.glob("*.tmp*"))  # written atomically: no temporary file left


def test_bad_flags_are_refused(capsys):
  assert nc.main(["--preset=test", "--seeds=1"]) == 1
  assert "--seeds must be >= 2" in capsys.readouterr().err
  assert nc.main(["--preset=nope"]) == 1
  assert "unknown preset" in capsys.readouterr().err
