"""Demo collection: the scripted demonstrator, batched over seeds, recorded as a dataset.

One jitted function runs a batch of whole episodes (``vmap`` over seeds, ``lax.scan`` over the policy steps);
each step records the observation (from a per-step key), the demonstrator's action, the pivot and whether the
simulator rejected the move. Python loops only over batches, keeping successful episodes in seed order until
the count is reached, so the result does not depend on the batch size.

Seeds: episode ``s`` uses ``key = jax.random.key(s)``; ``k_params, k_obs = jax.random.split(key)``,
``params = env.sample_params(k_params)``, and step ``t`` observes with ``jax.random.fold_in(k_obs, t)``.
Training, test, held-out evaluation and validation seeds come from disjoint ranges ``[start, start +
seed_range)`` (by default [0, 1e6), [1e6, 2e6), [4e6, 5e6) and [3e6, 4e6); [2e6, 3e6) held the held-out
configurations of the tables up to 7fd3ec9, which chose settings, and is used by nothing). The held-out and validation
configurations are ``env.sample_params`` of the first ``num_eval`` / ``num_val`` seeds of their ranges, every
one kept (no success filter); the validation ones are for choosing settings and for the evaluations during
training, the held-out ones for a finished run's final readout only (``dataset``). Adding the validation
split changes no other array: the demos and held-out configurations of a config are the same bytes with and
without it.

Noise-injected demos (DART, Laskey et al. 2017): with ``action_noise`` / ``rotation_noise`` > 0 the env executes
the demonstrator's action plus Gaussian noise (std in m / rad, iid per component and step; the env keeps only its
own degrees of freedom and clips to its bounds), while the recorded label stays the demonstrator's clean action
at the state it saw. The demos then visit states off the demonstrator's own path, labelled with the action that
leads back. The noise of step ``t`` comes from ``jax.random.fold_in(jax.random.fold_in(jax.random.key(s),
NOISE_STREAM), t)``, a stream apart from the params and observation keys, so the configurations and observation
keys of seed ``s`` are the same with and without it. With ``noise_phases`` the noise is added only at steps whose
demonstrator state (before it acts) is in one of those phases (pour_water's demonstrator: 0 transport, 1 tilt,
2 hold, 3 tilt back). At 0 (the default) no noise is drawn and the data are those recorded without these
options (the toy-env replay test checks the documented keys). The demonstrator score on the eval configs is
always the clean demonstrator's.

Lifted starts: with ``init_lift_max`` > 0 a fraction ``init_lift_fraction`` of the demo episodes (training and
test; never the eval configurations) start with the pivot raised by U(0, init_lift_max) m (key
``jax.random.fold_in(jax.random.key(s), LIFT_STREAM)``), so the demos also show what to do from above the
carry height: move over the target and come down.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs
from dense6d_jax.data import camera as camera_lib
from dense6d_jax.data import dataset, observation
from dense6d_jax.envs.pour_water import demonstrator as demo_lib

# What a demo holds, as the simulator and the demonstrator make it: bumped with every change to either that
# changes a recorded episode (physics, reset, demonstrator, observation). It is part of the dataset's cache key
# (`train.TrainConfig.dataset_path`) and of its meta; the trainer refuses a dataset of another revision.
# 1: the simulator with the per-slot wall and domain insets (842cf2e) and SoftGym's demonstrator as of 7fd3ec9.
# 2: the fluid domain grown to [-5, 6.5] x [-5, 5] x [-0.05, 8] m, the box's workspace kept where it was.
DATA_REVISION = 2
NOISE_STREAM = 0x4E01  # fold_in data of the action-noise key (not 0 or 1: `split`'s streams)
LIFT_STREAM = 0x11F7  # fold_in data of the start-lift key
# split name (meta "seed_ranges") -> the CollectConfig field where its seed range starts
SEED_STARTS = {"train": "train_seed_start", "test": "test_seed_start", "eval": "eval_seed_start",
               "val": "val_seed_start"}


@dataclasses.dataclass(frozen=True)
class CollectConfig:
  """What to collect, and in which env: ``env`` is the env's config (``envs.make(env_name, env)``)."""

  num_demos: int = 100  # successful training demos
  num_test_demos: int = 10  # successful held-out demos ("testing loss")
  num_eval: int = 25  # held-out evaluation configurations (the final readout and reported tables only)
  num_val: int = 25  # validation configurations (choosing settings; the evaluations during training)
  num_steps: int = 100  # policy steps per episode
  num_points: int = observation.DEFAULT_NUM_POINTS
  points_per_wall: int = observation.DEFAULT_POINTS_PER_WALL  # "surface" candidates per wall
  observation: str = observation.DEFAULT_OBSERVATION  # `observation.OBSERVATIONS`: "surface" or "camera"
  camera_width: int = camera_lib.DEFAULT_WIDTH  # "camera": image size in pixels (SoftGym's 128 x 128)
  camera_height: int = camera_lib.DEFAULT_HEIGHT
  batch_size: int = 0  # episodes per jitted rollout call; 0 = max(num_demos, num_test_demos), 100 above 100 demos
  train_seed_start: int = 0
  test_seed_start: int = 1_000_000
  eval_seed_start: int = 4_000_000  # [2e6, 3e6) is retired (module docstring)
  val_seed_start: int = 3_000_000
  seed_range: int = 1_000_000  # seeds per split; the four ranges must not overlap
  max_attempts: int = 0  # per split; 0 = 20 x the number wanted (+ one batch)
  keep_failed: bool = False  # keep unsuccessful episodes too (for tiny smoke-test configs only)
  eval_demonstrator: bool = True  # also run the demonstrator on the eval configs, record its score
  demo_style: str = "default"  # `demonstrator.STYLES`: "default" (every recorded demo), "rise_first", "rise_high"
  action_noise: float = 0.0  # std (m) of the noise on the executed translation (DART; the label stays clean)
  rotation_noise: float = 0.0  # std (rad) of the noise on the executed axis-angle rotation
  noise_phases: tuple[int, ...] = ()  # noise only while the demonstrator state's `phase` is one of these; () = always
  init_lift_max: float = 0.0  # demos (train/test, not eval) may start this much higher (m, uniform); 0 = off
  init_lift_fraction: float = 0.5  # the fraction of demo episodes lifted (the rest start as sampled)
  env_name: str = "pour_water"
  env: envs.pour_water.Config = envs.pour_water.Config()

  def episode_batch(self) -> int:
    """`batch_size`, or its automatic value when 0."""
    if self.batch_size:
      return self.batch_size
    return max(self.num_demos, self.num_test_demos) if self.num_demos <= 100 else 100

  def observe_kwargs(self) -> dict:
    """`observation.observe`'s mode arguments of these settings (the observation, the camera)."""
    return observation.observe_kwargs(self.observation, self.camera_width, self.camera_height)

  def validate(self) -> None:
    for f in ("num_demos", "num_test_demos", "num_eval", "num_val", "num_steps", "num_points",
              "points_per_wall", "seed_range", "camera_width", "camera_height"):
      if getattr(self, f) < 1:
        raise ValueError(f"CollectConfig.{f} must be >= 1, got {getattr(self, f)}")
    if self.batch_size < 0:
      raise ValueError(f"CollectConfig.batch_size must be >= 0 (0 = automatic), got {self.batch_size}")
    if self.max_attempts < 0:
      raise ValueError(f"CollectConfig.max_attempts must be >= 0, got {self.max_attempts}")
    for f in ("action_noise", "rotation_noise", "init_lift_max", "init_lift_fraction"):
      v = getattr(self, f)
      if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
        raise ValueError(f"CollectConfig.{f} must be a finite float >= 0, got {v!r}")
    if self.init_lift_fraction > 1:
      raise ValueError(f"CollectConfig.init_lift_fraction must be <= 1, got {self.init_lift_fraction}")
    if not all(isinstance(ph, int) and not isinstance(ph, bool) for ph in self.noise_phases):
      raise ValueError(f"CollectConfig.noise_phases must be a tuple of ints, got {self.noise_phases!r}")
    starts = sorted((getattr(self, f), f) for f in SEED_STARTS.values())
    for (a, fa), (b, fb) in zip(starts, starts[1:]):
      if a + self.seed_range > b:
        raise ValueError(f"CollectConfig seed ranges overlap: {fa}={a} + seed_range={self.seed_range} > "
                         f"{fb}={b}")
    if starts[0][0] < 0 or starts[-1][0] + self.seed_range > 2**31:
      raise ValueError("CollectConfig seed ranges must lie in [0, 2**31)")
    if self.observation not in observation.OBSERVATIONS:
      raise ValueError(f"CollectConfig.observation={self.observation!r} is not one of {observation.OBSERVATIONS}")
    if self.demo_style not in demo_lib.STYLES:
      raise ValueError(f"CollectConfig.demo_style={self.demo_style!r} is not one of {demo_lib.STYLES}")
    for f in ("num_eval", "num_val"):
      if getattr(self, f) > self.seed_range:
        raise ValueError(f"CollectConfig.{f}={getattr(self, f)} exceeds seed_range={self.seed_range}")


