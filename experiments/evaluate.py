r"""Evaluate a saved policy: rollouts on the validation configurations (and, when asked, the held-out ones) and
the split losses.

  python -m experiments.evaluate --workdir=runs/quick_rp_dense_s0 [--epoch=10] [--heldout] [--rejection_rules]

Rebuilds the network and head from the config stored in the work directory (`load_policy`), rolls out
every trained seed on the dataset's configurations in one jitted vmapped call per set and readout, and writes
`WORKDIR/eval_<epoch>_<split>.json` (`eval_<epoch>.json` with `--heldout`). By default it rolls out the
validation configurations only, the ones to choose anything on (an epoch, a setting); `--heldout` adds the
held-out ones (a report, never to choose on; both sets, as a finished run's final evaluation), printed
after validation and labelled so; `--split=heldout` rolls out the held-out ones alone. Progress lines ("[eval] ...") say which set and readout runs, the
episodes done, elapsed and ETA. Exit status 1 with the reason on stderr when the work directory holds no
checkpoint or its dataset is missing or malformed (or holds no validation configurations where they are
asked for). `--rejection_rules` also records which rule refused each episode's last move (below the ground,
outside the fluid domain, into the target box) and prints the failed episodes that ended so by rule; the
rollouts are the same. `--readouts=tool_mean,...` also reads the same networks out by other test-time rules
(dense heads: `heads.dense.DenseHead.select`), labelled `<head>[select=<rule>]`: ours, for diagnosis.
"""

from __future__ import annotations

import sys

from absl import flags

from experiments.cli import app_main, run_main

SPLITS = ("validation", "heldout")


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  out = {
      "workdir": flags.DEFINE_string("workdir", None, "Work directory of a training run.", **fv),
      "epoch": flags.DEFINE_integer("epoch", None, "Checkpoint epoch (default: the latest).", **fv),
      "split": flags.DEFINE_enum("split", "validation", list(SPLITS),
                                 "The configurations to roll out: validation (the default; for choosing "
                                 "anything) or heldout (a report only: never choose on it).", **fv),
      "heldout": flags.DEFINE_bool("heldout", False, "Also roll out the held-out configurations (a report: "
                                   "never choose on it), as a finished run's final evaluation.", **fv),
      "readouts": flags.DEFINE_list("readouts", [], "Further test-time rules for a dense head's networks, "
                                    "read out beside its own (labelled <head>[select=<rule>]): mean, tool_mean "
                                    "(the mean of the actions implied at the head's points / at the tool "
                                    "points), pivot, random (heads.dense.DenseHead.select). Ours, for "
                                    "diagnosis; the file is eval_<epoch>_<split>_select-<rule>[_select-<rule>...].json.", **fv),
      "rejection_rules": flags.DEFINE_bool("rejection_rules", False, "Record which rule refused a move "
                                           "(pour_water Config.rejection_rules).", **fv),
  }
  flags.mark_flag_as_required("workdir", **fv)
  return out


def run(fl: dict) -> int:
  """The evaluation the parsed flags ask for; exit status 1 with the reason on stderr."""
  from dense6d_jax.data.dataset import DatasetError
  from dense6d_jax.train import evaluator
  from dense6d_jax.train.checkpoint import WorkdirError
  split = fl["split"].value
  if fl["heldout"].value:
    split = None if split == "validation" else split  # None: both sets
  try:
    out = evaluator.evaluate_workdir(fl["workdir"].value, fl["epoch"].value,
                                     rejection_rules=fl["rejection_rules"].value, split=split,
                                     readouts=tuple(fl["readouts"].value))
  except (ValueError, DatasetError, WorkdirError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  for line in evaluator.success_lines(out):
    print(line)
  print(f"epoch {out['epoch']} | workdir {fl['workdir'].value}")
  if fl["rejection_rules"].value:
    from dense6d_jax.report import failure_kinds
    for name in evaluator.CONFIG_SETS:
      if name in out:
        print(f"{evaluator.SET_LABELS[name]} final state{failure_kinds(out[name]['per_config'])}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """``python -m experiments.evaluate`` with the flags in ``argv`` (without the program name; default
  ``sys.argv[1:]``), parsed into fresh absl FlagValues; exit status 1 with the reason on stderr."""
  return run_main(define_flags, "experiments.evaluate", run, argv)


if __name__ == "__main__":
  app_main(define_flags, run)
