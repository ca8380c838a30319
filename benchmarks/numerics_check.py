r"""Numerics check: the fast training path (fused Pallas SA kernels, Pallas FPS) against today's, loss for loss.

  python -m benchmarks.numerics_check --out=results/bench/numerics/paper   # GPU: paper preset, 5,000 updates, 3 seeds
  python -m benchmarks.numerics_check --preset=test --updates=240 --set data.num_demos=8 --set data.num_test_demos=2 \
      --set data.num_steps=4 --set backbone_overrides.fps_start=random --out=results/bench/numerics/cpu_test_preset

Same learning: a faster training path may change the numerics only where the loss curve does not. This trains
one config (`--preset`, `--head` and `--set key=value` overrides, as `experiments.train`) on two paths, each with
the trainer itself (`train.train_and_evaluate`: its jitted epoch, `lax.scan` over minibatches with the
`num_seeds` = `--seeds` seeds vmapped, its split losses), on the same dataset:

  reference  backbone_overrides fused=False, fps_impl="xla": XLA's SA layers and FPS loop (today's path);
  fast       fused=True, fused_impl=--fused_impl, fps_impl=--fps_impl: the paper preset's fast path, by default
             the Pallas kernels ("pallas" on a GPU; on a CPU the same kernels interpreted, "interpret").

Both train `--updates` updates (rounded up to whole epochs; the config's `epochs` set to that, so a cosine schedule
runs whole) without rollouts (`data.num_eval=0`, evaluation at the end only: the split losses). A seed draws the
same initial parameters, minibatches, dropout masks and FPS starts on both paths, so a per-seed difference is the
paths' numerics alone (the table's "max per-seed |fast - ref|").

The rule, fixed before any run: at each of `--rows` points of the training-loss curve (an epoch's mean training
loss, per seed) and for the final train and test losses (the trainer's split losses, eval mode, per seed),
|mean_fast - mean_ref| <= max_ref - min_ref, the reference's seed-to-seed range over the `--seeds` seeds;
"within the seed spread: yes" iff it holds at every row. It needs >= 2 seeds.

Printed: the hardware (jax backend, device kind, CPU model), jax version, commit, date and the command, then the
table (per path: mean, min..max and std over seeds; fast - reference; the verdict per row) and the verdict line.
`--out=DIR` writes DIR/numerics_check.md (the same text) and DIR/numerics_check.json (the table, every epoch's
per-seed loss of both paths, the configs, timings), each atomically. `--workdir=DIR` keeps the two runs in
DIR/reference and DIR/fast (the same command again resumes or re-reads them); by default they train in a temporary
directory, removed at the end. Exit status 0 whatever the verdict (a measurement), 1 on bad input or a diverged run.
"""

from __future__ import annotations

import datetime
import json
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from absl import flags
import numpy as np

from experiments.cli import command_line, git_commit, run_main
from experiments.train import build_config, config_args

PATHS = ("reference", "fast")
RULE = ("|mean_fast - mean_ref| <= max_ref - min_ref (the reference's seed-to-seed range) at every row: each "
        "training-loss point (an epoch's mean loss) and the final train and test losses (split losses, eval mode)")
MD_FILE, JSON_FILE = "numerics_check.md", "numerics_check.json"


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "preset": flags.DEFINE_string("preset", "paper", "Config preset: paper, quick, test.", **fv),
      "head": flags.DEFINE_string("head", None, "Action head (default: the preset's).", **fv),
      "set": flags.DEFINE_multi_string("set", [], "KEY=VALUE: override a config field of both paths "
                                       "(repeatable; as experiments.train).", **fv),
      "updates": flags.DEFINE_integer("updates", 5000, "Updates per seed and path (rounded up to whole "
                                      "epochs).", **fv),
      "seeds": flags.DEFINE_integer("seeds", 3, "Seeds, vmapped (config num_seeds; from config seed on).", **fv),
      "rows": flags.DEFINE_integer("rows", 5, "Points of the training-loss curve in the table (evenly spaced "
                                   "epochs, the last one included).", **fv),
      "fused_impl": flags.DEFINE_string("fused_impl", "", "The fast path's backbone fused_impl (auto | xla | "
                                        "pallas | interpret); empty: pallas on a GPU, interpret elsewhere.", **fv),
      "fps_impl": flags.DEFINE_string("fps_impl", "", "The fast path's backbone fps_impl (xla | pallas | "
                                      "interpret | auto); empty: pallas on a GPU, interpret elsewhere.", **fv),
      "workdir": flags.DEFINE_string("workdir", None, "Keep the runs in DIR/reference and DIR/fast (default: "
                                     "a temporary directory, removed at the end).", **fv),
      "out": flags.DEFINE_string("out", None, "Write DIR/numerics_check.md and DIR/numerics_check.json.", **fv),
  }


