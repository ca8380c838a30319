"""Table I from finished runs: a head's seeds gathered from its work directories (one vmapped job, or one
per seed as `tools/gpu_chunk.sh` lays them out), checked against the requested config, merged per head;
a head with no run of its own read out from its twin's runs (`heads.readout_twins`)."""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

from dense6d_jax import heads as heads_lib
from dense6d_jax.report import reading
from dense6d_jax.report.table import COLUMNS
from dense6d_jax.train import checkpoint as ckpt_lib
from dense6d_jax.train import config as config_lib
from dense6d_jax.train.loop import SUMMARY_FILE
from dense6d_jax.train.metrics_log import MetricsLog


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


def training_history(workdir: Path) -> list[dict]:
  """Which process trained which epochs of the run in `workdir`, from its metrics.jsonl: one entry per stretch
  of consecutive epochs one process trained, `{"first", "last", "devices", "commit", "date"}` (from its
  "process" record; None for the last three where the records predate them, a "compile" record then marking
  each process), with "eval_by" (`{"devices", "commit"}`) where an evaluation of the stretch's last epoch is
  recorded."""
  history: list[dict] = []
  proc: dict | None = None
  for r in MetricsLog(workdir).read():
    kind = r.get("kind")
    if kind == "process":
      proc = r
    elif kind == "compile":  # the epoch's compile: of the process just recorded, or of an unrecorded one
      if proc is not None and "commit" in proc and not proc.get("compiled"):
        proc["compiled"] = True
      else:
        proc = {"compiled": True}  # a process of a run older than the process records
    elif kind == "train":
      e = int(r["epoch"])
      if history and history[-1]["process"] is proc and history[-1]["last"] == e - 1:
        history[-1]["last"] = e
      else:
        history.append({"first": e, "last": e, "process": proc})
    elif kind == "eval" and history and int(r.get("epoch", -1)) == history[-1]["last"]:
      history[-1]["eval_by"] = proc
  out = []
  for h in history:
    p = h["process"] or {}
    entry = {"first": h["first"], "last": h["last"], "devices": (p.get("hardware") or {}).get("devices"),
             "commit": p.get("commit"), "date": p.get("date")}
    if "eval_by" in h:
      entry["eval_by"] = {"devices": ((h["eval_by"] or {}).get("hardware") or {}).get("devices"),
                          "commit": (h["eval_by"] or {}).get("commit")}
    out.append(entry)
  return out


def history_line(history: Sequence[dict]) -> str:
  """`training_history` as text: "epochs 1-89 on NVIDIA H100 80GB HBM3 at b56f800 (2026-12-25); 90-100 on ...;
  final evaluation on ...", or, for a run whose records predate the process records, its stretches alone."""
  if not history:
    return "no epochs recorded"
  span = lambda h: f"{h['first']}" if h["first"] == h["last"] else f"{h['first']}-{h['last']}"
  if not any(h["devices"] or h["commit"] for h in history):
    return (f"epochs {', '.join(span(h) for h in history)} ({len(history)} process(es); their cards and commits "
            "are not in these records)")
  def who(devices, commit, date=None) -> str:
    return (f"on {', '.join(sorted(set(devices or ['?'])))} at {commit or '?'}"
            + (f" ({str(date)[:10]})" if date else ""))
  text = "epochs " + "; ".join(f"{span(h)} {who(h['devices'], h['commit'], h['date'])}" for h in history)
  ev = history[-1].get("eval_by")
  if ev and (ev["devices"] or ev["commit"]):
    text += f"; final evaluation {who(ev['devices'], ev['commit'])}"
  return text


def find_seed_runs(root: Path, head: str, seeds: Sequence[int]) -> dict[int, tuple[Path, int]]:
  """{seed: (work directory, index of the seed in its summary/config)} for the requested seeds of `head`,
  from `<root>/<head>` (a vmapped job or seed 0 alone) and `<root>/<head>_s<k>` (gpu_chunk.sh's tags)."""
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
      f = d / SUMMARY_FILE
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
    merged = {"head": head, "seeds": list(seeds), "epoch": [], "dirs": [], "history": []}
    if src != head:
      merged["readout_of"] = src
    for key in COLUMNS:
      merged[key] = []
    merged["reading"] = reading.reading(dataclasses.replace(base, head=head))
    val = [per_seed[seed][0].get("validation", {}).get("success") for seed in seeds]
    if all(v is not None for v in val):
      merged["validation"] = {"success": [float(v[per_seed[seed][1]]) for v, seed in zip(val, seeds)]}
    for seed in seeds:
      summ, i = per_seed[seed]
      merged["epoch"].append(int(summ["epoch"]))
      merged["dirs"].append(str(found[seed][0]))
      merged["history"].append(history_line(training_history(found[seed][0])))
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


def variant_label(config, base) -> list[str]:
  """The config fields (dotted, `name=value`) in which a variant's run differs from the table's `base`, besides
  head, seeds and the resumable fields: ["head_options.dense_points=tool"], ["data.observation=camera"], ..."""
  same = dataclasses.replace(config, seed=base.seed, num_seeds=base.num_seeds)
  diffs = config_lib.diff(same, dataclasses.replace(base, head=config.head))
  if not diffs:
    raise ValueError("a variant's runs have the table's own config: tabulate them as its rows, not as a variant")
  parts = []
  for k, (a, b) in sorted(diffs.items()):
    if isinstance(a, Mapping) and isinstance(b, Mapping):  # backbone_overrides, head_options: the keys that differ
      parts += [f"{k}.{sub}={a.get(sub)}" for sub in sorted(set(a) | set(b)) if a.get(sub) != b.get(sub)]
    else:
      parts.append(f"{k}={a}")
  return parts


def assemble_variant(root: Path, heads: Sequence[str], seeds: Sequence[int], base) -> tuple[dict, list[str], dict]:
  """A variant's rows beside the table's: (summaries keyed "<head> [<label>]", pending lines, training hardware)
  of the finished runs of `heads` under `root`, whose config is read from the runs themselves (they must share it
  up to head and seeds, as in `assemble`). Each row keeps its `head`, names its reading (`report.reading`) and
  its `variant` label (`variant_label` against the table's `base`), so it is shown and paired against the
  table's RP-Dense as a labelled row."""
  cfg = None
  for head in heads:
    for other in (head, *heads_lib.readout_twins(head)):
      found = find_seed_runs(root, other, seeds)
      if found:
        cfg = ckpt_lib.read_config(next(iter(found.values()))[0])
        break
    if cfg is not None:
      break
  if cfg is None:
    return {}, [f"variant {root}: no run of {', '.join(heads)} with seeds {list(seeds)}"], {}
  parts = variant_label(cfg, base)
  label = ", ".join(parts)
  summaries, pending, hardware = assemble(root, heads, seeds, cfg)
  rows = {}
  for head, s in summaries.items():
    rows[f"{head} [{label}]"] = {**s, "head": head, "variant": label, "variant_parts": parts,
                                 "variant_root": str(root),
                                 "reading": reading.reading(dataclasses.replace(cfg, head=head))}
  return rows, [f"{line} [variant {label}]" for line in pending], hardware
