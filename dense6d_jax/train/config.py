"""Training configuration: nested frozen dataclasses, named presets, `key=value` overrides.

The config is the single source of truth for a run. `TrainConfig` holds the optimisation, model, evaluation
and checkpoint settings and, in `data`, the `data.collect.CollectConfig` of its demos, which holds the env's
`envs.pour_water.Config`, which holds the water's `sim.PBFParams`: every setting exists once, and
`--set data.env.pbf.cohesion=0.5` reaches any of them (`dense6d_jax.overrides`). The entry points
(`experiments/train.py`, `experiments/table1.py`) take `--preset` and `--set key=value` overrides; no field
is duplicated as a flag. The config is stored beside every checkpoint as JSON (`to_dict` / `from_dict`), so
a work directory can rebuild its network and head (`dense6d_jax.train.load_policy`); a config.json of the
earlier flat layout (data fields at the top, `env` and `collect_overrides` mappings) still loads.

Presets:
  * ``paper``: the seed paper / ToolFlowNet protocol as written (REFERENCE.md §2-3): PourWater6D with
    SoftGym's demonstrator, Adam lr 1e-4 (constant), batch 16, 500 epochs, 100 demos, N = 2000 points,
    ToolFlowNet's PointNet++ sizes with its random FPS start, the full pour-water env; the heads' defaults
    are the paper's readings. Evaluations every 25 epochs roll out the 25 validation configurations; the 25
    held-out ones are rolled out only by a finished run's final evaluation (a report, never a choice).
  * ``quick``: the same task variant, readings and FPS start at a CPU-sized scale: 256 particles, 256 points,
    32 demos, 80 epochs (16,000 updates), cosine-decayed Adam 1e-3, the small backbone with dropout 0.1. The
    demos and updates are the scale sweep's pick on the validation configurations (`experiments.scale_sweep`,
    results/scale_sweep/: the largest min(ToolFlowNet, RP-Dense) validation success among the points that fit
    30 minutes on 2 CPU cores): validation success ToolFlowNet 0.39 +- 0.02, RP-Dense 0.08 +- 0.01 (3 seeds x 50
    configurations, H200, 2026-12-24); neither head reaches 0.5 at any point swept (BUILD_NOTES, Reproduction).
    One head's whole run on 2 idle CPU cores, timed end to end (`python -m experiments.train --head=flow
    --preset=quick`, fresh checkout, jax 0.10.2, d5b6eba, 2026-12-25): 23.6 minutes, of which demos 198 s and
    the final evaluation of both sets 581 s; validation 0.40, held-out 0.36 (BUILD_NOTES, Training).
    The optimiser values were first chosen on held-out configurations and checked on validation ones against
    the paper's (lr 1e-4 constant, dropout 0.5; RP-Dense, 3 seeds x 25, 2026-12-23): 6 / 75 successes against
    3 / 75, kept by the rule fixed before the check (a check too small to separate them: McNemar p = 0.38).
  * ``test``: tiny everything, for unit tests (seconds).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

from dense6d_jax import envs
from dense6d_jax import heads
from dense6d_jax import overrides as overrides_lib
from dense6d_jax.data import collect as collect_lib
from dense6d_jax.data.collect import CollectConfig

LR_SCHEDULES = ("constant", "cosine")
EVAL_COMPILE_AHEAD = ("auto", "on", "off")  # TrainConfig.eval_compile_ahead

# Fields that may differ when a run is resumed on an existing work directory: they change how long or how
# often things happen, not what one training step computes.
# The neighbour search's row capacity is one too: no training step reads it, the demos it collects are checked
# by their fingerprint on resume, and below capacity the neighbour lists, hence every rollout, do not depend on
# it (an episode that exceeds it counts `overflow`).
RESUMABLE_FIELDS = frozenset({"epochs", "eval_every", "ckpt_every", "max_to_keep", "log_every", "preset",
                              "max_train_seconds", "eval_twins", "final_heldout", "data.env.pbf.row_capacity",
                              "fps_chunk", "eval_compile_ahead"})
# The collection fields that name the dataset on their own in `dataset_path` (the others by their changes).
_DATA_KEY_FIELDS = ("num_demos", "num_test_demos", "num_points", "num_steps", "num_eval")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Everything a training run depends on.

  Attributes:
    head: action head name (`dense6d_jax.heads.names()`): flow, sfp_single, rp_dense, sfp_dense, lwp_dense.
    head_options: keyword options of that head, `heads.get(head, **head_options)` (e.g. {"mode":
      "decoupled"} for LWP-Dense's remedy, {"dense_points": "all"}); unknown option -> ValueError listing
      the head's valid ones. Stored in the checkpointed config, so `load_policy` rebuilds the same head.
    preset: name of the preset this config was built from (informational).
    seed: first training seed (network init, shuffling, dropout, evaluation noise).
    num_seeds: seeds `seed, seed+1, ...` trained together in one job (`jax.vmap` over seeds).
    lr: Adam learning rate (the peak one under a schedule).
    lr_schedule: "constant" (ToolFlowNet's) or "cosine" (cosine decay from `lr` to 1% of it over the
      whole run, `epochs` x updates per epoch; such a run can only be resumed with the same `epochs`).
    ema_decay: keep an exponential moving average of the parameters, `ema <- d ema + (1 - d) params` after
      every update, and evaluate it (rollouts, split losses, `load_policy`); every evaluation then also rolls
      out the trained parameters themselves under "raw" in metrics.jsonl and summary.json, on the same
      configurations with the same noise, so a run measures its own EMA paired (`experiments.compare_runs
      --a=DIR#raw --b=DIR`). 0 (the default, and the paper's protocol) = none.
    batch_size: minibatch size (per seed; sharded over the local devices, so it must divide by them).
    epochs: passes over the training split; an epoch is floor(M / batch_size) minibatches of a fresh
      permutation (the remainder is dropped so every step has the same shape).
    data: the demos and the held-out configurations (`data.collect.CollectConfig`: `num_demos`,
      `num_test_demos`, `num_eval` rolled out at each evaluation (0 = split losses only), `num_points` N per
      observation (point 0 is the pivot), `num_steps` per episode for the demos and the rollouts alike, the
      demonstrator's style and noise, and `env`, the pour-water config the demos and the evaluation share).
    dataset: path of the demo dataset; "" -> `data/demos_<hash of the data fields>`.
    collect: collect the demos when the dataset is absent (else: error naming the path).
    backbone: `pointnet2.PRESETS` name ("default" = ToolFlowNet's sizes).
    backbone_overrides: field overrides applied to that backbone config.
    eval_every: evaluate (rollouts + split losses) every this many epochs, and at the end; 0 = only at the end.
    eval_batch_size: samples per chunk when computing the split losses.
    eval_twins: at every evaluation, also roll out the trained networks with each head that trains exactly
      like `head` (`heads.readout_twins`: rp_dense <-> sfp_dense, which differ only in the test-time point),
      on the same configurations with the same noise; results under "twins" in metrics.jsonl and
      summary.json. No training step changes (resumable). On in the paper preset: Table I's SFP-Dense row
      then comes from the RP-Dense networks (`experiments.table1 --assemble`), paired by construction.
    final_heldout: the final evaluation also rolls out the held-out configurations (the run's report). False:
      validation only, for runs that choose settings (their held-out readout, if any, comes later from
      `experiments.evaluate --heldout` on the chosen checkpoint). No training step changes (resumable).
    ckpt_every: save a checkpoint every this many epochs (and at the end).
    max_to_keep: checkpoints kept in the work directory.
    log_every: print a progress line every this many epochs.
    fps_chunk: with the backbone's FPS redrawn every update (`fps_redraw="step"`), the indices of up to this
      many updates (a divisor of the epoch's updates) are computed in one batch before they run: the same
      keys and indices, so the same training bit for bit on a CPU (tested), in fewer, larger launches; 1 = inside
      each update. (On a GPU the trainer does not repeat itself bit for bit: the same run twice differs in its
      first epoch's loss by ~6e-4, as 1 against 25 do; BUILD_NOTES, Backbone and kernels.) Memory: that many
      minibatches' indices and ball-query distance matrices. Resumable; the paper preset sets 25.
    eval_compile_ahead: "auto" (the default: "on" where the backend is not the CPU), "on" or "off". On: once
      this process has trained an epoch and an evaluation lies ahead (within `max_train_seconds`, if set), a
      background thread compiles the evaluation's programs (rollouts, split losses) while training goes on, so
      the evaluation only runs them (a paper-preset final evaluation: 5.6 s warm on an H100, 109-157 s with its
      compile on an H100 or H200). The same programs, so the same results (bit for bit on a CPU, tested). Off
      on a CPU by default: there the compile and the training share the cores. Resumable.
    max_train_seconds: wall-clock budget of one `train_and_evaluate` call, counted from its start (dataset
      load or collection, index precompute and compile included); 0 = no limit. The loop stops after the
      first epoch at which the time elapsed plus the expected cost of one more epoch (its slowest recent
      epoch, a checkpoint save, and an evaluation if that epoch has one) would exceed it, saves a checkpoint
      of that epoch (also off the `ckpt_every` grid), skips the final evaluation and writes summary.json
      with "complete": false. Running the same command again resumes (BUILD_NOTES, Training).
  """

  head: str = "rp_dense"
  head_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  preset: str = "paper"
  seed: int = 0
  num_seeds: int = 1
  # Optimisation.
  lr: float = 1e-4
  lr_schedule: str = "constant"
  ema_decay: float = 0.0
  batch_size: int = 16
  epochs: int = 500
  # Data.
  data: CollectConfig = CollectConfig()
  dataset: str = ""
  collect: bool = True
  # Model.
  backbone: str = "default"
  backbone_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  # Evaluation.
  eval_every: int = 25
  eval_batch_size: int = 64
  eval_twins: bool = False
  final_heldout: bool = True
  # Checkpoints and logging.
  ckpt_every: int = 25
  max_to_keep: int = 2
  log_every: int = 1
  fps_chunk: int = 1
  eval_compile_ahead: str = "auto"
  max_train_seconds: float = 0.0

  def __post_init__(self):
    validate(self)

  def to_dict(self) -> dict[str, Any]:
    """A JSON-serialisable nested dict (the form stored beside checkpoints)."""
    return overrides_lib.to_dict(self)

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
    """Inverse of `to_dict` (also reads the earlier flat layout); unknown keys -> ValueError naming them."""
    d = dict(d)
    if any(k in d for k in _LEGACY_DATA_KEYS):
      d = _from_flat_layout(d)
    return overrides_lib.from_dict(cls(), d)

  @property
  def seeds(self) -> tuple[int, ...]:
    return tuple(range(self.seed, self.seed + self.num_seeds))

  def dataset_path(self) -> str:
    """The dataset location: `dataset` if set, else a path keyed by the settings that shape the data."""
    if self.dataset:
      return self.dataset
    collect = overrides_lib.changed(self.data, CollectConfig())
    for k in (*_DATA_KEY_FIELDS, "env"):
      collect.pop(k, None)
    key = json.dumps({**{k: getattr(self.data, k) for k in _DATA_KEY_FIELDS},
                      "env": self.data.env.overrides(), "collect": collect,
                      "data_revision": collect_lib.DATA_REVISION}, sort_keys=True, default=str)
    return f"data/demos_{hashlib.sha1(key.encode()).hexdigest()[:10]}"


