r"""Train a policy by behaviour cloning, evaluate it, and keep everything in a work directory.

  python -m experiments.train --head=rp_dense --preset=quick            # README main job, <= 15 min CPU
  python -m experiments.train --head=flow --preset=paper --workdir=runs/flow_paper
  python -m experiments.train --head=sfp_dense --preset=quick --set lr=3e-4 --config.epochs=20

Only `--head`, `--preset` and `--workdir` are flags of their own; every other setting is a field of
`dense6d_jax.train.TrainConfig`, overridden with `--set key=value` (repeatable) or `--config.key=value`
(`--set env.water_dim_range=(4,5)` sets one env override). Running the same command again on the same work
directory resumes from its latest checkpoint; a work directory of another config is refused. With
`--set max_train_seconds=S` the run stops cleanly before S seconds with a checkpoint (summary.json
"complete": false) and says so; the same command again continues it. Exit status: 0 on success (also when
stopped on the time budget), 1 on bad input (unknown head, missing or malformed dataset, work directory of another config)
or a diverged (non-finite) loss, with the reason on stderr.

`--check_dataset` trains nothing: it loads the config's dataset (collecting it if absent), prints its
fingerprint and per-array hashes as one `DATASET_CHECK {json}` line and compares them with the work
directory's `dataset.json` (the demos its checkpoints were trained on): exit 0 when they match or the work
directory has no record, 3 when they differ (naming the arrays). `--compare_to=PATH` adds, per array, the
largest absolute difference from another dataset directory. The GPU chunks run it before resuming, since
the demos are re-collected on every machine.
"""

from __future__ import annotations

import argparse
import sys


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
  """(namespace with head/preset/workdir, the list of key=value config overrides)."""
  p = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--head", default=None, help="action head: flow, sfp_single, rp_dense, sfp_dense, lwp_dense "
                 "(default: the preset's)")
  p.add_argument("--preset", default="quick", help="config preset: paper, quick, test (default: quick)")
  p.add_argument("--workdir", default=None, help="work directory (default: runs/<preset>_<head>_s<seed>)")
  p.add_argument("--check_dataset", action="store_true", help="collect/load and fingerprint the dataset, "
                 "compare it with the work directory's record, train nothing (exit 0 same, 3 different)")
  p.add_argument("--compare_to", default=None, metavar="PATH", help="with --check_dataset: also print each "
                 "array's largest absolute difference from the dataset at PATH")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
  args, rest = p.parse_known_args(argv)
  overrides = list(args.set)
  for item in rest:
    if item.startswith("--config."):
      overrides.append(item[len("--config."):])
    else:
      p.error(f"unrecognised argument {item!r} (config fields are set with --set key=value or "
              "--config.key=value)")
  return args, overrides


def build_config(args: argparse.Namespace, overrides: list[str]):
  from dense6d_jax.train import config as config_lib
  config = config_lib.get_preset(args.preset)
  if args.head is not None:
    overrides = [f"head={args.head}", *overrides]
  return config_lib.apply_overrides(config, overrides)


def main(argv: list[str] | None = None) -> int:
  args, overrides = parse_args(argv)
  try:
    config = build_config(args, overrides)  # unknown head / field: ValueError, before jax is imported
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  workdir = args.workdir or f"runs/{config.preset}_{config.head}_s{config.seed}"
  from dense6d_jax.data.dataset import DatasetError
  from dense6d_jax.train import loop
  from dense6d_jax.train.checkpoint import WorkdirError
  try:
    if args.check_dataset:
      return check_dataset(config, workdir, args.compare_to)
    summary = loop.train_and_evaluate(config, workdir)
  except (ValueError, DatasetError, WorkdirError, loop.TrainingDiverged, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if not summary.get("complete", True):
    print(f"STOPPED ON ITS TIME BUDGET (max_train_seconds={summary['max_train_seconds']:g}) at epoch "
          f"{summary['epoch']}/{summary['epochs']}: checkpoint of epoch {summary['epoch']} saved in {workdir}, "
          "no final evaluation yet. To resume, run the same command again (same --workdir and settings; "
          "max_train_seconds may change).", flush=True)
    return 0
  if "success" in summary:
    print(f"success rate {summary['success']} | performance {summary['performance']} "
          f"({config.num_eval} held-out configs, epoch {summary['epoch']}) | workdir {workdir}")
  return 0


def check_dataset(config, workdir: str, compare_to: str | None) -> int:
  """`--check_dataset`: 0 when the dataset matches the work directory's record (or there is none), 3 if not."""
  import json
  import time
  from pathlib import Path
  from dense6d_jax.data import dataset as dataset_lib
  from dense6d_jax.train import loop
  t0 = time.perf_counter()
  ds = loop.get_dataset(config)
  record = loop.dataset_record(ds)
  out = {"path": record["path"], "sha256": record["sha256"], "arrays": record["arrays"],
         "seconds": round(time.perf_counter() - t0, 1)}
  f = Path(workdir) / loop.DATASET_FILE
  rc = 0
  if f.is_file():
    same, differ = loop.compare_dataset_record(json.loads(f.read_text()), record)
    out.update(workdir_record=str(f), same=same, differ=differ)
    rc = 0 if same else 3
  if compare_to:
    out["max_abs_diff"] = loop.dataset_differences(ds, dataset_lib.load(compare_to))
    out["compare_to"] = compare_to
  print("DATASET_CHECK " + json.dumps(out, sort_keys=True), flush=True)
  if rc:
    print(f"the dataset {record['path']} differs from the one recorded in {f}: arrays {', '.join(differ) or '?'}",
          file=sys.stderr)
  return rc


if __name__ == "__main__":
  sys.exit(main())