PRESETS: dict[str, CollectConfig] = {
    # The seed paper's data, the demos the `paper` training preset trains on: PourWater6D, SoftGym's
    # demonstrator, ToolFlowNet's depth camera, 100 training demos, N = 2000, 25 held-out configs; 10 test demos.
    "paper": CollectConfig(observation="camera", env=envs.pour_water.Config(dof=6)),
    # The `quick` training preset's data: the same task and observation at a CPU size.
    "quick": CollectConfig(num_demos=32, num_test_demos=2, num_points=256, num_eval=25, num_steps=100,
                           batch_size=6, eval_demonstrator=False, observation="camera",
                           env=envs.pour_water.Config(dof=6, water_dim_range=(4, 4), num_particles=256)),
    # CPU smoke run (~1 min on 2 cores): the smallest water block, few points. The demonstrator does not
    # succeed on it, so failed episodes are kept: for checking the pipeline, not for training.
    "tiny": CollectConfig(num_demos=2, num_test_demos=1, num_eval=2, num_points=256, points_per_wall=32,
                          batch_size=2, keep_failed=True,
                          env=envs.pour_water.Config(water_dim_range=(4, 4), num_particles=256)),
}


# CollectConfig fields that do not change what a dataset holds: how it was collected (batching, the attempt
# cap, the demonstrator's score on the held-out configurations) or how much of it a run reads (the numbers of
# held-out and validation configurations: a run checks that the dataset holds as many as it asks for).
NOT_DATA_FIELDS = ("batch_size", "max_attempts", "eval_demonstrator", "num_eval", "num_val")


