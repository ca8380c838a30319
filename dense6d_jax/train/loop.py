"""`train_and_evaluate(config, workdir)`: the whole job, in big_vision-style sections.

mesh -> input (load or collect the demos, precompute PointNet++ indices, place on device) -> model and
optimiser -> checkpoint (auto-resume) -> compile (timed apart) -> loop over epochs (progress line,
metrics.jsonl, checkpoint every `ckpt_every`, evaluation every `eval_every`, stop early on the
`max_train_seconds` budget) -> final evaluation (summary.json).
"""

from __future__ import annotations

import datetime
import json
import os
import threading
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from dense6d_jax import atomic
from dense6d_jax import envs
from dense6d_jax import hardware
from dense6d_jax.data import observation
from dense6d_jax.train import _inputs
from dense6d_jax.train import checkpoint as ckpt_lib
from dense6d_jax.train import fingerprint as fingerprint_lib
from dense6d_jax.train import step as step_lib
from dense6d_jax.train._model import build_model
from dense6d_jax.train.config import TrainConfig
from dense6d_jax.train.demos import get_dataset
from dense6d_jax.train.evaluator import PERIODIC_SETS, Evaluator, abstract, eval_line, evaluated_variables
from dense6d_jax.train.metrics_log import MetricsLog, jsonable

SUMMARY_FILE = "summary.json"
# A checkpoint save's expected cost before one has been timed in this process (paper scale: < 1 s).
DEFAULT_SAVE_S = 5.0


class TrainingDiverged(RuntimeError):
  """A loss or gradient went non-finite; the last good checkpoint is kept."""


def _fmt_time(s: float) -> str:
  return str(datetime.timedelta(seconds=int(round(s))))


# --------------------------------------------------------------------------------------------- main loop

