r"""Where an evaluation's time goes: the trainer's policy-in-the-loop rollouts, timed as cumulative stages.

  python -m benchmarks.bench_eval --out=results/bench_eval_gpu.json          # GPU: paper preset, C = 25
  python -m benchmarks.bench_eval --batches=64 --repeats=2 --out=results/bench_eval_gpu_64.json
  python -m benchmarks.bench_eval --stages=policy --profile_dir=/tmp/eval_trace   # + a trace of stage 4
  python -m benchmarks.bench_eval --stages=evaluator --repeats=2   # the trainer's whole evaluation, per part
  python -m benchmarks.bench_eval --preset=quick --head=rp_dense --stages=evaluator --repeats=1 --evaluator_reference
  python -m benchmarks.bench_eval --set num_seeds=2 --head=flow --set backbone_overrides.fused=False  # variants
  python -m benchmarks.bench_eval --preset=test --batches=2 --steps=2 --split_samples=8   # CPU, ~1 min (compiles)

What is timed. For a training preset (`--preset`, `--head`, `--set key=value` as in experiments.train), C
held-out configurations (`--batches`, default the preset's num_eval) sampled from the preset's env the way
`data.collect` samples the dataset's (seed `eval_seed_start + i`), and a network with freshly initialised
parameters (`train.step.init_state`, the preset's seeds), one jitted `lax.scan` of `--steps` policy steps
(default the preset's num_steps), vmapped over the S x C episodes (S = num_seeds), per cumulative stage:

  reset                 `env.reset_from_params` only (its settle steps); every stage below includes it
  sim                   + `env.step` with a zero action in every step
  sim+observe           + `observation.observe` (N points) every step, summed into the scan's carry
  sim+observe+indices   + `pointnet2.precompute_indices` (FPS, ball queries, kNN) of that observation
  policy                the Evaluator's own rollout: `evaluate.evaluate_rollouts` with `make_policy_fn`
                        (observe -> model.act -> env.step), jitted as `Evaluator` jits it
  split_loss            apart: the Evaluator's split-loss pass (`evaluator.jitted_split_loss`, chunks of
                        eval_batch_size) over `--split_samples` synthetic samples of N points (0: skip)
  evaluator             apart: the trainer's whole final evaluation, `Evaluator` itself (split losses over
                        synthetic splits of the preset's sizes or `--evaluator_samples`, then the validation
                        and held-out rollouts of the head and its eval_twins), per part (`eval_parts_s`),
                        compiles apart (`eval_compile_s`); with `--evaluator_reference` also the same
                        rollouts as one program per readout (jitted `evaluate_rollouts` with each head's
                        `make_policy_fn`, the Evaluator's former way), timed side by side and checked
                        episode for episode against the Evaluator's

Per stage: compile seconds (`lower().compile()`), run seconds (best of `--repeats` calls, each ending in
`block_until_ready`; no untimed warm-up, the first call's seconds are in the JSON), ms per policy step
(run seconds / steps: the whole batch of episodes advancing one step, the reset amortised over the episode)
and its increment over the stage before it in `--stages`. `policy`'s run seconds are one rollout set of the
Evaluator (its eval_twins readouts are further sets of the same cost). The split-loss rows give ms per sample.
The evaluator row compiles as the trainer does (ahead of each program's first call, default compiler
options): its first call's seconds include those compiles (given apart), the best of the next `--repeats`
calls is the warm figure.
The JSON (`--out`) is rewritten after every stage, so a run cut short keeps what it measured. Stages 0-3 hold
the tool still (zero action); the simulator's shapes are static (fixed neighbour and stencil capacities), so
its cost should not depend on the motion, and `policy` - `sim+observe+indices` is the network and the head.

On a GPU machine with MuJoCo installed: `python -m benchmarks.bench_eval --out=bench_eval.json` (tools/gpu_eval.sh
runs it as part of one GPU job).

`--profile_dir=DIR` traces one more call of stage 4 (first batch size) with jax.profiler (perfetto JSON) and
writes its compiled HLO as DIR/policy_hlo.txt.gz; the GPU's command buffers are then switched off for the
whole process (they would hide the kernels), so that run's timings are not the headline figures. Per-kernel
device time per policy step, offline:
  python -m benchmarks.bench_backbone --summarize_trace=DIR/plugins/profile/*/*.perfetto_trace.json.gz \
      --summarize_hlo=DIR/policy_hlo.txt.gz --summarize_updates=STEPS
"""

from __future__ import annotations

