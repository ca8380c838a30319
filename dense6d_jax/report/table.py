"""Table I as markdown: ours (mean +- standard error over seeds) beside the seed paper's single run, with the
per-configuration outcomes and the provenance lines (command, hardware, config)."""

from __future__ import annotations

import datetime
from collections.abc import Sequence

import numpy as np

from dense6d_jax.report.failures import failure_kinds

# Seed paper, Table I (REFERENCE.md section 3): train loss, test loss, success, percentage.
PAPER = {
    "flow": ("ToolFlowNet", 0.0018, 0.0046, 0.60, 0.72),
    "sfp_single": ("SFP-Single", 0.0081, 0.0146, 0.20, 0.42),
    "rp_dense": ("RP-Dense", 0.0073, 0.0136, 0.68, 0.77),
    "sfp_dense": ("SFP-Dense", 0.0074, 0.0140, 0.40, 0.53),
    "lwp_dense": ("LWP-Dense", 0.0045, 0.0356, 0.00, 0.08),
}
COLUMNS = ("train_loss", "test_loss", "success", "performance")


def display_name(key: str, summary: dict) -> str:
  """A row's method name: the paper's name of its head, with a variant's label (`assemble_variant`) after it."""
  name = PAPER[summary.get("head", key)][0]
  return f"{name} [{summary['variant']}]" if summary.get("variant") else name


def mean_se(values) -> tuple[float, float]:
  """Mean and standard error (sample std / sqrt(n); NaN for one value)."""
  v = np.asarray(values, np.float64)
  se = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else float("nan")
  return float(v.mean()), float(se)


def _cell(values, digits: int) -> str:
  if values is None:
    return "n/a"
  m, se = mean_se(values)
  return f"{m:.{digits}f} ± {se:.{digits}f}" if np.isfinite(se) else f"{m:.{digits}f}"


