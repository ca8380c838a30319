r"""The trainer's updates/s against its FLOP count, the card's peak and PyTorch + torch_geometric, in one table.

  python -m benchmarks.bench_trainer --preset=paper --head=rp_dense --runs=s1_chunk1,s1_chunk25,s3_chunk25 \
      --first_budget_s=240 --budget_s=75 --torch=recomputed,precomputed,plain \
      --numerics=results/bench/numerics/h100_paper/numerics_check.json --out=DIR   # GPU: gpu_figures.sh part trainer
  python -m benchmarks.bench_trainer --preset=test --runs=s1,s2 --budget_s=60 --torch=plain --out=/tmp/bt \
      --set epochs=100000 --set ckpt_every=100000 --set log_every=500     # CPU: the test preset, stopped on budgets

Trainer rows. Each of `--runs` (`s<S>` or `s<S>_chunk<K>`: S seeds vmapped in one job, at the preset's fps_chunk or
with `--set fps_chunk=K`; K = 1 computes the FPS indices inside each update) is one subprocess, `python -m
experiments.train --preset=P [--head=H] --workdir=WORKDIR/<name> --set num_seeds=S --set max_train_seconds=B --set
eval_every=0 [--set fps_chunk=K] [the --set overrides given here]`, under a hard timeout of B + `--margin_s`; it
stops cleanly on its time budget B (`--budget_s`; the first run `--first_budget_s`, as it also collects the demos
where the preset's dataset is absent: its collection seconds are reported apart) without a final evaluation. Its
updates/s (summed over its seeds) is the median over its epochs (the `metrics.jsonl` records of kind "train"), the
first epoch left out (it may include the first launch's transfers; tools/fps_pick.py's reading); a run with one
epoch uses that one, marked. Its epoch compile seconds: the record of kind "compile". A run that fails or times out
is a row saying so with its exit status (and what it had timed).

FLOPs. GFLOP per update: `benchmarks.roofline`'s count for the run's config (`roofline.build`: forward + backward of
every Dense layer at the preset's batch, N and head out_dim), per seed; a row's TFLOP/s = updates/s x GFLOP / 1e3,
and its fraction of the card's dense TF32 peak (`roofline.CARDS`, matched to jax's device kind; on a CPU or another
card the TFLOP/s is printed, the fraction left blank with the reason). The count is for indices precomputed: the
paper preset's FPS redrawn every update (FPS, ball query and kNN inside each update) is work it does not count.

PyTorch rows (`--torch`): `python -m benchmarks.torch_pointnet2` at the same batch, N, out_dim and backbone sizes
(its `default` = ToolFlowNet's, or `--small`; another backbone: the row says it has no twin), TF32 allowed
(`--tf32`, JAX's GPU default): `recomputed` (torch_cluster's ops, graphs recomputed every step, ToolFlowNet's way),
`precomputed` (torch_cluster, graphs precomputed), `plain` (plain-PyTorch ops, graphs precomputed). Where torch,
torch_geometric or torch_cluster does not import, the row says "<module> not installed" instead. Each trainer row
gives its updates/s over each PyTorch row's (x-times; the goal: >= 15x torch_cluster recomputed) and over its goal
(600 updates/s for one seed, 1,000 summed over several).

Numerics row (`--numerics`): the verdict of a `benchmarks.numerics_check` result (its numerics_check.json: the
verdict, the rows outside, its command, commit, date and device), or with `--numerics=run` one run of it here
(`--preset`, `--head`, the `--set` overrides and `--numerics_args`).

Printed: the hardware (jax backend, device, CPU), jax version, commit, date and the command, then the table and its
notes. `--out=DIR` writes DIR/bench_trainer.md (the same text) and DIR/bench_trainer.json (every row's figures,
epochs, commands and exit statuses), each atomically and again after every row (a command stopped midway leaves the
rows it measured, the rest listed as not run), and each subprocess's log as DIR/<name>.log. `--workdir=DIR` keeps
the trainer runs in DIR/<name> (a name that exists there is refused: the trainer would resume it); by default they
run in a temporary directory, removed at the end. It runs from the repository's root (the commit is read from its
git, or `DENSE6D_COMMIT`), the subprocesses in the same directory (the demos in its data/), the GPU left to them:
this process never initialises jax's backend. Exit status 0 whatever the measurements,
1 on a bad flag.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import re
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from absl import flags

from experiments.cli import command_line, git_commit, run_main
from experiments.train import config_args

REPO = Path(__file__).resolve().parents[1]
MD_FILE, JSON_FILE = "bench_trainer.md", "bench_trainer.json"
GOAL_ONE_SEED, GOAL_SUMMED = 600.0, 1000.0   # updates/s: one seed; summed over several
GOAL_VS_TORCH = 15.0                         # x torch_cluster with graphs recomputed every step
RUN_NAME = re.compile(r"^s([1-9][0-9]*)(?:_chunk([1-9][0-9]*))?$")
# Fields each trainer run sets itself: refused among the --set overrides.
RUN_FIELDS = ("num_seeds", "max_train_seconds", "eval_every", "fps_chunk")
# --torch rows: (torch_pointnet2 --ops, --precompute, what it is)
TORCH = {
    "recomputed": ("torch_cluster", False, "PyTorch + PyG, torch_cluster ops, graphs recomputed every step"),
    "precomputed": ("torch_cluster", True, "PyTorch + PyG, torch_cluster ops, graphs precomputed"),
    "plain": ("plain-torch", True, "PyTorch + PyG, plain-PyTorch ops, graphs precomputed"),
}
TORCH_MODULES = ("torch", "torch_geometric", "torch_cluster")
# The backbone sizes benchmarks.torch_pointnet2 has a twin of (its SIZES), and the fields they are.
TORCH_TWINS = ("default", "small")
SIZE_FIELDS = ("sa1", "sa2", "global_mlp", "fp3_mlp", "fp2_mlp", "fp1_mlp", "head_mlp", "fp2_k", "fp1_k")
_COLLECTED = re.compile(r"collected the dataset in ([0-9.]+)s")
_COMPILED = re.compile(r"compiled the epoch \((\d+) updates x (\d+) seed")


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "preset": flags.DEFINE_string("preset", "paper", "Training preset: paper, quick, test.", **fv),
      "head": flags.DEFINE_string("head", None, "Action head (default: the preset's).", **fv),
      "set": flags.DEFINE_multi_string("set", [], "KEY=VALUE: a config override of every run (repeatable; as "
                                       "experiments.train; not " + ", ".join(RUN_FIELDS) + ").", **fv),
      "runs": flags.DEFINE_list("runs", ["s1_chunk1", "s1_chunk25", "s3_chunk25"], "Trainer runs, in order: "
                                "s<S> (S seeds vmapped, the preset's fps_chunk) or s<S>_chunk<K> (and --set "
                                "fps_chunk=K).", **fv),
      "budget_s": flags.DEFINE_float("budget_s", 90.0, "Each run's max_train_seconds (its compile included).",
                                     **fv),
      "first_budget_s": flags.DEFINE_float("first_budget_s", None, "The first run's max_train_seconds (default: "
                                           "--budget_s + 240 where the preset's dataset is absent, as that run "
                                           "collects it first; else --budget_s).", **fv),
      "margin_s": flags.DEFINE_float("margin_s", 120.0, "A trainer run is killed after its budget + this many "
                                     "seconds (process start, a first epoch over the budget, the last save).",
                                     **fv),
      "torch": flags.DEFINE_list("torch", ["recomputed", "precomputed", "plain"], "PyTorch rows: "
                                 + ", ".join(TORCH) + " (empty: none).", **fv),
      "torch_args": flags.DEFINE_string("torch_args", "", "Further flags of benchmarks.torch_pointnet2 "
                                        "(e.g. \"--steps=50\").", **fv),
      "torch_timeout_s": flags.DEFINE_float("torch_timeout_s", 180.0, "A PyTorch row is killed after this "
                                            "many seconds.", **fv),
      "numerics": flags.DEFINE_string("numerics", "", "A numerics_check.json to read the verdict of, or "
                                      "\"run\" to run benchmarks.numerics_check here (empty: no verdict).", **fv),
      "numerics_args": flags.DEFINE_string("numerics_args", "", "With --numerics=run: further flags of "
                                           "benchmarks.numerics_check (e.g. \"--updates=1000 --seeds=3\").", **fv),
      "numerics_timeout_s": flags.DEFINE_float("numerics_timeout_s", 3600.0, "With --numerics=run: killed "
                                               "after this many seconds.", **fv),
      "workdir": flags.DEFINE_string("workdir", None, "Keep the runs in DIR/<name> (default: a temporary "
                                     "directory, removed at the end).", **fv),
      "out": flags.DEFINE_string("out", None, "Write DIR/bench_trainer.md, DIR/bench_trainer.json and each "
                                 "subprocess's log DIR/<name>.log.", **fv),
  }


# ---------------------------------------------------------------------------------------------- arithmetic

def parse_runs(items) -> list[dict]:
  """`--runs` items -> [{"name", "seeds", "fps_chunk" (None: the preset's)}]; ValueError naming a bad one."""
  runs = []
  for item in items:
    m = RUN_NAME.match(item.strip())
    if not m:
      raise ValueError(f"--runs: {item!r} is not s<seeds> or s<seeds>_chunk<fps_chunk> (e.g. s1, s3_chunk25)")
    runs.append({"name": item.strip(), "seeds": int(m.group(1)),
                 "fps_chunk": int(m.group(2)) if m.group(2) else None})
  if not runs:
    raise ValueError("--runs: no run given")
  names = [r["name"] for r in runs]
  if len(set(names)) != len(names):
    raise ValueError(f"--runs: a run is named twice: {','.join(names)}")
  return runs


def epoch_rate(records) -> dict:
  """The updates/s of a run from its metrics.jsonl records: the median over its "train" epochs, the first left
  out; with one epoch that one (`only_epoch`); with none, None."""
  train = sorted((r for r in records if r.get("kind") == "train"), key=lambda r: r["epoch"])
  timed = train[1:] if len(train) > 1 else train
  out = {"epochs": [{"epoch": r["epoch"], "updates_per_s": r["updates_per_s"]} for r in train],
         "only_epoch": len(train) == 1, "updates_per_s": None, "epochs_timed": "none"}
  if timed:
    out["updates_per_s"] = float(statistics.median(r["updates_per_s"] for r in timed))
    first, last = timed[0]["epoch"], timed[-1]["epoch"]
    out["epochs_timed"] = (f"{first} (the only one)" if len(train) == 1 else
                           str(first) if first == last else f"{first}-{last}")
  return out


def card_for(hw: dict | None):
  """(roofline.CARDS key, "") for the device `hw` (hardware.describe()) ran on, else (None, the reason)."""
  from benchmarks import roofline  # pylint: disable=g-import-not-at-top
  if not hw:
    return None, "the device was not read (its probe failed)"
  kind = hw["devices"][0] if hw.get("devices") else ""
  if hw.get("backend") != "gpu":
    return None, f"backend {hw.get('backend')} ({kind}): no card peak (roofline.CARDS holds GPUs)"
  low = kind.lower()
  for key in roofline.CARDS:  # the SXM parts; a PCIe or NVL card has other peaks
    if key in low and not any(w in low for w in ("pcie", "nvl")):
      return key, ""
  return None, f"device {kind!r} is none of roofline.CARDS ({', '.join(c.name for c in roofline.CARDS.values())})"


def throughput(updates_per_s, gflop, tf32_peak) -> dict:
  """TFLOP/s of `updates_per_s` updates of `gflop` GFLOP each, and its fraction of `tf32_peak` FLOP/s (None
  where a figure is missing)."""
  if updates_per_s is None or gflop is None:
    return {"tflops": None, "frac_tf32": None}
  tflops = updates_per_s * gflop / 1e3
  return {"tflops": tflops, "frac_tf32": None if tf32_peak is None else tflops * 1e12 / tf32_peak}


def goal_for(seeds: int) -> float:
  return GOAL_ONE_SEED if seeds == 1 else GOAL_SUMMED


def ratios(trainer_rows, torch_rows) -> None:
  """Sets each trainer row's "vs" {torch row name: its updates/s / the torch row's} and "of_goal"."""
  for r in trainer_rows:
    ups = r["updates_per_s"]
    r["goal"] = goal_for(r["seeds"])
    r["of_goal"] = None if ups is None else ups / r["goal"]
    r["vs"] = {t["name"]: (ups / t["updates_per_s"] if ups is not None and t["updates_per_s"] else None)
               for t in torch_rows}


# ---------------------------------------------------------------------------------------------- subprocesses

def _env() -> dict:
  """This process's environment, the repository first on PYTHONPATH (the entry points import from any
  directory), output unbuffered (the logs stream)."""
  path = os.environ.get("PYTHONPATH", "")
  return dict(os.environ, PYTHONPATH=str(REPO) + (os.pathsep + path if path else ""), PYTHONUNBUFFERED="1")


def _shown(cmd) -> str:
  """A subprocess's command as a person would type it (`python`, not this interpreter's path)."""
  return shlex.join(["python", *cmd[1:]] if cmd and cmd[0] == sys.executable else cmd)


def run_logged(name: str, cmd: list[str], timeout_s: float, log_path: Path, echo: bool = True) -> dict:
  """Runs `cmd` in its own process group, its output (stdout and stderr) into `log_path` and, with `echo`, onto
  stdout prefixed by [name]; the group is sent SIGTERM after `timeout_s` (SIGKILL 15 s later). Returns
  {"rc", "timed_out", "wall_s", "command"}."""
  log_path.parent.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()
  timed_out = threading.Event()
  with open(log_path, "w") as log:
    log.write(f"$ {_shown(cmd)}\n")
    log.flush()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                            env=_env(), start_new_session=True)

    def kill(sig=signal.SIGTERM):
      try:
        os.killpg(proc.pid, sig)
      except ProcessLookupError:
        pass

    def on_timeout():
      timed_out.set()
      kill()
      try:
        proc.wait(15)
      except subprocess.TimeoutExpired:
        kill(signal.SIGKILL)

    timer = threading.Timer(timeout_s, on_timeout)
    timer.daemon = True
    timer.start()
    try:
      for line in proc.stdout:
        log.write(line)
        if echo:
          print(f"[{name}] {line}", end="", flush=True)
      rc = proc.wait()
    finally:
      timer.cancel()
      if proc.poll() is None:  # interrupted: leave nothing running
        kill(signal.SIGKILL)
        proc.wait()
  return {"rc": rc, "timed_out": timed_out.is_set(), "wall_s": time.perf_counter() - t0, "command": _shown(cmd)}


def _last_error(log_path: Path) -> str:
  """The log's last "error: ..." line, else its last non-empty line (cut to 200 characters)."""
  try:
    lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
  except OSError:
    return ""
  errs = [ln for ln in lines if ln.startswith("error:") or "Error" in ln.split(":")[0]]
  return ((errs or lines or [""])[-1])[:200]


def status_of(res: dict, timeout_s: float, log_path: Path) -> str | None:
  """"timed out ..." / "failed ..." for a subprocess that did not end well, else None."""
  if res["timed_out"]:
    return f"timed out: killed after {timeout_s:g} s (exit status {res['rc']})"
  if res["rc"] != 0:
    return f"failed: exit status {res['rc']} ({_last_error(log_path)})"
  return None


def probe_json(name: str, code: str, args, log_path: Path, timeout_s: float = 300.0):
  """The JSON a `python -c code args` subprocess prints last, or None (its failure in the log)."""
  res = run_logged(name, [sys.executable, "-c", code, *args], timeout_s, log_path, echo=False)
  if res["rc"] != 0:
    return None
  lines = [ln for ln in log_path.read_text().splitlines() if ln.startswith("{")]
  return json.loads(lines[-1]) if lines else None


_HARDWARE = "import json; from dense6d_jax import hardware; print(json.dumps(hardware.describe()))"
_IMPORTS = """import importlib, json, sys
out = {}
for m in sys.argv[1:]:
  try:
    importlib.import_module(m)
    out[m] = None
  except Exception as e:
    out[m] = {"type": type(e).__name__, "name": getattr(e, "name", None), "message": str(e)[:300]}
print(json.dumps(out))"""


def import_failure(module: str, err: dict | None) -> str | None:
  """"<module> not installed" / "<module> does not import (...)" from the import probe's entry, or None."""
  if err is None:
    return None
  if err["type"] == "ModuleNotFoundError" and err.get("name"):
    missing = err["name"].split(".")[0]
    return f"{missing} not installed" + ("" if missing == module else f" (needed by {module})")
  return f"{module} does not import ({err['type']}: {err['message']})"


# ---------------------------------------------------------------------------------------------- rows

def trainer_command(args, run: dict, workdir: Path, budget_s: float) -> list[str]:
  cmd = [sys.executable, "-m", "experiments.train", f"--preset={args['preset']}"]
  cmd += [f"--head={args['head']}"] if args["head"] else []
  cmd += [f"--workdir={workdir}", "--set", f"num_seeds={run['seeds']}", "--set", f"max_train_seconds={budget_s:g}",
          "--set", "eval_every=0"]
  cmd += ["--set", f"fps_chunk={run['fps_chunk']}"] if run["fps_chunk"] else []
  for s in args["set"]:
    cmd += ["--set", s]
  return cmd


def read_trainer_run(workdir: Path, log_path: Path) -> dict:
  """A trainer run's figures from its work directory (metrics.jsonl, summary.json) and its log."""
  mpath = workdir / "metrics.jsonl"
  records = [json.loads(ln) for ln in mpath.read_text().splitlines() if ln.strip()] if mpath.is_file() else []
  out = epoch_rate(records)
  compiles = [r["compile_s"] for r in records if r.get("kind") == "compile"]
  out["compile_s"] = compiles[0] if compiles else None
  text = log_path.read_text(errors="replace") if log_path.is_file() else ""
  m = _COLLECTED.search(text)
  out["collect_s"] = float(m.group(1)) if m else None
  m = _COMPILED.search(text)
  out["updates_per_epoch"] = int(m.group(1)) if m else None
  spath = workdir / "summary.json"
  summary = json.loads(spath.read_text()) if spath.is_file() else {}
  out["ended"] = (None if not summary else
                  f"complete (epoch {summary['epoch']}/{summary['epochs']})" if summary.get("complete") else
                  f"stopped on its time budget after epoch {summary['epoch']}")
  return out


def torch_command(variant: str, tc: dict, json_path: Path, extra: str) -> list[str]:
  ops, precompute, _ = TORCH[variant]
  cmd = [sys.executable, "-m", "benchmarks.torch_pointnet2", f"--batch={tc['batch']}",
         f"--num_points={tc['num_points']}", f"--out_dims={tc['out_dim']}", f"--norm={tc['norm']}", f"--ops={ops}",
         "--tf32", f"--out={json_path}"]
  cmd += ["--precompute"] if precompute else []
  cmd += ["--small"] if tc["sizes"] == "small" else []
  return cmd + shlex.split(extra)


def read_numerics(path: Path) -> dict:
  """The numerics row from a numerics_check.json: its verdict, the rows outside, where and how it was made."""
  d = json.loads(path.read_text())
  rows = d.get("rows", [])
  outside = [f"{r['loss']} at {r['updates']}" for r in rows if not r["within"]]
  hw = d.get("hardware", {})
  return {"path": str(path), "within_seed_spread": bool(d["within_seed_spread"]), "rows_inside": len(rows) -
          len(outside), "rows": len(rows), "outside": outside, "command": d.get("command"), "commit": d.get("commit"),
          "date": d.get("date"), "device": ", ".join(sorted(set(hw.get("devices", [])))) or None,
          "jax": hw.get("jax")}


# ---------------------------------------------------------------------------------------------- the config

def bench_config(args) -> dict:
  """What the rows share, from the preset with --head and --set: the run config's batch, N, head out_dim,
  backbone, dataset, GFLOP per update (roofline's count, or the reason it has none) and the PyTorch twin's sizes
  (or the reason there is none). ValueError for a bad override."""
  from benchmarks import roofline  # pylint: disable=g-import-not-at-top
  from dense6d_jax import heads  # pylint: disable=g-import-not-at-top
  from dense6d_jax.models import pointnet2  # pylint: disable=g-import-not-at-top
  from dense6d_jax.train import _model, config as config_lib  # pylint: disable=g-import-not-at-top
  for s in args["set"]:
    key = s.split("=", 1)[0].strip()
    if key in RUN_FIELDS:
      raise ValueError(f"--set {s!r}: {key} is set by each run (--runs, --budget_s), not by --set")
  overrides = ([f"head={args['head']}"] if args["head"] else []) + list(args["set"])
  cfg = config_lib.apply_overrides(config_lib.get_preset(args["preset"]), overrides)
  bb = _model._backbone_config(cfg)  # pylint: disable=protected-access
  out_dim = heads.get(cfg.head, **dict(cfg.head_options)).out_dim
  c = {"preset": cfg.preset, "head": cfg.head, "backbone": cfg.backbone,
       "backbone_overrides": dict(cfg.backbone_overrides), "batch": cfg.batch_size, "num_points": cfg.data.num_points,
       "out_dim": out_dim, "norm": bb.norm, "dataset": cfg.dataset_path(), "fps_chunk": cfg.fps_chunk,
       "fps_redrawn": bb.fps_start == "random" and bb.fps_redraw == "step", "gflop": None, "gflop_reason": ""}
  try:
    mods = roofline.build(bb, cfg.batch_size, cfg.data.num_points, out_dim)
    c["gflop"] = sum(m.flops("fwd") + m.flops("bwd") for m in mods) / 1e9
  except ValueError as e:
    c["gflop_reason"] = f"roofline counts no FLOPs for this backbone: {e}"
  base = pointnet2.PRESETS[cfg.backbone]
  same = all(getattr(bb, f) == getattr(base, f) for f in SIZE_FIELDS)
  c["torch_sizes"] = cfg.backbone if cfg.backbone in TORCH_TWINS and same else None
  c["torch_reason"] = "" if c["torch_sizes"] else (
      f"no PyTorch twin of this backbone (benchmarks.torch_pointnet2 has pointnet2.PRESETS "
      f"{' and '.join(TORCH_TWINS)} as they are; this is {cfg.backbone!r}"
      + (" with other sizes" if cfg.backbone in TORCH_TWINS else "") + ")")
  return c


def _check_flags(fl) -> dict:
  """The flags' values, checked; ValueError naming the first bad one."""
  args = {k: h.value for k, h in fl.items()}
  args["runs"] = parse_runs(args["runs"])
  for k in ("budget_s", "first_budget_s"):
    if args[k] is not None and not (math.isfinite(args[k]) and args[k] > 0):
      raise ValueError(f"--{k} must be a positive number of seconds, got {args[k]:g}")
  for k in ("margin_s", "torch_timeout_s", "numerics_timeout_s"):
    if not (math.isfinite(args[k]) and args[k] >= 0):
      raise ValueError(f"--{k} must be a non-negative number of seconds, got {args[k]:g}")
  torch = [t.strip() for t in args["torch"] if t.strip()]
  bad = [t for t in torch if t not in TORCH]
  if bad or len(set(torch)) != len(torch):
    raise ValueError(f"--torch: {','.join(torch)}: each of {', '.join(TORCH)} at most once")
  args["torch"] = torch
  n = args["numerics"]
  if n and n != "run" and not Path(n).is_file():
    raise ValueError(f"--numerics: no such file {n!r} (a numerics_check.json, or \"run\")")
  if args["numerics_args"] and n != "run":
    raise ValueError("--numerics_args needs --numerics=run")
  for k in ("torch_args", "numerics_args"):
    try:
      shlex.split(args[k])
    except ValueError as e:
      raise ValueError(f"--{k}: {e}") from None
  if args["workdir"]:
    names = [r["name"] for r in args["runs"]] + (["numerics"] if n == "run" else [])
    taken = [x for x in names if (Path(args["workdir"]) / x).exists()]
    if taken:
      raise ValueError(f"--workdir: {', '.join(str(Path(args['workdir']) / x) for x in taken)} exists (the trainer "
                       "would resume it): remove it or give another --workdir")
  return args


# ---------------------------------------------------------------------------------------------- the table

def _f(v, fmt, suffix=""):
  return "" if v is None else format(v, fmt) + suffix


def _tf(v):
  return "" if v is None else f"{v:.3g}" if v < 10 else f"{v:.1f}"


def render_table(trainer_rows, torch_rows, numerics) -> list[str]:
  """The markdown table: the trainer rows, the PyTorch rows, the numerics row."""
  vs = [t["name"] for t in torch_rows]
  head = (["run", "what", "seeds", "fps_chunk", "epochs timed", "updates/s", "TFLOP/s", "of TF32 peak", "of goal"]
          + [f"x {t['name']}" for t in torch_rows] + ["epoch compile s", "status"])
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for r in trainer_rows:
    cells = [r["name"], r["what"], str(r["seeds"]), str(r["fps_chunk"]), r["epochs_timed"],
             _f(r["updates_per_s"], ".1f"), _tf(r["tflops"]), _f(None if r["frac_tf32"] is None else
                                                               100 * r["frac_tf32"], ".1f", "%"),
             _f(None if r["of_goal"] is None else 100 * r["of_goal"], ".0f", f"% of {r['goal']:,.0f}")]
    cells += [_f(r["vs"].get(n), ".2f", "x") for n in vs]
    cells += [_f(r["compile_s"], ".1f"), r["status"]]
    lines.append("| " + " | ".join(cells) + " |")
  for t in torch_rows:
    cells = [t["name"], t["what"], "1", "", "", _f(t["updates_per_s"], ".1f"), _tf(t["tflops"]),
             _f(None if t["frac_tf32"] is None else 100 * t["frac_tf32"], ".1f", "%"), ""]
    cells += [""] * len(vs) + ["", t["status"]]
    lines.append("| " + " | ".join(cells) + " |")
  if numerics.get("within_seed_spread") is None:
    what, status = "numerics check (benchmarks.numerics_check)", numerics["status"]
  else:
    what = (f"numerics check: within the seed spread: **{'yes' if numerics['within_seed_spread'] else 'no'}** "
            f"({numerics['rows_inside']} of {numerics['rows']} rows inside"
            + (f"; outside at {'; '.join(numerics['outside'])}" if numerics["outside"] else "") + ")")
    status = (f"{numerics['status']}: `{numerics['path']}`, `{numerics['command']}`, commit {numerics['commit']}, "
              f"{numerics['date']}, {numerics['device']}")
  lines.append("| " + " | ".join(["numerics", what] + [""] * (len(head) - 3) + [status]) + " |")
  return lines


def notes(c: dict, card, card_reason: str, trainer_rows, torch_rows) -> list[str]:
  out = []
  if c["gflop"] is not None:
    out.append(
        f"- GFLOP per update: {c['gflop']:.2f} per seed (`benchmarks.roofline`'s count for this config: forward + "
        f"backward of every Dense layer, batch {c['batch']}, N = {c['num_points']}, out_dim {c['out_dim']}); "
        "TFLOP/s = updates/s (summed over the seeds) x GFLOP / 1e3. The count is for indices precomputed"
        + (": this preset's FPS redrawn every update (FPS, ball query and kNN inside each update) is work it does "
           "not count" if c["fps_redrawn"] else "") + "; it leaves out LayerNorm, ReLU, dropout and Adam's "
        "elementwise work.")
  else:
    out.append(f"- No GFLOP per update: {c['gflop_reason']}.")
  out.append(f"- Peak: {card.name}, TF32 dense {card.tf32 / 1e12:.0f} TFLOP/s (`roofline.CARDS`)." if card else
             f"- No fraction of peak: {card_reason}.")
  out.append("- updates/s: the median over the run's epochs (metrics.jsonl, kind \"train\"; summed over the "
             "vmapped seeds), the first epoch left out; a run with one epoch gives that one, marked \"(the only "
             "one)\". Epoch compile s: its record of kind \"compile\", inside the run's budget, not in updates/s.")
  first = trainer_rows[0] if trainer_rows else None
  if first:
    out.append(f"- Budgets (max_train_seconds, compile and any demo collection included): "
               + ", ".join(f"{r['name']} {r['budget_s']:g} s" for r in trainer_rows) + "; "
               + (f"{first['name']} collected the demos first ({c['dataset']}) in {first['collect_s']:.1f} s."
                  if first["collect_s"] is not None else f"the demos ({c['dataset']}) were there already."))
  if torch_rows:
    out.append(f"- PyTorch rows: `benchmarks.torch_pointnet2` at batch {c['batch']}, N = {c['num_points']}, "
               f"out_dim {c['out_dim']}, norm {c['norm']}, TF32 allowed (`--tf32`), one network; its TFLOP/s at the "
               "same count (PyG's PointNetConv runs SA2's first layer per edge: it executes more FLOPs than "
               "counted). x columns: the trainer row's updates/s (summed over its seeds) over the PyTorch row's.")
  out.append(f"- Goals: {GOAL_ONE_SEED:,.0f} updates/s for one seed, {GOAL_SUMMED:,.0f} summed over "
             f"several; >= {GOAL_VS_TORCH:g}x torch_cluster with graphs recomputed every step.")
  return out


def render(res: dict) -> str:
  hw, c = res["hardware"], res["config"]
  device = (f"jax {hw['jax']}, backend {hw['backend']}, device(s) {', '.join(sorted(set(hw['devices'])))} "
            f"(x{hw['num_devices']}), CPU {hw['cpu']} (x{hw['cpu_count']})" if hw else "hardware not read")
  lines = [f"# The trainer's training speed: {res['title']}", "",
           f"- hardware: {device}",
           f"- commit {res['commit']}, {res['date']}",
           f"- command: `{res['command']}`",
           f"- config: preset {c['preset']}, head {c['head']}, backbone {c['backbone']} with "
           f"{c['backbone_overrides']}, batch {c['batch']}, N = {c['num_points']}, out_dim {c['out_dim']}", ""]
  lines += res["table"] + [""] + res["notes"]
  return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- the CLI

def _terminate(signum, frame):  # pylint: disable=unused-argument
  raise SystemExit(128 + signum)


def trainer_row(args, c: dict, index: int, r: dict, root: Path, logs: Path, dataset_absent: bool, peak) -> dict:
  """One trainer run (`r`, the `index`th of --runs) and its row."""
  budget = args["budget_s"]
  if index == 0:
    budget = args["first_budget_s"] or (budget + 240.0 if dataset_absent else budget)
  timeout = budget + args["margin_s"]
  wd, log = root / r["name"], logs / f"{r['name']}.log"
  res = run_logged(r["name"], trainer_command(args, r, wd, budget), timeout, log)
  fig = read_trainer_run(wd, log)
  status = status_of(res, timeout, log)
  if status and fig["updates_per_s"] is not None:
    status += f"; {len(fig['epochs'])} epoch(s) recorded before"
  seeds = r["seeds"]
  return {"kind": "trainer", "name": r["name"], "seeds": seeds, "fps_chunk": r["fps_chunk"] or c["fps_chunk"],
          "what": f"experiments.train, {seeds} seed" + ("s vmapped" if seeds > 1 else ""),
          "budget_s": budget, "timeout_s": timeout, **res, **fig,
          "status": status or "ok: " + (fig["ended"] or "ended"), **throughput(fig["updates_per_s"], c["gflop"], peak)}


def torch_row(args, c: dict, variant: str, imports: dict, root: Path, logs: Path, peak) -> dict:
  """One PyTorch row: skipped where a module it needs does not import or the backbone has no twin, else run."""
  name = f"torch_{variant}"
  ops, _, what = TORCH[variant]
  row = {"kind": "torch", "name": name, "variant": variant, "what": what, "updates_per_s": None, "rc": None,
         "command": None}
  need = ("torch", "torch_geometric") + (("torch_cluster",) if ops == "torch_cluster" else ())
  unknown = {"type": "the import probe failed", "name": None, "message": "its log is probes/torch_imports.log"}
  missing = next((f for f in (import_failure(m, imports.get(m, unknown)) for m in need) if f), None)
  if missing or not c["torch_sizes"]:
    row["status"] = f"skipped: {missing or c['torch_reason']}"
  else:
    tc = {k: c[k] for k in ("batch", "num_points", "out_dim", "norm")} | {"sizes": c["torch_sizes"]}
    jpath, log = root / f"{name}.json", logs / f"{name}.log"
    res = run_logged(name, torch_command(variant, tc, jpath, args["torch_args"]), args["torch_timeout_s"], log)
    row.update(res)
    row["status"] = status_of(res, args["torch_timeout_s"], log) or "failed: no JSON written"
    if res["rc"] == 0 and not res["timed_out"] and jpath.is_file():
      d = json.loads(jpath.read_text())
      row.update(updates_per_s=d["rows"][0]["updates_per_s"], ms_per_update=d["rows"][0]["ms_per_update"],
                 ops=d["ops"], device=d["device"], torch_version=d["torch"], pyg_version=d["pyg"],
                 status=f"ok: ops {d['ops']}, torch {d['torch']}, PyG {d['pyg']}, {d['device']}")
  return {**row, **throughput(row["updates_per_s"], c["gflop"], peak)}


def numerics_row(args, root: Path, out: Path | None, logs: Path) -> dict:
  """The numerics verdict: read from --numerics, or run here with --numerics=run."""
  if args["numerics"] == "run":
    ndir = (out or root) / "numerics"
    cmd = [sys.executable, "-m", "benchmarks.numerics_check", f"--preset={args['preset']}"]
    cmd += ([f"--head={args['head']}"] if args["head"] else []) + [f"--set={s}" for s in args["set"]]
    cmd += [f"--out={ndir}", f"--workdir={root / 'numerics'}", *shlex.split(args["numerics_args"])]
    res = run_logged("numerics", cmd, args["numerics_timeout_s"], logs / "numerics.log")
    status = status_of(res, args["numerics_timeout_s"], logs / "numerics.log")
    jpath = ndir / "numerics_check.json"
    if status is None and jpath.is_file():
      return {**read_numerics(jpath), "status": "run here", "run": res}
    return {"status": status or "failed: no numerics_check.json written", "within_seed_spread": None, "run": res}
  if args["numerics"]:
    try:
      return {**read_numerics(Path(args["numerics"])), "status": "read from"}
    except (ValueError, KeyError, TypeError) as e:
      return {"status": f"unreadable: {args['numerics']}: {type(e).__name__}: {e}", "within_seed_spread": None}
  return {"status": "not checked (no --numerics)", "within_seed_spread": None}


def run(fl: dict) -> int:
  """The benchmark the parsed flags ask for; exit status 1 with the reason on stderr for a bad flag. With --out,
  the files are rewritten after every row (a command stopped midway leaves the rows it measured)."""
  try:
    args = _check_flags(fl)
    c = bench_config(args)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  from benchmarks import roofline  # pylint: disable=g-import-not-at-top
  from dense6d_jax import atomic  # pylint: disable=g-import-not-at-top
  commit = git_commit()  # the code this run runs
  date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
  command = command_line("benchmarks.bench_trainer", fl, repeatable=("set",))
  root = Path(args["workdir"]) if args["workdir"] else Path(tempfile.mkdtemp(prefix="bench_trainer_"))
  out = Path(args["out"]) if args["out"] else None
  logs = out or root / "logs"
  trainer_rows, torch_rows = [], []
  numerics = {"status": "not read yet", "within_seed_spread": None}

  def result(done: bool) -> dict:
    pending = ([r["name"] for r in args["runs"][len(trainer_rows):]]
               + [f"torch_{v}" for v in args["torch"][len(torch_rows):]] + ([] if done else ["numerics"]))
    ratios(trainer_rows, torch_rows)
    return {"title": title, "command": command, "commit": commit, "date": date, "hardware": hw,
            "card": None if card is None else {"key": card_key, "name": card.name, "tf32": card.tf32},
            "card_reason": card_reason, "config": c, "complete": done, "pending": pending,
            "goals": {"one_seed": GOAL_ONE_SEED, "summed": GOAL_SUMMED, "vs_torch_cluster_recomputed": GOAL_VS_TORCH},
            "trainer": trainer_rows, "torch": torch_rows, "numerics": numerics,
            "table": render_table(trainer_rows, torch_rows, numerics),
            "notes": notes(c, card, card_reason, trainer_rows, torch_rows)
            + ([] if done else [f"- PARTIAL: not run yet: {', '.join(pending)}."])}

  def write(res: dict) -> None:
    if out:
      atomic.write_text(out / MD_FILE, render(res))
      atomic.write_text(out / JSON_FILE, json.dumps(res, indent=1, default=str) + "\n")

  # SIGTERM (a `timeout` around this command) ends the subprocess in flight too: its process group is its own.
  main_thread = threading.current_thread() is threading.main_thread()
  previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
  try:
    hw = probe_json("hardware", _HARDWARE, [], root / "probes" / "hardware.log")
    card_key, card_reason = card_for(hw)
    card = roofline.CARDS[card_key] if card_key else None
    peak = card.tf32 if card else None
    title = (hw["devices"][0] if hw and hw.get("devices") else "device not read") + f", preset {c['preset']}"
    print(f"[bench_trainer] {title}; commit {commit}; {command}", flush=True)
    dataset_absent = not Path(c["dataset"]).exists()
    for i, r in enumerate(args["runs"]):
      trainer_rows.append(trainer_row(args, c, i, r, root, logs, dataset_absent, peak))
      write(result(False))
    imports = {}
    if args["torch"]:
      imports = probe_json("torch_imports", _IMPORTS, TORCH_MODULES, root / "probes" / "torch_imports.log") or {}
    for v in args["torch"]:
      torch_rows.append(torch_row(args, c, v, imports, root, logs, peak))
      write(result(False))
    numerics = numerics_row(args, root, out, logs)
  finally:
    if main_thread:
      signal.signal(signal.SIGTERM, previous)
    if not args["workdir"]:
      shutil.rmtree(root, ignore_errors=True)
  res = result(True)
  text = render(res)
  print("\n" + text, end="", flush=True)
  write(res)
  if out:
    print(f"wrote {out / MD_FILE} and {out / JSON_FILE}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """``python -m benchmarks.bench_trainer`` with the flags in ``argv`` (without the program name; default
  ``sys.argv[1:]``); exit status 1 with the reason on stderr."""
  return run_main(define_flags, "benchmarks.bench_trainer", run, config_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
  sys.exit(main())