import dataclasses
import glob
import gzip
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from dense6d_jax import atomic, envs
from dense6d_jax.data import observation
from dense6d_jax.models import pointnet2
from dense6d_jax.train import _inputs
from dense6d_jax.train import config as config_lib
from dense6d_jax.train import evaluate as eval_lib
from dense6d_jax.train import evaluator
from dense6d_jax.train import step as step_lib
from dense6d_jax.train._model import build_model
from experiments import cli

ROLLOUT_STAGES = ("reset", "sim", "sim+observe", "sim+observe+indices", "policy")
STAGES = ROLLOUT_STAGES + ("split_loss", "evaluator")
_MULTI_FLAGS = ("set", "compiler_option")  # repeatable flags


class UsageError(ValueError):
  """A bad flag, stage or --set override (the CLI prints it without a traceback)."""


@dataclasses.dataclass(frozen=True)
class BenchConfig:
  """One benchmark run. ``batches``: the C values (None: the preset's num_eval); ``steps`` None: its
  num_steps; ``stages``: a subset of STAGES, measured in STAGES' order."""
  preset: str = "paper"
  head: str | None = None
  overrides: tuple[str, ...] = ()
  batches: tuple[int, ...] | None = None
  steps: int | None = None
  repeats: int = 3
  stages: tuple[str, ...] = STAGES
  split_samples: int = 1000
  evaluator_samples: tuple[int, int] | None = None  # (train, test) split samples; None: the preset's
  evaluator_reference: bool = False  # the evaluator stage also times one rollout program per readout
  profile_dir: str | None = None
  compiler_options: tuple[tuple[str, object], ...] = ()  # XLA options of every timed program's compile


def train_config(cfg: BenchConfig):
  """The TrainConfig of ``cfg``: preset, head, --set overrides (ValueError naming a bad one)."""
  try:
    config = config_lib.get_preset(cfg.preset)
  except ValueError as e:
    raise UsageError(str(e)) from None
  overrides = ([f"head={cfg.head}"] if cfg.head is not None else []) + list(cfg.overrides)
  try:
    return config_lib.apply_overrides(config, overrides)
  except ValueError as e:
    raise UsageError(str(e)) from None


def validate(cfg: BenchConfig) -> None:
  unknown = [s for s in cfg.stages if s not in STAGES]
  if unknown or not cfg.stages:
    raise UsageError(f"unknown stage(s) {unknown or '(none given)'}; valid stages: {', '.join(STAGES)}")
  if cfg.batches is not None and (not cfg.batches or min(cfg.batches) < 1):
    raise UsageError(f"--batches must be positive integers, got {cfg.batches}")
  if cfg.steps is not None and cfg.steps < 1:
    raise UsageError(f"--steps must be >= 1, got {cfg.steps}")
  if cfg.evaluator_samples is not None and (len(cfg.evaluator_samples) != 2 or min(cfg.evaluator_samples) < 1):
    raise UsageError(f"--evaluator_samples must be two positive integers TRAIN,TEST, got {cfg.evaluator_samples}")
  if cfg.repeats < 1 or cfg.split_samples < 0:
    raise UsageError(f"--repeats must be >= 1 and --split_samples >= 0, got {cfg.repeats}, {cfg.split_samples}")


# ------------------------------------------------------------------------------------------ setup
@dataclasses.dataclass(frozen=True)
class Setup:
  config: object       # TrainConfig
  env: object
  model: object        # train._model.Model
  variables: dict      # stacked over the S seeds, as the Evaluator passes them
  state: object        # the TrainState they come from (the evaluator stage's input)
  num_seeds: int
  steps: int
  points_per_wall: int


def build(cfg: BenchConfig) -> Setup:
  """Env, model and freshly initialised (seed-stacked) variables of ``cfg``'s preset."""
  config = train_config(cfg)
  model = build_model(config)
  env = envs.make(config.data.env_name, config.data.env)
  # step_lib.init_state's own jitted function (the parameters training starts from), compiled with the
  # benchmark's compiler options.
  seeds = jnp.asarray(config.seeds, jnp.uint32)
  init, _, _ = _compile(step_lib._jitted_init(model, step_lib.make_optimizer(config.lr), config.data.num_points),
                        (seeds,), cfg.compiler_options)
  state = init(seeds)
  variables = {"params": state.params, **state.model_state}
  ppw = config.data.points_per_wall
  return Setup(config=config, env=env, model=model, variables=variables, state=state, num_seeds=config.num_seeds,
               steps=cfg.steps or config.data.num_steps, points_per_wall=ppw)


