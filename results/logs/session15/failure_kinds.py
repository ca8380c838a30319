"""Failure kinds of quick runs' last evaluation, per seed (experiments.table1.failure_kinds).
PYTHONPATH=. python results/logs/session15/failure_kinds.py WORKDIR [...]"""
import sys

import numpy as np

from dense6d_jax.train import loop
from experiments.table1 import failure_kinds

for d in sys.argv[1:]:
  ev = [r for r in loop.MetricsLog(d).read() if r.get("kind") == "eval" and "per_config" in r][-1]
  pc = {k: np.asarray(v) for k, v in ev["per_config"].items()}
  seeds = pc["success"].shape[0] if pc["success"].ndim == 2 else 1
  for i in range(seeds):
    one = {k: v[i] if v.ndim == 2 else v for k, v in pc.items()}
    print(d, f"seed index {i}, epoch {ev['epoch']}", failure_kinds(one))
