"""report.assembly.training_history: which process (card, commit) trained which epochs of a run, from the
"process" records the trainer writes as it starts, and the stretches alone for records that predate them."""

import json

from dense6d_jax.report import assembly
from dense6d_jax.train import loop
from test_train import quiet, synthetic_config, synthetic_dataset


def test_a_resumed_run_names_each_process_and_the_final_evaluation(tmp_path, monkeypatch):
  ds = synthetic_dataset(tmp_path / "ds")
  run = tmp_path / "run"
  monkeypatch.setenv("DENSE6D_COMMIT", "aaaaaaa")
  loop.train_and_evaluate(synthetic_config(ds, epochs=1), run, log=quiet)
  monkeypatch.setenv("DENSE6D_COMMIT", "bbbbbbb")
  summary = loop.train_and_evaluate(synthetic_config(ds, epochs=3), run, log=quiet)  # resumes at epoch 1
  assert summary["commit"] == "bbbbbbb"
  hist = assembly.training_history(run)
  assert [(h["first"], h["last"], h["commit"]) for h in hist] == [(1, 1, "aaaaaaa"), (2, 3, "bbbbbbb")]
  # each call evaluated its last epoch (the 1-epoch run's final evaluation, then the 3-epoch run's)
  assert hist[0]["eval_by"]["commit"] == "aaaaaaa" and hist[-1]["eval_by"]["commit"] == "bbbbbbb"
  line = assembly.history_line(hist)
  device = summary["hardware"]["devices"][0]
  assert line.startswith(f"epochs 1 on {device} at aaaaaaa (") and f"; 2-3 on {device} at bbbbbbb (" in line
  assert line.endswith(f"; final evaluation on {device} at bbbbbbb")


def test_records_older_than_the_process_records_give_their_stretches_alone(tmp_path):
  records = [{"kind": "compile", "epoch": 0}] + [{"kind": "train", "epoch": e} for e in (1, 2, 3)] + [
      {"kind": "compile", "epoch": 3}, {"kind": "train", "epoch": 4}, {"kind": "eval", "epoch": 4, "eval_s": 1.0}]
  (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
  hist = assembly.training_history(tmp_path)
  assert [(h["first"], h["last"], h["commit"]) for h in hist] == [(1, 3, None), (4, 4, None)]
  assert assembly.history_line(hist) == ("epochs 1-3, 4 (2 process(es); their cards and commits are not in these "
                                         "records)")
  assert assembly.history_line([]) == "no epochs recorded"