def eval_params(setup: Setup, num: int, options=(), start: int | None = None):
  """``num`` held-out configurations (from seed ``start``, default the held-out seeds' start), sampled as
  ``data.collect`` samples the dataset's (leading dim num)."""
  start = int(setup.config.data.eval_seed_start if start is None else start)
  seeds = jnp.arange(start, start + num, dtype=jnp.int32)
  keys = jax.vmap(lambda s: jax.random.split(jax.random.key(s))[0])(seeds)
  sample, _, _ = _compile(jax.jit(jax.vmap(setup.env.sample_params)), (keys,), options)
  return sample(keys)


# ------------------------------------------------------------------------------------------ stages
def probe_rollouts(setup: Setup, stage: str):
  """Stages 0-3: ``fn(params (E,...), keys (E,)) -> (final metrics, performance (E, T), carry sum (E,))``,
  jitted, vmapped over E episodes; the same scan as ``evaluate.rollout`` with a zero action, each step
  doing the stage's extra work and summing its outputs into the carry (so none of it is dead code)."""
  env, model = setup.env, setup.model
  n, ppw, steps = setup.config.data.num_points, setup.points_per_wall, setup.steps
  zero = jnp.zeros(6, jnp.float32)

  def one(params, key):
    state = env.reset_from_params(params)
    if stage == "reset":
      return state.metrics, state.metrics["performance"][None], jnp.zeros((), jnp.float32)

    def body(carry, k):
      state, acc = carry
      if stage != "sim":
        k_obs, _ = jax.random.split(k)  # as make_policy_fn splits its key
        obs = observation.observe(env, state, k_obs, num_points=n, points_per_wall=ppw,
                                  **setup.config.data.observe_kwargs())
        acc = acc + jnp.sum(obs.points) + jnp.sum(obs.classes) + jnp.sum(obs.mask, dtype=jnp.float32)
        if stage == "sim+observe+indices":
          idx = model.precompute_indices(obs.points, obs.mask)
          acc = acc + sum(jnp.sum(x, dtype=jnp.float32) for x in jax.tree.leaves(idx))
      state = env.step(state, zero)
      return (state, acc), state.metrics["performance"]

    (final, acc), perf = jax.lax.scan(body, (state, jnp.zeros((), jnp.float32)),
                                      jax.random.split(key, steps))
    return final.metrics, perf, acc

  return jax.jit(jax.vmap(one))


def policy_rollouts(setup: Setup):
  """Stage 4, exactly as ``train.evaluator.Evaluator`` builds it: ``fn(variables, params, key)``."""
  policy_fn = eval_lib.make_policy_fn(setup.env, setup.model, setup.config.data.num_points, setup.points_per_wall,
                                      setup.config.data.observe_kwargs())
  return jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(
      setup.env, policy_fn, v, p, k, setup.steps, stacked_seeds=True))


def synthetic_split(setup: Setup, num: int, options=()) -> dict:
  """``num`` samples of scene-like clouds (N points in a 0.5 m box, point 0 a tool point, random classes
  and actions) with their PointNet++ indices, on the device: the fields ``_inputs.device_split`` gives the
  Evaluator (indices here from ``pointnet2.precompute_indices_batched`` instead of its chunks of 256)."""
  n = setup.config.data.num_points
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.25, 0.25, (num, n, 3)).astype(np.float32)
  class_id = rng.integers(0, 3, (num, n))
  class_id[:, 0] = 0
  data = jax.tree.map(jnp.asarray, {
      "points": points, "classes": np.eye(3, dtype=np.float32)[class_id], "mask": np.ones((num, n), bool),
      "action": rng.normal(0.0, 0.01, (num, 6)).astype(np.float32), "pivot": points[:, 0]})
  bb = setup.model.backbone_config  # chunks of 64: ~1 GB of distance matrices at N = 2000
  batched = jax.jit(lambda p, m, k: pointnet2.precompute_indices_batched(p, m, bb, 64, k))
  key = jax.random.PRNGKey(_inputs.INDEX_KEY_SEED)  # the FPS starts' key with fps_start="random", as the trainer's
  indices, _, _ = _compile(batched, (data["points"], data["mask"], key), options)
  return dict(data, indices=indices(data["points"], data["mask"], key))


def _timed(compiled, args, repeats: int) -> tuple[float, float]:
  """(best, first) seconds of ``repeats`` calls, each ending in ``block_until_ready``."""
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - t0)
  return min(times), times[0]