def data_description(cfg: CollectConfig) -> dict[str, Any]:
  """The meta entries that define what a dataset of `cfg` holds, as JSON values: the data revision, the env's
  name and full config, and every CollectConfig field but `NOT_DATA_FIELDS`. `collect` writes them into the
  meta; the trainer compares them with its config's, field by field (`train._inputs.check_dataset`)."""
  collect_config = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "env" and k not in NOT_DATA_FIELDS}
  return _jsonable({"data_revision": DATA_REVISION, "env_name": cfg.env_name,
                    "data_config": collect_config, "env_config_full": dataclasses.asdict(cfg.env)})


def _noise_std(cfg: CollectConfig) -> np.ndarray | None:
  """(6,) std of the executed-action noise (t_x, t_y, t_z, r_x, r_y, r_z), or None without noise."""
  if not (cfg.action_noise or cfg.rotation_noise):
    return None
  return np.array([cfg.action_noise] * 3 + [cfg.rotation_noise] * 3, np.float32)


def _lift(params, cfg: CollectConfig, key):
  """``params`` with the start pivot raised by U(0, init_lift_max) m in a fraction ``init_lift_fraction`` of
  episodes (``u, h = jax.random.uniform`` of ``jax.random.split(key)``: lifted iff ``u < fraction``)."""
  if not hasattr(params, "init_pos"):
    raise ValueError(f"CollectConfig.init_lift_max={cfg.init_lift_max} needs env params with an `init_pos` "
                     f"field (the start pivot); {type(params).__name__} has none")
  ku, kh = jax.random.split(key)
  lift = jnp.where(jax.random.uniform(ku) < cfg.init_lift_fraction,
                   jax.random.uniform(kh, (), jnp.float32, 0.0, cfg.init_lift_max), 0.0)
  return params.replace(init_pos=params.init_pos.at[2].add(lift))


def _perturbed(cfg: CollectConfig) -> bool:
  return _noise_std(cfg) is not None or bool(cfg.init_lift_max)


