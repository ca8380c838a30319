"""Training configuration: one frozen dataclass, named presets, `key=value` overrides.

The config is the single source of truth for a run: the entry points (`experiments/train.py`,
`experiments/table1.py`) take `--preset` and `--set key=value` (or `--config.key=value`) overrides of its
fields; no field is duplicated as a flag. The config is stored beside every checkpoint, so a work
directory can rebuild its network and head (`dense6d_jax.train.load_policy`).

Presets:
  * ``paper``: the seed paper / ToolFlowNet protocol (REFERENCE.md §2): Adam lr 1e-4, batch 16, 500 epochs,
    100 demos, N = 2000 points, evaluation on 25 held-out configurations every 25 epochs, ToolFlowNet's
    PointNet++ sizes, the full pour-water env.
  * ``quick``: 256 particles, 256 points, 16 demos, 40 epochs (cosine-decayed Adam 1e-3), the small
    backbone with dropout 0.1: the README's main-job command, end to end in <= 15 minutes on a 2-core CPU
    (BUILD_NOTES "Quick preset" has the measurements and why dropout 0.1).
  * ``test``: tiny everything, for unit tests (seconds).
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

HEAD_NAMES = ("flow", "sfp_single", "rp_dense", "sfp_dense", "lwp_dense")
LR_SCHEDULES = ("constant", "cosine")

# Fields that may differ when a run is resumed on an existing work directory: they change how long or how
# often things happen, not what one training step computes.
_MAPPING_FIELDS = ("env", "backbone_overrides", "collect_overrides", "head_options")
RESUMABLE_FIELDS = frozenset({"epochs", "eval_every", "ckpt_every", "max_to_keep", "log_every", "preset",
                              "max_train_seconds", "eval_twins", "eval_estimate_s"})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Everything a training run depends on.

  Attributes:
    head: action head name (`dense6d_jax.heads.get`): flow, sfp_single, rp_dense, sfp_dense, lwp_dense.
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
    num_demos: successful training demonstrations to collect when the dataset is absent.
    num_test_demos: held-out demonstrations (the "testing loss" split).
    num_points: points N per observation (point 0 is the pivot, BUILD_NOTES "Observation").
    num_steps: policy steps per episode, for the demos and the evaluation rollouts alike.
    dataset: path of the demo dataset; "" -> `data/demos_<hash of the data fields>`.
    collect: collect the demos when the dataset is absent (else: error naming the path).
    collect_overrides: further `data.collect.CollectConfig` fields (e.g. batch_size, keep_failed).
    env: overrides for `envs.make("pour_water", **env)` (e.g. fewer particles). The demos and the
      evaluation use the same env.
    backbone: `pointnet2.PRESETS` name ("default" = ToolFlowNet's sizes).
    backbone_overrides: field overrides applied to that backbone config.
    eval_every: evaluate (rollouts + split losses) every this many epochs, and at the end; 0 = only at the end.
    num_eval: held-out configurations rolled out (the dataset's `.eval_params[:num_eval]`); 0 = no
      rollouts (the evaluations report the split losses only).
    eval_batch_size: samples per chunk when computing the split losses.
    eval_twins: at every evaluation, also roll out the trained networks with each head that trains exactly
      like `head` (`heads.readout_twins`: rp_dense <-> sfp_dense, which differ only in the test-time point),
      on the same configurations with the same noise; results under "twins" in metrics.jsonl and
      summary.json. No training step changes (resumable). On in the paper preset: Table I's SFP-Dense row
      then comes from the RP-Dense networks (`experiments.table1 --assemble`), paired by construction.
    ckpt_every: save a checkpoint every this many epochs (and at the end).
    max_to_keep: checkpoints kept in the work directory.
    log_every: print a progress line every this many epochs.
    max_train_seconds: wall-clock budget of one `train_and_evaluate` call, counted from its start (dataset
      load or collection, index precompute and compile included); 0 = no limit. The loop stops after the
      first epoch at which the time elapsed plus the expected cost of one more epoch (its slowest recent
      epoch, a checkpoint save, and an evaluation if that epoch has one) would exceed it, saves a checkpoint
      of that epoch (also off the `ckpt_every` grid), skips the final evaluation and writes summary.json
      with "complete": false. Running the same command again resumes (BUILD_NOTES "Chunked training").
    eval_estimate_s: the seconds the time budget reserves for an evaluation while the work directory has
      none recorded yet (a new run's first evaluation, compile included); once one is recorded, the
      slowest recorded one is used instead. 0 = reserve nothing. `experiments/gpu_chunk.sh` sets it from
      the H100 figures (BUILD_NOTES "Session 7").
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
  num_demos: int = 100
  num_test_demos: int = 10
  num_points: int = 2000
  num_steps: int = 100
  dataset: str = ""
  collect: bool = True
  collect_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  env: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  # Model.
  backbone: str = "default"
  backbone_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  # Evaluation.
  eval_every: int = 25
  num_eval: int = 25
  eval_batch_size: int = 64
  eval_twins: bool = False
  # Checkpoints and logging.
  ckpt_every: int = 25
  max_to_keep: int = 2
  log_every: int = 1
  max_train_seconds: float = 0.0
  eval_estimate_s: float = 0.0

  def __post_init__(self):
    validate(self)

  def to_dict(self) -> dict[str, Any]:
    """A JSON-serialisable dict (the form stored beside checkpoints)."""
    d = dataclasses.asdict(self)
    d["env"] = dict(self.env)
    d["backbone_overrides"] = dict(self.backbone_overrides)
    d["collect_overrides"] = dict(self.collect_overrides)
    d["head_options"] = dict(self.head_options)
    return d

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
    """Inverse of `to_dict`; unknown keys -> ValueError naming them."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
      raise ValueError(f"unknown config field(s) {unknown}; valid fields: {sorted(names)}")
    d = dict(d)
    for k in _MAPPING_FIELDS:  # JSON turns tuples into lists; the env wants tuples back
      if k in d:
        d[k] = {n: tuple(v) if isinstance(v, list) else v for n, v in d[k].items()}
    return cls(**d)

  @property
  def seeds(self) -> tuple[int, ...]:
    return tuple(range(self.seed, self.seed + self.num_seeds))

  def dataset_path(self) -> str:
    """The dataset location: `dataset` if set, else a path keyed by the fields that shape the data."""
    if self.dataset:
      return self.dataset
    key = json.dumps({"num_demos": self.num_demos, "num_test_demos": self.num_test_demos,
                      "num_points": self.num_points, "num_steps": self.num_steps, "num_eval": self.num_eval,
                      "env": dict(self.env), "collect": dict(self.collect_overrides)},
                     sort_keys=True, default=str)
    return f"data/demos_{hashlib.sha1(key.encode()).hexdigest()[:10]}"


