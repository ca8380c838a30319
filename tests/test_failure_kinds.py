"""experiments.failure_kinds on the committed record of the paper-scale RP-Dense run (no JAX needed)."""

import json
from pathlib import Path

import pytest

from experiments import failure_kinds

RECORD = Path(__file__).parents[1] / "results" / "runs" / "default_demos" / "rp_dense"


def _record_evaluations():
  """The record's evaluations with per-configuration outcomes, read straight from metrics.jsonl: epoch -> the
  held-out outcomes of its one seed, {field: list of 25}."""
  out = {}
  for line in (RECORD / "metrics.jsonl").read_text().splitlines():
    r = json.loads(line)
    if r.get("kind") == "eval" and "per_config" in r:
      out[r["epoch"]] = {k: v[0] for k, v in r["per_config"].items()}
  return out


def _kinds_by_hand(pc):
  """Each failed episode's kind by the definitions of experiments.failure_kinds' docstring, one at a time:
  stuck (its last move was refused), else spilled (over a quarter of the water outside both boxes, i.e. in
  neither the target (performance) nor the pouring box (in_tool)), else under-poured."""
  counts = {"stuck": 0, "spilled": 0, "under-poured": 0}
  for i in range(len(pc["success"])):
    # every particle counted once (the record keeps 6 decimals)
    assert abs(pc["spilled"][i] - (1.0 - pc["performance"][i] - pc["in_tool"][i])) < 1e-5
    if pc["success"][i] >= 0.5:
      continue
    if pc["rejected"][i] > 0.5:
      counts["stuck"] += 1
    elif 1.0 - pc["performance"][i] - pc["in_tool"][i] > 0.25:
      counts["spilled"] += 1
    else:
      counts["under-poured"] += 1
  return counts


def test_the_record_s_failures_by_kind():
  evals = _record_evaluations()
  summary = json.loads((RECORD / "summary.json").read_text())
  for epoch, want_total in ((500, 7), (400, 2)):
    pc = evals[epoch]
    n = len(pc["success"])
    success = sum(s >= 0.5 for s in pc["success"]) / n
    k = _kinds_by_hand(pc)
    assert sum(k.values()) == want_total and n == 25  # 7 of 25 failed at epoch 500 (5 stuck), 2 at 400
    kw = dict(split="heldout") if epoch == 500 else dict(epoch=epoch, split="heldout")
    (line,) = failure_kinds.per_seed_lines(RECORD, **kw)
    assert line == (f"{RECORD} (heldout) seed index 0, epoch {epoch}, success {success:.2f}; failures: "
                    f"{k['stuck']} stuck, {k['spilled']} spilled, {k['under-poured']} under-poured of {n} episodes")
  assert _kinds_by_hand(evals[500]) == {"stuck": 5, "spilled": 0, "under-poured": 2}
  assert max(evals) == 500 and summary["success"] == [pytest.approx(sum(evals[500]["success"]) / 25)]


def test_errors_name_the_directory(tmp_path):
  with pytest.raises(ValueError, match="no metrics.jsonl"):
    failure_kinds.last_evaluation(tmp_path)
  with pytest.raises(ValueError, match="at epoch 7"):
    failure_kinds.last_evaluation(RECORD, epoch=7, split="heldout")
  # A record made before the validation split has held-out outcomes only.
  with pytest.raises(ValueError, match="on the validation configurations"):
    failure_kinds.last_evaluation(RECORD)


def test_a_labelled_record_gives_each_split(tmp_path):
  # Records with the validation split: periodic evaluations hold "validation" only, the final one both.
  val = {"success": [1.0, 0.0], "rejected": [0.0, 1.0], "spilled": [0.0, 0.0]}
  held = {"success": [0.0, 0.0], "rejected": [0.0, 0.0], "spilled": [0.5, 0.0]}
  lines = [{"kind": "eval", "epoch": 1, "validation": {"per_config": val}},
           {"kind": "eval", "epoch": 2, "validation": {"per_config": val}, "heldout": {"per_config": held},
            "per_config": held}]
  (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
  (v,) = failure_kinds.per_seed_lines(tmp_path)
  assert "epoch 2, success 0.50; failures: 1 stuck, 0 spilled, 0 under-poured of 2 episodes" in v
  (h,) = failure_kinds.per_seed_lines(tmp_path, split="heldout")
  assert "epoch 2, success 0.00; failures: 0 stuck, 1 spilled, 1 under-poured of 2 episodes" in h
  assert "epoch 1" in failure_kinds.per_seed_lines(tmp_path, epoch=1)[0]
  with pytest.raises(ValueError, match="heldout configurations at epoch 1"):
    failure_kinds.last_evaluation(tmp_path, epoch=1, split="heldout")