def _episode_fn(env, demonstrator, cfg: CollectConfig, perturbed: bool = True
                ) -> Callable[[jax.Array], dict[str, jax.Array]]:
  """Single-episode rollout ``seed () int32 -> record`` (per-step arrays with leading dim T). ``record
  ["executed"]`` is the action the env was given (the label plus the noise; not saved), ``record
  ["overflow"]`` the neighbour candidates the simulator dropped in the step (0 for an env without the metric;
  summed into the split's stats, not saved as an array); ``perturbed=False``
  ignores the config's noise and lifted starts (the clean demonstrator on the sampled configurations)."""
  n, t_steps = cfg.num_points, cfg.num_steps
  std = _noise_std(cfg) if perturbed else None
  lift = perturbed and bool(cfg.init_lift_max)
  observe_kw = cfg.observe_kwargs()

  def episode(seed):
    k_params, k_obs = jax.random.split(jax.random.key(seed))
    k_noise = jax.random.fold_in(jax.random.key(seed), NOISE_STREAM)
    params = env.sample_params(k_params)
    if lift:
      params = _lift(params, cfg, jax.random.fold_in(jax.random.key(seed), LIFT_STREAM))
    state = env.reset_from_params(params)
    demo_state = demonstrator.init(state)

    def body(carry, t):
      state, demo_state = carry
      if std is not None and cfg.noise_phases:
        if not hasattr(demo_state, "phase"):
          raise ValueError(f"CollectConfig.noise_phases={cfg.noise_phases} needs a demonstrator state with a "
                           f"`phase` field; {type(demo_state).__name__} has none")
        phase_before = demo_state.phase
      obs = observation.observe(env, state, jax.random.fold_in(k_obs, t), n, cfg.points_per_wall, **observe_kw)
      action, demo_state = demonstrator.act(state, demo_state)
      action = jnp.asarray(action, jnp.float32)
      executed = action
      if std is not None:
        noise = std * jax.random.normal(jax.random.fold_in(k_noise, t), (6,), jnp.float32)
        if cfg.noise_phases:
          noise = jnp.where(jnp.isin(phase_before, jnp.asarray(cfg.noise_phases)), noise, 0.0)
        executed = action + noise
      nxt = env.step(state, executed)
      ids = jnp.where(obs.mask, jnp.argmax(obs.classes, -1), dataset.PAD_CLASS).astype(jnp.uint8)
      rec = {"points": obs.points, "class_id": ids, "action": action, "executed": executed,
             "pivot": obs.points[0], "rejected": jnp.asarray(nxt.metrics["rejected"], bool),
             "overflow": jnp.asarray(nxt.metrics.get("overflow", 0), jnp.int32)}
      return (nxt, demo_state), rec

    (final, _), rec = jax.lax.scan(body, (state, demo_state), jnp.arange(t_steps))
    rec["success"] = jnp.asarray(final.metrics["success"], bool)
    rec["performance"] = jnp.asarray(final.metrics["performance"], jnp.float32)
    return rec

  return episode


class _Progress:
  """One line per batch: kept/wanted, attempts, success rate, episodes/s and ETA (run time only)."""

  def __init__(self, name: str, wanted: int, log: Callable[[str], None]):
    self.name, self.wanted, self.log = name, wanted, log
    self.t0 = time.perf_counter()

  def update(self, kept: int, attempted: int, succeeded: int, mean_performance: float) -> None:
    dt = time.perf_counter() - self.t0
    rate = attempted / dt if dt > 0 else float("nan")
    keep_rate = kept / dt if dt > 0 else 0.0
    eta = f"{(self.wanted - kept) / keep_rate:.1f}s" if keep_rate > 0 else "? (none kept yet)"
    self.log(f"[{self.name}] kept {kept}/{self.wanted} | attempted {attempted} "
             f"(success {succeeded / max(attempted, 1):.0%}, mean performance {mean_performance:.2f}) | "
             f"{rate:.2f} episodes/s | elapsed {dt:.1f}s | ETA {eta}")