def validate(c: TrainConfig) -> None:
  """Raises ValueError naming the first bad field."""
  if c.head not in HEAD_NAMES:
    raise ValueError(f"unknown head {c.head!r}; valid heads: {', '.join(HEAD_NAMES)}")
  positive = ("num_seeds", "batch_size", "num_demos", "num_test_demos", "num_points", "num_steps",
              "eval_batch_size", "ckpt_every", "max_to_keep", "log_every")
  for name in positive:
    v = getattr(c, name)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
      raise ValueError(f"config field {name!r} must be a positive integer, got {v!r}")
  for name in ("epochs", "eval_every", "seed", "num_eval"):
    v = getattr(c, name)
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
      raise ValueError(f"config field {name!r} must be a non-negative integer, got {v!r}")
  if not (isinstance(c.ema_decay, (int, float)) and not isinstance(c.ema_decay, bool)
          and 0.0 <= c.ema_decay < 1.0):
    raise ValueError(f"config field 'ema_decay' must be a number in [0, 1) (0 = no moving average), "
                     f"got {c.ema_decay!r}")
  if not (isinstance(c.lr, (int, float)) and c.lr > 0):
    raise ValueError(f"config field 'lr' must be a positive number, got {c.lr!r}")
  for name, zero in (("max_train_seconds", "no limit"), ("eval_estimate_s", "none")):
    v = getattr(c, name)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0:
      raise ValueError(f"config field {name!r} must be a non-negative number (0 = {zero}), got {v!r}")
  if not isinstance(c.eval_twins, bool):
    raise ValueError(f"config field 'eval_twins' must be true or false, got {c.eval_twins!r}")
  if c.lr_schedule not in LR_SCHEDULES:
    raise ValueError(f"config field 'lr_schedule' must be one of {', '.join(LR_SCHEDULES)}, got {c.lr_schedule!r}")
  if c.num_points < 2:
    raise ValueError(f"config field 'num_points' must be >= 2 (point 0 is the pivot), got {c.num_points}")
  for name in _MAPPING_FIELDS:
    if not isinstance(getattr(c, name), Mapping):
      raise ValueError(f"config field {name!r} must be a mapping, got {getattr(c, name)!r}")
  if c.head_options:
    from dense6d_jax import heads  # checks the option names and values now, before any data is collected
    try:
      heads.get(c.head, **dict(c.head_options))
    except (TypeError, ValueError) as e:
      raise ValueError(f"config field 'head_options' {dict(c.head_options)}: {e}") from None


# ---------------------------------------------------------------------------------------------- presets

def _paper() -> TrainConfig:
  # The GPU preset: SA1's MLP + max through the fused Pallas kernels (same params and maths; 132 vs 107
  # updates/s unfused on an H100, same call, BUILD_NOTES); on a CPU it runs the same maths in XLA.
  # eval_twins: SFP-Dense is RP-Dense's training read out at point 0; evaluating it on the RP-Dense networks
  # saves training it again (3 x 500 epochs) and pairs the two rows (BUILD_NOTES "Session 6").
  # demo_style "rise_first" (session 13): the demonstrator rises clear of the target rim before it moves toward
  # the target. With the default style RP-Dense seed 0 (success 0.72) failed mostly by pressing the box against
  # tall targets below their rim, where every move is refused; at the quick scale rise_first demos took RP-Dense
  # from 0.48 to 0.64 (mean of 3 seeds) and flow from 0.86 to 0.90 (2 seeds) (BUILD_NOTES "Session 13"). Gate:
  # RP-Dense seed 0 is trained first on them; the default-demo record is kept in results/runs/default_demos/.
  return TrainConfig(preset="paper", backbone_overrides={"fused": True}, eval_twins=True,
                     collect_overrides={"demo_style": "rise_first"})


