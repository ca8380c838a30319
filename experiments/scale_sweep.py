r"""The scale sweep behind the quick preset: validation success and train / test loss of ToolFlowNet and RP-Dense
(+ SFP-Dense read out of it) against the number of updates, demos, points N and backbone width, on the paper's
protocol (PourWater6D, depth camera, dense loss and selection over all points, random FPS start), on the
validation configurations only.

  python -m experiments.scale_sweep --root=runs/scale_sweep                     # every point, in order
  python -m experiments.scale_sweep --root=runs/scale_sweep --points=base@16000,demos64@16000 --heads=flow
  python -m experiments.scale_sweep --root=runs/scale_sweep --report=results/scale_sweep \
      --cpu_ups=small:256=40.1,small:512=21.0,medium:256=15.2                # table + figure

A point is a variant (`VARIANTS`: one change to `BASE`) trained for a number of updates (rounded up to whole
epochs) under the quick preset's optimiser (Adam 1e-3, cosine-decayed over the run, dropout 0.1): each point is
its own run, in `ROOT/<variant>_u<updates>/<head>` (resumable), its seeds vmapped in one job, evaluated once at
its end on `data.num_val` validation configurations. (A constant rate would give the whole curve from one run,
but at this scale it measured far below the cosine schedule: BUILD_NOTES "Options".) No run rolls out the
held-out configurations (`final_heldout=False`): the sweep chooses, the held-out set reports.
`--report` tabulates every finished run (`sweep.md`, `sweep.json`) and draws the curves (`sweep.png`); with
`--cpu_ups` (measured 2-core CPU updates/s per backbone:N, `benchmarks.bench_backbone`) each point also gets its
CPU training minutes.

The rule that picks the quick preset from the sweep, fixed before its runs: among the points whose estimated
whole run on 2 CPU cores (demos + training + final evaluation) is at most 30 minutes, the one with the largest
min(ToolFlowNet, RP-Dense) mean validation success; a point within one standard error of it that costs less
CPU time is preferred.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from absl import flags

from experiments.cli import run_main

# The base of every variant: the quick preset (task, observation, readings, FPS start, optimiser: Adam 1e-3
# cosine-decayed, dropout 0.1) with 32 demos
# and 50 validation configurations, no held-out rollouts.
BASE = ("data.num_demos=32", "data.num_val=50", "final_heldout=False")
# name -> overrides on BASE: one axis each.
VARIANTS = {
    "base": (),
    "demos16": ("data.num_demos=16",),
    "demos64": ("data.num_demos=64",),
    "n512": ("data.num_points=512",),
    "medium": ("backbone=medium",),
    # The paper's optimiser values (ToolFlowNet's: Adam 1e-4 constant, dropout 0.5) against the preset's.
    "paper_optim": ("lr=1e-4", "lr_schedule=constant", "backbone_overrides.dropout=0.5"),
    # The dense loss in raw units (Eqs. 1-3 as written: radians and metres) instead of network units
    # (rotation / 0.05 rad, translation / 0.02 m); a labelled option, dense heads only (deviation 20).
    "raw_units": ("head_options.loss_units=raw",),
}
# The default points, most informative first (a sweep cut short has the ones that matter).
POINTS = ("base@16000", "demos64@16000", "base@32000", "n512@16000", "demos16@16000", "base@8000",
          "paper_optim@16000", "medium@16000", "demos64@32000")


def parse_point(text: str) -> tuple[str, int]:
  """"variant@updates" -> (variant, updates); a bad one -> ValueError naming it."""
  name, sep, n = text.partition("@")
  if not sep or not n.isdigit() or int(n) < 1:
    raise ValueError(f"a sweep point is VARIANT@UPDATES (e.g. base@16000), got {text!r}")
  if name not in VARIANTS:
    raise ValueError(f"unknown variant {name!r} in point {text!r}; valid: {', '.join(VARIANTS)}")
  return name, int(n)


def define_flags(flag_values=None) -> dict:
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "root": flags.DEFINE_string("root", "runs/scale_sweep", "Root of the work directories "
                                  "<variant>_u<updates>/<head>.", **fv),
      "points": flags.DEFINE_list("points", list(POINTS), "VARIANT@UPDATES points to run, in this order.", **fv),
      "heads": flags.DEFINE_list("heads", ["flow", "rp_dense"], "Heads to train at every point.", **fv),
      "seeds": flags.DEFINE_integer("seeds", 3, "Seeds per run (vmapped in one job).", lower_bound=1, **fv),
      "set": flags.DEFINE_multi_string("set", [], "KEY=VALUE: an override applied to every run (repeatable).",
                                       **fv),
      "report": flags.DEFINE_string("report", None, "Train nothing: tabulate the runs under --root into this "
                                    "directory (sweep.md, sweep.json, sweep.png).", **fv),
      "cpu_ups": flags.DEFINE_string("cpu_ups", "", "With --report: 2-core CPU updates/s as "
                                     "backbone:N=ups,... (each point's CPU training time).", **fv),
  }


def point_config(name: str, updates: int, head: str, seeds: int, extra=()):
  """The TrainConfig of variant `name` trained for at least `updates` updates (whole epochs) as `head`."""
  from dense6d_jax import train
  if name not in VARIANTS:
    raise ValueError(f"unknown variant {name!r}; valid: {', '.join(VARIANTS)}")
  cfg = train.apply_overrides(train.get_preset("quick"), [*BASE, *VARIANTS[name], f"head={head}",
                                                          f"num_seeds={seeds}", *extra])
  per_epoch = max(1, cfg.data.num_demos * cfg.data.num_steps // cfg.batch_size)
  epochs = max(1, math.ceil(updates / per_epoch))
  return train.apply_overrides(cfg, {"epochs": epochs, "eval_every": 0, "ckpt_every": max(1, epochs // 4)})


def _run(fl) -> int:
  from dense6d_jax import train
  root = Path(fl["root"].value)
  points = [parse_point(p) for p in fl["points"].value]
  for name, updates in points:
    for head in fl["heads"].value:
      cfg = point_config(name, updates, head, fl["seeds"].value, fl["set"].value)
      print(f"== {name}@{updates}/{head}: {cfg.epochs} epochs", flush=True)
      train.train_and_evaluate(cfg, root / f"{name}_u{updates}" / head)
  return 0


def _cpu_rates(text: str) -> dict[tuple[str, int], float]:
  out = {}
  for item in filter(None, text.split(",")):
    try:
      key, v = item.split("=")
      backbone, n = key.split(":")
      out[(backbone, int(n))] = float(v)
    except ValueError:
      raise ValueError(f"--cpu_ups: expected backbone:N=updates_per_s, got {item!r}") from None
  return out


def collect_points(root: Path) -> list[dict]:
  """One row per (variant, head or twin, evaluation): updates, validation success per seed, split losses."""
  from dense6d_jax.train import config as config_lib
  rows = []
  for cfg_file in sorted(root.glob("*/*/config.json")):
    workdir = cfg_file.parent
    cfg = config_lib.TrainConfig.from_dict(json.loads(cfg_file.read_text()))
    per_epoch = cfg.data.num_demos * cfg.data.num_steps // cfg.batch_size
    metrics = workdir / "metrics.jsonl"
    if not metrics.exists():
      continue
    for line in metrics.read_text().splitlines():
      rec = json.loads(line)
      if rec.get("kind") != "eval" or "validation" not in rec:
        continue
      readouts = {cfg.head: rec["validation"]}
      readouts.update({t: r["validation"] for t, r in rec.get("twins", {}).items() if "validation" in r})
      for head, val in readouts.items():
        rows.append({"variant": workdir.parent.name.rsplit("_u", 1)[0], "head": head, "trained_as": cfg.head, "epoch": rec["epoch"],
                     "updates": rec["epoch"] * per_epoch, "backbone": cfg.backbone, "num_points": cfg.data.num_points,
                     "num_demos": cfg.data.num_demos, "lr": cfg.lr, "num_val": len(val["per_config"]["success"][0]),
                     "success": val["success"], "train_loss": rec.get("train_loss"),
                     "test_loss": rec.get("test_loss")})
  return rows


def _mean_se(xs):
  m = sum(xs) / len(xs)
  if len(xs) < 2:
    return m, float("nan")
  return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs))


def report(root: Path, out: Path, cpu_ups: dict) -> None:
  from dense6d_jax import atomic
  rows = collect_points(root)
  if not rows:
    raise ValueError(f"no finished evaluations under {root}")
  for r in rows:
    r["success_mean"], r["success_se"] = _mean_se(r["success"])
    ups = cpu_ups.get((r["backbone"], r["num_points"]))
    r["cpu_train_min"] = None if ups is None else r["updates"] / ups / 60
  lines = ["# Scale sweep: validation success against the scale (paper protocol, the quick preset's optimiser)", "",
           f"Runs under `{root}`; each row is the final evaluation of one run (its own cosine schedule) on its "
           "validation configurations (mean ± SE over seeds); losses are the mean over seeds. CPU minutes: "
           "updates / the 2-core CPU updates/s of that backbone and N (training alone; blank where not "
           "measured).", "",
           "| variant | head | demos | N | backbone | lr | updates | CPU train min | val success | train loss | "
           "test loss |", "|---|---|---|---|---|---|---|---|---|---|---|"]
  for r in sorted(rows, key=lambda r: (list(VARIANTS).index(r["variant"]) if r["variant"] in VARIANTS else 99,
                                       r["head"], r["updates"])):
    loss = lambda v: "" if v is None else f"{sum(v) / len(v):.4f}"
    cpu = "" if r["cpu_train_min"] is None else f"{r['cpu_train_min']:.1f}"
    lines.append(f"| {r['variant']} | {r['head']} | {r['num_demos']} | {r['num_points']} | {r['backbone']} | "
                 f"{r['lr']:g} | {r['updates']} | {cpu} | {r['success_mean']:.2f} ± {r['success_se']:.2f} "
                 f"(n={len(r['success'])}x{r['num_val']}) | {loss(r['train_loss'])} | {loss(r['test_loss'])} |")
  cards = sorted({str(json.loads(f.read_text()).get("hardware", "unknown")) for f in root.glob("*/*/summary.json")})
  lines += ["", "Hardware of the runs: " + ("; ".join(map(str, cards)) or "unknown (no finished run)")]
  out.mkdir(parents=True, exist_ok=True)
  atomic.write_text(out / "sweep.md", "\n".join(lines).rstrip() + "\n")
  atomic.write_text(out / "sweep.json", json.dumps(rows, indent=1) + "\n")
  _figure(rows, out / "sweep.png")
  print("\n".join(lines))


def _figure(rows, path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  heads = sorted({r["head"] for r in rows})
  fig, axes = plt.subplots(2, len(heads), figsize=(4.2 * len(heads), 6.5), squeeze=False, sharex=True)
  for j, head in enumerate(heads):
    for variant in [v for v in VARIANTS if any(r["variant"] == v for r in rows)]:
      pts = sorted((r for r in rows if r["head"] == head and r["variant"] == variant), key=lambda r: r["updates"])
      if not pts:
        continue
      x = [r["updates"] for r in pts]
      line = axes[0, j].errorbar(x, [r["success_mean"] for r in pts], yerr=[r["success_se"] for r in pts],
                                 marker="o", capsize=2, label=variant)
      if pts[0]["train_loss"] is not None:
        c = line[0].get_color()
        axes[1, j].plot(x, [sum(r["train_loss"]) / len(r["train_loss"]) for r in pts], "-o", color=c)
        axes[1, j].plot(x, [sum(r["test_loss"]) / len(r["test_loss"]) for r in pts], "--s", color=c)
    axes[0, j].set_title(f"{head}: validation success")
    axes[0, j].axhline(0.5, color="grey", lw=0.8, ls=":")
    axes[0, j].set_ylim(0, 1)
    axes[1, j].set_title(f"{head}: train (solid) / test (dashed) loss")
    axes[1, j].set_yscale("log")
    axes[1, j].set_xlabel("updates")
  axes[0, 0].legend(fontsize=8)
  fig.tight_layout()
  from dense6d_jax import atomic
  atomic.write_with(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
  plt.close(fig)


def main(argv=None) -> int:
  def run(fl) -> int:
    try:
      if fl["report"].value:
        report(Path(fl["root"].value), Path(fl["report"].value), _cpu_rates(fl["cpu_ups"].value))
        return 0
      for point in fl["points"].value:
        parse_point(point)
      return _run(fl)
    except ValueError as e:
      print(f"error: {e}", file=sys.stderr)
      return 1
  return run_main(define_flags, "scale_sweep", run, argv)


if __name__ == "__main__":
  sys.exit(main())
