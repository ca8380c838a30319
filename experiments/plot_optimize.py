r"""Plot the surrogate and the real performance over the iterations of `experiments.optimize_pour` records.

  python -m experiments.plot_optimize --records=results/optimize_pour/demonstrator,results/optimize_pour/demonstrator_random \
      --labels=gradient,random --out=docs/optimize_pour.png

One line per record and quantity: the mean over the record's sequences (configurations x starts x learning
rates) at each iterate, with every sequence's own curve drawn thin behind it. Left: the optimiser's objective
(the surrogate minus the spill term, what Adam ascends); right: the real `performance` (the share of the water
in the target, what every report uses). The figure's caption line names the records' commands and commits.
Needs the `viz` extra (matplotlib). Exit status 0, or 1 with the reason on stderr.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from absl import flags

from experiments import cli

QUANTITIES = (("objective", "surrogate objective (optimised)"), ("performance", "real performance (reported)"))


def define_flags(fv: flags.FlagValues) -> dict:
  return {
      "records": flags.DEFINE_list("records", None, "experiments.optimize_pour output directories", flag_values=fv),
      "labels": flags.DEFINE_list("labels", None, "one legend label per record (default: the directory names)",
                                  flag_values=fv),
      "out": flags.DEFINE_string("out", "optimize_pour.png", "output .png", flag_values=fv),
  }


def load(directory: str) -> dict:
  p = Path(directory) / "record.json"
  if not p.is_file():
    raise ValueError(f"{directory}: no record.json of experiments.optimize_pour")
  rec = json.loads(p.read_text())
  for q, _ in QUANTITIES:
    if q not in rec.get("history", {}):
      raise ValueError(f"{p}: its history has no {q!r}")
  return rec


def plot(records: list[dict], labels: list[str], out: str) -> None:
  """Writes the two-panel figure to ``out`` (written to a temporary name, then renamed)."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  from dense6d_jax.viz import pour

  fig = Figure(figsize=(10, 3.8), dpi=100)
  FigureCanvasAgg(fig)
  axes = fig.subplots(1, 2)
  colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")
  for ax, (q, name) in zip(axes, QUANTITIES):
    for j, (rec, label) in enumerate(zip(records, labels)):
      h = np.asarray(rec["history"][q], np.float64)  # (K + 1, B)
      it = np.arange(h.shape[0])
      c = colours[j % len(colours)]
      ax.plot(it, h, color=c, alpha=0.18, linewidth=0.8)
      ax.plot(it, h.mean(axis=1), color=c, linewidth=2.2, marker="o", label=f"{label} (mean of {h.shape[1]})")
    ax.set_xlabel("optimiser iteration (0 = the start)")
    ax.set_title(name, fontsize=10)
    ax.grid(alpha=0.3)
  axes[1].legend(fontsize=8, loc="lower left")
  caption = "; ".join(f"{lab}: {rec.get('command', '?').replace('python -m experiments.optimize_pour ', '')} "
                      f"@ {rec.get('commit', '?')}" for rec, lab in zip(records, labels))
  fig.text(0.01, 0.01, caption, fontsize=5.5, wrap=True)
  fig.tight_layout(rect=(0, 0.06, 1, 1))
  fig.canvas.draw()
  image = np.asarray(fig.canvas.buffer_rgba())[..., :3]
  pour.write_png(out, image)


def run(fl: dict) -> int:
  dirs = fl["records"].value or []
  if not dirs:
    print("error: --records: give at least one experiments.optimize_pour directory", file=sys.stderr)
    return 1
  labels = fl["labels"].value or [Path(d).name for d in dirs]
  if len(labels) != len(dirs):
    print(f"error: --labels: {len(labels)} labels for {len(dirs)} records", file=sys.stderr)
    return 1
  if not fl["out"].value.lower().endswith(".png"):
    print(f"error: --out must end in .png, got {fl['out'].value!r}", file=sys.stderr)
    return 1
  try:
    records = [load(d) for d in dirs]
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  plot(records, labels, fl["out"].value)
  print(f"wrote {fl['out'].value}")
  return 0


def main(argv=None) -> int:
  return cli.run_main(define_flags, "plot_optimize", run, argv)


if __name__ == "__main__":
  sys.exit(main())
