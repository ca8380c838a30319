r"""The seed paper's Table I and Fig. 4: train and evaluate every head over several seeds.

  python -m experiments.table1 --preset=quick                     # CPU, small; all five heads, 3 seeds
  python -m experiments.table1 --preset=paper --seeds=3           # the paper's protocol (GPU)
  python -m experiments.table1 --preset=quick --heads=flow,rp_dense --seeds=2 --set epochs=5

Each head trains all its seeds in one job (`jax.vmap` over seeds, config field `num_seeds`) in
`<workdir>/<head>` (resumable: run the same command again), on one shared demo dataset. Writes
`results/table1.md` (train loss, test loss, success, percentage as mean +- standard error over seeds,
beside the paper's numbers, with the command, hardware, jax version and date) and `results/fig4.png`.
Both are written atomically. With `eval_twins` (on in the paper preset, `--set eval_twins=true` elsewhere) a
head whose readout twin comes earlier in --heads is not trained: SFP-Dense's row is the RP-Dense networks
read out at point 0 (below).

  python -m experiments.table1 --preset=paper --seeds=3 --assemble   # train nothing: tabulate finished runs

`--assemble` builds the table from runs trained elsewhere (e.g. in chunks on a borrowed GPU by
`experiments/gpu_chunk.sh`, whose packs are unpacked under --workdir): a head's seeds either in one vmapped
job `<head>/` or one per work directory, `<head>/` (seed 0), `<head>_s1/`, `<head>_s2/`, ... Each run's stored
config must equal the preset's (+ --set) up to head, seed, num_seeds and the resumable fields; runs not
finished are listed under the table with the epoch they reached. The hardware line names the cards the
runs were trained on. A head with no run of its own is taken from its readout twin's runs when their final
evaluations hold it (`heads.readout_twins`, config `eval_twins`, on in the paper preset): SFP-Dense trains
with RP-Dense's loss, so its row is the RP-Dense networks read out at point 0, paired by construction.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

# Seed paper, Table I (REFERENCE.md section 3): train loss, test loss, success, percentage.
PAPER = {
    "flow": ("ToolFlowNet", 0.0018, 0.0046, 0.60, 0.72),
    "sfp_single": ("SFP-Single", 0.0081, 0.0146, 0.20, 0.42),
    "rp_dense": ("RP-Dense", 0.0073, 0.0136, 0.68, 0.77),
    "sfp_dense": ("SFP-Dense", 0.0074, 0.0140, 0.40, 0.53),
    "lwp_dense": ("LWP-Dense", 0.0045, 0.0356, 0.00, 0.08),
}
COLUMNS = ("train_loss", "test_loss", "success", "performance")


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
      "configurations. Paper: a single run, 100 demos, N = 2000, 500 epochs, 25 held-out configurations.",
      "",
      "| method | train loss | test loss | success | percentage | paper train loss | paper test loss | "
      "paper success | paper percentage |",
      "|---|---|---|---|---|---|---|---|---|",
  ]
  for head, s in summaries.items():
    name, *paper = PAPER[head]
    ours = [_cell(s["train_loss"], 4), _cell(s["test_loss"], 4), _cell(s.get("success"), 2),
            _cell(s.get("performance"), 2)]
    lines.append(f"| {name} | " + " | ".join(ours) + " | " + " | ".join(f"{p:g}" for p in paper) + " |")
  seeds = {h: s["seeds"] for h, s in summaries.items()}
  lines += ["", f"Seeds per method: {seeds}. Epoch of the evaluated checkpoint: "
            f"{ {h: s['epoch'] for h, s in summaries.items()} }.", ""]
  for head, s in summaries.items():
    if s.get("readout_of"):
      src = PAPER[s["readout_of"]][0]
      lines += [f"{PAPER[head][0]} was not trained apart: it is the {src} networks (same seeds) read out with "
                f"{PAPER[head][0]}'s test-time point. The two train with the same loss (the seed paper: \"the "
                f"training loss is the same as Equation 2\"), so a {PAPER[head][0]} run is a {src} run; its "
                f"losses are {src}'s and its rollouts use the same configurations and noise, so the two rows "
                f"differ only by the readout (`heads.readout_twins`, config `eval_twins`).", ""]
  lines += per_config_lines(summaries)
  if pending:
    lines += [f"Not finished (yet): {', '.join(pending)}.", ""]
  return "\n".join(lines)


def per_config_lines(summaries: dict[str, dict]) -> list[str]:
  """Markdown: per held-out configuration, how many seeds of each method succeeded (one digit per
  configuration, in order), the success difference to a reference method paired over the same
  configurations (mean over configurations of the per-configuration difference of seed-mean successes, ±
  its standard error over configurations; the reference is RP-Dense when present), and the mean spilled /
  rejected fractions. Only methods whose summaries hold per-configuration outcomes (`per_config`, recorded
  since session 5); empty when none does."""
  succ = {h: np.asarray(s["per_config"]["success"], np.float64) for h, s in summaries.items()
          if s.get("per_config") and "success" in s["per_config"]}
  if not succ:
    return []
  ref = "rp_dense" if "rp_dense" in succ else next(iter(succ))
  rows = []
  for head, sc in succ.items():  # sc: (seeds, configurations)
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
    rows.append(f"| {PAPER[head][0]} | `{counts}` | {paired} | {extra} |")
  return ["Per held-out configuration (digit i: how many seeds succeeded on configuration i; the success "
          f"difference to {PAPER[ref][0]} paired over the same configurations, ± its standard error over "
          "configurations; means of the final water fractions and of the rejection / non-finite-action flags; "
          "the failed episodes by kind: stuck = the last move was rejected (the box pressed against the target "
          "box, the floor or the domain's edge), spilled = over a quarter of the water outside both boxes, "
          "under-poured = the rest, water left in the pouring box):",
          "", f"| method | successes per configuration | success - {PAPER[ref][0]} (paired) | final state |",
          "|---|---|---|---|", *rows, ""]


def failure_kinds(pc: dict) -> str:
  """'; failures: a stuck, b spilled, c under-poured' over every (seed, configuration) episode of a
  per-configuration record that failed (see `per_config_lines`); '' without the fields it needs."""
  if not all(k in pc for k in ("success", "rejected", "spilled")):
    return ""
  fail = np.asarray(pc["success"], np.float64) < 0.5
  stuck = fail & (np.asarray(pc["rejected"], np.float64) > 0.5)
  spilled = fail & ~stuck & (np.asarray(pc["spilled"], np.float64) > 0.25)
  under = fail & ~stuck & ~spilled
  by_rule = ""
  if any(k.startswith("rejected_") for k in pc):  # recorded with Config.rejection_rules: which rule
    from dense6d_jax.envs.pour_water import REJECTION_RULES  # refused the stuck episodes' last move
    rules = [r for r in REJECTION_RULES if "rejected_" + r in pc]
    counts = [int((stuck & (np.asarray(pc["rejected_" + r], np.float64) > 0.5)).sum()) for r in rules]
    by_rule = " (" + ", ".join(f"{c} {r}" for c, r in zip(counts, rules)) + ")"
  return (f"; failures: {int(stuck.sum())} stuck{by_rule}, {int(spilled.sum())} spilled, {int(under.sum())} "
          f"under-poured of {fail.size} episodes")


def readout_summary(summary: dict, head: str, twin: str) -> dict | None:
  """`twin`'s finished run (its summary.json) as `head`'s row: the same networks read out with `head`
  (config `eval_twins`; `heads.readout_twins`). Success, percentage and per-configuration outcomes come from
  the twin's final evaluation of that readout; the losses are the same function of the same networks. None
  when the run has rollout results but none with `head`'s readout (evaluated with eval_twins off)."""
  readout = summary.get("twins", {}).get(head)
  if readout is None and "success" in summary:
    return None
  out = {k: v for k, v in summary.items() if k != "twins"}
  out.update(readout or {})
  out.update(head=head, readout_of=twin)
  return out


