"""`train_and_evaluate(config, workdir)`: the whole job, in big_vision-style sections.

mesh -> input (load or collect the demos, precompute PointNet++ indices, place on device) -> model and
optimiser -> checkpoint (auto-resume) -> compile (timed apart) -> loop over epochs (progress line,
metrics.jsonl, checkpoint every `ckpt_every`, evaluation every `eval_every`, stop early on the
`max_train_seconds` budget) -> final evaluation (summary.json).
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from dense6d_jax import heads as heads_lib
from dense6d_jax.train import _inputs
from dense6d_jax.train import checkpoint as ckpt_lib
from dense6d_jax.train import evaluate as eval_lib
from dense6d_jax.train import step as step_lib
from dense6d_jax.train._model import Model, build_model
from dense6d_jax.train.config import TrainConfig

METRICS_FILE = "metrics.jsonl"
SUMMARY_FILE = "summary.json"
DATASET_FILE = "dataset.json"  # the fingerprint of the demos the work directory was trained on
# A checkpoint save's expected cost before one has been timed in this process (paper scale: < 1 s).
DEFAULT_SAVE_S = 5.0


class TrainingDiverged(RuntimeError):
  """A loss or gradient went non-finite; the last good checkpoint is kept."""


# ------------------------------------------------------------------------------------------ small helpers

class MetricsLog:
  """Metrics as JSON lines in `WORKDIR/metrics.jsonl`, one object per train epoch or evaluation."""

  def __init__(self, workdir: Path):
    self.path = Path(workdir) / METRICS_FILE

  def truncate_after(self, epoch: int) -> None:
    """Drops records of epochs after `epoch` (written by a run killed before its next checkpoint)."""
    if not self.path.is_file():
      return
    keep = [line for line in self.path.read_text().splitlines()
            if line.strip() and json.loads(line).get("epoch", 0) <= epoch]
    ckpt_lib.write_text_atomic(self.path, "".join(line + "\n" for line in keep))

  def append(self, record: dict) -> None:
    with open(self.path, "a") as f:
      f.write(json.dumps(record, default=_jsonable) + "\n")
      f.flush()

  def read(self) -> list[dict]:
    if not self.path.is_file():
      return []
    return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]


def _jsonable(x):
  if isinstance(x, (np.ndarray, np.generic, jax.Array)):
    return np.asarray(x).tolist()
  return str(x)


def hardware() -> dict:
  """What ran this: devices, jax version, host CPU."""
  cpu = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          cpu = line.split(":", 1)[1].strip()
          break
  except OSError:
    pass
  devs = jax.devices()
  return {"backend": jax.default_backend(), "devices": [d.device_kind for d in devs],
          "num_devices": len(devs), "cpu": cpu, "cpu_count": os.cpu_count(), "jax": jax.__version__}


def _fmt_time(s: float) -> str:
  return str(datetime.timedelta(seconds=int(round(s))))


# -------------------------------------------------------------------------------------------------- input

def get_dataset(config: TrainConfig, log: Callable[[str], None] = print):
  """Loads the dataset at `config.dataset_path()`, collecting it first if absent and `config.collect`."""
  from dense6d_jax.data import dataset as dataset_lib
  path = Path(config.dataset_path())
  if not path.exists():
    if not config.collect:
      raise _inputs.DataError(f"dataset {path} does not exist (and collect=False)")
    log(f"dataset {path} is absent: collecting {config.num_demos} demos ...")
    t0 = time.perf_counter()
    collect_dataset(config, path, log)
    log(f"collected the dataset in {time.perf_counter() - t0:.1f}s")
  return dataset_lib.load(path)


def _dataset_items(ds):
  """(name, array) for every stored array of both splits and the evaluation configurations, sorted."""
  from dense6d_jax.data import dataset as dataset_lib
  derived = {"classes", "mask"}  # expanded from class_id by dataset.load
  for split in dataset_lib.SPLITS:
    arrays = getattr(ds, split)
    for k in sorted(set(arrays) - derived):
      yield f"{split}/{k}", np.ascontiguousarray(np.asarray(arrays[k]))
  for k in sorted(ds.eval_params_arrays):
    yield f"eval/{k}", np.ascontiguousarray(np.asarray(ds.eval_params_arrays[k]))


def _hash_array(h, name: str, a: np.ndarray) -> None:
  h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
  h.update(memoryview(a).cast("B") if a.size else b"")


def _dataset_hashes(ds) -> tuple[str, dict[str, str]]:
  """(fingerprint, per-array hashes) in one pass over the arrays (the paper dataset is ~274 MB)."""
  h = hashlib.sha256()
  per = {}
  for name, a in _dataset_items(ds):
    one = hashlib.sha256()
    for g in (h, one):
      _hash_array(g, name, a)
    per[name] = one.hexdigest()[:16]
  meta = {k: ds.meta.get(k) for k in ("num_points", "num_steps", "env_name", "env_config", "seeds")}
  h.update(json.dumps(meta, sort_keys=True, default=str).encode())
  return h.hexdigest(), per


def dataset_fingerprint(ds) -> str:
  """sha256 of a loaded dataset's content: every stored array of both splits (name, dtype, shape, bytes),
  the evaluation configurations and the data-shaping meta fields (not the creation date or the package
  version), so a re-collection of the same demos gives the same fingerprint."""
  return _dataset_hashes(ds)[0]


def dataset_array_hashes(ds) -> dict[str, str]:
  """{"train/points": sha256 hex (first 16 digits), ...}: one hash per stored array, so a fingerprint
  mismatch can name the arrays that differ (e.g. the water positions but not the actions)."""
  return _dataset_hashes(ds)[1]


def dataset_differences(a, b) -> dict[str, float | str]:
  """Per stored array, the largest absolute difference between two datasets (float64; 0.0 = equal), or a
  string saying why they cannot be compared (missing, other shape)."""
  other = dict(_dataset_items(b))
  out: dict[str, float | str] = {}
  for name, x in _dataset_items(a):
    y = other.pop(name, None)
    if y is None:
      out[name] = "missing in the second"
    elif x.shape != y.shape:
      out[name] = f"shape {x.shape} != {y.shape}"
    elif x.size == 0:
      out[name] = 0.0
    elif x.dtype == bool:
      out[name] = float(np.sum(x != y))
    else:
      out[name] = float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64))))
  out.update({name: "missing in the first" for name in other})
  return out


def dataset_record(ds) -> dict:
  """What `WORKDIR/dataset.json` holds about a dataset: its fingerprint, per-array hashes and sizes."""
  fingerprint, arrays = _dataset_hashes(ds)
  return {"sha256": fingerprint, "path": str(ds.path),
          "train_samples": int(len(ds.train["action"])), "test_samples": int(len(ds.test["action"])),
          "train_episodes": int(len(ds.train["episode_seed"])) if "episode_seed" in ds.train else None,
          "created": ds.meta.get("created"), "package_version": ds.meta.get("package_version"),
          "arrays": arrays}


def compare_dataset_record(stored: dict, record: dict) -> tuple[bool, list[str]]:
  """(same fingerprint?, the arrays whose hashes differ; empty when the stored record has none)."""
  a, b = stored.get("arrays") or {}, record.get("arrays") or {}
  differ = sorted(k for k in set(a) | set(b) if a and a.get(k) != b.get(k))
  return stored.get("sha256") == record.get("sha256"), differ


def check_dataset_fingerprint(workdir: Path, ds, record: dict, resumed_epoch: int,
                              log: Callable[[str], None] = print) -> None:
  """Records the dataset's fingerprint in `WORKDIR/dataset.json` or, when resuming (`resumed_epoch` > 0),
  checks it against the recorded one: a resumed run must train on the very same demos. `record` is
  `dataset_record(ds)` (fingerprint and per-array hashes).

  Raises:
    DataError: the dataset differs from the one the work directory's checkpoints were trained on.
  """
  f = workdir / DATASET_FILE
  fingerprint = record["sha256"]
  if resumed_epoch and f.is_file():
    stored = json.loads(f.read_text())
    same, differ = compare_dataset_record(stored, record)
    if not same:
      which = (f" (arrays that differ: {', '.join(differ)})" if differ else
               " (the record holds no per-array hashes, so which arrays differ is unknown)")
      raise _inputs.DataError(
          f"the dataset {ds.path} (sha256 {fingerprint[:16]}..., {record['train_samples']} train samples) is "
          f"not the one the checkpoints in {workdir} were trained on (sha256 {str(stored.get('sha256'))[:16]}..., "
          f"{stored.get('train_samples')} train samples, recorded in {f}){which}; refusing to resume from epoch "
          f"{resumed_epoch}. Re-collected demos differ when the simulator, demonstrator or collection code or "
          "settings changed (or the collection is not deterministic on this machine): use the original "
          "dataset (--set dataset=PATH) or a new --workdir")
    if "arrays" not in stored:  # an older record: add the per-array hashes of these (identical) demos
      ckpt_lib.write_text_atomic(f, json.dumps({**stored, "arrays": record["arrays"]}, indent=2) + "\n")
    return
  if resumed_epoch:
    log(f"{f} is absent (a work directory from before fingerprints): recording the current dataset's; "
        f"it cannot be checked against the data of epochs 1-{resumed_epoch}")
  ckpt_lib.write_text_atomic(f, json.dumps(record, indent=2) + "\n")


def collect_dataset(config: TrainConfig, path: Path, log: Callable[[str], None] = print) -> None:
  """Collects `config.num_demos` demos (+ test demos and the held-out configurations) into `path`."""
  from dense6d_jax.data import collect as collect_lib
  fields = dict(num_demos=config.num_demos, num_test_demos=config.num_test_demos, num_eval=config.num_eval,
                num_steps=config.num_steps, num_points=config.num_points, env=dict(config.env),
                batch_size=max(config.num_demos, config.num_test_demos) if config.num_demos <= 100 else 100)
  fields.update(config.collect_overrides)
  try:
    cfg = collect_lib.CollectConfig(**fields)
  except TypeError as e:
    raise ValueError(f"bad collect_overrides {dict(config.collect_overrides)}: {e}") from None
  collect_lib.collect(cfg, path, log=log)


# ------------------------------------------------------------------------------------------------- evals

def evaluation_key(config: TrainConfig) -> jax.Array:
  """The evaluation's key: fixed per run, so every evaluation of a run (and experiments.evaluate,
  trace_episode, bench_eval) sees the same noise; `evaluate.episode_keys` splits it per episode."""
  return jax.random.fold_in(jax.random.PRNGKey(config.seed), 0xE7A1)


class Evaluator:
  """Rollouts on the held-out configurations (one jitted call, vmapped over seeds and configurations)
  and the split losses (eval mode), for a stacked TrainState."""

  def __init__(self, env, model: Model, config: TrainConfig, eval_params, splits: dict[str, dict],
               points_per_wall: int | None = None):
    self.config, self.eval_params, self.splits = config, eval_params, splits

    def rollouts(m: Model):
      policy_fn = eval_lib.make_policy_fn(env, m, config.num_points, points_per_wall)
      return jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(
          env, policy_fn, v, p, k, config.num_steps, stacked_seeds=True))

    self._rollouts = rollouts(model)
    # config.eval_twins: the same networks read out by each head that trains like this one (same loss).
    twins = heads_lib.readout_twins(config.head, **dict(config.head_options)) if config.eval_twins else {}
    self._twin_rollouts = {n: rollouts(dataclasses.replace(model, head=h)) for n, h in twins.items()}
    # batches of rollouts per evaluation (the head's + its twins', + the raw parameters' with ema_decay)
    raw = int(config.ema_decay > 0)
    self.rollout_sets = 1 + len(self._twin_rollouts) + raw if eval_params is not None else 1
    self._split_loss = _jitted_split_loss(model, config.eval_batch_size)
    self.key = evaluation_key(config)
    self.compiled = False

  def __call__(self, state: step_lib.TrainState) -> dict:
    """The evaluation of `state`'s moving average of the parameters when it keeps one (`ema_params`), else of
    its `params`; with an average, the trained parameters' rollouts and split losses too, under "raw" (same
    key)."""
    t0 = time.perf_counter()

    def evaluate(params, twins: bool) -> dict:
      variables = {"params": params, **state.model_state}
      res: dict[str, Any] = {}
      for name, data in self.splits.items():
        losses = jax.device_get(self._split_loss(variables, data))
        res[f"{name}_loss"] = np.asarray(losses["loss"]).tolist()
      if self.eval_params is not None:
        def rollout_results(fn) -> dict:  # success, performance per seed; per_config (seeds, configurations)
          final = jax.device_get(fn(variables, self.eval_params, self.key)[0])
          summ = eval_lib.summarize_rollouts(final)
          return {"success": summ["success"].tolist(), "performance": summ["performance"].tolist(),
                  "per_config": eval_lib.per_config_metrics(final)}

        res.update(rollout_results(self._rollouts))
        if twins and self._twin_rollouts:  # same key: the same noise as the head's own rollouts
          res["twins"] = {name: rollout_results(fn) for name, fn in self._twin_rollouts.items()}
      return res

    ema = getattr(state, "ema_params", None)  # any object with params and model_state will do
    out = evaluate(state.params if ema is None else ema, twins=True)
    if ema is not None:
      out["raw"] = evaluate(state.params, twins=False)
    out["eval_s"] = time.perf_counter() - t0
    out["rollout_sets"] = self.rollout_sets  # batches of rollouts timed in eval_s (head's, twins', raw)
    out["first_eval_includes_compile"] = not self.compiled
    self.compiled = True
    return out


@functools.lru_cache(maxsize=16)
def _jitted_split_loss(model: Model, chunk: int):
  return jax.jit(jax.vmap(eval_lib.make_split_loss(model, chunk), in_axes=(0, None)))


# --------------------------------------------------------------------------------------------- main loop

def train_and_evaluate(config: TrainConfig, workdir: str | os.PathLike,
                       log: Callable[[str], None] = print) -> dict:
  """Trains `config` in `workdir` (resuming from its latest checkpoint) and evaluates; returns the summary.

  Raises:
    ValueError (unknown head, bad config), DataError / DatasetError (missing or malformed dataset),
    WorkdirError (workdir of another config), TrainingDiverged (non-finite loss).
  """
  t_start = time.perf_counter()  # max_train_seconds counts from here
  workdir = Path(workdir)
  model = build_model(config)
  ckpt_lib.claim_workdir(workdir, config)
  log(f"workdir {workdir} | head {config.head} | preset {config.preset} | seeds {list(config.seeds)}")

  # ---- mesh: the batch is split over all local devices ('data' axis); params and data are replicated.
  mesh = step_lib.make_mesh()
  repl = step_lib.replicated(mesh)
  if config.batch_size % mesh.size:
    raise ValueError(f"batch_size={config.batch_size} is not divisible by the {mesh.size} local devices")

  # ---- input
  ds = get_dataset(config, log)
  _inputs.check_dataset(ds, config)
  ds_record = dataset_record(ds)  # fingerprint + per-array hashes, one pass
  fingerprint = ds_record["sha256"]
  from dense6d_jax import envs
  env = envs.make("pour_water", **dict(config.env))
  eval_params = _inputs.check_eval_params(ds.eval_params, config.num_eval) if config.num_eval else None
  t0 = time.perf_counter()
  train_data = _inputs.device_split(model, ds.train, repl)
  test_data = _inputs.device_split(model, ds.test, repl)
  num_samples = int(train_data["action"].shape[0])
  log(f"data: {num_samples} train / {int(test_data['action'].shape[0])} test samples, N={config.num_points}; "
      f"PointNet++ indices precomputed in {time.perf_counter() - t0:.1f}s")

  # ---- model, optimiser, checkpoint (auto-resume)
  steps_per_epoch = num_samples // config.batch_size
  decay_steps = max(config.epochs * steps_per_epoch, 1)  # the schedule's length (unused when constant)
  tx = step_lib.make_optimizer(config.lr, config.lr_schedule, decay_steps)
  state = step_lib.init_state(model, tx, config.seeds, config.num_points, ema=config.ema_decay > 0)
  ckpt = ckpt_lib.Checkpointer(workdir, config.max_to_keep)
  metrics = MetricsLog(workdir)
  start = ckpt.latest_epoch() or 0
  check_dataset_fingerprint(workdir, ds, ds_record, start, log)  # before anything is restored or trained
  if start:
    state, _ = ckpt.restore(start, state)
    log(f"resumed from the checkpoint of epoch {start}")
  metrics.truncate_after(start)
  eval_records = [r for r in metrics.read() if r.get("kind") == "eval" and "eval_s" in r]
  state = jax.device_put(state, repl)

  # ---- compile (timed apart)
  epoch_fn = step_lib.jitted_train_epoch(model, config.lr, num_samples, config.batch_size, mesh,
                                         config.lr_schedule, decay_steps, config.ema_decay)
  compile_s = 0.0
  if start < config.epochs:
    t0 = time.perf_counter()
    compiled = epoch_fn.lower(state, train_data).compile()
    compile_s = time.perf_counter() - t0
    log(f"compiled the epoch ({steps_per_epoch} updates x {config.num_seeds} seed(s)) in {compile_s:.1f}s")
    metrics.append({"kind": "compile", "epoch": start, "compile_s": compile_s})

  evaluator = Evaluator(env, model, config, eval_params, {"train": train_data, "test": test_data},
                        ds.meta.get("points_per_wall"))
  # Expected evaluation cost for the time budget: the slowest evaluation recorded so far (any process),
  # scaled to this evaluator's number of rollout batches (eval_twins may have changed since it was timed;
  # an overestimate, as the split losses in eval_s do not scale).
  eval_times = [float(r["eval_s"]) * evaluator.rollout_sets / r.get("rollout_sets", 1) for r in eval_records]
  last_good = start
  epoch_times: list[float] = []
  save_times: list[float] = []
  result: dict | None = None
  budget = float(config.max_train_seconds)
  stopped: dict | None = None  # set when the time budget ends the run early

  def save(epoch: int) -> None:
    t0 = time.perf_counter()
    ckpt.save(epoch, state, config)
    save_times.append(time.perf_counter() - t0)

  def eval_reserve() -> float:  # the expected cost of the next evaluation
    return max(eval_times) if eval_times else float(config.eval_estimate_s)

  def is_eval_epoch(e: int) -> bool:
    return bool(config.eval_every and e % config.eval_every == 0) or e == config.epochs

  for epoch in range(start + 1, config.epochs + 1):
    t0 = time.perf_counter()
    state, m = compiled(state, train_data)
    m = jax.device_get(m)
    dt = time.perf_counter() - t0
    epoch_times.append(dt)
    bad = np.asarray(jax.device_get(state.bad_step))
    if np.any(bad >= 0):
      s = int(np.argmax(bad >= 0))
      raise TrainingDiverged(
          f"non-finite loss or gradient at update step {int(bad[s])} (epoch {epoch}, seed {config.seeds[s]}); "
          f"stopped; the last good checkpoint is " + (f"epoch {last_good}" if last_good else "none (no "
                                                      "checkpoint had been written yet)") + f" in {workdir}")
    loss = np.asarray(m["loss"])
    ups = steps_per_epoch * config.num_seeds / dt
    eta = np.mean(epoch_times[-5:]) * (config.epochs - epoch)
    metrics.append({"kind": "train", "epoch": epoch, "step": int(np.asarray(state.step).max()),
                    "epoch_s": dt, "updates_per_s": ups,
                    **{k: np.asarray(v).tolist() for k, v in m.items()}})
    if epoch % config.log_every == 0 or epoch == config.epochs:
      log(f"epoch {epoch}/{config.epochs} | loss {loss.mean():.5f} | {ups:.1f} updates/s | "
          f"epoch {dt:.1f}s | ETA {_fmt_time(eta)}")
    if epoch % config.ckpt_every == 0 or epoch == config.epochs:
      save(epoch)
      last_good = epoch
    if is_eval_epoch(epoch):
      ev = evaluator(state)
      metrics.append({"kind": "eval", "epoch": epoch, **ev})
      eval_times.append(float(ev["eval_s"]))
      log(_eval_line(epoch, ev))
      result = ev
    if budget and epoch < config.epochs:
      # Would one more epoch (the slowest of the last few), its checkpoint save and its evaluation, if it
      # has one, still end inside the budget? If not, stop here with a checkpoint of this epoch.
      elapsed = time.perf_counter() - t_start
      need = (max(epoch_times[-3:]) + (max(save_times) if save_times else DEFAULT_SAVE_S)
              + (eval_reserve() if is_eval_epoch(epoch + 1) else 0.0))
      if elapsed + need > budget:
        if last_good != epoch:
          save(epoch)  # off the ckpt_every grid
          last_good = epoch
        stopped = {"elapsed_s": time.perf_counter() - t_start, "next_epoch_s": need}
        log(f"stopped on the time budget (max_train_seconds={budget:g}) after epoch {epoch}/{config.epochs}: "
            f"{elapsed:.1f}s elapsed + ~{need:.1f}s for one more epoch would exceed it; checkpoint of epoch "
            f"{epoch} saved in {workdir}; run the same command again to resume")
        break
  ckpt.close()

  common = {"compile_s": compile_s, "train_s": float(np.sum(epoch_times)), "dataset_sha256": fingerprint,
            "hardware": hardware(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
  if stopped is not None:  # no final evaluation: the run goes on in a later call
    summary = {"head": config.head, "preset": config.preset, "epoch": last_good, "epochs": config.epochs,
               "complete": False, "stopped_by": "max_train_seconds", "max_train_seconds": budget,
               "seeds": list(config.seeds), **stopped, **common}
    ckpt_lib.write_text_atomic(workdir / SUMMARY_FILE, json.dumps(summary, indent=2, default=_jsonable) + "\n")
    return summary
  final_epoch = max(start, config.epochs)
  if result is None:  # nothing left to train: the run had finished; evaluate the final checkpoint again
    result = evaluator(state)
  summary = {"head": config.head, "preset": config.preset, "epoch": final_epoch, "epochs": config.epochs,
             "complete": True, "seeds": list(config.seeds), **result, **common}
  ckpt_lib.write_text_atomic(workdir / SUMMARY_FILE, json.dumps(summary, indent=2, default=_jsonable) + "\n")
  log(f"final (epoch {final_epoch}): " + _eval_line(final_epoch, result).split(": ", 1)[1])
  return summary


def _eval_line(epoch: int, ev: dict) -> str:
  f = lambda xs: " ".join(f"{x:.4g}" for x in xs)
  roll = (f"success {f(ev['success'])} | performance {f(ev['performance'])} | " if "success" in ev
          else "no rollouts (num_eval=0) | ")
  twins = "".join(f" | {n} (same networks): success {f(t['success'])}, performance {f(t['performance'])}"
                  for n, t in ev.get("twins", {}).items())
  if "raw" in ev:  # ema_decay: the line's figures are the moving average's; the trained parameters' too
    r = ev["raw"]
    twins += (f" | raw (no EMA): " + (f"success {f(r['success'])}, " if "success" in r else "")
              + f"test loss {f(r['test_loss'])}")
  return (f"eval epoch {epoch}: {roll}train loss {f(ev['train_loss'])} | test loss {f(ev['test_loss'])} | "
          f"{ev['eval_s']:.1f}s{twins}")


def evaluate_workdir(workdir: str | os.PathLike, epoch: int | None = None,
                     log: Callable[[str], None] = print, rejection_rules: bool = False) -> dict:
  """Evaluates checkpoint `epoch` (default: latest) of `workdir` exactly as training's evaluation does
  (same dataset, held-out configurations and evaluation key); writes `WORKDIR/eval_<epoch>.json`.
  `rejection_rules`: the env also records which rule refused a move (pour_water `Config.rejection_rules`),
  so `per_config` gains rejected_ground / rejected_domain / rejected_target (of the last move, as
  `rejected`); the simulation itself is the same."""
  config, model, state, epoch = ckpt_lib.load_state(workdir, epoch)
  ds = get_dataset(config, log)
  _inputs.check_dataset(ds, config)
  from dense6d_jax import envs
  env_overrides = dict(config.env)
  if rejection_rules:
    env_overrides["rejection_rules"] = True
  env = envs.make("pour_water", **env_overrides)
  eval_params = _inputs.check_eval_params(ds.eval_params, config.num_eval) if config.num_eval else None
  splits = {name: _inputs.device_split(model, getattr(ds, name)) for name in ("train", "test")}
  result = Evaluator(env, model, config, eval_params, splits, ds.meta.get("points_per_wall"))(state)
  out = {"head": config.head, "epoch": epoch, "seeds": list(config.seeds), **result, "hardware": hardware(),
         "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
  ckpt_lib.write_text_atomic(Path(workdir) / f"eval_{epoch}.json",
                             json.dumps(out, indent=2, default=_jsonable) + "\n")
  log(_eval_line(epoch, result))
  return out