def _compile(fn, args, options=()) -> tuple[object, float, float]:
  """(compiled, lower seconds, lower + compile seconds); ``options``: XLA (key, value) compile options."""
  t0 = time.perf_counter()
  lowered = fn.lower(*args)
  t1 = time.perf_counter()
  compiled = lowered.compile(compiler_options=dict(options) or None)
  return compiled, t1 - t0, time.perf_counter() - t0


def _is_oom(err: Exception) -> bool:
  text = str(err)
  return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def _profile(compiled, args, outdir: str) -> str:
  """One traced call of ``compiled`` into ``outdir`` (+ its HLO); returns the trace's path (or "")."""
  os.makedirs(outdir, exist_ok=True)
  with gzip.open(os.path.join(outdir, "policy_hlo.txt.gz"), "wt") as f:
    f.write(compiled.as_text())
  with jax.profiler.trace(outdir, create_perfetto_trace=True):
    jax.block_until_ready(compiled(*args))
  found = sorted(glob.glob(os.path.join(outdir, "**", "*perfetto_trace.json.gz"), recursive=True),
                 key=os.path.getmtime)
  return found[-1] if found else ""


# ------------------------------------------------------------------------------------------ run
def run(cfg: BenchConfig, log=print, on_row=None) -> dict:
  """Every (C, stage) of ``cfg``. Returns {"setup": what was measured, "rows": one dict per row}; calls
  ``on_row(result)`` after every row (to save partial results)."""
  validate(cfg)
  setup = build(cfg)
  config, env = setup.config, setup.env
  batches = cfg.batches or (config.data.num_eval,)
  if min(batches) < 1:
    raise UsageError(f"the preset's num_eval is {config.data.num_eval}: give --batches")
  s = setup.num_seeds
  dev = jax.devices()[0]
  out = {"setup": {
      "device": getattr(dev, "device_kind", str(dev)), "backend": jax.default_backend(),
      "num_devices": jax.device_count(), "jax": jax.__version__, "preset": cfg.preset, "head": config.head,
      "backbone": config.backbone, "backbone_overrides": dict(config.backbone_overrides),
      "num_points": config.data.num_points, "points_per_wall": setup.points_per_wall,
      "particles": env.config.num_particles, "water_dim_range": list(env.config.water_dim_range),
      "steps": setup.steps, "action_repeat": env.config.action_repeat, "substeps": env.config.substeps,
      "iterations": env.config.pbf.iterations, "settle_steps": env.config.settle_steps,
      "neighbour_search": env.config.neighbour_mode(), "kernels": env.config.pbf.kernels, "seeds": s,
      "repeats": cfg.repeats, "eval_batch_size": config.eval_batch_size,
      "command_buffers_off": bool(cfg.profile_dir), "compiler_options": dict(cfg.compiler_options),
      "config": config.to_dict()},
      "rows": []}

  def add(row):
    out["rows"].append(row)
    if on_row:
      on_row(out)

  key = evaluator.evaluation_key(config)  # the Evaluator's key
  for c in batches:
    params = eval_params(setup, c, cfg.compiler_options)
    water = np.asarray(params.num_water)
    episodes = s * c
    tiled = jax.tree.map(lambda x: jnp.tile(x, (s,) + (1,) * (x.ndim - 1)), params)  # (S*C, ...)
    keys = jax.random.split(key, episodes)
    prev = None
    for stage in (st for st in ROLLOUT_STAGES if st in cfg.stages):
      row = {"stage": stage, "batch": c, "episodes": episodes, "steps": setup.steps,
             "mean_water": float(water.mean()), "increment_over": prev["stage"] if prev else None}
      if stage == "policy":
        fn, args = policy_rollouts(setup), (setup.variables, params, key)
      else:
        fn, args = probe_rollouts(setup, stage), (tiled, keys)
      try:
        compiled, row["lower_s"], row["compile_s"] = _compile(fn, args, cfg.compiler_options)
        row["run_s"], row["first_s"] = _timed(compiled, args, cfg.repeats)
      except Exception as err:  # noqa: BLE001 -- an OOM at a large C is a result, not a crash
        if not _is_oom(err):
          raise
        row["error"] = "out of memory"
        log(f"[C={c} {stage}] out of memory")
        add(row)
        continue
      row["ms_per_step"] = 1e3 * row["run_s"] / setup.steps
      row["increment_ms_per_step"] = row["ms_per_step"] - (prev["ms_per_step"] if prev else 0.0)
      if stage == "policy" and cfg.profile_dir and c == batches[0]:
        row["trace"] = _profile(compiled, args, cfg.profile_dir)
        log(f"[C={c} policy] trace: {row['trace'] or '(none found)'} (HLO: "
            f"{os.path.join(cfg.profile_dir, 'policy_hlo.txt.gz')})")
      log(f"[C={c} {stage}] compile {row['compile_s']:.1f} s, run {row['run_s']:.3f} s "
          f"(first {row['first_s']:.3f} s), {row['ms_per_step']:.3f} ms/step")
      prev = row
      add(row)
    policy = next((r for r in out["rows"] if r["batch"] == c and r["stage"] == "policy" and "run_s" in r), None)
    for r in out["rows"]:
      if policy and r.get("batch") == c and "increment_ms_per_step" in r:
        r["share_of_policy"] = r["increment_ms_per_step"] / policy["ms_per_step"]
  if "split_loss" in cfg.stages and cfg.split_samples:
    m, chunk = cfg.split_samples, config.eval_batch_size
    row = {"stage": "split_loss", "samples": m, "chunk": chunk, "seeds": s}
    try:
      t0 = time.perf_counter()
      data = jax.block_until_ready(synthetic_split(setup, m, cfg.compiler_options))
      row["indices_s"] = time.perf_counter() - t0
      args = (setup.variables, data)
      compiled, row["lower_s"], row["compile_s"] = _compile(evaluator.jitted_split_loss(setup.model, chunk), args,
                                                           cfg.compiler_options)
      row["run_s"], row["first_s"] = _timed(compiled, args, cfg.repeats)
      row["ms_per_sample"] = 1e3 * row["run_s"] / m
      log(f"[M={m} split_loss] compile {row['compile_s']:.1f} s, run {row['run_s']:.3f} s, "
          f"{row['ms_per_sample']:.4f} ms/sample")
    except Exception as err:  # noqa: BLE001
      if not _is_oom(err):
        raise
      row["error"] = "out of memory"
      log(f"[M={m} split_loss] out of memory")
    add(row)
  if "evaluator" in cfg.stages:
    add(evaluator_row(setup, cfg, batches[0], log))
  return out


