"""report.assembly.training_history for records older than the "process" records the trainer writes as it
starts (a resumed run's history from them: tests/test_checkpoint.py, beside the other resume tests)."""

import json

from dense6d_jax.report import assembly


def test_records_older_than_the_process_records_give_their_stretches_alone(tmp_path):
  records = [{"kind": "compile", "epoch": 0}] + [{"kind": "train", "epoch": e} for e in (1, 2, 3)] + [
      {"kind": "compile", "epoch": 3}, {"kind": "train", "epoch": 4}, {"kind": "eval", "epoch": 4, "eval_s": 1.0}]
  (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
  hist = assembly.training_history(tmp_path)
  assert [(h["first"], h["last"], h["commit"]) for h in hist] == [(1, 3, None), (4, 4, None)]
  assert assembly.history_line(hist) == ("epochs 1-3, 4 (2 process(es); their cards and commits are not in these "
                                         "records)")
  assert assembly.history_line([]) == "no epochs recorded"