# ---------------------------------------------------------------------------------------------- statistics

def seed_stats(values) -> dict:
  """mean, min, max and std (ddof 1; 0 for one seed) of per-seed values."""
  v = np.asarray(values, np.float64)
  return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max()),
          "std": float(v.std(ddof=1)) if v.size > 1 else 0.0}


def compare(loss: str, updates: int, ref, fast) -> dict:
  """One row of the table from the per-seed values `ref` and `fast` (same seeds, same order): their statistics,
  mean_fast - mean_ref, the largest per-seed |fast - ref|, and whether the rule holds (`RULE`)."""
  ref, fast = np.asarray(ref, np.float64), np.asarray(fast, np.float64)
  if ref.shape != fast.shape or ref.ndim != 1:
    raise ValueError(f"per-seed values of {loss} at {updates}: shapes {ref.shape} and {fast.shape}")
  r, f = seed_stats(ref), seed_stats(fast)
  diff = f["mean"] - r["mean"]
  return {"loss": loss, "updates": int(updates), "reference": r, "fast": f, "difference": diff,
          "max_seed_abs_difference": float(np.max(np.abs(fast - ref))), "spread": r["max"] - r["min"],
          "within": bool(abs(diff) <= r["max"] - r["min"])}


def checkpoint_epochs(epochs: int, rows: int) -> list[int]:
  """`rows` evenly spaced epochs of 1..epochs, the last one included (fewer where epochs < rows)."""
  if rows <= 1:
    return [epochs]
  return sorted({int(round(e)) for e in np.linspace(1, epochs, min(rows, epochs))})


def table_rows(curves: dict, finals: dict, steps_per_epoch: int, rows: int) -> list[dict]:
  """The table's rows: `curves[path]` (epochs, seeds) epoch-mean training losses, `finals[path]` {"train": (S,),
  "test": (S,)} final split losses; the curve at `checkpoint_epochs`, then the two final losses."""
  ref, fast = (np.asarray(curves[p], np.float64) for p in PATHS)
  if ref.shape != fast.shape:
    raise ValueError(f"the two paths' curves differ in shape: {ref.shape} and {fast.shape}")
  epochs = ref.shape[0]
  out = [compare("train (epoch mean)", e * steps_per_epoch, ref[e - 1], fast[e - 1])
         for e in checkpoint_epochs(epochs, rows)]
  for split in ("train", "test"):
    out.append(compare(f"{split} (final, eval)", epochs * steps_per_epoch, finals["reference"][split],
                       finals["fast"][split]))
  return out


def verdict(rows: Sequence[dict]) -> bool:
  return all(r["within"] for r in rows)


def _g(x: float) -> str:
  return f"{x:.5g}"