def evaluator_row(setup: Setup, cfg: BenchConfig, c: int, log=print) -> dict:
  """The trainer's whole evaluation, ``train.evaluator.Evaluator`` called on the setup's state as the final
  evaluation calls it: the split losses (synthetic splits of the preset's sizes, or ``evaluator_samples``)
  and the rollouts of the validation (num_val) and ``c`` held-out configurations, by the head and each of its
  eval_twins. ``repeats + 1`` calls: the first compiles (its own jits, default compiler options), the best of
  the rest is the warm figure; ``parts_s`` is that call's ``eval_parts_s``."""
  config, s = setup.config, setup.num_seeds
  m_train, m_test = cfg.evaluator_samples or (config.data.num_demos * setup.steps,
                                              config.data.num_test_demos * setup.steps)
  nv = config.data.num_val
  row = {"stage": "evaluator", "batch": c, "validation": nv, "train_samples": m_train, "test_samples": m_test,
         "seeds": s, "steps": setup.steps}
  try:
    t0 = time.perf_counter()
    splits = {"train": synthetic_split(setup, m_train, cfg.compiler_options),
              "test": synthetic_split(setup, m_test, cfg.compiler_options)}
    jax.block_until_ready(splits)
    row["splits_s"] = time.perf_counter() - t0
    val = eval_params(setup, nv, cfg.compiler_options, start=config.data.val_seed_start) if nv else None
    ev = evaluator.Evaluator(setup.env, setup.model, config, eval_params(setup, c, cfg.compiler_options), splits,
                             setup.points_per_wall, val_params=val, observe_kwargs=config.data.observe_kwargs(),
                             log=log)
    calls = [ev(setup.state) for _ in range(cfg.repeats + 1)]
  except Exception as err:  # noqa: BLE001
    if not _is_oom(err):
      raise
    row["error"] = "out of memory"
    log(f"[C={c} evaluator] out of memory")
    return row
  warm = min(calls[1:], key=lambda r: r["eval_s"])
  row.update(rollout_sets=warm["rollout_sets"], first_s=calls[0]["eval_s"], run_s=warm["eval_s"],
             parts_s=warm["eval_parts_s"], first_parts_s=calls[0]["eval_parts_s"],
             first_compile_s=calls[0]["eval_compile_s"], readouts=list(ev.readouts))
  row["periodic_s"] = sum(t for k, t in warm["eval_parts_s"].items() if not k.endswith("heldout"))
  log(f"[C={c} evaluator] first call {row['first_s']:.1f} s (compiles {sum(row['first_compile_s'].values()):.1f} s), "
      f"warm {row['run_s']:.3f} s (validation only, as during training: ~{row['periodic_s']:.3f} s)")
  if cfg.evaluator_reference:
    row["reference"] = reference_rollouts(setup, ev, calls[0], log)
  return row


