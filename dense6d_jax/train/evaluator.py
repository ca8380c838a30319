"""Evaluation during and after training: rollouts on the validation configurations (every evaluation) and
the held-out ones (the final evaluation only), and the split losses.

`Evaluator` evaluates a stacked TrainState in one jitted call per configuration set and readout (vmapped over
seeds and configurations, one compiled program for all of them), printing its progress;
`evaluate_workdir` evaluates a finished work directory's checkpoint the same way; `Evaluator.recorded_rollout`
runs a set's rollouts again with every step's env state recorded (pictures of the evaluated episodes).
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import atomic
from dense6d_jax import envs
from dense6d_jax import hardware
from dense6d_jax import heads as heads_lib
from dense6d_jax.data import observation
from dense6d_jax.train import _inputs
from dense6d_jax.train import checkpoint as ckpt_lib
from dense6d_jax.train import demos
from dense6d_jax.train import evaluate as eval_lib
from dense6d_jax.train import step as step_lib
from dense6d_jax.train._model import Model
from dense6d_jax.train.config import TrainConfig
from dense6d_jax.train.metrics_log import jsonable


# The configuration sets an evaluation rolls out (dense6d_jax.data.dataset.CONFIG_SPLITS): the validation
# configurations at every evaluation during training, the held-out ones at the final evaluation only.
CONFIG_SETS = ("validation", "heldout")
PERIODIC_SETS = ("validation",)
SET_LABELS = {"validation": "validation", "heldout": "held-out (report)"}  # how printouts name the sets
VALIDATION_STREAM = 0x7A11  # fold_in data of the validation rollouts' key


def evaluation_key(config: TrainConfig, configs: str = "heldout") -> jax.Array:
  """The evaluation's key on the `configs` set ("heldout" or "validation"): fixed per run, so every
  evaluation of a run (and experiments.evaluate, trace_episode, bench_eval) sees the same noise;
  `evaluate.episode_keys` splits it per episode. The validation key is folded from the held-out one, which
  is the same whether or not a validation set is evaluated (records without validation results included)."""
  key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 0xE7A1)
  if configs not in CONFIG_SETS:
    raise ValueError(f"unknown configuration set {configs!r}; valid: {', '.join(CONFIG_SETS)}")
  return jax.random.fold_in(key, VALIDATION_STREAM) if configs == "validation" else key


def readout_variants(head, selects: Sequence[str]) -> dict:
  """{"<head>[select=<s>]": head with test-time rule s} for each s of `selects`: the same networks read out
  by another rule (`heads.dense.DenseHead.select`; e.g. "tool_mean", the mean of the actions the valid tool
  points imply). Labelled variants of ours for diagnosis, beside the head and its twins in an evaluation.
  Raises ValueError for a head without a `select` rule or an unknown rule."""
  if not selects:
    return {}
  if not isinstance(head, heads_lib.DenseHead):
    raise ValueError(f"readouts {list(selects)}: only the dense heads with a test-time rule (DenseHead: "
                     f"sfp_single, rp_dense, sfp_dense) take one; the run's head is {head.name!r}")
  out = {}
  for s in selects:
    if s == head.select:
      raise ValueError(f"readout {s!r} is the head {head.name!r}'s own rule; it is read out already")
    name = f"{head.name}[select={s}]"
    out[name] = dataclasses.replace(head, name=name, select=s)  # DenseHead validates s
  return out


class Evaluator:
  """Rollouts on the validation and held-out configurations (one jitted call per set and readout, vmapped
  over seeds and configurations) and the split losses (eval mode), for a stacked TrainState.

  Each set's results sit under its name, `{"validation": {success, performance, per_config}, "heldout":
  {...}}`, in the head's own results, in each of `twins` and in `raw`. Where the held-out configurations
  were rolled out, their results are also the top-level `success`, `performance` and `per_config` (of the
  head, of each twin, of raw): those keys mean the held-out configurations in every record
  (experiments.table1 and the training printout read them); an evaluation of the validation set only has
  none.

  One rollout program serves every call: the readout (the head or one of its `eval_twins`, which read out
  the same networks) is an argument of it, so the sets (same number of configurations), the readouts, the
  raw parameters and every later evaluation reuse one compile (the split losses: one a split size). Each
  program is compiled ahead of its first call. `eval_parts_s` gives the seconds of each part
  of `eval_s` (each split's loss, each set's rollouts per readout, "raw/..." the trained parameters' under
  `ema_decay`), compiles included; `eval_compile_s` the compile seconds within them (a part that compiled
  nothing is absent). `log` (None = silent) gets a progress line as each part starts, compiles and ends:
  the set and readout, episodes done, the part's seconds, elapsed and ETA."""

  def __init__(self, env, model: Model, config: TrainConfig, eval_params, splits: dict[str, dict],
               points_per_wall: int | None = None, val_params=None, observe_kwargs: dict | None = None,
               log: Callable[[str], None] | None = None, readouts: Sequence[str] = ()):
    self.config, self.eval_params, self.splits, self.log = config, eval_params, splits, log
    self.configs = {name: p for name, p in (("validation", val_params), ("heldout", eval_params))
                    if p is not None}
    # config.eval_twins: the same networks read out by each head that trains like this one (same loss).
    twins = heads_lib.readout_twins(config.head, **dict(config.head_options)) if config.eval_twins else {}
    twins.update(readout_variants(model.head, readouts))
    self.readouts = (config.head, *twins)  # readout r of the rollout program: the head, then its twins
    policy_fn = eval_lib.make_readout_policy_fn(env, model, (model.head, *twins.values()), config.data.num_points,
                                                points_per_wall, observe_kwargs)
    steps = config.data.num_steps
    # final env metrics (S, C) of readout r; the per-step performance is not kept
    self._rollouts = jax.jit(lambda v, p, k, r: eval_lib.evaluate_rollouts(
        env, lambda v_, state, k_: policy_fn(v_, state, k_, r), v, p, k, steps, stacked_seeds=True)[0])
    # the same rollouts returning record(env state) of every step too (recorded_rollout), one per record
    self._recording = lambda record: jax.jit(lambda v, p, k, r: eval_lib.evaluate_rollouts(
        env, lambda v_, state, k_: policy_fn(v_, state, k_, r), v, p, k, steps, stacked_seeds=True,
        record=record)[::2])
    self._recordings: dict = {}  # record -> its jitted rollouts
    raw = int(config.ema_decay > 0)  # the raw parameters are read out by the head only
    # batches of rollouts (one readout, one set) per evaluation: the head's + its twins', + raw's
    self._per_set = len(self.readouts) + raw
    self.rollout_sets = self._per_set * len(self.configs) or 1  # ... in an evaluation of every set
    self._split_loss = jitted_split_loss(model, config.eval_batch_size)  # one program per split size
    self.keys = {name: evaluation_key(config, name) for name in CONFIG_SETS}
    self.key = self.keys["heldout"]
    self._executables: dict = {}  # (function, argument types) -> its compiled program
    self.compiled = False

  def _executable(self, fn, args) -> tuple[Any, float]:
    """`fn` compiled for `args` (once per argument shapes, dtypes and placements) and the seconds this
    call spent compiling it (0 when it was compiled before)."""
    leaves, tree = jax.tree.flatten(args)
    sig = (fn, tree, tuple(_arg_type(x) for x in leaves))
    if sig not in self._executables:
      t = time.perf_counter()
      self._executables[sig] = fn.lower(*args).compile()
      return self._executables[sig], time.perf_counter() - t
    return self._executables[sig], 0.0

  def compile_ahead(self, variables: dict, sets=None) -> float:
    """Compiles every program `__call__(state, sets)` runs, for `variables` of its state's types (as
    `{"params": ..., **model_state}`; `abstract(...)` of them will do, so the state may be donated
    meanwhile): the split losses and the rollouts of each set. Returns the seconds it took. A later call
    finds them compiled and only runs them (TrainConfig.eval_compile_ahead: the trainer calls this from a
    background thread while it trains, and joins it before it evaluates)."""
    t = time.perf_counter()
    names = [n for n in CONFIG_SETS if n in self.configs and (sets is None or n in sets)]
    for data in self.splits.values():
      self._executable(self._split_loss, (variables, data))
    for name in names:
      self._executable(self._rollouts, self.rollout_args(variables, name, 0))
    self.compiled = True
    return time.perf_counter() - t

  def rollout_args(self, variables: dict, name: str, readout: int) -> tuple:
    """The arguments of the rollout program for set `name` read out by `self.readouts[readout]`."""
    return variables, self.configs[name], self.keys[name], np.int32(readout)

  def rollout(self, variables: dict, name: str, readout: int = 0) -> dict:
    """The final env metrics `(S, C)` of set `name` read out by `self.readouts[readout]`, on the host: the
    program and arguments `__call__` runs (`variables` seed-stacked, as `{"params": ..., **model_state}`)."""
    args = self.rollout_args(variables, name, readout)
    return jax.device_get(self._executable(self._rollouts, args)[0](*args))

  def recorded_rollout(self, variables: dict, name: str, readout: int, record: Callable[[Any], Any]) -> tuple:
    """`rollout`'s episodes with `record(env_state)` of the reset state and of every step: `(final metrics
    (S, C), frames)` on the host, each leaf of frames with leading dims (S, C, num_steps + 1). The arguments
    are the rollout program's (`rollout_args`: every seed, every configuration of the set, its key, the
    readout traced); the program is that program with the frames as further outputs of its scan, compiled
    apart. Whether its final metrics equal the evaluation's bit for bit is XLA's to decide (fusion may
    differ); compare them (`per_config_metrics`) with the evaluation's record before trusting the frames."""
    if record not in self._recordings:
      self._recordings[record] = self._recording(record)
    args = self.rollout_args(variables, name, readout)
    return jax.device_get(self._executable(self._recordings[record], args)[0](*args))

  def __call__(self, state: step_lib.TrainState, sets=None) -> dict:
    """The evaluation of `state`'s moving average of the parameters when it keeps one (`ema_params`), else of
    its `params`; with an average, the trained parameters' rollouts and split losses too, under "raw" (same
    keys). `sets`: the configuration sets to roll out, of CONFIG_SETS (default: every one this evaluator
    holds); a set it holds no configurations for is skipped."""
    t0 = time.perf_counter()
    if sets is not None and not set(sets) <= set(CONFIG_SETS):
      raise ValueError(f"unknown configuration sets {sorted(set(sets) - set(CONFIG_SETS))}; valid: "
                       f"{', '.join(CONFIG_SETS)}")
    sets = [n for n in CONFIG_SETS if n in self.configs and (sets is None or n in sets)]
    num_seeds = int(jax.tree.leaves(state.params)[0].shape[0])
    num_configs = {n: int(jax.tree.leaves(self.configs[n])[0].shape[0]) for n in sets}
    progress = EvalProgress(self.log, num_seeds * sum(num_configs.values()) * self._per_set, t0)
    parts: dict[str, float] = {}  # seconds of each part, each ending in a device_get (compiles included)
    compiles: dict[str, float] = {}  # ... of which compiling
    readouts = list(self.readouts) + (["raw " + self.readouts[0]] if self._per_set > len(self.readouts) else [])
    progress.emit(f"evaluating: split losses ({', '.join(self.splits) or 'none'}); "
                  + (f"{progress.episodes} episodes: {' + '.join(SET_LABELS[n] for n in sets)} read out by "
                     f"{', '.join(readouts)}" if sets else "no rollouts"))

    def timed(part: str, what: str, fn, args, episodes: int = 0):
      """`fn(*args)` on the host, compiled first where it is new, as the part `part` (`what`, for people)."""
      t = time.perf_counter()
      progress.start(what, episodes)
      compiled, compile_s = self._executable(fn, args)
      if compile_s:
        compiles[part] = compile_s
        progress.compiled(what, compile_s)
      out = jax.device_get(compiled(*args))
      parts[part] = time.perf_counter() - t
      progress.finish(what, parts[part], compile_s, episodes)
      return out

    def evaluate(params, raw: bool) -> dict:
      prefix = "raw/" if raw else ""
      variables = {"params": params, **state.model_state}
      res: dict[str, Any] = {}
      for name, data in self.splits.items():
        m = int(jax.tree.leaves(data)[0].shape[0])
        losses = timed(f"{prefix}{name}_loss", f"{prefix}{name} loss ({m} samples)", self._split_loss,
                       (variables, data))
        res[f"{name}_loss"] = np.asarray(losses["loss"]).tolist()
      for name in sets:
        for r, readout in enumerate(self.readouts[:1] if raw else self.readouts):
          part = f"{prefix}{name}" if r == 0 else f"{readout}/{name}"
          what = (f"{prefix}{SET_LABELS[name]}, {readout}: {num_seeds} seed(s) x {num_configs[name]} "
                  f"configurations, {self.config.data.num_steps} steps")
          final = timed(part, what, self._rollouts, self.rollout_args(variables, name, r),
                        num_seeds * num_configs[name])
          summ = eval_lib.summarize_rollouts(final)
          block = {"success": summ["success"].tolist(), "performance": summ["performance"].tolist(),
                   "per_config": eval_lib.per_config_metrics(final)}  # per seed; per (seed, config)
          if r == 0:
            res[name] = block
          else:  # a twin: the same networks and keys, its own readout
            res.setdefault("twins", {}).setdefault(readout, {})[name] = block
      if "heldout" in sets:  # the top-level keys: the held-out configurations'
        res.update(res["heldout"])
        for t in res.get("twins", {}).values():
          t.update(t["heldout"])
      return res

    ema = getattr(state, "ema_params", None)  # any object with params and model_state will do
    out = evaluate(evaluated_variables(state)["params"], raw=False)
    if ema is not None:
      out["raw"] = evaluate(state.params, raw=True)
    out["eval_s"] = time.perf_counter() - t0
    out["eval_parts_s"] = parts  # "train_loss", "validation", "sfp_dense/heldout", "raw/test_loss", ...
    out["eval_compile_s"] = compiles
    out["rollout_sets"] = self._per_set * len(sets) or 1  # batches of rollouts timed in eval_s (head's, twins', raw)
    out["first_eval_includes_compile"] = not self.compiled
    self.compiled = True
    progress.summary(out["eval_s"])
    return out


def _arg_type(x) -> tuple:
  """What a compiled program is specialised to in an argument: shape, dtype and placement (a jax.Array's or a
  ShapeDtypeStruct's sharding; None for host values)."""
  if isinstance(x, (jax.Array, jax.ShapeDtypeStruct)):
    return tuple(x.shape), np.dtype(x.dtype), x.sharding
  return np.shape(x), np.result_type(x), None


def abstract(tree):
  """`tree` with each jax.Array replaced by a ShapeDtypeStruct of its shape, dtype and sharding: the types a
  program is compiled for, without the buffers (which a donating step may free meanwhile)."""
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
                      if isinstance(x, jax.Array) else x, tree)


def evaluated_variables(state) -> dict:
  """The variables an evaluation of `state` (a seed-stacked TrainState, or any object with params,
  model_state and optionally ema_params) rolls out first: `{"params": its moving average if it keeps one,
  else its params, **model_state}` (the raw parameters' rollouts, under "raw", use `state.params`)."""
  ema = getattr(state, "ema_params", None)
  return {"params": state.params if ema is None else ema, **state.model_state}


class EvalProgress:
  """The progress lines of one evaluation, as `data.collect`'s: each part (a split's loss, a set's
  rollouts) when it starts, when its compile ends and when it ends, with the episodes done of the
  evaluation's, the part's seconds, the elapsed seconds and an ETA of the rollouts left (their episodes at
  the run seconds per episode so far, compiles apart). `log` None: silent."""

  def __init__(self, log: Callable[[str], None] | None, episodes: int, t0: float | None = None,
               clock: Callable[[], float] = time.perf_counter):
    self.log, self.episodes, self.done, self.clock = log, episodes, 0, clock
    self.run_s = {"rollouts": 0.0, "split losses": 0.0}  # seconds so far, compiles apart
    self.compile_s = 0.0
    self.t0 = clock() if t0 is None else t0

  def emit(self, text: str) -> None:
    if self.log is not None:
      self.log(f"[eval] {text} | elapsed {self.clock() - self.t0:.1f}s")

  def eta(self) -> str:
    """The rollouts left at the run seconds per episode so far: "?" before any has run."""
    if self.done >= self.episodes:
      return "0s"
    per_episode = self.run_s["rollouts"] / self.done if self.done else 0.0
    return f"{(self.episodes - self.done) * per_episode:.0f}s" if per_episode else "?"

  def start(self, what: str, episodes: int = 0) -> None:
    self.emit(f"{what}: rolling out {episodes} episodes ..." if episodes else f"{what} ...")

  def compiled(self, what: str, seconds: float) -> None:
    self.emit(f"{what}: compiled in {seconds:.1f}s")

  def finish(self, what: str, seconds: float, compile_s: float = 0.0, episodes: int = 0) -> None:
    """A part of `seconds` ended, `compile_s` of them compiling; `episodes` rolled out (0: a split loss)."""
    self.compile_s += compile_s
    self.run_s["rollouts" if episodes else "split losses"] += seconds - compile_s
    took = f"{seconds:.1f}s" + (f" (compile {compile_s:.1f}s)" if compile_s else "")
    if not episodes:
      self.emit(f"{what}: done in {took}")
      return
    self.done += episodes
    self.emit(f"{what}: {self.done}/{self.episodes} episodes | part {took} | ETA {self.eta()}")

  def summary(self, seconds: float) -> None:
    self.emit(f"evaluation done in {seconds:.1f}s: compiles {self.compile_s:.1f}s, split losses "
               f"{self.run_s['split losses']:.1f}s, rollouts {self.run_s['rollouts']:.1f}s")


@functools.lru_cache(maxsize=16)
def jitted_split_loss(model: Model, chunk: int):
  return jax.jit(jax.vmap(eval_lib.make_split_loss(model, chunk), in_axes=(0, None)))


def eval_line(epoch: int, ev: dict) -> str:
  """One evaluation record as a line: validation first, then the held-out configurations labelled a report
  (SET_LABELS), the split losses, the seconds, each twin's and raw's rollouts."""
  f = lambda xs: " ".join(f"{x:.4g}" for x in xs)
  short = {"validation": "validation", "heldout": "held-out"}

  def sets(block: dict, label=short) -> list[tuple[str, dict]]:  # (label, results) per set rolled out
    out = [(label[n], block[n]) for n in CONFIG_SETS if n in block]
    return out or ([(label["heldout"], block)] if "success" in block else [])  # a record with no set keys

  roll = "".join(f"{n}: success {f(r['success'])} | performance {f(r['performance'])} | "
                 for n, r in sets(ev, SET_LABELS)) or "no rollouts (num_eval=0) | "
  twins = "".join(f" | {n} (same networks): " + "; ".join(
      f"success {f(r['success'])}, performance {f(r['performance'])} ({s})" for s, r in sets(t))
                  for n, t in ev.get("twins", {}).items())
  if "raw" in ev:  # ema_decay: the line's figures are the moving average's; the trained parameters' too
    r = ev["raw"]
    twins += (" | raw (no EMA): " + "".join(f"success {f(x['success'])} ({s}), " for s, x in sets(r))
              + f"test loss {f(r['test_loss'])}")
  return (f"eval epoch {epoch}: {roll}train loss {f(ev['train_loss'])} | test loss {f(ev['test_loss'])} | "
          f"{ev['eval_s']:.1f}s{twins}")


def success_lines(record: dict) -> list[str]:
  """A finished evaluation's success lines, for people: validation first, then the held-out configurations
  labelled a report (SET_LABELS), each with its twins' readouts of the same networks. A record with no set
  keys holds the held-out configurations' at its top level."""
  readouts = [(record.get("head", "the head"), record),
              *((f"{n} (same networks)", t) for n, t in record.get("twins", {}).items())]
  lines = []
  for name in CONFIG_SETS:
    for i, (readout, block) in enumerate(readouts):
      res = block.get(name, block if name == "heldout" and not set(CONFIG_SETS) & set(block) else None)
      if not res or "success" not in res:
        continue
      configs = len(res["per_config"]["success"][0]) if "per_config" in res else 0
      lead = f"  {readout}: " if i else f"{SET_LABELS[name]}: "
      what = readout + (f", {configs} configurations" if configs else "")
      lines.append(f"{lead}success rate {res['success']} | performance {res['performance']}"
                   + ("" if i else f" ({what})"))
  return lines


def workdir_evaluator(workdir: str | os.PathLike, epoch: int | None = None,
                      log: Callable[[str], None] | None = print, rejection_rules: bool = False,
                      split: str | None = None, split_losses: bool = True, readouts: Sequence[str] = ()) -> dict:
  """The Evaluator of checkpoint `epoch` (default: latest) of `workdir` as training's evaluation builds it
  (same dataset, env, configurations, readouts and evaluation keys): a dict of `config`, `model`, `state`
  (seed-stacked), `epoch`, `dataset`, `env` and `evaluator`. `split`, `rejection_rules`: as `evaluate_workdir`;
  `split_losses` False leaves the train / test splits out (rollouts only, no PointNet++ precompute);
  `readouts`: further test-time rules for the same networks (`readout_variants`), evaluated as twins are."""
  if split is not None and split not in CONFIG_SETS:
    raise ValueError(f"unknown split {split!r}; valid: {', '.join(CONFIG_SETS)}")
  config, model, state, epoch = ckpt_lib.load_state(workdir, epoch)
  ds = demos.get_dataset(config, log or (lambda _: None))
  _inputs.check_dataset(ds, config)
  env = envs.make(config.data.env_name, config.data.env, **({"rejection_rules": True} if rejection_rules else {}))
  sets = CONFIG_SETS if split is None else (split,)
  rollouts = bool(config.data.num_eval)
  eval_params = (_inputs.check_eval_params(ds.eval_params, config.data.num_eval)
                 if rollouts and "heldout" in sets else None)
  val_params = ds.val_params if rollouts and "validation" in sets else None
  splits = ({name: _inputs.device_split(model, getattr(ds, name)) for name in ("train", "test")}
            if split_losses else {})
  ev = Evaluator(env, model, config, eval_params, splits, ds.meta.get("points_per_wall"), val_params=val_params,
                 observe_kwargs=observation.observe_kwargs_from_meta(ds.meta), log=log, readouts=readouts)
  return {"config": config, "model": model, "state": state, "epoch": epoch, "dataset": ds, "env": env,
          "evaluator": ev}


def evaluate_workdir(workdir: str | os.PathLike, epoch: int | None = None,
                     log: Callable[[str], None] = print, rejection_rules: bool = False,
                     split: str | None = None, readouts: Sequence[str] = ()) -> dict:
  """Evaluates checkpoint `epoch` (default: latest) of `workdir` exactly as training's evaluation does
  (same dataset, configurations and evaluation keys: `workdir_evaluator`); writes `WORKDIR/eval_<epoch>.json`,
  or `eval_<epoch>_<split>.json` with `split`.
  `split`: "validation" or "heldout" rolls out that set only; None both, as the final evaluation of a run
  (the held-out configurations are for reports, never for choosing anything). The validation set needs a
  dataset that holds one (DatasetError otherwise); the held-out set alone works on any.
  `rejection_rules`: the env also records which rule refused a move (pour_water `Config.rejection_rules`),
  so `per_config` gains rejected_ground / rejected_domain / rejected_target (of the last move, as
  `rejected`); the simulation itself is the same. `readouts` (`readout_variants`): further test-time rules
  read out beside the head and its twins, under "twins"; the file's name then gains `_select-<s>` per
  rule, so the run's own evaluation files stay as training wrote them."""
  built = workdir_evaluator(workdir, epoch, log, rejection_rules, split, readouts=readouts)
  config, epoch = built["config"], built["epoch"]
  result = built["evaluator"](built["state"])
  out = {"head": config.head, "epoch": epoch, "seeds": list(config.seeds), **result,
         "hardware": hardware.describe(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
  name = f"eval_{epoch}" + ("" if split is None else f"_{split}") + "".join(f"_select-{r}" for r in readouts)
  name += ".json"
  atomic.write_text(Path(workdir) / name, json.dumps(out, indent=2, default=jsonable) + "\n")
  log(eval_line(epoch, result))
  return out
