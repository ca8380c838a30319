"""Evaluation during and after training: rollouts on the validation configurations (every evaluation) and
the held-out ones (the final evaluation only), and the split losses.

`Evaluator` evaluates a stacked TrainState in one jitted call per rollout set (vmapped over seeds and
configurations); `evaluate_workdir` evaluates a finished work directory's checkpoint the same way.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import jax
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


class Evaluator:
  """Rollouts on the validation and held-out configurations (one jitted call per set, vmapped over seeds
  and configurations) and the split losses (eval mode), for a stacked TrainState.

  Each set's results sit under its name, `{"validation": {success, performance, per_config}, "heldout":
  {...}}`, in the head's own results, in each of `twins` and in `raw`. Where the held-out configurations
  were rolled out, their results are also the top-level `success`, `performance` and `per_config` (of the
  head, of each twin, of raw): those keys mean the held-out configurations in every record
  (experiments.table1 and the training printout read them); an evaluation of the validation set only has
  none. `eval_parts_s` gives the seconds of each part of `eval_s` (each split's loss, each set's rollouts per
  readout), the first call's with its compiles."""

  def __init__(self, env, model: Model, config: TrainConfig, eval_params, splits: dict[str, dict],
               points_per_wall: int | None = None, val_params=None, observe_kwargs: dict | None = None):
    self.config, self.eval_params, self.splits = config, eval_params, splits
    self.configs = {name: p for name, p in (("validation", val_params), ("heldout", eval_params))
                    if p is not None}

    def rollouts(m: Model):
      policy_fn = eval_lib.make_policy_fn(env, m, config.data.num_points, points_per_wall, observe_kwargs)
      return jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(
          env, policy_fn, v, p, k, config.data.num_steps, stacked_seeds=True))

    self._rollouts = rollouts(model)
    # config.eval_twins: the same networks read out by each head that trains like this one (same loss).
    twins = heads_lib.readout_twins(config.head, **dict(config.head_options)) if config.eval_twins else {}
    self._twin_rollouts = {n: rollouts(dataclasses.replace(model, head=h)) for n, h in twins.items()}
    # batches of rollouts per evaluation (the head's + its twins', + the raw parameters' with ema_decay)
    raw = int(config.ema_decay > 0)
    self._per_set = 1 + len(self._twin_rollouts) + raw  # batches of rollouts per configuration set
    self.rollout_sets = self._per_set * len(self.configs) or 1  # ... in an evaluation of every set
    self._split_loss = jitted_split_loss(model, config.eval_batch_size)
    self.keys = {name: evaluation_key(config, name) for name in CONFIG_SETS}
    self.key = self.keys["heldout"]
    self.compiled = False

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
    parts: dict[str, float] = {}  # seconds of each part, each ending in a device_get (compiles included)

    def timed(part: str, fn: Callable[[], Any]) -> Any:
      t = time.perf_counter()
      out = fn()
      parts[part] = time.perf_counter() - t
      return out

    def evaluate(params, twins: bool, prefix: str = "") -> dict:
      variables = {"params": params, **state.model_state}
      res: dict[str, Any] = {}
      for name, data in self.splits.items():
        losses = timed(f"{prefix}{name}_loss", lambda: jax.device_get(self._split_loss(variables, data)))
        res[f"{name}_loss"] = np.asarray(losses["loss"]).tolist()
      def rollout_results(fn, name, part) -> dict:  # success, performance per seed; per_config (seeds, configs)
        final = timed(part, lambda: jax.device_get(fn(variables, self.configs[name], self.keys[name])[0]))
        summ = eval_lib.summarize_rollouts(final)
        return {"success": summ["success"].tolist(), "performance": summ["performance"].tolist(),
                "per_config": eval_lib.per_config_metrics(final)}

      for name in sets:
        res[name] = rollout_results(self._rollouts, name, f"{prefix}{name}")
        if twins and self._twin_rollouts:  # same key: the same noise as the head's own rollouts
          for twin, fn in self._twin_rollouts.items():
            res.setdefault("twins", {}).setdefault(twin, {})[name] = rollout_results(fn, name, f"{twin}/{name}")
      if "heldout" in sets:  # the top-level keys: the held-out configurations'
        res.update(res["heldout"])
        for t in res.get("twins", {}).values():
          t.update(t["heldout"])
      return res

    ema = getattr(state, "ema_params", None)  # any object with params and model_state will do
    out = evaluate(state.params if ema is None else ema, twins=True)
    if ema is not None:
      out["raw"] = evaluate(state.params, twins=False, prefix="raw/")
    out["eval_s"] = time.perf_counter() - t0
    out["eval_parts_s"] = parts  # "train_loss", "validation", "sfp_dense/heldout", "raw/test_loss", ...
    out["rollout_sets"] = self._per_set * len(sets) or 1  # batches of rollouts timed in eval_s (head's, twins', raw)
    out["first_eval_includes_compile"] = not self.compiled
    self.compiled = True
    return out


@functools.lru_cache(maxsize=16)
def jitted_split_loss(model: Model, chunk: int):
  return jax.jit(jax.vmap(eval_lib.make_split_loss(model, chunk), in_axes=(0, None)))


def eval_line(epoch: int, ev: dict) -> str:
  f = lambda xs: " ".join(f"{x:.4g}" for x in xs)
  label = {"validation": "validation", "heldout": "held-out"}

  def sets(block: dict) -> list[tuple[str, dict]]:  # (label, results) per configuration set rolled out
    out = [(label[n], block[n]) for n in CONFIG_SETS if n in block]
    return out or ([("held-out", block)] if "success" in block else [])  # a record with no set keys

  roll = "".join(f"{n}: success {f(r['success'])} | performance {f(r['performance'])} | "
                 for n, r in sets(ev)) or "no rollouts (num_eval=0) | "
  twins = "".join(f" | {n} (same networks): " + "; ".join(
      f"success {f(r['success'])}, performance {f(r['performance'])} ({s})" for s, r in sets(t))
                  for n, t in ev.get("twins", {}).items())
  if "raw" in ev:  # ema_decay: the line's figures are the moving average's; the trained parameters' too
    r = ev["raw"]
    twins += (" | raw (no EMA): " + "".join(f"success {f(x['success'])} ({s}), " for s, x in sets(r))
              + f"test loss {f(r['test_loss'])}")
  return (f"eval epoch {epoch}: {roll}train loss {f(ev['train_loss'])} | test loss {f(ev['test_loss'])} | "
          f"{ev['eval_s']:.1f}s{twins}")


def evaluate_workdir(workdir: str | os.PathLike, epoch: int | None = None,
                     log: Callable[[str], None] = print, rejection_rules: bool = False,
                     split: str | None = None) -> dict:
  """Evaluates checkpoint `epoch` (default: latest) of `workdir` exactly as training's evaluation does
  (same dataset, configurations and evaluation keys); writes `WORKDIR/eval_<epoch>.json`, or
  `eval_<epoch>_<split>.json` with `split`.
  `split`: "validation" or "heldout" rolls out that set only; None both, as the final evaluation of a run
  (the held-out configurations are for reports, never for choosing anything). The validation set needs a
  dataset that holds one (DatasetError otherwise); the held-out set alone works on any.
  `rejection_rules`: the env also records which rule refused a move (pour_water `Config.rejection_rules`),
  so `per_config` gains rejected_ground / rejected_domain / rejected_target (of the last move, as
  `rejected`); the simulation itself is the same."""
  if split is not None and split not in CONFIG_SETS:
    raise ValueError(f"unknown split {split!r}; valid: {', '.join(CONFIG_SETS)}")
  config, model, state, epoch = ckpt_lib.load_state(workdir, epoch)
  ds = demos.get_dataset(config, log)
  _inputs.check_dataset(ds, config)
  env = envs.make(config.data.env_name, config.data.env, **({"rejection_rules": True} if rejection_rules else {}))
  sets = CONFIG_SETS if split is None else (split,)
  rollouts = bool(config.data.num_eval)
  eval_params = (_inputs.check_eval_params(ds.eval_params, config.data.num_eval)
                 if rollouts and "heldout" in sets else None)
  val_params = ds.val_params if rollouts and "validation" in sets else None
  splits = {name: _inputs.device_split(model, getattr(ds, name)) for name in ("train", "test")}
  result = Evaluator(env, model, config, eval_params, splits, ds.meta.get("points_per_wall"),
                     val_params=val_params, observe_kwargs=observation.observe_kwargs_from_meta(ds.meta))(state)
  out = {"head": config.head, "epoch": epoch, "seeds": list(config.seeds), **result,
         "hardware": hardware.describe(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
  name = f"eval_{epoch}.json" if split is None else f"eval_{epoch}_{split}.json"
  atomic.write_text(Path(workdir) / name, json.dumps(out, indent=2, default=jsonable) + "\n")
  log(eval_line(epoch, result))
  return out
