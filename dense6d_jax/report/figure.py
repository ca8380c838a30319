"""Fig. 4: success per method, ours (mean +- SE over seeds) beside the seed paper's, with a provenance caption."""

from __future__ import annotations

import datetime
from pathlib import Path

import matplotlib
matplotlib.use("Agg")  # files only, no display; before pyplot is imported
import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top,wrong-import-position
import numpy as np

from dense6d_jax import atomic
from dense6d_jax.report.table import PAPER, mean_se


def plot_fig4(summaries: dict[str, dict], path: Path, caption: str = "", title: str | None = None) -> None:
  """Bar chart of success per method (ours with SE error bars, the paper's beside, each bar labelled with its
  value), written atomically.

  `title` names the scale (`fig_title`); `caption` (command, hardware, preset, jax version, date) is printed
  under the chart."""
  heads = list(summaries)
  x = np.arange(len(heads))
  ours = [mean_se(summaries[h].get("success", [0.0])) for h in heads]  # no rollouts (num_eval=0): 0
  fig, ax = plt.subplots(figsize=(max(7.0, 1.3 * len(heads)), 4.2 if caption else 3.6), dpi=120)
  errs = [0 if not np.isfinite(se) else se for _, se in ours]
  bars = ax.bar(x - 0.2, [m for m, _ in ours], 0.4, yerr=errs, capsize=3, label="ours (mean ± SE over seeds)",
                color="tab:blue")
  paper = ax.bar(x + 0.2, [PAPER[summaries[h].get("head", h)][3] for h in heads], 0.4, label="seed paper (Table I)",
                 color="tab:gray")
  ax.bar_label(bars, labels=[f"{m:.2f}" for m, _ in ours], padding=2 + 60 * max(errs, default=0), fontsize=7)
  ax.bar_label(paper, labels=[f"{v:.2f}" for v in paper.datavalues], padding=2, fontsize=7)
  short = lambda parts: "\n".join(p.split("=", 1)[0].split(".")[-1] + "=" + p.split("=", 1)[1] for p in parts)
  names = [PAPER[summaries[h].get("head", h)][0] + (f"\n{short(summaries[h]['variant_parts'])}"
                                                   if summaries[h].get("variant_parts") else "") for h in heads]
  ax.set_xticks(x, names, fontsize=7 if any("\n" in n for n in names) else None)
  ax.set_ylabel("success rate")
  ax.set_ylim(0, 1)
  ax.legend(loc="upper right", fontsize=8)
  ax.set_title(title or "PourWater: success per method", fontsize=9)
  if caption:
    fig.text(0.01, 0.01, caption, fontsize=6, va="bottom", ha="left", wrap=True)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
  else:
    fig.tight_layout()
  try:
    atomic.write_with(path, lambda tmp: fig.savefig(tmp, format="png"))
  finally:
    plt.close(fig)


def fig_title(base, num_seeds: int) -> str:
  """The figure's title: the task, the configurations read out and the scale, ours against the paper's."""
  task = "PourWater6D" if base.data.env.dof == 6 else "PourWater (3-DoF)"
  if base.preset == "paper":
    return f"{task}, held-out success at the paper's scale ({base.epochs} epochs, {num_seeds} seed(s)) vs the paper"
  return (f"{task}, held-out success at the {base.preset} scale ({base.data.num_demos} demos, N = "
          f"{base.data.num_points}, {base.epochs} epochs, {num_seeds} seeds)\nvs the paper's (100 demos, N = 2000, "
          f"500 epochs, 1 run): compare the ranking, not the heights")


def fig_caption(command: str, hardware: dict, base) -> str:
  """The figure's provenance line: command, hardware, preset and scale, jax version, date."""
  scale = "the paper's protocol" if base.preset == "paper" else f"{base.preset} scale, NOT the paper's protocol"
  date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
  return (f"{command}\n{hardware['backend']} / host CPU {hardware['cpu']} ({hardware['cpu_count']} cores); "
          f"preset {base.preset} ({scale}: {base.data.num_demos} demos, N = {base.data.num_points}, "
          f"{base.epochs} epochs, {base.data.num_eval} held-out configs); jax {hardware['jax']}; {date}")