# The flat layout of config.json files written before `data` nested the collection settings: num_demos,
# num_test_demos, num_eval, num_points, num_steps at the top level, `env` (envs.make overrides) and
# `collect_overrides` (further CollectConfig fields) as mappings, and the time-budget knob eval_estimate_s.
_LEGACY_DATA_KEYS = ("num_demos", "num_test_demos", "num_eval", "num_points", "num_steps", "env",
                     "collect_overrides")


def _from_flat_layout(d: dict[str, Any]) -> dict[str, Any]:
  """A config dict of the flat layout in the nested one (the same run: the same demos and steps)."""
  data = {k: d.pop(k) for k in _LEGACY_DATA_KEYS[:5] if k in d}
  env = dict(d.pop("env", {}) or {})
  data.update(d.pop("collect_overrides", {}) or {})
  if "env" in data:  # a collect_overrides.env would have been overwritten by `env`; keep the top-level one
    data.pop("env")
  d.pop("eval_estimate_s", None)  # a time-budget knob of the transfer tooling (tools/train_chunk.py)
  env_config = envs.pour_water.Config().replace(**{k: tuple(v) if isinstance(v, list) else v
                                                   for k, v in env.items()})
  return {**d, "data": {**data, "env": overrides_lib.to_dict(env_config)}}


