r"""Train a policy by behaviour cloning, evaluate it, and keep everything in a work directory.

  python -m experiments.train --head=flow --preset=quick                # the README's first training run
  python -m experiments.train --head=flow --preset=paper --workdir=runs/flow_paper
  python -m experiments.train --head=sfp_dense --preset=quick --set lr=3e-4 --config.epochs=20

Only `--head`, `--preset` and `--workdir` are flags of their own; every other setting is a field of
`dense6d_jax.train.TrainConfig`, overridden with `--set key=value` (repeatable) or `--config.key=value`;
nested fields by their dotted path (`--set data.num_demos=8`, `--set data.env.water_dim_range=(4,5)`,
`--set data.env.pbf.cohesion=0.5`, `--set head_options.mode=decoupled`). Running the same command again on
the same work directory resumes from its latest checkpoint; a work directory of another config is refused.
With `--set max_train_seconds=S` the run stops cleanly before S seconds with a checkpoint (summary.json
"complete": false) and says so; the same command again continues it. Exit status: 0 on success (also when
stopped on the time budget), 1 on bad input (unknown head or field, missing or malformed dataset, work
directory of another config) or a diverged (non-finite) loss, with the reason on stderr.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from absl import flags

from experiments.cli import run_main


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "head": flags.DEFINE_string("head", None, "Action head: flow, sfp_single, rp_dense, sfp_dense, lwp_dense "
                                  "(default: the preset's).", **fv),
      "preset": flags.DEFINE_string("preset", "quick", "Config preset: paper, quick, test.", **fv),
      "workdir": flags.DEFINE_string("workdir", None, "Work directory (default: "
                                     "runs/<preset>_<head>_s<seed>).", **fv),
      "set": flags.DEFINE_multi_string("set", [], "KEY=VALUE: override a config field (repeatable).", **fv),
  }


def config_args(argv: Sequence[str]) -> list[str]:
  """``argv`` with each ``--config.key=value`` as ``--set=key=value`` (the two spellings of an override)."""
  return [f"--set={a[len('--config.'):]}" if a.startswith("--config.") else a for a in argv]


def build_config(fl: dict):
  """The preset with ``--head`` and the ``--set`` overrides applied; ValueError naming a bad one."""
  from dense6d_jax.train import config as config_lib  # pylint: disable=g-import-not-at-top
  overrides = list(fl["set"].value)
  if fl["head"].value is not None:
    overrides = [f"head={fl['head'].value}", *overrides]
  return config_lib.apply_overrides(config_lib.get_preset(fl["preset"].value), overrides)


def default_workdir(config) -> str:
  return f"runs/{config.preset}_{config.head}_s{config.seed}"


def run(fl: dict) -> int:
  """The training the parsed flags ask for; exit status 1 with the reason on stderr."""
  # Imported here, after the flags are parsed: a bad flag fails before jax and the simulator are loaded.
  from dense6d_jax.data.dataset import DatasetError  # pylint: disable=g-import-not-at-top
  from dense6d_jax.train import loop  # pylint: disable=g-import-not-at-top
  from dense6d_jax.train.checkpoint import WorkdirError  # pylint: disable=g-import-not-at-top
  try:
    config = build_config(fl)
    workdir = fl["workdir"].value or default_workdir(config)
    summary = loop.train_and_evaluate(config, workdir)
  except (ValueError, DatasetError, WorkdirError, loop.TrainingDiverged, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return report(summary, config, workdir)


def report(summary: dict, config, workdir: str) -> int:
  """Prints how the run ended: stopped on its time budget, or its validation success first, then the
  held-out configurations' as a report (each with its eval_twins' readouts); exit status 0."""
  if not summary.get("complete", True):
    print(f"STOPPED ON ITS TIME BUDGET (max_train_seconds={summary['max_train_seconds']:g}) at epoch "
          f"{summary['epoch']}/{summary['epochs']}: checkpoint of epoch {summary['epoch']} saved in {workdir}, "
          "no final evaluation yet. To resume, run the same command again (same --workdir and settings; "
          "max_train_seconds may change).", flush=True)
    return 0
  from dense6d_jax.train.evaluator import success_lines  # pylint: disable=g-import-not-at-top
  for line in success_lines(summary):
    print(line)
  print(f"epoch {summary['epoch']} | workdir {workdir}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """``python -m experiments.train`` with the flags in ``argv`` (without the program name; default
  ``sys.argv[1:]``); exit status 1 with the reason on stderr."""
  return run_main(define_flags, "experiments.train", run, config_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
  sys.exit(main())