def table(rows: Sequence[dict]) -> str:
  """The markdown table of `table_rows`, then the verdict line."""
  lines = ["| loss | updates | ref mean | ref min..max | ref std | fast mean | fast min..max | fast std | "
           "fast - ref | max per-seed abs(fast - ref) | abs(fast - ref) <= ref range |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    a, b = r["reference"], r["fast"]
    lines.append(f"| {r['loss']} | {r['updates']} | {_g(a['mean'])} | {_g(a['min'])}..{_g(a['max'])} | "
                 f"{a['std']:.3g} | {_g(b['mean'])} | {_g(b['min'])}..{_g(b['max'])} | {b['std']:.3g} | "
                 f"{r['difference']:+.3g} | {r['max_seed_abs_difference']:.3g} | "
                 f"{'yes' if r['within'] else 'no'} ({abs(r['difference']):.3g} vs {r['spread']:.3g}) |")
  bad = [f"{r['loss']} at {r['updates']}" for r in rows if not r["within"]]
  lines.append("")
  lines.append(f"within the seed spread: {'yes' if verdict(rows) else 'no'}"
               + ("" if not bad else f" (outside at: {'; '.join(bad)})"))
  return "\n".join(lines)


# ------------------------------------------------------------------------------------------------- runs

def kernels(value: str) -> str:
  """A fast-path impl flag's value: itself, or where empty the Pallas kernels of this backend."""
  import jax  # pylint: disable=g-import-not-at-top
  return value or ("pallas" if jax.default_backend() == "gpu" else "interpret")


def path_overrides(path: str, fused_impl: str, fps_impl: str) -> dict:
  """The backbone fields that make a config's `path`."""
  if path == "reference":
    return {"backbone_overrides.fused": False, "backbone_overrides.fps_impl": "xla"}
  return {"backbone_overrides.fused": True, "backbone_overrides.fused_impl": fused_impl,
          "backbone_overrides.fps_impl": fps_impl}


def path_configs(base, num_samples: int, updates: int, fused_impl: str, fps_impl: str):
  """{path: its TrainConfig} for `updates` updates of `base` on its dataset, no rollouts; and the epochs."""
  from dense6d_jax.train import config as config_lib  # pylint: disable=g-import-not-at-top
  steps = num_samples // base.batch_size
  if steps < 1:
    raise ValueError(f"the training split has {num_samples} samples, fewer than batch_size={base.batch_size}")
  epochs = max(1, math.ceil(updates / steps))
  common = {"epochs": epochs, "dataset": base.dataset_path(), "collect": False, "data.num_eval": 0,
            "eval_every": 0, "ckpt_every": epochs, "max_to_keep": 1, "log_every": max(1, epochs // 10)}
  return {p: config_lib.apply_overrides(base, {**common, **path_overrides(p, fused_impl, fps_impl)})
          for p in PATHS}, epochs, steps


def train_path(config, workdir: Path, name: str) -> dict:
  """`train_and_evaluate(config, workdir)`; its per-epoch per-seed training losses, final split losses, times."""
  from dense6d_jax.train import loop, metrics_log  # pylint: disable=g-import-not-at-top
  summary = loop.train_and_evaluate(config, workdir, log=lambda s: print(f"[{name}] {s}", flush=True))
  if not summary.get("complete", True):
    raise RuntimeError(f"the {name} run stopped on its time budget (max_train_seconds) at epoch "
                       f"{summary['epoch']}/{summary['epochs']}: with --workdir, the same command again resumes it")
  records = {r["epoch"]: r for r in metrics_log.MetricsLog(workdir).read() if r.get("kind") == "train"}
  if sorted(records) != list(range(1, config.epochs + 1)):
    raise RuntimeError(f"{workdir}: metrics.jsonl holds train epochs {sorted(records)}, not 1..{config.epochs}")
  curve = [records[e]["loss"] for e in range(1, config.epochs + 1)]
  updates_per_s = [records[e]["updates_per_s"] for e in range(1, config.epochs + 1)]
  return {"curve": curve, "final": {"train": summary["train_loss"], "test": summary["test_loss"]},
          "compile_s": summary["compile_s"], "train_s": summary["train_s"],
          "median_updates_per_s": float(np.median(updates_per_s)), "hardware": summary["hardware"]}


def _header(hw: dict, commit: str, date: str, command: str, base, configs: dict, num_samples: dict,
            epochs: int, steps: int) -> str:
  bb = {p: dict(configs[p].backbone_overrides) for p in PATHS}
  return "\n".join([
      "# Numerics check: the fast training path against the reference", "",
      f"- command: `{command}`",
      f"- commit {commit}, {date}; jax {hw['jax']}, backend {hw['backend']}, device(s) "
      f"{', '.join(sorted(set(hw['devices'])))} (x{hw['num_devices']}), CPU {hw['cpu']} (x{hw['cpu_count']})",
      f"- config: preset {base.preset}, head {base.head}, backbone {base.backbone}, batch {base.batch_size}, "
      f"N = {base.data.num_points}, {num_samples['train']} train / {num_samples['test']} test samples "
      f"({base.dataset_path()}); {epochs} epochs x {steps} updates = {epochs * steps} updates x {base.num_seeds} "
      f"seeds {list(base.seeds)} (vmapped)",
      f"- reference: backbone_overrides {bb['reference']}",
      f"- fast: backbone_overrides {bb['fast']}",
      f"- rule (fixed before the run): {RULE}", ""])


def run(fl: dict) -> int:
  """The check the parsed flags ask for; exit status 1 with the reason on stderr."""
  # Imported here, after the flags are parsed: a bad flag fails before jax and the simulator are loaded.
  from dense6d_jax import atomic, hardware  # pylint: disable=g-import-not-at-top
  from dense6d_jax.data.dataset import DatasetError  # pylint: disable=g-import-not-at-top
  from dense6d_jax.train import config as config_lib, demos, loop  # pylint: disable=g-import-not-at-top
  from dense6d_jax.train.checkpoint import WorkdirError  # pylint: disable=g-import-not-at-top
  commit = git_commit()  # the code this run runs
  date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
  command = command_line("benchmarks.numerics_check", fl, repeatable=("set",))
  root = Path(fl["workdir"].value) if fl["workdir"].value else Path(tempfile.mkdtemp(prefix="numerics_check_"))
  try:
    if fl["seeds"].value < 2:
      raise ValueError(f"--seeds must be >= 2 (the rule compares with the seed-to-seed range), got "
                       f"{fl['seeds'].value}")
    if fl["updates"].value < 1 or fl["rows"].value < 1:
      raise ValueError("--updates and --rows must be >= 1")
    base = config_lib.apply_overrides(build_config(fl), {"num_seeds": fl["seeds"].value})
    ds = demos.get_dataset(base)  # collected first where absent (with the preset's held-out configurations)
    num_samples = {s: int(len(getattr(ds, s)["action"])) for s in ("train", "test")}
    del ds
    configs, epochs, steps = path_configs(base, num_samples["train"], fl["updates"].value,
                                          kernels(fl["fused_impl"].value), kernels(fl["fps_impl"].value))
    hw = hardware.describe()
    header = _header(hw, commit, date, command, base, configs, num_samples, epochs, steps)
    print(header, flush=True)
    results = {}
    for p in PATHS:
      t0 = time.perf_counter()
      results[p] = train_path(configs[p], root / p, p)
      results[p]["wall_s"] = time.perf_counter() - t0
  except (ValueError, DatasetError, WorkdirError, loop.TrainingDiverged, FileNotFoundError, RuntimeError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  finally:
    if not fl["workdir"].value:
      shutil.rmtree(root, ignore_errors=True)
  rows = table_rows({p: results[p]["curve"] for p in PATHS}, {p: results[p]["final"] for p in PATHS}, steps,
                    fl["rows"].value)
  times = "\n".join(
      f"- {p}: compile {results[p]['compile_s']:.1f} s, train {results[p]['train_s']:.1f} s "
      f"({results[p]['median_updates_per_s']:.3g} updates/s summed over seeds, median epoch; timed, not a "
      f"benchmark), {results[p]['wall_s']:.1f} s in all" for p in PATHS)
  text = f"{header}\n{table(rows)}\n\n{times}\n"
  print(f"\n{table(rows)}\n\n{times}", flush=True)
  if fl["out"].value:
    out = Path(fl["out"].value)
    record = {"command": command, "commit": commit, "date": date, "hardware": hw, "rule": RULE,
              "within_seed_spread": verdict(rows), "rows": rows, "epochs": epochs, "steps_per_epoch": steps,
              "num_samples": num_samples, "seeds": list(base.seeds),
              "configs": {p: configs[p].to_dict() for p in PATHS}, "paths": results}
    atomic.write_text(out / MD_FILE, text)
    atomic.write_text(out / JSON_FILE, json.dumps(record, indent=1, default=str) + "\n")
    print(f"wrote {out / MD_FILE} and {out / JSON_FILE}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """``python -m benchmarks.numerics_check`` with the flags in ``argv`` (without the program name; default
  ``sys.argv[1:]``); exit status 1 with the reason on stderr."""
  return run_main(define_flags, "benchmarks.numerics_check", run,
                  config_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
  sys.exit(main())