def reference_rollouts(setup: Setup, ev, record: dict, log=print) -> dict:
  """The Evaluator's rollouts (every set of ``ev``, every readout) as one program per readout: a jitted
  ``evaluate_rollouts`` of each head's own ``make_policy_fn`` (the per-step performance kept), compiled
  once per readout (both sets share it) and called once per set. Returns ``{"compile_s": {readout: s},
  "run_s": {part: s}, "same_episodes": bool}`` (parts named as ``eval_parts_s``); ``same_episodes``: every
  per_config metric equals the Evaluator's ``record``."""
  from dense6d_jax import heads as heads_lib
  config, model = setup.config, setup.model
  heads = {config.head: model.head, **heads_lib.readout_twins(config.head, **dict(config.head_options))}
  out = {"compile_s": {}, "run_s": {}, "same_episodes": True}
  for r, readout in enumerate(ev.readouts):
    policy_fn = eval_lib.make_policy_fn(setup.env, dataclasses.replace(model, head=heads[readout]),
                                        config.data.num_points, setup.points_per_wall, config.data.observe_kwargs())
    fn = jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(setup.env, policy_fn, v, p, k, config.data.num_steps,
                                                            stacked_seeds=True))  # the Evaluator's steps
    compiled = None
    for name in ev.configs:
      args = (setup.variables, ev.configs[name], ev.keys[name])
      if compiled is None:
        compiled, _, out["compile_s"][readout] = _compile(fn, args)
      t0 = time.perf_counter()
      final = jax.device_get(compiled(*args)[0])
      part = name if r == 0 else f"{readout}/{name}"
      out["run_s"][part] = time.perf_counter() - t0
      mine = record[name] if r == 0 else record["twins"][readout][name]
      out["same_episodes"] &= mine["per_config"] == eval_lib.per_config_metrics(final)
      log(f"[reference {part}] {out['run_s'][part]:.2f} s (compile {out['compile_s'][readout]:.1f} s a readout)")
  return out