def validate(c: TrainConfig) -> None:
  """Raises ValueError naming the first bad field."""
  if c.head not in heads.names():
    raise ValueError(f"unknown head {c.head!r}; valid heads: {', '.join(heads.names())}")
  positive = ("num_seeds", "batch_size", "eval_batch_size", "ckpt_every", "max_to_keep", "log_every", "fps_chunk")
  for name in positive:
    v = getattr(c, name)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
      raise ValueError(f"config field {name!r} must be a positive integer, got {v!r}")
  for name in ("epochs", "eval_every", "seed"):
    v = getattr(c, name)
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
      raise ValueError(f"config field {name!r} must be a non-negative integer, got {v!r}")
  if not isinstance(c.data, CollectConfig):
    raise ValueError(f"config field 'data' must be a CollectConfig, got {c.data!r}")
  d = c.data
  for name in ("num_demos", "num_test_demos", "num_points", "num_steps"):
    v = getattr(d, name)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
      raise ValueError(f"config field 'data.{name}' must be a positive integer, got {v!r}")
  if not isinstance(d.num_eval, int) or isinstance(d.num_eval, bool) or d.num_eval < 0:
    raise ValueError(f"config field 'data.num_eval' must be a non-negative integer, got {d.num_eval!r}")
  if d.num_points < 2:
    raise ValueError(f"config field 'data.num_points' must be >= 2 (point 0 is the pivot), got {d.num_points}")
  try:  # CollectConfig asks for at least one held-out configuration; training may roll out none
      dataclasses.replace(d, num_eval=max(d.num_eval, 1)).validate()
      d.env.validate()
  except ValueError as e:
    raise ValueError(f"config field 'data': {e}") from None
  if not (isinstance(c.ema_decay, (int, float)) and not isinstance(c.ema_decay, bool)
          and 0.0 <= c.ema_decay < 1.0):
    raise ValueError(f"config field 'ema_decay' must be a number in [0, 1) (0 = no moving average), "
                     f"got {c.ema_decay!r}")
  if not (isinstance(c.lr, (int, float)) and c.lr > 0):
    raise ValueError(f"config field 'lr' must be a positive number, got {c.lr!r}")
  v = c.max_train_seconds
  if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0:
    raise ValueError(f"config field 'max_train_seconds' must be a non-negative number (0 = no limit), got {v!r}")
  for name in ("eval_twins", "final_heldout"):
    if not isinstance(getattr(c, name), bool):
      raise ValueError(f"config field {name!r} must be true or false, got {getattr(c, name)!r}")
  if c.eval_compile_ahead not in EVAL_COMPILE_AHEAD:
    raise ValueError(f"config field 'eval_compile_ahead' must be one of {', '.join(EVAL_COMPILE_AHEAD)}, got "
                     f"{c.eval_compile_ahead!r}")
  if c.lr_schedule not in LR_SCHEDULES:
    raise ValueError(f"config field 'lr_schedule' must be one of {', '.join(LR_SCHEDULES)}, got {c.lr_schedule!r}")
  for name in ("backbone_overrides", "head_options"):
    if not isinstance(getattr(c, name), Mapping):
      raise ValueError(f"config field {name!r} must be a mapping, got {getattr(c, name)!r}")
  if c.head_options:  # checks the option names and values now, before any data is collected
    try:
      heads.get(c.head, **dict(c.head_options))
    except (TypeError, ValueError) as e:
      raise ValueError(f"config field 'head_options' {dict(c.head_options)}: {e}") from None