def train_and_evaluate(config: TrainConfig, workdir: str | os.PathLike,
                       log: Callable[[str], None] = print, eval_estimate_s: float = 0.0) -> dict:
  """Trains `config` in `workdir` (resuming from its latest checkpoint) and evaluates; returns the summary.

  `eval_estimate_s`: with `config.max_train_seconds`, the seconds the time budget reserves for an evaluation
  while the work directory has none recorded yet (a new run's first evaluation, compile included); once one
  is recorded, the slowest recorded one is used instead. 0 = reserve nothing (tools/train_chunk.py sets it
  for time-limited GPU jobs).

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
  ds_record = fingerprint_lib.dataset_record(ds)  # fingerprint + per-array hashes, one pass
  fingerprint = ds_record["sha256"]
  env = envs.make(config.data.env_name, config.data.env)
  num_eval = config.data.num_eval
  eval_params = _inputs.check_eval_params(ds.eval_params, num_eval) if num_eval else None
  val_params = ds.val_params if num_eval else None  # every validation configuration of the dataset
  t0 = time.perf_counter()
  train_data = _inputs.device_split(model, ds.train, repl)
  test_data = _inputs.device_split(model, ds.test, repl)
  num_samples = int(train_data["action"].shape[0])
  log(f"data: {num_samples} train / {int(test_data['action'].shape[0])} test samples, N={config.data.num_points}; "
      f"PointNet++ indices precomputed in {time.perf_counter() - t0:.1f}s")

  # ---- model, optimiser, checkpoint (auto-resume)
  steps_per_epoch = num_samples // config.batch_size
  decay_steps = max(config.epochs * steps_per_epoch, 1)  # the schedule's length (unused when constant)
  tx = step_lib.make_optimizer(config.lr, config.lr_schedule, decay_steps)
  state = step_lib.init_state(model, tx, config.seeds, config.data.num_points, ema=config.ema_decay > 0)
  ckpt = ckpt_lib.Checkpointer(workdir, config.max_to_keep)
  metrics = MetricsLog(workdir)
  start = ckpt.latest_epoch() or 0
  fingerprint_lib.check_dataset_fingerprint(workdir, ds, ds_record, start, log)  # before anything is restored or trained
  if start:
    state, _ = ckpt.restore(start, state)
    log(f"resumed from the checkpoint of epoch {start}")
  metrics.truncate_after(start)
  # Who trains from here: the code's commit and the machine (report.assembly reads which epochs each trained).
  commit = hardware.code_commit()
  metrics.append({"kind": "process", "epoch": start, "commit": commit, "hardware": hardware.describe(),
                  "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")})
  eval_records = [r for r in metrics.read() if r.get("kind") == "eval" and "eval_s" in r]
  state = jax.device_put(state, repl)

  # ---- compile (timed apart)
  epoch_fn = step_lib.jitted_train_epoch(model, config.lr, num_samples, config.batch_size, mesh,
                                         config.lr_schedule, decay_steps, config.ema_decay, config.fps_chunk)
  compile_s = 0.0
  if start < config.epochs:
    t0 = time.perf_counter()
    compiled = epoch_fn.lower(state, train_data).compile()
    compile_s = time.perf_counter() - t0
    log(f"compiled the epoch ({steps_per_epoch} updates x {config.num_seeds} seed(s)) in {compile_s:.1f}s")
    metrics.append({"kind": "compile", "epoch": start, "compile_s": compile_s})

  evaluator = Evaluator(env, model, config, eval_params, {"train": train_data, "test": test_data},
                        ds.meta.get("points_per_wall"), val_params=val_params,
                        observe_kwargs=observation.observe_kwargs_from_meta(ds.meta), log=log)
  # Expected evaluation cost for the time budget: the slowest evaluation recorded so far (any process),
  # scaled to this evaluator's number of rollout batches (eval_twins may have changed since it was timed;
  # an overestimate, as the split losses in eval_s do not scale): with its compile (`eval_times`), and without
  # it (`eval_run_times`) for when this process has compiled the programs ahead.
  eval_times = [_eval_cost(r, evaluator.rollout_sets, compiled=False) for r in eval_records]
  eval_run_times = [_eval_cost(r, evaluator.rollout_sets, compiled=True) for r in eval_records]
  ahead = _CompileAhead(evaluator, log) if _compile_ahead_on(config.eval_compile_ahead) else None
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

  def save_reserve() -> float:  # the expected cost of a checkpoint save
    return max(save_times) if save_times else DEFAULT_SAVE_S

  def eval_reserve() -> float:  # the expected cost of the next evaluation
    if not eval_times:
      return float(eval_estimate_s)
    return max(eval_run_times) if ahead is not None and ahead.done() else max(eval_times)

  def next_eval_epoch(e: int) -> int | None:
    return next((x for x in range(e + 1, config.epochs + 1) if is_eval_epoch(x)), None)

  def is_eval_epoch(e: int) -> bool:
    return bool(config.eval_every and e % config.eval_every == 0) or e == config.epochs

  try:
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
        # validation during training; the held-out configurations only at the final evaluation
        t_eval = time.perf_counter()
        ahead_rec = ahead.join() if ahead is not None and ahead.started() else {}
        ev = evaluator(state, None if epoch == config.epochs and config.final_heldout else PERIODIC_SETS)
        ev = {**ev, **ahead_rec, "eval_s": time.perf_counter() - t_eval}  # the wait for the compile included
        metrics.append({"kind": "eval", "epoch": epoch, **ev})
        eval_times.append(_eval_cost(ev, evaluator.rollout_sets, compiled=False))  # as a final one
        eval_run_times.append(_eval_cost(ev, evaluator.rollout_sets, compiled=True))
        log(eval_line(epoch, ev))
        result = ev
      if budget and epoch < config.epochs:
        # Would one more epoch (the slowest of the last few), its checkpoint save and its evaluation, if it
        # has one, still end inside the budget? If not, stop here with a checkpoint of this epoch.
        elapsed = time.perf_counter() - t_start
        need = max(epoch_times[-3:]) + save_reserve() + (eval_reserve() if is_eval_epoch(epoch + 1) else 0.0)
        if elapsed + need > budget:
          if last_good != epoch:
            save(epoch)  # off the ckpt_every grid
            last_good = epoch
          stopped = {"elapsed_s": time.perf_counter() - t_start, "next_epoch_s": need}
          log(f"stopped on the time budget (max_train_seconds={budget:g}) after epoch {epoch}/{config.epochs}: "
              f"{elapsed:.1f}s elapsed + ~{need:.1f}s for one more epoch would exceed it; checkpoint of epoch "
              f"{epoch} saved in {workdir}; run the same command again to resume")
          break
      nxt = next_eval_epoch(epoch)
      if ahead is not None and not ahead.started() and nxt is not None:
        # Start compiling the evaluation's programs now if its epoch is expected inside the budget (its
        # compile included: the reserve of an evaluation not compiled ahead).
        need = ((nxt - epoch) * max(epoch_times[-3:]) + save_reserve()
                + (max(eval_times) if eval_times else float(eval_estimate_s)))
        if not budget or time.perf_counter() - t_start + need <= budget:
          ahead.start(abstract(evaluated_variables(state)),
                      None if nxt == config.epochs and config.final_heldout else PERIODIC_SETS)
  except Exception:  # a diverged run: no compile thread outlives the call (an interrupt leaves it behind)
    if ahead is not None and ahead.started():
      ahead.join()
    raise
  ckpt.close()
  if ahead is not None and ahead.started():
    ahead.join()  # a compile still running (a run stopped on its budget): no thread outlives the call

  common = {"compile_s": compile_s, "train_s": float(np.sum(epoch_times)), "dataset_sha256": fingerprint,
            "hardware": hardware.describe(), "commit": commit,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
  if stopped is not None:  # no final evaluation: the run goes on in a later call
    summary = {"head": config.head, "preset": config.preset, "epoch": last_good, "epochs": config.epochs,
               "complete": False, "stopped_by": "max_train_seconds", "max_train_seconds": budget,
               "seeds": list(config.seeds), **stopped, **common}
    atomic.write_text(workdir / SUMMARY_FILE, json.dumps(summary, indent=2, default=jsonable) + "\n")
    return summary
  final_epoch = max(start, config.epochs)
  if result is None:  # nothing left to train: the run had finished; evaluate the final checkpoint again
    result = evaluator(state, None if config.final_heldout else PERIODIC_SETS)
  summary = {"head": config.head, "preset": config.preset, "epoch": final_epoch, "epochs": config.epochs,
             "complete": True, "seeds": list(config.seeds), **result, **common}
  atomic.write_text(workdir / SUMMARY_FILE, json.dumps(summary, indent=2, default=jsonable) + "\n")
  log(f"final (epoch {final_epoch}): " + eval_line(final_epoch, result).split(": ", 1)[1])
  return summary


# ------------------------------------------------------------------------------- the evaluation's compile


def _compile_ahead_on(setting: str) -> bool:
  """TrainConfig.eval_compile_ahead resolved: "auto" is on where the default backend is not the CPU."""
  return setting == "on" or (setting == "auto" and jax.default_backend() != "cpu")


def _eval_cost(record: dict, rollout_sets: int, compiled: bool) -> float:
  """An evaluation record's seconds, scaled to `rollout_sets` batches of rollouts: as it would take with its
  programs to compile (`compiled` False: the compile it ran, or the one a thread ran ahead of it, counted in
  full) or with them compiled already (True: its compiles and any wait for the thread taken out)."""
  ran_compiles = sum(float(v) for v in (record.get("eval_compile_s") or {}).values())
  ahead_s, wait_s = float(record.get("eval_compile_ahead_s", 0.0)), float(record.get("eval_ahead_wait_s", 0.0))
  if compiled:
    seconds = float(record["eval_s"]) - ran_compiles - wait_s
  else:
    seconds = float(record["eval_s"]) + max(ahead_s - wait_s, 0.0)
  return max(seconds, 0.0) * rollout_sets / record.get("rollout_sets", 1)


class _CompileAhead:
  """The evaluation's programs compiled by a background thread (`Evaluator.compile_ahead`) while the trainer
  trains; `join` waits for it and returns the record's fields (the compile's seconds, the wait). A compile
  that fails is logged, and the evaluation then compiles its programs itself."""

  def __init__(self, evaluator: Evaluator, log: Callable[[str], None]):
    self.evaluator, self.log = evaluator, log
    self.thread: threading.Thread | None = None
    self.seconds: float | None = None
    self.error: BaseException | None = None
    self.reported = False

  def start(self, variables, sets) -> None:
    def run():
      try:
        self.seconds = self.evaluator.compile_ahead(variables, sets)
      except Exception as e:  # noqa: BLE001: reported by join; the evaluation compiles for itself instead
        self.error = e
    self.log("compiling the evaluation's programs in the background (eval_compile_ahead)")
    self.thread = threading.Thread(target=run, name="eval-compile-ahead", daemon=True)
    self.thread.start()

  def started(self) -> bool:
    return self.thread is not None

  def done(self) -> bool:
    return self.thread is not None and not self.thread.is_alive() and self.error is None

  def join(self) -> dict:
    t = time.perf_counter()
    self.thread.join()
    wait = time.perf_counter() - t
    if self.reported:
      return {}
    self.reported = True
    if self.error is not None:
      self.log(f"compiling the evaluation ahead failed ({type(self.error).__name__}: {self.error}); the "
               "evaluation compiles its programs itself")
      return {}
    self.log(f"the evaluation's programs compiled ahead in {self.seconds:.1f}s (waited {wait:.1f}s for them)")
    return {"eval_compile_ahead_s": self.seconds, "eval_ahead_wait_s": wait}
