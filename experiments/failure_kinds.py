r"""Why the failed episodes of saved runs failed, per seed, read from their records (nothing is evaluated).

  python -m experiments.failure_kinds --workdirs=runs/quick_rp_dense_s0
  python -m experiments.failure_kinds --split=heldout --workdirs=results/runs/default_demos/rp_dense --epoch=400

For each work directory (or committed record: anything with ``metrics.jsonl``) takes its last evaluation with
per-configuration outcomes on ``--split``'s configurations (or the one at ``--epoch``): ``validation`` (the
default; every evaluation during training has them), or ``heldout`` (a finished run's final readout, for
reports; a record made before the validation split holds only these, at the top level of its evaluations).
It prints, per seed of the run, the failed episodes by kind (`dense6d_jax.report.failure_kinds`): stuck (the last move was refused), spilled (over a quarter of the
water outside both boxes), under-poured (the rest); split by rejection rule when the run was evaluated with
``--rejection_rules``.
"""

from __future__ import annotations

import json
from pathlib import Path

from absl import app, flags
import numpy as np

from dense6d_jax.report import failure_kinds
from experiments import cli

_WORKDIRS = flags.DEFINE_list("workdirs", [], "work directories or records holding metrics.jsonl")
_EPOCH = flags.DEFINE_integer("epoch", None, "the evaluation's epoch (default: the last with per-configuration outcomes)")
_SPLIT = flags.DEFINE_enum("split", "validation", ["validation", "heldout"], "which configurations' outcomes")
SPLITS = ("validation", "heldout")


def _per_config(record: dict, split: str) -> dict | None:
  """The evaluation record's per-configuration outcomes on `split` (held-out: the labelled block, else the
  top level, as in records made before the validation split)."""
  block = record.get(split)
  if isinstance(block, dict) and "per_config" in block:
    return block["per_config"]
  return record.get("per_config") if split == "heldout" else None


def last_evaluation(workdir: str | Path, epoch: int | None = None, split: str = "validation") -> dict:
  """The evaluation record of `workdir`'s metrics.jsonl at `epoch` (default: the last one) that has
  per-configuration outcomes on `split`, as {"epoch", "per_config"}; ValueError naming the directory when
  there is none."""
  if split not in SPLITS:
    raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
  path = Path(workdir) / "metrics.jsonl"
  if not path.is_file():
    raise ValueError(f"{workdir}: no metrics.jsonl")
  records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
  evals = [{"epoch": r.get("epoch"), "per_config": _per_config(r, split)} for r in records
           if r.get("kind") == "eval" and (epoch is None or r.get("epoch") == epoch)]
  evals = [e for e in evals if e["per_config"] is not None]
  if not evals:
    what = f"at epoch {epoch}" if epoch is not None else "in any evaluation"
    raise ValueError(f"{workdir}: no per-configuration outcomes on the {split} configurations {what}")
  return evals[-1]


def per_seed_lines(workdir: str | Path, epoch: int | None = None, split: str = "validation") -> list[str]:
  """One line per seed of the run: directory, split, seed index, epoch and its failures by kind."""
  ev = last_evaluation(workdir, epoch, split)
  pc = {k: np.asarray(v) for k, v in ev["per_config"].items()}
  seeds = pc["success"].shape[0] if pc["success"].ndim == 2 else 1
  lines = []
  for i in range(seeds):
    one = {k: v[i] if v.ndim == 2 else v for k, v in pc.items()}
    lines.append(f"{workdir} ({split}) seed index {i}, epoch {ev['epoch']}, success {np.mean(one['success']):.2f}"
                 f"{failure_kinds(one)}")
  return lines


def main(argv):
  del argv
  if not _WORKDIRS.value:
    raise app.UsageError("name at least one work directory: --workdirs=DIR[,DIR...]")
  for d in _WORKDIRS.value:
    for line in per_seed_lines(d, _EPOCH.value, _SPLIT.value):
      print(line)


if __name__ == "__main__":
  cli.app_run(main)