def _quick() -> TrainConfig:
  return TrainConfig(
      preset="quick", lr=1e-3, lr_schedule="cosine", batch_size=16, epochs=40, num_demos=16, num_test_demos=2,
      num_points=256, env={"water_dim_range": (4, 4), "num_particles": 256}, backbone="small",
      backbone_overrides={"dropout": 0.1},
      collect_overrides={"eval_demonstrator": False, "batch_size": 6}, eval_every=0, num_eval=25, num_steps=100,
      ckpt_every=5, log_every=1)


def _test() -> TrainConfig:
  return TrainConfig(
      preset="test", lr=1e-3, batch_size=4, epochs=2, num_demos=2, num_test_demos=1, num_points=64,
      env={"water_dim_range": (3, 3), "num_particles": 108, "settle_steps": 10,
           "unroll_walls": False},  # same results as unrolled, ~2x shorter CPU compile
      backbone="small",
      collect_overrides={"keep_failed": True}, eval_every=0, num_eval=2, num_steps=3, eval_batch_size=8,
      ckpt_every=1, log_every=1)


PRESETS = {"paper": _paper, "quick": _quick, "test": _test}


def get_preset(name: str) -> TrainConfig:
  """The named preset; unknown -> ValueError listing the presets."""
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
  return PRESETS[name]()


# -------------------------------------------------------------------------------------------- overrides

def _parse_value(text: str) -> Any:
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text  # a bare string such as a path or a head name


def _coerce(name: str, value: Any, default: Any) -> Any:
  """Coerces `value` to the type of the field's default, or raises ValueError naming the field."""
  if isinstance(default, bool):
    if isinstance(value, bool):
      return value
    if isinstance(value, str) and value.lower() in ("true", "false"):
      return value.lower() == "true"
    raise ValueError(f"config field {name!r} expects true/false, got {value!r}")
  if isinstance(default, int):
    if isinstance(value, int) and not isinstance(value, bool):
      return value
    raise ValueError(f"config field {name!r} expects an integer, got {value!r}")
  if isinstance(default, float):
    if isinstance(value, (int, float)) and not isinstance(value, bool):
      return float(value)
    raise ValueError(f"config field {name!r} expects a number, got {value!r}")
  if isinstance(default, str):
    return value if isinstance(value, str) else str(value)
  return value


def apply_overrides(config: TrainConfig, overrides: Sequence[str] | Mapping[str, Any]) -> TrainConfig:
  """Returns `config` with `key=value` overrides applied.

  `overrides` is a sequence of "key=value" strings (values parsed as Python literals, else taken as
  strings) or a mapping. Keys are config fields; `env.<name>`, `backbone_overrides.<name>`,
  `collect_overrides.<name>` and `head_options.<name>` set one entry of those mappings. Unknown fields -> ValueError listing the valid ones.
  """
  if isinstance(overrides, Mapping):
    items = list(overrides.items())
  else:
    items = []
    for text in overrides:
      if "=" not in text:
        raise ValueError(f"override {text!r} is not of the form key=value")
      key, value = text.split("=", 1)
      items.append((key.strip().removeprefix("config."), _parse_value(value.strip())))
  fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
  changes: dict[str, Any] = {}
  for key, value in items:
    top, _, sub = key.partition(".")
    if top not in fields:
      raise ValueError(f"unknown config field {top!r}; valid fields: {', '.join(sorted(fields))}")
    current = changes.get(top, getattr(config, top))
    if top in _MAPPING_FIELDS:
      if sub:
        new = dict(current)
        new[sub] = value
        changes[top] = new
      elif isinstance(value, Mapping):
        changes[top] = dict(value)
      else:
        raise ValueError(f"config field {top!r} expects a mapping or {top}.<name>=value, got {value!r}")
    else:
      if sub:
        raise ValueError(f"config field {top!r} has no sub-fields (got {key!r})")
      changes[top] = _coerce(top, value, getattr(TrainConfig(), top))
  return dataclasses.replace(config, **changes)


def diff(a: TrainConfig, b: TrainConfig, ignore: frozenset[str] = RESUMABLE_FIELDS) -> dict[str, tuple]:
  """Fields (not in `ignore`) whose values differ: {name: (a's value, b's value)}.

  Under a learning-rate schedule `epochs` sets the schedule's length, so it is compared too.
  """
  if a.lr_schedule != "constant" or b.lr_schedule != "constant":
    ignore = ignore - {"epochs"}
  da, db = a.to_dict(), b.to_dict()
  out = {}
  for k in da:
    if k in ignore:
      continue
    va, vb = json.loads(json.dumps(da[k], default=str)), json.loads(json.dumps(db[k], default=str))
    if va != vb:
      out[k] = (da[k], db[k])
  return out