def find_seed_runs(root: Path, head: str, seeds: Sequence[int]) -> dict[int, tuple[Path, int]]:
  """{seed: (work directory, index of the seed in its summary/config)} for the requested seeds of `head`,
  from `<root>/<head>` (a vmapped job or seed 0 alone) and `<root>/<head>_s<k>` (gpu_chunk.sh's tags)."""
  import re
  from dense6d_jax.train import checkpoint as ckpt_lib
  found: dict[int, tuple[Path, int]] = {}
  tag = re.compile(rf"^{re.escape(head)}_s[0-9]+$")  # not e.g. rp_dense_s1.mismatch_<date> (set aside)
  dirs = [root / head] + sorted(d for d in root.glob(f"{head}_s*") if tag.match(d.name))
  for d in dirs:
    cfg = ckpt_lib.read_config(d) if d.is_dir() else None
    if cfg is None or cfg.head != head:
      continue
    for i, seed in enumerate(cfg.seeds):
      if seed in seeds and seed not in found:
        found[seed] = (d, i)
  return found


def assemble(root: Path, heads: Sequence[str], seeds: Sequence[int], base) -> tuple[dict, list[str], dict]:
  """(summaries of the finished heads, pending lines, training hardware) from finished runs under `root`.

  A head counts as finished when every requested seed has a complete summary (its final evaluation).
  Raises ValueError naming the run whose config differs from `base` (besides head/seed/num_seeds and the
  resumable fields) or when the finished runs were trained on different demos.
  """
  import dataclasses
  import json
  from dense6d_jax import heads as heads_lib
  from dense6d_jax.train import checkpoint as ckpt_lib, config as config_lib, loop
  summaries, pending = {}, []
  devices, jaxes, backends, datasets = set(), set(), set(), {}
  for head in heads:
    found, src = find_seed_runs(root, head, seeds), head
    if not found:  # no run of its own: a twin's runs evaluated with this head's readout (config.eval_twins)
      for other in heads_lib.readout_twins(head, **dict(base.head_options)):
        found, src = find_seed_runs(root, other, seeds), other
        if found:
          break
      else:
        src = head
    missing = [s for s in seeds if s not in found]
    per_seed, waiting = {}, []
    for seed, (d, i) in sorted(found.items()):
      cfg = ckpt_lib.read_config(d)
      want = dataclasses.replace(base, head=src, seed=cfg.seed, num_seeds=cfg.num_seeds)
      diff = config_lib.diff(cfg, want)
      if diff:
        raise ValueError(f"{d} holds a run of another config than --preset/--set ask for: " + ", ".join(
            f"{k}: stored {a!r} != requested {b!r}" for k, (a, b) in sorted(diff.items())))
      f = d / loop.SUMMARY_FILE
      summ = json.loads(f.read_text()) if f.is_file() else {}
      if "train_loss" not in summ or not summ.get("complete", True):  # no final evaluation yet
        waiting.append(f"seed {seed} at epoch {summ.get('epoch', 0)}/{cfg.epochs} in {d}")
        continue
      if src != head:
        if head not in summ.get("twins", {}):
          waiting.append(f"seed {seed}: the final evaluation in {d} has no {head} readout (eval_twins was off; "
                         f"its training command again with --set eval_twins=true re-evaluates the finished run "
                         f"with it)")
          continue
        summ = readout_summary(summ, head, src)  # the twin's networks read out by this head
      per_seed[seed] = (summ, i)
    if missing or waiting:
      what = waiting + ([f"seed(s) {missing} not started"] if missing else [])
      pending.append(f"{head} ({'; '.join(what)})" if src == head else
                     f"{head} (from the {src} runs: {'; '.join(what)})")
      continue
    merged = {"head": head, "seeds": list(seeds), "epoch": [], "dirs": []}
    if src != head:
      merged["readout_of"] = src
    for key in COLUMNS:
      merged[key] = []
    for seed in seeds:
      summ, i = per_seed[seed]
      merged["epoch"].append(int(summ["epoch"]))
      merged["dirs"].append(str(found[seed][0]))
      for key in COLUMNS:
        if key in summ:
          merged[key].append(float(summ[key][i]))
      hw = summ.get("hardware", {})
      devices.update(hw.get("devices", []))
      jaxes.add(hw.get("jax", "?"))
      backends.add(hw.get("backend", "?"))
      datasets.setdefault(summ.get("dataset_sha256"), []).append(f"{head} seed {seed}")
    pcs = [per_seed[seed][0].get("per_config") for seed in seeds]
    if all(pc and "success" in pc for pc in pcs):  # (seed, configuration) outcomes, for paired comparisons
      keys = set.intersection(*(set(pc) for pc in pcs))
      merged["per_config"] = {k: [pc[k][per_seed[seed][1]] for pc, seed in zip(pcs, seeds)] for k in sorted(keys)}
    merged["epoch"] = merged["epoch"][0] if len(set(merged["epoch"])) == 1 else merged["epoch"]
    summaries[head] = {k: v for k, v in merged.items() if v != []}
  if len(datasets) > 1:
    raise ValueError("the finished runs were trained on different demo datasets: " + "; ".join(
        f"sha256 {str(k)[:16]}...: {', '.join(v)}" for k, v in datasets.items()))
  hardware = {"backend": "/".join(sorted(backends)) or "?", "devices": sorted(devices) or ["?"],
              "num_devices": 1, "jax": "/".join(sorted(jaxes)) or "?",
              "dataset_sha256": next(iter(datasets), None)}
  return summaries, pending, hardware


