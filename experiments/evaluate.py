r"""Evaluate a saved policy: rollouts on the held-out configurations and the split losses.

  python -m experiments.evaluate --workdir=runs/quick_rp_dense_s0 [--epoch=10]

Rebuilds the network and head from the config stored in the work directory (`load_policy`), rolls out
every trained seed on the dataset's held-out configurations in one jitted vmapped call, and writes
`WORKDIR/eval_<epoch>.json`. Exit status 1 with the reason on stderr when the work directory holds no
checkpoint or its dataset is missing or malformed.
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.evaluate", description=__doc__.split("\n\n")[0])
  p.add_argument("--workdir", required=True, help="work directory of a training run")
  p.add_argument("--epoch", type=int, default=None, help="checkpoint epoch (default: the latest)")
  args = p.parse_args(argv)
  from dense6d_jax.data.dataset import DatasetError
  from dense6d_jax.train import loop
  from dense6d_jax.train.checkpoint import WorkdirError
  try:
    out = loop.evaluate_workdir(args.workdir, args.epoch)
  except (ValueError, DatasetError, WorkdirError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if "success" in out:
    print(f"success rate {out['success']} | performance {out['performance']} | epoch {out['epoch']}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