# ------------------------------------------------------------------------------------------ output
def markdown(result: dict) -> str:
  """The header (hardware, preset, sizes) and one table per kind of row."""
  su = result["setup"]
  overrides = f" {su['backbone_overrides']}" if su["backbone_overrides"] else ""
  lines = [
      f"device: {su['device']} x{su['num_devices']} ({su['backend']}); jax {su['jax']}; preset {su['preset']}, "
      f"head {su['head']}, backbone {su['backbone']}{overrides}; N = {su['num_points']} "
      f"points ({su['points_per_wall']} per wall); P = {su['particles']} particle slots per env (water_dim_range "
      f"{tuple(su['water_dim_range'])}, {su['neighbour_search']} search, kernels {su['kernels']}); "
      f"{su['steps']} policy steps x {su['action_repeat']} simulator steps x {su['substeps']} substeps x "
      f"{su['iterations']} iterations, reset settles {su['settle_steps']} steps; {su['seeds']} seed(s) x C "
      f"episodes per call; best of {su['repeats']} calls"
      + ("; GPU command buffers OFF (--profile_dir)" if su["command_buffers_off"] else "")
      + (f"; compiler options {su['compiler_options']}" if su["compiler_options"] else ""),
  ]
  rollouts = [r for r in result["rows"] if r["stage"] in ROLLOUT_STAGES]
  if rollouts:
    lines += ["", "| C | episodes | stage | compile s | run s | ms/step | +ms/step | share of policy |",
              "|---|---|---|---|---|---|---|---|"]
  for r in rollouts:
    if "error" in r:
      lines.append(f"| {r['batch']} | {r['episodes']} | {r['stage']} | {r['error']} | - | - | - | - |")
      continue
    share = f"{100 * r['share_of_policy']:.1f}%" if "share_of_policy" in r else "-"
    lines.append(f"| {r['batch']} | {r['episodes']} | {r['stage']} | {r['compile_s']:.1f} | {r['run_s']:.3f} | "
                 f"{r['ms_per_step']:.3f} | {r['increment_ms_per_step']:+.3f} | {share} |")
  splits = [r for r in result["rows"] if r["stage"] == "split_loss"]
  if splits:
    lines += ["", f"split loss (the Evaluator's pass over one split, eval mode, chunks of "
                  f"{splits[0]['chunk']}; synthetic samples, indices precomputed apart):", "",
              "| M | seeds | compile s | run s | ms/sample | samples/s |", "|---|---|---|---|---|---|"]
    for r in splits:
      if "error" in r:
        lines.append(f"| {r['samples']} | {r['seeds']} | {r['error']} | - | - | - |")
      else:
        lines.append(f"| {r['samples']} | {r['seeds']} | {r['compile_s']:.1f} | {r['run_s']:.3f} | "
                     f"{r['ms_per_sample']:.4f} | {r['samples'] / r['run_s']:,.0f} |")
  for r in (r for r in result["rows"] if r["stage"] == "evaluator"):
    lines += ["", f"the trainer's whole evaluation (train.evaluator.Evaluator, the final evaluation's sets): "
                  f"{r['validation']} validation + {r['batch']} held-out configurations x {r['seeds']} seed(s), "
                  f"split losses over {r['train_samples']} train + {r['test_samples']} test synthetic samples; "
                  f"first call (compiles included) vs the best of the rest:", ""]
    if "error" in r:
      lines.append(f"{r['error']}")
      continue
    lines += ["| part | first call s | warm s | share of warm |", "|---|---|---|---|"]
    for k, t in r["parts_s"].items():
      lines.append(f"| {k} | {r['first_parts_s'][k]:.2f} | {t:.3f} | {100 * t / r['run_s']:.1f}% |")
    lines.append(f"| whole evaluation ({r['rollout_sets']} rollout sets) | {r['first_s']:.2f} | {r['run_s']:.3f} | "
                 f"100.0% |")
    lines.append(f"| validation only (as during training; sum of its parts) | - | {r['periodic_s']:.3f} | "
                 f"{100 * r['periodic_s'] / r['run_s']:.1f}% |")
    if r.get("first_compile_s") is not None:
      comp = r["first_compile_s"]
      lines += ["", f"compiles in the first call ({sum(comp.values()):.2f} s of {r['first_s']:.2f} s; readouts "
                    f"{', '.join(r['readouts'])} share one rollout program): "
                + (", ".join(f"{k} {t:.2f} s" for k, t in comp.items()) or "none")]
    ref = r.get("reference")
    if ref:
      comp = r["first_compile_s"]
      roll = lambda k: not k.endswith("_loss")
      new_c = sum(t for k, t in comp.items() if roll(k))
      new_run = sum(r["first_parts_s"][k] - comp.get(k, 0.0) for k in r["first_parts_s"] if roll(k))
      old_c, old_run = sum(ref["compile_s"].values()), sum(ref["run_s"].values())
      lines += ["", "the same rollouts, one program for every readout (the Evaluator's first call) vs one program "
                    f"per readout (the former way, timed after it in the same process); same episodes: "
                    f"{'yes' if ref['same_episodes'] else 'NO'}:", "",
                "| rollouts | programs compiled | compile s | run s | compile + run s |", "|---|---|---|---|---|",
                f"| one program per readout | {len(ref['compile_s'])} | {old_c:.2f} | {old_run:.2f} | "
                f"{old_c + old_run:.2f} |",
                f"| one program (Evaluator) | {sum(1 for k in comp if roll(k))} | {new_c:.2f} | {new_run:.2f} | "
                f"{new_c + new_run:.2f} |",
                f"| ratio (per readout / one) | - | {old_c / new_c if new_c else float('nan'):.2f} | "
                f"{old_run / new_run if new_run else float('nan'):.2f} | "
                f"{(old_c + old_run) / (new_c + new_run) if new_c + new_run else float('nan'):.2f} |"]
  return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ CLI