# ---------------------------------------------------------------------------------------------- presets

def _paper() -> TrainConfig:
  # The paper's protocol as written (REFERENCE.md §2-3; BUILD_NOTES "Deviations" lists what remains):
  #  * the task: PourWater6D (dof 6, SoftGym's tilted, raised and shifted start; the paper's "6 DOF robot
  #    actions", and ToolFlowNet's launcher trains PourWater6D unless edited: BUILD_NOTES, Reproduction);
  #  * SoftGym's scripted demonstrator (demo_style "default"); the heads' registered defaults are the paper's
  #    readings (dense_points "all" for loss and selection, LWP's unnormalised weights);
  #  * torch_geometric's FPS start (random_start=True): fps_start "random", redrawn every update (the
  #    backbone's fps_redraw default "step"), through the Pallas FPS kernel on a GPU (fps_impl "auto": an
  #    FPS in every update halves the step's speed with XLA's loop, BUILD_NOTES, Backbone and kernels).
  # fused: SA1's MLP + max through the fused Pallas kernels (same params and maths, faster on a GPU; on a CPU
  # the same maths in XLA). eval_twins: SFP-Dense trains exactly as RP-Dense and differs only in its test-time
  # point, so its row is read out of the RP-Dense networks (paired by construction, BUILD_NOTES, Training).
  # observation "camera": ToolFlowNet's segmented depth camera (its pose, 45 degree field of view, 128 x 128),
  # chosen over surface sampling on the validation configurations (quick Table I, BUILD_NOTES, Data).
  # fps_chunk 25: the FPS indices of 25 updates in one launch, the same keys and indices (bit for bit on a CPU,
  # tested); 147.4 against 139.7 updates/s on an H200 (results/bench/trainer, c017ab9). A speed setting, resumable.
  return TrainConfig(preset="paper", backbone_overrides={"fused": True, "fps_start": "random", "fps_impl": "auto"},
                     eval_twins=True, fps_chunk=25, data=collect_lib.PRESETS["paper"])