def render_table(summaries: dict[str, dict], command: str, hardware: dict, config_line: str,
                 pending: Sequence[str] = ()) -> str:
  """Markdown of Table I: ours (mean ± SE over seeds) beside the paper's single run.

  `pending`: heads requested but not finished yet (listed under the table).
  """
  devices = ", ".join(sorted(set(hardware["devices"])))
  lines = [
      "# Table I: dense transformation vs flow (PourWater)",
      "",
      f"- command: `{command}`",
      f"- hardware: {hardware['backend']} ({devices}; {hardware['num_devices']} device(s)); host CPU "
      f"{hardware['cpu']} ({hardware['cpu_count']} cores)",
      f"- jax {hardware['jax']}; date {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
      f"- config: {config_line}",
      "- ours: mean ± standard error over seeds (each seed a separate training run, same demos); losses are "
      "each head's own training loss (different units per head, as in the paper), evaluated over the "
      "train / test split in eval mode; success and percentage from the final checkpoint on the held-out "
      "configurations (a report: nothing is chosen on them), val success on the validation configurations. "
      "Reading: paper-literal, or ours with each difference from the paper preset named "
      "(`report.reading`). Paper: a single run, 100 demos, N = 2000, 500 epochs, 25 held-out configurations.",
      "",
      "| method | reading | train loss | test loss | val success | success | percentage | paper train loss | "
      "paper test loss | paper success | paper percentage |",
      "|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  for key, s in summaries.items():
    _, *paper = PAPER[s.get("head", key)]
    name = display_name(key, s)
    ours = [s.get("reading", "?"), _cell(s["train_loss"], 4), _cell(s["test_loss"], 4),
            _cell(s.get("validation", {}).get("success"), 2), _cell(s.get("success"), 2),
            _cell(s.get("performance"), 2)]
    lines.append(f"| {name} | " + " | ".join(ours) + " | " + " | ".join(f"{p:g}" for p in paper) + " |")
  seeds = {h: s["seeds"] for h, s in summaries.items()}
  lines += ["", f"Seeds per method: {seeds}. Epoch of the evaluated checkpoint: "
            f"{ {h: s['epoch'] for h, s in summaries.items()} }.", ""]
  for key, s in summaries.items():
    if s.get("readout_of") and not s.get("variant"):
      head, src = s.get("head", key), PAPER[s["readout_of"]][0]
      lines += [f"{PAPER[head][0]} was not trained apart: it is the {src} networks (same seeds) read out with "
                f"{PAPER[head][0]}'s test-time point. The two train with the same loss (the seed paper: \"the "
                f"training loss is the same as Equation 2\"), so a {PAPER[head][0]} run is a {src} run; its "
                f"losses are {src}'s and its rollouts use the same configurations and noise, so the two rows "
                f"differ only by the readout (`heads.readout_twins`, config `eval_twins`).", ""]
  lines += per_config_lines(summaries)
  hist = [(key, s) for key, s in summaries.items() if s.get("history") and not s.get("readout_of")]
  if hist:
    lines += ["Where each run was trained (its metrics.jsonl: the card and commit of each process that trained it):",
              ""]
    lines += [f"- {display_name(key, s)}, seed {seed}: {h}" for key, s in hist for seed, h in zip(s["seeds"],
                                                                                                s["history"])]
    lines += [""]
  if pending:
    lines += [f"Not finished (yet): {', '.join(pending)}.", ""]
  return "\n".join(lines)


def per_config_lines(summaries: dict[str, dict]) -> list[str]:
  """Markdown: per held-out configuration, how many seeds of each method succeeded (one digit per
  configuration, in order), the success difference to a reference method paired over the same
  configurations (mean over configurations of the per-configuration difference of seed-mean successes, ±
  its standard error over configurations; the reference is RP-Dense when present), and the mean spilled /
  rejected fractions. Only methods whose summaries hold per-configuration outcomes (`per_config`; summaries
  of older runs may lack it); empty when none does."""
  succ = {h: np.asarray(s["per_config"]["success"], np.float64) for h, s in summaries.items()
          if s.get("per_config") and "success" in s["per_config"]}
  if not succ:
    return []
  ref = "rp_dense" if "rp_dense" in succ else next(iter(succ))
  ref_name = display_name(ref, summaries[ref])
  rows = []
  for head, sc in succ.items():  # sc: (seeds, configurations); head: the row's key
    pc = summaries[head]["per_config"]
    counts = "".join(str(int(c)) if c < 10 else "+" for c in np.round(sc.sum(0)).astype(int))
    if head == ref:
      paired = "reference"
    elif sc.shape[-1] == succ[ref].shape[-1]:
      d = sc.mean(0) - succ[ref].mean(0)
      se = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else float("nan")
      paired = f"{d.mean():+.2f} ± {se:.2f}"
    else:
      paired = "n/a (other configurations)"
    extra = ", ".join(f"{k} {float(np.mean(pc[k])):.3f}" for k in ("spilled", "in_tool", "rejected", "nan_action")
                      if k in pc)
    extra += failure_kinds(pc)
    rows.append(f"| {display_name(head, summaries[head])} | `{counts}` | {paired} | {extra} |")
  return ["Per held-out configuration (digit i: how many seeds succeeded on configuration i; the success "
          f"difference to {ref_name} paired over the same configurations, ± its standard error over "
          "configurations; means of the final water fractions and of the rejection / non-finite-action flags; "
          "the failed episodes by kind: stuck = the last move was rejected (the box pressed against the target "
          "box, the floor or the domain's edge), spilled = over a quarter of the water outside both boxes, "
          "under-poured = the rest, water left in the pouring box):",
          "", f"| method | successes per configuration | success - {ref_name} (paired) | final state |",
          "|---|---|---|---|", *rows, ""]


def config_line(base) -> str:
  """The table's config line: preset and scale, the training and data settings every head shares."""
  line = (f"preset {base.preset}, {base.data.num_demos} demos, N = {base.data.num_points}, {base.epochs} epochs, "
          f"batch {base.batch_size}, lr {base.lr:g} ({base.lr_schedule}), backbone {base.backbone} "
          f"{dict(base.backbone_overrides)}, head options {dict(base.head_options)}, env overrides "
          f"{base.data.env.overrides()}, {base.data.num_eval} held-out configurations x {base.data.num_steps} steps")
  if base.preset != "paper":
    line += (f" -- the {base.preset} scale (small, CPU-sized), NOT the paper's protocol "
             "(100 demos, N = 2000, 500 epochs, full env): compare the ranking, not the numbers")
  return line