def define_flags(flag_values=None):
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "preset": flags.DEFINE_enum("preset", "paper", list(config_lib.PRESETS), "Training preset.", **fv),
      "head": flags.DEFINE_string("head", None, "Action head (default: the preset's).", **fv),
      "set": flags.DEFINE_multi_string("set", [], "Config override key=value (repeatable), as "
                                       "experiments.train's, e.g. --set num_seeds=2 --set env.settle_steps=20.",
                                       **fv),
      "batches": flags.DEFINE_list("batches", None, "Held-out configuration counts C, e.g. 25,64 "
                                   "(default: the preset's num_eval).", **fv),
      "steps": flags.DEFINE_integer("steps", None, "Policy steps per rollout (default: the preset's "
                                    "num_steps).", **fv),
      "repeats": flags.DEFINE_integer("repeats", 3, "Timed calls per stage (best reported).", **fv),
      "stages": flags.DEFINE_list("stages", list(STAGES), "Stages to measure: " + ", ".join(STAGES) + ".",
                                  **fv),
      "split_samples": flags.DEFINE_integer("split_samples", 1000, "Samples M of the split-loss pass "
                                            "(0: skip it).", **fv),
      "evaluator_samples": flags.DEFINE_list("evaluator_samples", None, "TRAIN,TEST: the evaluator stage's "
                                             "split sizes (default the preset's num_demos and num_test_demos "
                                             "x num_steps).", **fv),
      "evaluator_reference": flags.DEFINE_bool("evaluator_reference", False, "The evaluator stage also rolls "
                                               "out its sets as one program per readout (the former way), "
                                               "timed side by side and checked episode for episode.", **fv),
      "profile_dir": flags.DEFINE_string("profile_dir", None, "Trace one call of stage 4 into DIR "
                                         "(switches the GPU's command buffers off).", **fv),
      "compiler_option": flags.DEFINE_multi_string(
          "compiler_option", [], "XLA option key=value for every timed compile (repeatable), e.g. "
          "xla_backend_optimization_level=0 (the test's, for short CPU compiles).", **fv),
      "out": flags.DEFINE_string("out", None, "Also write the results to FILE.json (after every stage).", **fv),
  }


def compiler_options(items) -> tuple[tuple[str, object], ...]:
  """``["key=value", ...]`` -> ((key, value), ...), values as Python literals (``cli.parse_overrides``)."""
  try:
    return cli.compiler_options(items)
  except ValueError as e:
    raise UsageError(str(e)) from None


def config_from_flags(fl) -> BenchConfig:
  """BenchConfig of the parsed flags; UsageError naming a bad value."""
  def ints(name):
    try:
      return tuple(int(b) for b in fl[name].value)
    except ValueError:
      raise UsageError(f"--{name} must be integers, got {fl[name].value}") from None
  cfg = BenchConfig(preset=fl["preset"].value, head=fl["head"].value, overrides=tuple(fl["set"].value),
                    batches=ints("batches") if fl["batches"].value else None, steps=fl["steps"].value,
                    repeats=fl["repeats"].value, stages=tuple(fl["stages"].value),
                    split_samples=fl["split_samples"].value,
                    evaluator_samples=ints("evaluator_samples") if fl["evaluator_samples"].value else None,
                    evaluator_reference=fl["evaluator_reference"].value,
                    profile_dir=fl["profile_dir"].value,
                    compiler_options=compiler_options(fl["compiler_option"].value))
  validate(cfg)
  train_config(cfg)  # unknown head / field, malformed --set: UsageError now, before anything is built
  return cfg


def main(argv, fl) -> None:
  if len(argv) > 1:
    raise UsageError(f"unexpected arguments {argv[1:]}")
  cfg = config_from_flags(fl)
  out = fl["out"].value
  if out and not out.endswith(".json"):
    raise UsageError(f"--out must end in .json, got {out!r}")
  if cfg.profile_dir and "xla_gpu_enable_command_buffer" not in os.environ.get("XLA_FLAGS", ""):
    # As bench_backbone --profile: CUDA graphs would hide the kernels from the trace. Read when the
    # backend starts, which is below (nothing has touched a device yet).
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_gpu_enable_command_buffer=").strip()
  command = cli.command_line("benchmarks.bench_eval", fl, _MULTI_FLAGS)

  def save(result):
    if out:
      atomic.write_text(out, json.dumps({"command": command, **result}, indent=1) + "\n")

  result = run(cfg, log=lambda s: print(s, flush=True), on_row=save)
  print(f"\n`{command}`\n\n" + markdown(result), flush=True)
  if out:
    print(f"wrote {out}")


if __name__ == "__main__":
  _FL = define_flags()

  def _main(argv):
    try:
      main(argv, _FL)
    except UsageError as e:  # a bad flag or --set: the reason, without a traceback
      print(f"error: {e}", file=sys.stderr)
      sys.exit(1)

  cli.app_run(_main)
