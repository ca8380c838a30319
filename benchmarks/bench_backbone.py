r"""Benchmark: PointNet++ backbone forward + backward + Adam updates per second.

Measures, for each output width (3 = flow head, 6 = dense-6D heads) and each index mode
(`precomputed`: sampling/grouping indices computed once per sample, as the training pipeline does;
`inside`: FPS, ball query and kNN recomputed in every step, as ToolFlowNet does), the compile time
and the steady-state updates/s of one jitted `lax.scan` over `--scan` updates (distinct batches, so
nothing is loop-invariant). The loss is a masked per-point MSE against a random target, standing in
for the heads' losses (their cost is negligible next to the backbone's).

CPU, small:  python -m benchmarks.bench_backbone --batch 2 --num_points 256 --preset small
GPU, full:   python -m benchmarks.bench_backbone --out results/bench_backbone.json
             (batch 16, N = 2000, ToolFlowNet sizes; add --dtype bfloat16 --norm none for variants,
             --fused for the fused Pallas SA MLP + max kernels, --fused_impl to force an impl)
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import time

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np
import optax

from dense6d_jax import atomic, hardware
from dense6d_jax.models import pointnet2
from experiments import cli

_BATCH = flags.DEFINE_integer("batch", 16, "clouds per update")
_N = flags.DEFINE_integer("num_points", 2000, "points per cloud")
_PRESET = flags.DEFINE_enum("preset", "default", list(pointnet2.PRESETS), "network size preset")
_NORM = flags.DEFINE_string("norm", None, "override config.norm (layer | none)")
_DTYPE = flags.DEFINE_string("dtype", None, "override config.dtype (float32 | bfloat16)")
_FUSED = flags.DEFINE_bool("fused", False, "config.fused: SA1/SA2 MLP + max through the fused "
                           "grouped_mlp_max (Pallas kernels on GPU, XLA reference elsewhere)")
_FUSED_IMPL = flags.DEFINE_string("fused_impl", None, "override config.fused_impl "
                                  "(auto | xla | pallas | interpret)")
_FIRST = flags.DEFINE_bool("fused_first_layer", None, "override config.fused_first_layer (SA1's first "
                           "Dense inside the fused kernels)")
_FPS_IMPL = flags.DEFINE_string("fps_impl", None, "override config.fps_impl (xla | pallas | interpret | auto): "
                                "the sampling that the 'inside' mode runs in every update")
_OUT_DIMS = flags.DEFINE_list("out_dims", ["3", "6"], "output widths to measure")
_MODES = flags.DEFINE_list("modes", ["precomputed", "inside"], "index modes to measure")
_SCAN = flags.DEFINE_integer("scan", 10, "updates per jitted call (lax.scan over distinct batches)")
_REPEATS = flags.DEFINE_integer("repeats", 5, "timed calls per configuration (after one warm-up)")
_OUT = flags.DEFINE_string("out", None, "optional JSON path for the results")
_PROFILE = flags.DEFINE_string("profile", None, "also trace 2 timed calls of the first configuration with "
                               "jax.profiler into DIR (perfetto JSON + the compiled HLO, gzipped) and print "
                               "the device time per kernel")
_PROFILE_TOP = flags.DEFINE_integer("profile_top", 40, "kernels listed by --profile")
_SUMMARIZE = flags.DEFINE_string("summarize_trace", None, "offline: summarise this perfetto trace (from "
                                 "--profile) and exit; with --summarize_hlo and --summarize_updates")
_SUMMARIZE_HLO = flags.DEFINE_string("summarize_hlo", "", "the step's HLO text (.txt or .txt.gz)")
_SUMMARIZE_UPDATES = flags.DEFINE_integer("summarize_updates", 20, "updates the trace holds "
                                          "(--profile traces 2 calls of --scan updates)")


def _synthetic_batches(key, num, b, n):
  """`num` batches of scene-like clouds: (num, b, n, 3) points in a 0.5 m box, one-hot classes."""
  k1, k2 = jax.random.split(key)
  pts = jax.random.uniform(k1, (num, b, n, 3), minval=-0.25, maxval=0.25)
  cls = jax.nn.one_hot(jax.random.randint(k2, (num, b, n), 0, 3), 3)
  mask = jnp.ones((num, b, n), bool)
  return pts, cls, mask


def _hlo_groups(hlo_text):
  """HLO instruction name -> "module fwd|bwd" from the op_name metadata of it and its fused computation."""
  comp_ops: dict = collections.defaultdict(list)
  inst: dict = {}
  comp = None
  for line in hlo_text.splitlines():
    m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
    if m and not line.startswith(" "):
      comp = m.group(1)
      continue
    m = re.match(r"^\s+(?:ROOT )?%?([\w.\-]+) = ", line)
    if not m:
      continue
    ops = re.findall(r'op_name="([^"]*)"', line)
    calls = re.findall(r"calls=%?([\w.\-]+)", line)
    inst[m.group(1)] = (ops, calls)
    if comp is not None:
      comp_ops[comp].extend(ops)

  def group(name):
    if name not in inst:
      return None
    ops, calls = inst[name]
    ops = list(ops) + [o for c in calls for o in comp_ops.get(c, [])]
    mods = collections.Counter()
    bwd = 0
    for o in ops:
      m = re.search(r"PointNet2Seg\)+/(\w+)", o)
      mods[m.group(1) if m else "other"] += 1
      bwd += o.count("transpose(")
    if not mods:
      return "other"
    mods.pop("other", None) if len(mods) > 1 else None
    return f"{mods.most_common(1)[0][0]} {'bwd' if bwd else 'fwd'}"

  return group


def _profile(compiled, state, batches, scan, outdir, top):
  """Traces two calls of `compiled` into `outdir` (+ the compiled HLO) and prints `summarize_trace`."""
  os.makedirs(outdir, exist_ok=True)
  hlo = compiled.as_text()
  with gzip.open(os.path.join(outdir, "step_hlo.txt.gz"), "wt") as f:
    f.write(hlo)
  calls = 2
  with jax.profiler.trace(outdir, create_perfetto_trace=True):
    for _ in range(calls):
      state = jax.block_until_ready(compiled(*state[:3], batches))
  found = sorted(glob.glob(os.path.join(outdir, "**", "*perfetto_trace.json.gz"), recursive=True),
                 key=os.path.getmtime)
  if not found:
    print(f"--profile: no perfetto trace under {outdir}")
    return
  summarize_trace(found[-1], hlo, calls * scan, top)


def summarize_trace(trace_path, hlo_text, updates, top=40):
  """Prints device time per network module and per kernel (ms per update) from a perfetto trace
  (`jax.profiler.trace(..., create_perfetto_trace=True)`) of `updates` updates. Kernels are mapped to
  modules through the compiled HLO's op_name metadata (`hlo_text`, "" for none): "sa2 bwd" is a kernel
  whose ops come from PointNet2Seg/sa2 under a transpose (the backward pass)."""
  group = _hlo_groups(hlo_text)
  opener = gzip.open if str(trace_path).endswith(".gz") else open
  with opener(trace_path, "rt") as f:
    trace = json.load(f)
  events = trace["traceEvents"] if isinstance(trace, dict) else trace
  procs = {e["pid"]: e.get("args", {}).get("name", "") for e in events
           if e.get("ph") == "M" and e.get("name") == "process_name"}
  per_proc: dict = {}
  for e in events:
    if e.get("ph") != "X" or "dur" not in e:
      continue
    args = e.get("args") or {}
    name = str(args.get("hlo_op") or e.get("name", "?"))
    d = per_proc.setdefault(procs.get(e.get("pid"), str(e.get("pid"))), {})
    t = d.setdefault(name, [0.0, 0, e.get("name", "?")])
    t[0] += float(e["dur"])
    t[1] += 1
  has_gpu = any("gpu" in p.lower() for p in per_proc)
  for proc, d in per_proc.items():
    if has_gpu and "gpu" not in proc.lower():
      continue
    total = sum(v[0] for v in d.values())
    print(f"\n--profile {proc!r}: {total / 1e3 / updates:.3f} ms of events per update "
          f"({len(d)} names; nested events count twice on a host track)")
    groups: dict = {}
    for name, (us, _, _) in d.items():
      g = group(name) or "unmapped"
      groups[g] = groups.get(g, 0.0) + us
    print("| module | ms/update | share |\n|---|---|---|")
    for g, us in sorted(groups.items(), key=lambda kv: -kv[1]):
      print(f"| {g} | {us / 1e3 / updates:.4f} | {us / max(total, 1e-9):.1%} |")
    print("\n| ms/update | share | calls/update | module | hlo op | kernel |\n|---|---|---|---|---|---|")
    for name, (us, cnt, kname) in sorted(d.items(), key=lambda kv: -kv[1][0])[:top]:
      print(f"| {us / 1e3 / updates:.4f} | {us / max(total, 1e-9):.1%} | {cnt / updates:.1f} | "
            f"{group(name) or '-'} | {name[:40]} | {kname[:60]} |")
  print(f"--profile: trace {trace_path}")


def _bench_one(cfg, out_dim, mode, b, n, scan, repeats, profile=None):
  net = pointnet2.PointNet2Seg(config=cfg, out_dim=out_dim)
  pts, cls, mask = _synthetic_batches(jax.random.key(0), scan, b, n)
  target = jax.random.normal(jax.random.key(1), (scan, b, n, out_dim))
  precompute = jax.jit(jax.vmap(jax.vmap(lambda p, m: pointnet2.precompute_indices(p, m, cfg))))
  t0 = time.perf_counter()
  idx = jax.block_until_ready(precompute(pts, mask)) if mode == "precomputed" else None
  t_pre = time.perf_counter() - t0
  params = jax.jit(net.init)({"params": jax.random.key(2)}, pts[0], cls[0], mask[0],
                             indices=None if idx is None else jax.tree.map(lambda x: x[0], idx))
  tx = optax.adam(1e-4)
  opt_state = tx.init(params)

  def loss_fn(params, batch, key):
    p, c, m, i, y = batch
    out = net.apply(params, p, c, m, indices=i, train=True, rngs={"dropout": key})
    err = jnp.sum(jnp.square(out - y), axis=-1) * m
    return jnp.sum(err) / jnp.maximum(jnp.sum(m), 1)

  def update(carry, batch):
    params, opt_state, key = carry
    key, sub = jax.random.split(key)
    loss, grads = jax.value_and_grad(loss_fn)(params, batch, sub)
    updates, opt_state = tx.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state, key), loss

  @jax.jit
  def run(params, opt_state, key, batches):
    (params, opt_state, key), losses = jax.lax.scan(update, (params, opt_state, key), batches)
    return params, opt_state, key, losses

  batches = (pts, cls, mask, idx, target)
  key = jax.random.key(3)
  t0 = time.perf_counter()
  compiled = run.lower(params, opt_state, key, batches).compile()
  t_compile = time.perf_counter() - t0
  cost = compiled.cost_analysis()
  cost = (cost[0] if isinstance(cost, (list, tuple)) else cost) or {}
  state = jax.block_until_ready(compiled(params, opt_state, key, batches))  # warm-up
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    state = jax.block_until_ready(compiled(*state[:3], batches))
    times.append(time.perf_counter() - t0)
  losses = np.asarray(state[3])
  if not np.all(np.isfinite(losses)):
    raise RuntimeError(f"non-finite loss in benchmark ({mode}, D={out_dim}): {losses}")
  best = min(times)
  if profile:
    _profile(compiled, state, batches, scan, profile, _PROFILE_TOP.value)
  return {
      "out_dim": out_dim, "mode": mode, "compile_s": t_compile,
      "precompute_s": t_pre if mode == "precomputed" else None,
      "updates_per_s": scan / best, "updates_per_s_median": scan / float(np.median(times)),
      "ms_per_update": 1e3 * best / scan,
      # XLA's static cost estimate of the compiled program. HloCostAnalysis counts a loop body
      # once, so for the scan this is one update; loops inside an update (FPS, searchsorted in
      # "inside" mode) are likewise counted as one trip, i.e. undercounted.
      "xla_gflop_per_update": cost.get("flops", float("nan")) / 1e9,
      "xla_gb_accessed_per_update": cost.get("bytes accessed", float("nan")) / 1e9,
  }


def _hardware():
  dev = jax.devices()[0]
  name = getattr(dev, "device_kind", str(dev))
  cpu = hardware.cpu_model()
  return {"backend": jax.default_backend(), "device": name, "num_devices": jax.device_count(),
          "cpu": cpu, "cpu_cores": os.cpu_count(), "jax": jax.__version__}


def _write_json(path, obj):
  atomic.write_text(path, json.dumps(obj, indent=2))


def main(argv):
  del argv
  if _SUMMARIZE.value:
    hlo = ""
    if _SUMMARIZE_HLO.value:
      opener = gzip.open if _SUMMARIZE_HLO.value.endswith(".gz") else open
      with opener(_SUMMARIZE_HLO.value, "rt") as f:
        hlo = f.read()
    summarize_trace(_SUMMARIZE.value, hlo, _SUMMARIZE_UPDATES.value, _PROFILE_TOP.value)
    return
  if _PROFILE.value and "xla_gpu_enable_command_buffer" not in os.environ.get("XLA_FLAGS", ""):
    # One CUDA graph per step would hide every kernel from the trace: profile without them (the
    # whole run then measures without command buffers; its updates/s is not the headline figure).
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_gpu_enable_command_buffer=").strip()
  cfg = pointnet2.PRESETS[_PRESET.value]
  if _NORM.value is not None:
    cfg = cfg.replace(norm=_NORM.value)
  if _DTYPE.value is not None:
    cfg = cfg.replace(dtype=_DTYPE.value)
  if _FUSED.value:
    cfg = cfg.replace(fused=True)
  if _FUSED_IMPL.value is not None:
    cfg = cfg.replace(fused_impl=_FUSED_IMPL.value)
  if _FIRST.value is not None:
    cfg = cfg.replace(fused_first_layer=_FIRST.value)
  if _FPS_IMPL.value is not None:
    cfg = cfg.replace(fps_impl=_FPS_IMPL.value)
  hw = _hardware()
  b, n = _BATCH.value, _N.value
  rows = []
  for mode in _MODES.value:
    if mode not in ("precomputed", "inside"):
      raise ValueError(f"--modes entries must be 'precomputed' or 'inside', got {mode!r}")
    for d in _OUT_DIMS.value:
      r = _bench_one(cfg, int(d), mode, b, n, _SCAN.value, _REPEATS.value,
                     profile=_PROFILE.value if not rows else None)
      rows.append(r)
      print(f"  done D={d} {mode}: {r['updates_per_s']:.3g} updates/s", flush=True)
  s1, s2 = cfg.sizes(n)
  print(f"\nPointNet++ ({_PRESET.value}, norm={cfg.norm}, dtype={cfg.dtype}, fused={cfg.fused}"
        f"{'/' + cfg.fused_impl if cfg.fused else ''}"
        f"{', first layer on chip' if cfg.fused and cfg.fused_first_layer else ''}, "
        f"fps_impl={cfg.fps_impl}) fwd+bwd+Adam, "
        f"batch {b}, N = {n} (S1 = {s1}, S2 = {s2}, K = {cfg.sa1.max_neighbors}/"
        f"{cfg.sa2.max_neighbors}); device: {hw['device']} ({hw['backend']}), cpu: {hw['cpu']} "
        f"x{hw['cpu_cores']}, jax {hw['jax']}; {_SCAN.value} updates per call, best of "
        f"{_REPEATS.value}\n")
  print("| D | indices | updates/s | median updates/s | ms/update | compile s | precompute s "
        "| XLA GFLOP/update | XLA GB/update | achieved TFLOP/s | achieved GB/s |")
  print("|---|---|---|---|---|---|---|---|---|---|---|")
  for r in rows:
    pre = "-" if r["precompute_s"] is None else f"{r['precompute_s']:.2f}"
    sec = r["ms_per_update"] / 1e3
    print(f"| {r['out_dim']} | {r['mode']} | {r['updates_per_s']:.3g} | "
          f"{r['updates_per_s_median']:.3g} | {r['ms_per_update']:.4g} | {r['compile_s']:.1f} | "
          f"{pre} | {r['xla_gflop_per_update']:.1f} | {r['xla_gb_accessed_per_update']:.2f} | "
          f"{r['xla_gflop_per_update'] / sec / 1e3:.2f} | "
          f"{r['xla_gb_accessed_per_update'] / sec:.0f} |")
  print("\n(precompute s: indices for all scan x batch clouds, compile included.)")
  if _OUT.value:
    _write_json(_OUT.value, {"hardware": hw, "batch": b, "num_points": n, "preset": _PRESET.value,
                             "config": repr(cfg), "scan": _SCAN.value, "rows": rows})
    print(f"\nwrote {_OUT.value}")


if __name__ == "__main__":
  cli.app_run(main)