def plot_fig4(summaries: dict[str, dict], path: Path, caption: str = "") -> None:
  """Bar chart of success per method (ours with SE error bars, the paper's beside), written atomically.

  `caption` (command, hardware, preset, jax version, date) is printed under the chart."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  heads = list(summaries)
  x = np.arange(len(heads))
  ours = [mean_se(summaries[h].get("success", [0.0])) for h in heads]  # no rollouts (num_eval=0): 0
  fig, ax = plt.subplots(figsize=(7, 4.2 if caption else 3.6), dpi=120)
  ax.bar(x - 0.2, [m for m, _ in ours], 0.4, yerr=[0 if not np.isfinite(se) else se for _, se in ours],
         capsize=3, label="ours (mean ± SE over seeds)", color="tab:blue")
  ax.bar(x + 0.2, [PAPER[h][3] for h in heads], 0.4, label="seed paper (Table I)", color="tab:gray")
  ax.set_xticks(x, [PAPER[h][0] for h in heads])
  ax.set_ylabel("success rate")
  ax.set_ylim(0, 1)
  ax.legend(loc="upper right", fontsize=8)
  ax.set_title("PourWater: success per method")
  if caption:
    fig.text(0.01, 0.01, caption, fontsize=6, va="bottom", ha="left", wrap=True)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
  else:
    fig.tight_layout()
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".png")
  os.close(fd)
  try:
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
  finally:
    plt.close(fig)
    if os.path.exists(tmp):
      os.remove(tmp)


def fig_caption(command: str, hardware: dict, base) -> str:
  """The figure's provenance line: command, hardware, preset and scale, jax version, date."""
  scale = "the paper's protocol" if base.preset == "paper" else f"{base.preset} scale, NOT the paper's protocol"
  date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
  return (f"{command}\n{hardware['backend']} / host CPU {hardware['cpu']} ({hardware['cpu_count']} cores); "
          f"preset {base.preset} ({scale}: {base.num_demos} demos, N = {base.num_points}, {base.epochs} epochs, "
          f"{base.num_eval} held-out configs); jax {hardware['jax']}; {date}")


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.table1", description=__doc__.split("\n\n")[0])
  p.add_argument("--preset", default="quick", help="config preset: paper, quick, test")
  p.add_argument("--seeds", type=int, default=3, help="training seeds per method (vmapped in one job)")
  p.add_argument("--heads", default=",".join(PAPER), help="comma-separated heads")
  p.add_argument("--workdir", default=None, help="root of the per-head work directories "
                 "(default: runs/table1_<preset>)")
  p.add_argument("--results", default="results", help="where table1.md and fig4.png go")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="config override applied to every head")
  p.add_argument("--assemble", action="store_true", help="train nothing: tabulate the finished runs under "
                 "--workdir (one vmapped job per head, or one work directory per seed: <head>, <head>_s1, ...)")
  args = p.parse_args(argv)
  heads = [h.strip() for h in args.heads.split(",") if h.strip()]
  unknown = [h for h in heads if h not in PAPER]
  if unknown:
    print(f"error: unknown head(s) {unknown}; valid heads: {', '.join(PAPER)}", file=sys.stderr)
    return 1
  if args.seeds < 1:
    print(f"error: --seeds must be >= 1, got {args.seeds}", file=sys.stderr)
    return 1
  from dense6d_jax.train import config as config_lib
  try:
    base = config_lib.apply_overrides(config_lib.get_preset(args.preset), [*args.set, f"num_seeds={args.seeds}"])
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  from dense6d_jax.data.dataset import DatasetError
  from dense6d_jax.train import loop
  from dense6d_jax.train.checkpoint import WorkdirError
  root = Path(args.workdir or f"runs/table1_{args.preset}")
  hw = loop.hardware()
  config_line = (f"preset {base.preset}, {base.num_demos} demos, N = {base.num_points}, {base.epochs} epochs, "
                 f"batch {base.batch_size}, lr {base.lr:g} ({base.lr_schedule}), backbone {base.backbone} "
                 f"{dict(base.backbone_overrides)}, head options {dict(base.head_options)}, env overrides "
                 f"{dict(base.env)}, {base.num_eval} held-out configurations x {base.num_steps} steps")
  if base.preset != "paper":
    config_line += (f" -- the {base.preset} scale (small, CPU-sized), NOT the paper's protocol "
                    "(100 demos, N = 2000, 500 epochs, full env): compare the ranking, not the numbers")
  command = "python -m experiments.table1 " + " ".join(sys.argv[1:] if argv is None else argv)
  from dense6d_jax.train.checkpoint import write_text_atomic
  results = Path(args.results)
  summaries = {}
  if args.assemble:
    try:
      summaries, pending, trained_on = assemble(root, heads, list(range(base.seed, base.seed + args.seeds)), base)
    except ValueError as e:
      print(f"error: {e}", file=sys.stderr)
      return 1
    for line in pending:
      print(f"not finished: {line}", flush=True)
    if not summaries:
      print(f"error: no head has finished all {args.seeds} seed(s) under {root}; nothing written", file=sys.stderr)
      return 1
    hw_line = {**trained_on, "cpu": f"{hw['cpu']} (tabulated there; the runs' own host CPUs are in their "
               "summary.json)", "cpu_count": hw["cpu_count"]}
    config_line += (f"; trained on {', '.join(trained_on['devices'])} (jax {trained_on['jax']}), demos sha256 "
                    f"{str(trained_on['dataset_sha256'])[:16]}... for every run; tabulated from {root}")
    write_text_atomic(results / "table1.md", render_table(summaries, command.strip(), hw_line, config_line,
                                                          pending))
    plot_fig4(summaries, results / "fig4.png", fig_caption(command.strip(), hw_line, base))
    print(f"wrote {results / 'table1.md'} and {results / 'fig4.png'} ({len(summaries)}/{len(heads)} methods)",
          flush=True)
    return 0
  # With eval_twins, a head whose readout twin comes earlier in --heads is not trained again: its row is
  # the twin's networks read out with it (as --assemble does), e.g. SFP-Dense from the RP-Dense runs.
  readout_of: dict[str, str] = {}
  if base.eval_twins:
    from dense6d_jax import heads as heads_lib
    for head in heads:
      twins = heads_lib.readout_twins(head, **dict(base.head_options))
      src = next((h for h in heads[:heads.index(head)] if h in twins and h not in readout_of), None)
      if src is not None:
        readout_of[head] = src

  def write_table(pending):
    ordered = {h: summaries[h] for h in heads if h in summaries}
    write_text_atomic(results / "table1.md", render_table(ordered, command.strip(), hw, config_line, pending))
    return ordered

  for head in heads:
    if head in readout_of:
      continue
    cfg = config_lib.apply_overrides(base, [f"head={head}"])
    print(f"===== {head}: {args.seeds} seed(s) in {root / head}", flush=True)
    try:
      summary = loop.train_and_evaluate(cfg, root / head)
    except (ValueError, DatasetError, WorkdirError, loop.TrainingDiverged) as e:
      print(f"error ({head}): {e}", file=sys.stderr)
      return 1
    if not summary.get("complete", True):  # stopped on --set max_train_seconds: resume in a later call
      pending = [f"{head} (stopped on its time budget at epoch {summary['epoch']}/{summary['epochs']})"]
      pending += [h for h in heads if h not in summaries and h != head]
      if summaries:
        write_table(pending)
      print(f"{head} stopped on its time budget at epoch {summary['epoch']}/{summary['epochs']}; run the same "
            "command again to resume it (finished heads are re-evaluated, not retrained)", flush=True)
      return 0
    summaries[head] = summary
    for reader in [h for h, src in readout_of.items() if src == head]:
      row = readout_summary(summary, reader, head)
      if row is None:
        print(f"error ({reader}): the final evaluation in {root / head} has no {reader} readout", file=sys.stderr)
        return 1
      summaries[reader] = row
      print(f"===== {reader}: not trained apart, the {head} networks read out with {reader} (eval_twins)",
            flush=True)
    # Rewritten after every head, so an interrupted table keeps the methods that finished.
    pending = [h for h in heads if h not in summaries]
    ordered = write_table(pending)
    plot_fig4(ordered, results / "fig4.png", fig_caption(command.strip(), hw, base))
    print(f"wrote {results / 'table1.md'} and {results / 'fig4.png'} ({len(summaries)}/{len(heads)} methods)",
          flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