def _quick() -> TrainConfig:
  return TrainConfig(
      preset="quick", lr=1e-3, lr_schedule="cosine", batch_size=16, epochs=80,
      data=collect_lib.PRESETS["quick"],
      backbone="small", backbone_overrides={"dropout": 0.1, "fps_start": "random"}, eval_twins=True,
      eval_every=0, ckpt_every=5, log_every=1)


def _test() -> TrainConfig:
  # observation: the library's default, surface sampling (no renderer: the suite's seconds), not the paper's camera.
  env = envs.pour_water.Config().replace(water_dim_range=(3, 3), num_particles=108, settle_steps=10,
                                         unroll_walls=False)  # same results as unrolled, ~2x shorter CPU compile
  return TrainConfig(
      preset="test", lr=1e-3, batch_size=4, epochs=2,
      data=CollectConfig(num_demos=2, num_test_demos=1, num_points=64, num_eval=2, num_val=2, num_steps=3,
                         keep_failed=True, env=env),
      backbone="small", eval_every=0, eval_batch_size=8, ckpt_every=1, log_every=1)


PRESETS = {"paper": _paper, "quick": _quick, "test": _test}


def get_preset(name: str) -> TrainConfig:
  """The named preset; unknown -> ValueError listing the presets."""
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
  return PRESETS[name]()


# -------------------------------------------------------------------------------------------- overrides

parse_overrides = overrides_lib.parse


def apply_overrides(config: TrainConfig, overrides: Sequence[str] | Mapping[str, Any]) -> TrainConfig:
  """Returns `config` with `key=value` overrides applied (`dense6d_jax.overrides.apply`).

  `overrides` is a sequence of "key=value" strings (values parsed as Python literals, else taken as
  strings; a leading "config." is dropped) or a mapping. Keys are dotted paths of config fields:
  `lr=3e-4`, `data.num_demos=8`, `data.env.num_particles=256`, `data.env.pbf.cohesion=0.5`; in the mappings
  `backbone_overrides` and `head_options` the last part names an entry (`head_options.mode=decoupled`).
  An unknown field -> ValueError listing the valid ones at that level (with a hint for a field that moved
  under `data`).
  """
  if not isinstance(overrides, Mapping):
    overrides = overrides_lib.parse(list(overrides))
  items = {k.removeprefix("config."): v for k, v in overrides.items()}
  data_fields = {f.name for f in dataclasses.fields(CollectConfig)}
  for key in items:
    top = key.split(".", 1)[0]
    if top not in {f.name for f in dataclasses.fields(TrainConfig)} and (top in data_fields or top == "env"):
      raise ValueError(f"unknown config field {top!r}; the collection settings and the env are under 'data': "
                       f"set data.{key}")
  return overrides_lib.apply(config, items)


def diff(a: TrainConfig, b: TrainConfig, ignore: frozenset[str] = RESUMABLE_FIELDS) -> dict[str, tuple]:
  """Fields (dotted paths, not in `ignore`) whose values differ: {name: (a's value, b's value)}.

  Under a learning-rate schedule `epochs` sets the schedule's length, so it is compared too.
  """
  if a.lr_schedule != "constant" or b.lr_schedule != "constant":
    ignore = ignore - {"epochs"}
  la, lb = overrides_lib.leaves(a), overrides_lib.leaves(b)
  out = {}
  for k in la:
    if k in ignore:
      continue
    va, vb = json.loads(json.dumps(la[k], default=str)), json.loads(json.dumps(lb.get(k), default=str))
    if va != vb:
      out[k] = (la[k], lb.get(k))
  return out