def _run_split(name: str, rollout, cfg: CollectConfig, start: int, wanted: int,
               log: Callable[[str], None]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
  """Run batches of seeds ``start, start+1, ...`` until ``wanted`` episodes are kept."""
  max_attempts = cfg.max_attempts or 20 * wanted + cfg.batch_size
  max_attempts = min(max_attempts, cfg.seed_range)
  kept: list[dict[str, np.ndarray]] = []
  num_kept = attempted = 0
  perf_sum, succeeded = 0.0, 0
  prog = _Progress(name, wanted, log)
  while num_kept < wanted:
    if attempted >= max_attempts:
      raise RuntimeError(f"[{name}] only {num_kept} of {wanted} episodes succeeded in {attempted} attempts "
                         f"(max_attempts={max_attempts}); the demonstrator fails on this config "
                         "(keep_failed=True keeps failed episodes for smoke tests)")
    seeds = np.arange(start + attempted, start + attempted + cfg.batch_size, dtype=np.int32)
    rec = jax.device_get(rollout(jnp.asarray(seeds)))
    attempted += cfg.batch_size
    perf_sum += float(np.sum(rec["performance"]))
    succeeded += int(np.sum(rec["success"]))
    take = np.ones(cfg.batch_size, bool) if cfg.keep_failed else np.asarray(rec["success"], bool)
    take = take & (np.cumsum(take) <= wanted - num_kept)
    if take.any():
      rec = {k: v[take] for k, v in rec.items()}
      rec["seed"] = seeds[take]
      kept.append(rec)
      num_kept += int(take.sum())
    prog.update(num_kept, attempted, succeeded, perf_sum / attempted)
  rec = {k: np.concatenate([r[k] for r in kept]) for k in kept[0]}
  e, t, n = rec["points"].shape[:3]
  # Neighbour-search overflow per kept episode: a stored pour whose simulator dropped candidates depends on the
  # capacity (PBFParams.row_capacity), so the stats name those episodes (not an array: the fingerprint stays).
  lost = rec.pop("overflow").reshape(e, t).sum(axis=1)
  overflowed = np.nonzero(lost)[0]
  if len(overflowed):
    log(f"[{name}] {len(overflowed)} kept episode(s) overflowed the neighbour search (seeds "
        f"{rec['seed'][overflowed].tolist()}, {int(lost.sum())} candidates dropped): they depend on its capacity")
  split = {
      "points": rec["points"].reshape(e * t, n, 3),
      "class_id": rec["class_id"].reshape(e * t, n),
      "action": rec["action"].reshape(e * t, 6),
      "pivot": rec["pivot"].reshape(e * t, 3),
      "episode": np.repeat(np.arange(e, dtype=np.int32), t),
      "step": np.tile(np.arange(t, dtype=np.int32), e),
      "rejected": rec["rejected"].reshape(e * t),
      "episode_seed": rec["seed"].astype(np.int64),
      "episode_success": rec["success"],
      "episode_performance": rec["performance"],
  }
  stats = {"attempted": attempted, "succeeded": succeeded, "kept": e,
           "mean_performance": round(perf_sum / attempted, 4), "seeds_used": [start, start + attempted],
           "overflow": {"episodes": int(len(overflowed)), "dropped": int(lost.sum()),
                        "seeds": rec["seed"][overflowed].tolist()},
           "run_s": round(time.perf_counter() - prog.t0, 3),
           "episodes_per_s": round(attempted / max(time.perf_counter() - prog.t0, 1e-9), 3)}
  return split, stats


def collect(cfg: CollectConfig, out: str | Path, *, overwrite: bool = False,
            log: Callable[[str], None] = print, env=None, demonstrator=None) -> Path:
  """Collect the demo dataset described by ``cfg`` and write it to ``out`` (see ``dataset``).

  Args:
    cfg: what to collect.
    out: dataset directory to write (atomically).
    overwrite: replace an existing dataset at ``out``.
    log: progress sink (one line per batch).
    env, demonstrator: default ``envs.make(cfg.env_name, cfg.env)`` and
      ``envs.pour_water.demonstrator.get(cfg.demo_style)``; injectable for tests of the collection machinery.

  Returns:
    The dataset path.
  """
  cfg.validate()
  cfg = dataclasses.replace(cfg, batch_size=cfg.episode_batch())
  out = Path(out)
  if out.exists() and not overwrite:
    raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
  if env is None:
    env = envs.make(cfg.env_name, cfg.env)
  if demonstrator is None:
    demonstrator = demo_lib.get(cfg.demo_style)
  rollout = jax.jit(jax.vmap(_episode_fn(env, demonstrator, cfg)))
  t0 = time.perf_counter()
  seeds_shape = jax.ShapeDtypeStruct((cfg.batch_size,), jnp.int32)
  rollout = rollout.lower(seeds_shape).compile()
  compile_s = time.perf_counter() - t0
  noise = "" if _noise_std(cfg) is None else (f", executed-action noise std {cfg.action_noise} m / "
                                               f"{cfg.rotation_noise} rad")
  if cfg.init_lift_max:
    noise += f", {cfg.init_lift_fraction:.0%} of starts lifted by U(0, {cfg.init_lift_max}) m"
  log(f"compiled the batch-{cfg.batch_size} rollout ({cfg.num_steps} steps, N={cfg.num_points}{noise}) in "
      f"{compile_s:.1f}s on {jax.devices()[0].device_kind}")

  train, train_stats = _run_split("train", rollout, cfg, cfg.train_seed_start, cfg.num_demos, log)
  test, test_stats = _run_split("test", rollout, cfg, cfg.test_seed_start, cfg.num_test_demos, log)

  eval_seeds = np.arange(cfg.eval_seed_start, cfg.eval_seed_start + cfg.num_eval, dtype=np.int32)
  eval_params = sample_configurations(env, eval_seeds)
  val_seeds = np.arange(cfg.val_seed_start, cfg.val_seed_start + cfg.num_val, dtype=np.int32)
  val_params = sample_configurations(env, val_seeds)
  eval_stats: dict[str, Any] = {}
  if cfg.eval_demonstrator:
    clean = rollout
    if _perturbed(cfg):  # the demonstrator itself on the eval configs, not its noisy or lifted executions
      clean = jax.jit(jax.vmap(_episode_fn(env, demonstrator, cfg, perturbed=False))).lower(seeds_shape).compile()
    success, perf = [], []
    for i in range(0, cfg.num_eval, cfg.batch_size):
      chunk = eval_seeds[i:i + cfg.batch_size]
      padded = np.resize(chunk, cfg.batch_size)  # static batch: pad by repeating
      rec = jax.device_get(clean(jnp.asarray(padded)))
      success.append(rec["success"][:len(chunk)])
      perf.append(rec["performance"][:len(chunk)])
    eval_stats = {"demonstrator_success": float(np.mean(np.concatenate(success))),
                  "demonstrator_performance": float(np.mean(np.concatenate(perf)))}
    log(f"[eval] demonstrator on the {cfg.num_eval} eval configs: success {eval_stats['demonstrator_success']:.2f}, "
        f"performance {eval_stats['demonstrator_performance']:.3f}")

  env_config = env.config
  full_env = dataclasses.asdict(env_config) if dataclasses.is_dataclass(env_config) else str(env_config)
  meta = {
      **data_description(cfg),
      "num_points": cfg.num_points, "num_steps": cfg.num_steps, "points_per_wall": cfg.points_per_wall,
      "observation": cfg.observation, "camera_width": cfg.camera_width, "camera_height": cfg.camera_height,
      "env_name": cfg.env_name, "env_config": cfg.env.overrides(), "env_config_full": full_env,
      "collect_config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "env"},
      "seeds": {"train": train["episode_seed"].tolist(), "test": test["episode_seed"].tolist(),
                "eval": eval_seeds.tolist()},
      "val_seeds": val_seeds.tolist(),  # apart from "seeds", which the dataset fingerprint hashes
      "seed_ranges": {s: [getattr(cfg, f), getattr(cfg, f) + cfg.seed_range] for s, f in SEED_STARTS.items()},
      "stats": {"train": train_stats, "test": test_stats, "eval": eval_stats, "compile_s": round(compile_s, 3),
                "device": jax.devices()[0].device_kind, "jax_version": jax.__version__},
      "keep_failed": cfg.keep_failed,
  }
  path = dataset.save(out, train, test, eval_params, _jsonable(meta), overwrite=overwrite, val_params=val_params)
  log(f"wrote {path}: {len(train['action'])} train pairs, {len(test['action'])} test pairs, "
      f"{cfg.num_eval} held-out eval configs, {cfg.num_val} validation configs")
  return path


def sample_configurations(env, seeds: np.ndarray) -> dict[str, np.ndarray]:
  """``dataset.flatten_params`` of ``env.sample_params`` for each seed (its key's first split, as an
  episode's configuration): the held-out and validation configurations."""
  keys = jax.vmap(lambda s: jax.random.split(jax.random.key(s))[0])(jnp.asarray(seeds, jnp.int32))
  return dataset.flatten_params(jax.device_get(jax.vmap(env.sample_params)(keys)))


def _jsonable(x):
  """Config values (tuples, NumPy scalars) as plain JSON types."""
  if isinstance(x, Mapping):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.generic):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  if x is None or isinstance(x, (bool, int, float, str)):
    return x
  return str(x)
