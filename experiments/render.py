r"""Render a scripted-demonstrator pour headless on the CPU (matplotlib Agg; no OpenGL needed).

  python -m experiments.render --out=pour.gif                       # full config sampling, seed 0
  python -m experiments.render --out=docs/pour.gif --still=docs/pour.png --particles=medium --stride=2
  python -m experiments.render --out=/tmp/p.gif --particles=small --steps=3 --frames_dir=/tmp/frames
  python -m experiments.render --out=/tmp/c.gif --still=/tmp/c.png --particles=small --camera  # + camera
  python -m experiments.render --optimized=results/optimize_pour/demonstrator --config=0 --iterate=-1 \
      --out=/tmp/opt.gif --still=/tmp/opt.png     # an iterate of experiments.optimize_pour, replayed
  python -m experiments.render --observation_figure=docs/figures/observation.png --particles=medium \
      --config=0 --step=61                      # the policy's input, validation configuration 0
  python -m experiments.render --run=runs/quick_flow_s0 --config=3 --out=/tmp/flow.gif --still=/tmp/flow.png \
      --npz=/tmp/flow.npz                      # the run's evaluated episode, from its batched rollouts
  python -m experiments.render --run=runs/quick_flow_s0 --config=3 --demonstrator --out=/tmp/demo.gif \
      --npz=/tmp/demo.npz
  python -m experiments.render --comparison=/tmp/pair.png --recordings=/tmp/demo.npz,/tmp/flow.npz

Each frame: side view (x-z, the pouring plane) and a 3/4 3D view; walls are the env's colliders
(``env.walls``, oriented boxes), particles coloured in the pouring box / in the target / spilled (the
env's own tests, ``env.water_in_boxes``); the title has the policy step and the metrics. ``--out`` ending in
.mp4 needs imageio-ffmpeg. ``--still`` also writes one frame as PNG (``--still_step``; default mid-pour:
the first frame with < 70% of the water left in the pouring box).

``--optimized=DIR`` replays, open loop, the action sequence of one iterate (``--iterate``; 0 = the start, -1 =
the last) of one sequence (``--config``, its row in the record: configuration x start x learning rate) that ``experiments.optimize_pour`` wrote
into DIR, on that record's env and validation configuration, instead of running the demonstrator.

``--run=WORKDIR`` pours validation configuration ``--config`` of that training run (its dataset's validation
configurations, its env) with the run's trained policy (seed ``--seed_index``, latest checkpoint), as its
evaluation rolled it out: the run's Evaluator rolls out the whole validation set again, every seed and
configuration in its one vmapped program with the run's keys and the head's readout, this time recording every
step's state (``train.evaluator.Evaluator.recorded_rollout``; ``evaluated_recording``), and the picture is
episode (``--seed_index``, ``--config``) of that batch. Before anything is drawn, the batch's final metrics are
compared with the run's recorded evaluation (summary.json, validation ``per_config``): both are printed, and
if the episode's success or performance differs the picture is refused (``OutcomeMismatch``). That costs one
rollout of the set (quick preset, 25 configurations x 100 steps: ~4 minutes on 2 CPU cores, compile included).
``--single_replay`` replays the one episode as its own program instead (seconds, no check): it equals the
batched evaluation to round-off, which a closed loop with the move rules can amplify until the episode ends
otherwise (results/runs/quick_2026-12-24/). ``--demonstrator``: the scripted demonstrator on the same
configuration (its own single rollout; the run never evaluates it).

``--npz`` also keeps, beside the recording's arrays, its ``label`` (the head's paper name, or "scripted
demonstrator"), ``title`` and ``outcome`` (the run's recorded success and water fraction, or the
demonstrator's own); ``--comparison=PATH.png --recordings=a.npz,b.npz,...`` draws such recordings side by
side (``viz.pour.draw_comparison``): one column each, titled by label, configuration and outcome, rows the
mid-pour frame (``choose_still``) and the last.

``--observation_figure=PATH`` writes, instead of the animation, the policy's input (``observation_figure``):
the paper preset's point cloud (PourWater6D, the camera observation) of validation configuration ``--config``
at the reset state and mid-pour (``--step``), drawn in 3D by class beside the camera's depth and segmentation
images.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from dense6d_jax import envs, viz
from dense6d_jax import overrides as overrides_lib
from experiments import cli

# particle presets: env overrides (P = particle slots)
PARTICLES = {
    "small": dict(water_dim_range=(4, 4), num_particles=256),    # 224-256 particles
    "medium": dict(water_dim_range=(6, 6), num_particles=864),   # 756-864
    "full": {},                                                  # the env default: SoftGym's 4..10 range
}


def choose_still(rec: dict) -> int:
  """Mid-pour frame: the first with < 70% of the water left in the pouring box; the last if none."""
  started = np.flatnonzero(rec["in_tool"] < 0.7)
  return int(started[0]) if started.size else rec["pos"].shape[0] - 1


def optimized_episode(directory: str, config: int, iterate: int):
  """(env, params, (act, init), title, num_steps) replaying one iterate of an ``experiments.optimize_pour`` record.

  The record's env (its overrides of the env defaults) and the configuration's validation seed rebuild the
  configuration as the optimiser sampled it; the policy plays the iterate's actions in order, open loop.
  """
  from dense6d_jax.data import collect, dataset  # only this path needs the data package
  d = Path(directory)
  if not (d / "record.json").is_file() or not (d / "actions.npz").is_file():
    raise ValueError(f"--optimized: {d} holds no record.json + actions.npz of experiments.optimize_pour")
  rec = json.loads((d / "record.json").read_text())
  actions = np.load(d / "actions.npz")["actions"]  # (K + 1, B, T, 6)
  rows = rec.get("rows")  # one per sequence (configuration x start x learning rate), in the actions' order
  if rows is not None and len(rows) == actions.shape[1]:
    seeds = [r["seed"] for r in rows]
  elif actions.shape[1] == len(rec["validation_seeds"]):
    seeds = rec["validation_seeds"]
  else:
    raise ValueError(f"--optimized: {d} holds {actions.shape[1]} sequences for {len(rec['validation_seeds'])} "
                     "configurations (several starts or learning rates) and no rows naming them")
  if not 0 <= config < len(seeds):
    raise ValueError(f"--config must be in [0, {len(seeds)}) for {d}, got {config}")
  if not -actions.shape[0] <= iterate < actions.shape[0]:
    raise ValueError(f"--iterate must be in [{-actions.shape[0]}, {actions.shape[0]}) for {d}, got {iterate}")
  env_kw = {k: tuple(v) if isinstance(v, list) else v for k, v in rec["env"].items()}
  env = envs.make("pour_water", **env_kw)
  flat = collect.sample_configurations(env, np.asarray(seeds[config:config + 1], np.int32))
  params = jax.tree.map(lambda x: x[0], dataset.unflatten_params(env, flat, "the record's configuration"))
  seq = jnp.asarray(actions[iterate, config])
  k = iterate % actions.shape[0]

  def act(state, t):
    return seq[jnp.minimum(t, seq.shape[0] - 1)], t + 1

  kind = "start" if k == 0 else "optimised"
  title = f"{kind} (record {d.name}, iterate {k}/{actions.shape[0] - 1}), validation seed {seeds[config]}"
  return env, params, (act, lambda state: jnp.zeros((), jnp.int32)), title, seq.shape[0]


def run_episode(workdir: str, config: int, seed_index: int = 0, demonstrator: bool = False):
  """(env, params, (act, init), title, num_steps, recorded success or None, head) for validation configuration
  ``config`` of the training run in ``workdir``: its trained policy's episode as the run's evaluation rolls
  it out (``experiments.trace_episode.evaluated_episode``), or the scripted demonstrator's on the same
  configuration (policy None)."""
  from experiments import trace_episode
  try:
    ep = trace_episode.evaluated_episode(workdir, config, seed_index, "validation")
  except ValueError as e:
    raise ValueError(str(e).replace("--configs:", "--config:")) from None
  cfg, env, policy_fn, variables = ep["config"], ep["env"], ep["policy_fn"], ep["variables"]
  steps = cfg.data.num_steps
  where = f"validation configuration {config} (seed {cfg.data.val_seed_start + config})"
  if demonstrator:
    return env, ep["params"], None, f"scripted demonstrator, {where}", steps, None, cfg.head
  step_keys = jax.random.split(ep["key"], steps)  # as evaluate.rollout splits them

  def act(env_state, t):
    return policy_fn(variables, env_state, step_keys[t]), t + 1

  recorded = trace_episode.recorded_success(workdir, "validation", cfg.num_seeds, seed_index, config)
  title = f"{cfg.head} ({cfg.preset} preset, epoch {ep['epoch']}, seed {cfg.seeds[seed_index]}), {where}"
  return env, ep["params"], (act, lambda env_state: jnp.zeros((), jnp.int32)), title, steps, recorded, cfg.head


class OutcomeMismatch(ValueError):
  """A replayed episode ends otherwise than the run's recorded evaluation of it: no picture is drawn of it."""


def head_label(head: str) -> str:
  """The paper's name of a head (``report.table.PAPER``), or the head's own name."""
  from dense6d_jax.report import table
  return table.PAPER[head][0] if head in table.PAPER else head


def outcome_text(success: float, performance: float) -> str:
  return f"{'success' if success > 0.5 else 'failure'}, water in target {performance:.2f}"


def check_outcome(recorded_pc: dict, batch_pc: dict, seed_index: int, config: int, where: str = "",
                  log=print) -> dict:
  """The replayed batch's final metrics against the run's record, both ``per_config`` dicts (metric -> (S, C)
  nested lists, 6 decimals: ``evaluate.per_config_metrics``): ``recorded`` and ``batch`` (episode (``seed_index``,
  ``config``)'s success and performance in each), ``agree`` / ``episodes`` (the episodes whose every final
  metric the two share is equal, NaN equal to NaN). Logs both; ``OutcomeMismatch`` (naming ``where``) if the
  episode's success or performance differs."""
  keys = sorted(set(recorded_pc) & set(batch_pc))
  shape = np.shape(recorded_pc["success"])
  if np.shape(batch_pc["success"]) != shape:
    raise OutcomeMismatch(f"--run: the recorded batch has {np.shape(batch_pc['success'])} (seeds, configurations), the "
                          f"run's evaluation {shape}: not the evaluated episodes, no picture written")
  grid = lambda pc, k: np.asarray(pc[k], np.float64).reshape(shape)  # noqa: E731
  same = np.all([(grid(recorded_pc, k) == grid(batch_pc, k))
                 | (np.isnan(grid(recorded_pc, k)) & np.isnan(grid(batch_pc, k))) for k in keys], 0)
  pick = lambda pc: {k: float(grid(pc, k)[seed_index, config]) for k in ("success", "performance")}  # noqa: E731
  recorded, batch = pick(recorded_pc), pick(batch_pc)
  where = where or f"configuration {config}, seed index {seed_index}"
  log(f"{int(same.sum())} of {same.size} episodes of the recorded batch end with every final metric "
      f"({', '.join(keys)}) as the run's evaluation recorded")
  log(f"{where}: the run's evaluation: success {recorded['success']:g}, performance {recorded['performance']:.6f}; "
      f"the recorded batch: success {batch['success']:g}, performance {batch['performance']:.6f}")
  if recorded != batch:
    raise OutcomeMismatch(f"--run: the recorded batch's {where} ends with success {batch['success']:g}, performance "
                          f"{batch['performance']:.6f}; the run's evaluation recorded success "
                          f"{recorded['success']:g}, performance {recorded['performance']:.6f}: not the evaluated "
                          "episode, no picture written")
  return dict(recorded=recorded, batch=batch, agree=int(same.sum()), episodes=int(same.size))


def evaluated_recording(workdir: str, config: int, seed_index: int = 0, log=print) -> dict:
  """Episode (``seed_index``, ``config``) of the validation rollouts of the run in ``workdir`` as its evaluation
  rolled them out, recorded step by step, after checking it ends as the run recorded.

  The run's Evaluator (``train.evaluator.workdir_evaluator``: its dataset, env, readouts, keys; the latest
  checkpoint, its moving average if kept) rolls out every seed x every validation configuration in the
  evaluation's program with the head's readout, recording ``viz.pour.snapshot`` of every step
  (``Evaluator.recorded_rollout``). The batch's final metrics (``evaluate.per_config_metrics``, 6 decimals as
  recorded) are compared with summary.json's validation ``per_config``: ``OutcomeMismatch`` if the episode's
  success or performance differs; ValueError if the summary holds no validation outcome or is of another
  checkpoint, or if the dataset's validation configurations are not those of the run's dataset.json. Returns ``recording`` (``record_pour``'s layout), ``env``, ``config`` (the run's TrainConfig),
  ``epoch``, ``recorded`` and ``batch`` (the episode's final metrics: summary's and the recorded batch's),
  ``agree`` / ``episodes`` (the batch's episodes whose every recorded final metric equals the summary's),
  ``record_s`` (the rollouts, compile included), ``title``, ``label`` and ``outcome``.
  """
  import functools
  from dense6d_jax.train import evaluate as eval_lib, evaluator as evaluator_lib, fingerprint
  from experiments import trace_episode
  built = evaluator_lib.workdir_evaluator(workdir, None, None, split="validation", split_losses=False)
  summary_path = Path(workdir) / "summary.json"
  summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
  recorded_pc = trace_episode.recorded_outcome(summary, "validation")
  if not {"success", "performance"} <= set(recorded_pc):
    raise ValueError(f"--run: {summary_path} holds no recorded validation outcome (per_config) to check a batched "
                     "replay against; --single_replay replays the episode unchecked")
  cfg, ev, epoch = built["config"], built["evaluator"], built["epoch"]
  if summary.get("epoch") != epoch:
    raise ValueError(f"--run: {summary_path} records the evaluation of epoch {summary.get('epoch')}, the latest "
                     f"checkpoint is epoch {epoch}")
  stored = Path(workdir) / fingerprint.DATASET_FILE
  if stored.is_file():  # the validation configurations the run was evaluated on, array by array
    want = {k: v for k, v in (json.loads(stored.read_text()).get("arrays") or {}).items() if k.startswith("val/")}
    got = fingerprint.dataset_array_hashes(built["dataset"])
    differ = sorted(k for k in want if got.get(k) != want[k])
    if differ:
      raise ValueError(f"--run: the dataset {built['dataset'].path} holds other validation configurations than the "
                       f"run's ({stored}: {', '.join(differ)} differ)")
  num_configs = int(jax.tree.leaves(ev.configs["validation"])[0].shape[0])
  if not 0 <= config < num_configs:
    raise ValueError(f"--config: {config} is not a validation configuration index (0..{num_configs - 1})")
  if not 0 <= seed_index < cfg.num_seeds:
    raise ValueError(f"--seed_index: {seed_index} out of range: the run trained {cfg.num_seeds} seed(s)")
  env = built["env"]
  log(f"rolling out the run's validation set as its evaluation did: {cfg.num_seeds} seed(s) x {num_configs} "
      f"configurations x {cfg.data.num_steps} steps, {cfg.head} readout, every step recorded ...")
  t0 = time.perf_counter()
  final, frames = ev.recorded_rollout(evaluator_lib.evaluated_variables(built["state"]), "validation", 0,
                                      functools.partial(viz.pour.snapshot, env))
  record_s = time.perf_counter() - t0
  where = f"validation configuration {config} (seed {cfg.data.val_seed_start + config}), seed index {seed_index}"
  check = check_outcome(recorded_pc, eval_lib.per_config_metrics(final), seed_index, config, where, log)
  recorded, batch = check["recorded"], check["batch"]
  log(f"recorded batch in {record_s:.1f} s (incl. compile)")
  rec = viz.pour.recording(jax.tree.map(lambda x: x[seed_index, config], frames))
  label = head_label(cfg.head)
  title = f"{label} ({cfg.preset} preset, epoch {epoch}, seed {cfg.seeds[seed_index]}), validation configuration {config}"
  return dict(recording=rec, env=env, config=cfg, epoch=epoch, recorded=recorded, batch=batch,
              agree=check["agree"], episodes=check["episodes"], record_s=record_s, title=title, label=label,
              outcome=outcome_text(recorded["success"], recorded["performance"]) + " (the run's evaluation)")


def comparison(path: str, recordings: list[str], dpi: int = 80, log=print) -> dict:
  """One PNG of the ``--npz`` recordings ``recordings`` side by side (``viz.pour.draw_comparison``): a column
  each, titled with its label, title's configuration and outcome; rows the mid-pour frame (``choose_still``)
  and the last. Returns ``frames`` (per recording) and ``image_shape``."""
  import re
  if not path.lower().endswith(".png"):
    raise ValueError(f"--comparison must end in .png, got {path!r}")
  if not recordings:
    raise ValueError("--comparison needs --recordings=a.npz,b.npz,...")
  recs, titles, frames = [], [], []
  for r in recordings:
    with np.load(r) as z:
      missing = {"label", "title", "outcome"} - set(z.files)
      if missing:
        raise ValueError(f"--recordings: {r} holds no {', '.join(sorted(missing))} (write it with --run ... --npz)")
      rec = {k: z[k] for k in z.files if k not in ("label", "title", "outcome")}
      label, title, outcome = (str(z[k]) for k in ("label", "title", "outcome"))
    found = re.search(r"validation configuration \d+", title)
    titles.append(f"{label}" + (f", {found.group(0)}" if found else "") + f"\n{outcome}")
    recs.append(rec)
    frames.append([choose_still(rec), rec["pos"].shape[0] - 1])
  image = viz.pour.draw_comparison(recs, titles, frames, dpi=dpi)
  viz.write_png(path, image)
  log(f"wrote {path} ({image.shape[1]}x{image.shape[0]}, {os.path.getsize(path) / 1e3:.0f} kB): "
      + "; ".join(f"{t.splitlines()[0]} at steps {f}" for t, f in zip(titles, frames)))
  return dict(frames=frames, image_shape=image.shape, titles=titles)


def render(out: str, *, particles: str = "full", seed: int = 0, steps: int | None = None, stride: int = 1,
           fps: float = 10.0, still: str | None = None, still_step: int | None = None,
           frames_dir: str | None = None, npz: str | None = None, env_overrides: dict | None = None,
           camera: bool = False, optimized: str | None = None, config: int = 0, iterate: int = -1,
           run: str | None = None, seed_index: int = 0, demonstrator: bool = False,
           single_replay: bool = False, log=print) -> dict:
  """Run the demonstrator on the config sampled from ``seed`` (or, with ``optimized``, replay an optimiser's
  iterate: ``optimized_episode``; with ``run``, the run's evaluated episode from its batched rollouts,
  ``evaluated_recording``, or with ``single_replay`` / ``demonstrator`` one rollout, ``run_episode``) and write
  the animation (and still).

  Returns a summary dict: frames drawn, final metrics, record / draw seconds, the still frame's step,
  and ``recording`` (the ``viz.record_pour`` arrays); with ``run`` (batched) also ``evaluated``
  (``evaluated_recording``'s dict without its recording and env).
  """
  if particles not in PARTICLES:
    raise ValueError(f"unknown particle preset {particles!r}; choose from {sorted(PARTICLES)}")
  if stride < 1:
    raise ValueError(f"stride must be >= 1, got {stride}")
  if not out.lower().endswith((".gif", ".mp4")):
    raise ValueError(f"--out must end in .gif or .mp4, got {out!r}")
  if still is not None and not still.lower().endswith(".png"):
    raise ValueError(f"--still must end in .png, got {still!r}")
  policy, recorded = None, None
  if optimized and run:
    raise ValueError("--optimized and --run each choose the episode: give one")
  if demonstrator and not run:
    raise ValueError("--demonstrator needs --run (the run whose validation configuration it pours)")
  if single_replay and (demonstrator or not run):
    raise ValueError("--single_replay needs --run (and no --demonstrator): it replays the run's policy")
  rec, evaluated, label, outcome = None, None, None, None
  if optimized:
    env, params, policy, title, length = optimized_episode(optimized, config, iterate)
    steps = length if steps is None else min(int(steps), length)
  elif run and not (demonstrator or single_replay):
    if steps is not None:
      raise ValueError("--steps: a batched replay records the run's whole episodes; --single_replay for fewer steps")
    evaluated = evaluated_recording(run, config, seed_index, log)
    rec, env, title, t_rec = evaluated["recording"], evaluated["env"], evaluated["title"], evaluated["record_s"]
    label, outcome = evaluated["label"], evaluated["outcome"]
  elif run:
    env, params, policy, title, length, recorded, head = run_episode(run, config, seed_index, demonstrator)
    steps = length if steps is None else min(int(steps), length)
  else:
    env = envs.make("pour_water", **{**PARTICLES[particles], **(env_overrides or {})})
    params = env.sample_params(jax.random.key(seed))
  if rec is None:
    t0 = time.perf_counter()
    rec = viz.record_pour(env, params, steps, policy=policy)
    t_rec = time.perf_counter() - t0
  n_valid = int(rec["valid"].sum())
  log(f"recorded {rec['pos'].shape[0] - 1} policy steps, {n_valid} particles, in {t_rec:.1f} s "
      f"(incl. compile); final performance {rec['performance'][-1]:.3f}, spilled {rec['spilled'][-1]:.3f}, "
      f"left in pouring box {rec['in_tool'][-1]:.3f}")
  if recorded is not None:
    replay = float(rec["performance"][-1] > env.config.success_threshold)  # the env's success rule
    log(f"success: {replay:g} in this replay, {recorded:g} in the run's recorded evaluation of this episode")
  if run and evaluated is None:  # a single rollout: the demonstrator's, or the policy's unchecked replay
    own = float(rec["performance"][-1] > env.config.success_threshold)
    label = "scripted demonstrator" if demonstrator else head_label(head)
    outcome = outcome_text(own, float(rec["performance"][-1])) + (
        " (its own rollout)" if demonstrator else " (a single replay, unchecked)")
  if npz:
    meta = {} if label is None else {"label": np.asarray(label), "title": np.asarray(title),
                                     "outcome": np.asarray(outcome)}
    viz.pour.write_npz(npz, {**rec, **meta})
    log(f"wrote {npz}")
  limits = viz.frame_limits(rec)
  cams = viz.camera_images(rec) if camera else None  # depth + segmentation beside the 3D view
  title = (title if (optimized or run) else f"pour_water seed {seed}") + f", {n_valid} particles"
  idx = list(range(0, rec["pos"].shape[0], stride))
  if idx[-1] != rec["pos"].shape[0] - 1:
    idx.append(rec["pos"].shape[0] - 1)
  t0 = time.perf_counter()
  images = []
  for t in idx:
    img = viz.draw_frame(rec, t, limits, title=title, camera=cams)
    images.append(img)
    if frames_dir:
      viz.write_png(os.path.join(frames_dir, f"frame_{t:03d}.png"), img)
  viz.write_gif(out, images, fps=fps)
  t_draw = time.perf_counter() - t0
  log(f"wrote {out}: {len(images)} frames in {t_draw:.1f} s ({os.path.getsize(out) / 1e6:.2f} MB)")
  s = None
  if still:
    s = choose_still(rec) if still_step is None else int(still_step)
    viz.write_png(still, viz.draw_frame(rec, s, limits, title=title, dpi=100, camera=cams))
    log(f"wrote {still} (step {s})")
  out = dict(frames=len(images), performance=float(rec["performance"][-1]),
             spilled=float(rec["spilled"][-1]), in_tool=float(rec["in_tool"][-1]), record_s=t_rec,
             draw_s=t_draw, still_step=s, particles=n_valid, recording=rec)
  if evaluated is not None:
    out["evaluated"] = {k: v for k, v in evaluated.items() if k not in ("recording", "env")}
  return out


def validation_episode(env, config: int, data=None):
  """``(params, k_obs, seed)`` of validation configuration ``config`` (0 <= config < ``data.num_val``) of the
  collection config ``data`` (default the ``paper`` preset): seed ``val_seed_start + config``, split as
  ``data.collect`` splits an episode's key (``k_params, k_obs = split(key(seed))``), so step ``t``'s
  observation key is ``fold_in(k_obs, t)`` as in a recorded demo."""
  from dense6d_jax.data import collect  # only the observation figure needs the data package
  data = collect.PRESETS["paper"] if data is None else data
  if not 0 <= config < data.num_val:
    raise ValueError(f"--config must be a validation configuration in [0, {data.num_val}), got {config}")
  seed = data.val_seed_start + int(config)
  k_params, k_obs = jax.random.split(jax.random.key(seed))
  return env.sample_params(k_params), k_obs, seed


def observation_figure(path: str, *, particles: str = "full", config: int = 0, step: int | None = None,
                       env_overrides: dict | None = None, dpi: int = 100, log=print) -> dict:
  """The policy's input at the reset state and mid-pour, one PNG of 2 rows x 3 panels (``viz.observation``):
  the observation of the ``paper`` collection preset (``data.collect.PRESETS``: PourWater6D, the depth camera,
  N points) along the demonstrator's pour of validation configuration ``config``, the cloud in 3D by class
  beside the camera's depth and segmentation images. ``particles`` / ``env_overrides`` replace the preset's
  water (``PARTICLES``) to keep the simulation CPU-sized.

  ``step``: the mid-pour policy step (default ``choose_still``: the first with < 70% of the water left in the
  pouring box); only that many steps are simulated when given. Observation keys as a demo's
  (``validation_episode``). Returns ``frames`` (the two steps), ``counts`` (``viz.observation.frame_summary``
  of each row), ``observations`` (their arrays), ``seed``, ``particles``, ``image_shape`` and ``record_s`` /
  ``draw_s``.
  """
  from dense6d_jax.data import collect
  from dense6d_jax.viz import observation as obs_viz
  if particles not in PARTICLES:
    raise ValueError(f"unknown particle preset {particles!r}; choose from {sorted(PARTICLES)}")
  if not path.lower().endswith(".png"):
    raise ValueError(f"--observation_figure must end in .png, got {path!r}")
  if step is not None and step < 1:
    raise ValueError(f"--step must be >= 1 (step 0 is the first row), got {step}")
  data = collect.PRESETS["paper"]
  env = envs.make(data.env_name, data.env, **{**PARTICLES[particles], **(env_overrides or {})})
  if step is not None and step > env.config.episode_length:
    raise ValueError(f"--step must be <= the episode length {env.config.episode_length}, got {step}")
  params, k_obs, seed = validation_episode(env, config, data)
  t0 = time.perf_counter()
  rec = viz.record_pour(env, params, step)
  t_rec = time.perf_counter() - t0
  s = choose_still(rec) if step is None else int(step)
  kw = dict(num_points=data.num_points, points_per_wall=data.points_per_wall, **data.observe_kwargs())
  cam = kw["camera"]
  t0 = time.perf_counter()
  frames = [0, s]
  observations = [obs_viz.observe_frame(rec, t, jax.random.fold_in(k_obs, t), **kw) for t in frames]
  images = viz.camera_images(rec, cam)
  n_valid = int(rec["valid"].sum())
  title = (f"The policy's input along the scripted demonstrator's pour: {data.env_name} {env.config.dof}-DoF, "
           f"validation configuration {config} (seed {seed}), {n_valid} particles\nthe paper preset's observation: "
           f"N = {data.num_points} points, point 0 the pivot, the others drawn uniformly without replacement from the "
           f"{cam.width}x{cam.height} depth camera's box pixels (back-projected) and every particle")
  image, counts = obs_viz.draw_observation_figure(rec, frames, observations, images, title=title, dpi=dpi)
  viz.write_png(path, image)
  t_draw = time.perf_counter() - t0
  for c in counts:
    log(f"step {c['step']}: tool {c['tool']} of {c['tool_pixels']} px, target {c['target']} of "
        f"{c['target_pixels']} px, water {c['water']} of {c['particles']} particles ({c['water_hidden']} of "
        f"those behind a box; of all particles {c['particles_hidden']}), pivot 1, masked {c['masked']}; "
        f"performance {c['performance']:.3f}, in pouring box {c['in_tool']:.3f}")
  log(f"wrote {path} ({image.shape[1]}x{image.shape[0]}): recorded {rec['pos'].shape[0] - 1} steps in {t_rec:.1f} s, "
      f"observed and drew in {t_draw:.1f} s (incl. compile)")
  return dict(frames=frames, counts=counts, observations=observations, seed=seed, particles=n_valid,
              record_s=t_rec, draw_s=t_draw, image_shape=image.shape)


def define_flags(flag_values=None):
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called: the
  script calls it, so importing this module (tests, other scripts) defines none."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "out": flags.DEFINE_string("out", "pour.gif",
                                 "Animation path (.gif, or .mp4 with imageio-ffmpeg).", **fv),
      "particles": flags.DEFINE_enum("particles", "full", sorted(PARTICLES), "Particle preset.", **fv),
      "seed": flags.DEFINE_integer("seed", 0, "Config sampling seed.", **fv),
      "steps": flags.DEFINE_integer("steps", None, "Policy steps (default: the episode length).", **fv),
      "stride": flags.DEFINE_integer("stride", 2, "Draw every stride-th policy step.", **fv),
      "fps": flags.DEFINE_float("fps", 10.0, "Animation frames per second.", **fv),
      "still": flags.DEFINE_string("still", None, "Also write one frame to this .png.", **fv),
      "still_step": flags.DEFINE_integer("still_step", None,
                                         "Policy step of the still (default: mid-pour).", **fv),
      "frames_dir": flags.DEFINE_string("frames_dir", None,
                                        "Also write every drawn frame as PNG here.", **fv),
      "npz": flags.DEFINE_string("npz", None, "Also save the recording's arrays (.npz) here.", **fv),
      "env": flags.DEFINE_string("env", "", "Env config overrides key=value,...", **fv),
      "camera": flags.DEFINE_boolean("camera", False, "Also draw the depth camera's depth and segmentation "
                                     "images (what observation='camera' sees).", **fv),
      "optimized": flags.DEFINE_string("optimized", None, "Replay an iterate of experiments.optimize_pour's "
                                       "record in this directory instead of the demonstrator.", **fv),
      "config": flags.DEFINE_integer("config", 0, "With --optimized: the configuration (record row); with --run or "
                                     "--observation_figure: the validation configuration (seed val_seed_start + "
                                     "config).", **fv),
      "run": flags.DEFINE_string("run", None, "Pour validation configuration --config of this training run's "
                                 "work directory with its trained policy: the episode of its evaluation's batched "
                                 "rollouts, checked against its summary.json.", **fv),
      "seed_index": flags.DEFINE_integer("seed_index", 0, "With --run: which of the run's seeds.", **fv),
      "demonstrator": flags.DEFINE_boolean("demonstrator", False, "With --run: the scripted demonstrator on "
                                           "that configuration instead of the policy.", **fv),
      "single_replay": flags.DEFINE_boolean("single_replay", False, "With --run: replay the one episode as its own "
                                            "program (seconds; may end otherwise than the batched evaluation, "
                                            "unchecked) instead of the run's batched rollouts.", **fv),
      "comparison": flags.DEFINE_string("comparison", None, "Write only a side-by-side figure of --recordings "
                                        "(mid-pour and last frame of each) to this .png.", **fv),
      "recordings": flags.DEFINE_list("recordings", [], "With --comparison: .npz recordings written by --run ... "
                                      "--npz, one column each, in order.", **fv),
      "iterate": flags.DEFINE_integer("iterate", -1, "With --optimized: the iterate (0 = start, -1 = last).",
                                      **fv),
      "observation_figure": flags.DEFINE_string(
          "observation_figure", None, "Write only the observation figure to this .png: the paper preset's "
          "point cloud of validation configuration --config at step 0 and --step, beside the camera's images "
          "(viz.observation).", **fv),
      "step": flags.DEFINE_integer("step", None, "With --observation_figure: the mid-pour policy step "
                                   "(default: the first with < 70% of the water left in the pouring box).", **fv),
  }


def main(argv, fl) -> None:
  if len(argv) > 1:
    raise ValueError(f"unexpected arguments {argv[1:]}")
  overrides = {}
  if fl["env"].value:
    overrides = overrides_lib.parse(fl["env"].value)
  if fl["comparison"].value:
    comparison(fl["comparison"].value, fl["recordings"].value)
    return
  if fl["observation_figure"].value:
    observation_figure(fl["observation_figure"].value, particles=fl["particles"].value, config=fl["config"].value,
                       step=fl["step"].value, env_overrides=overrides)
    return
  render(fl["out"].value, particles=fl["particles"].value, seed=fl["seed"].value, steps=fl["steps"].value,
         stride=fl["stride"].value, fps=fl["fps"].value, still=fl["still"].value,
         still_step=fl["still_step"].value, frames_dir=fl["frames_dir"].value, npz=fl["npz"].value,
         env_overrides=overrides, camera=fl["camera"].value, optimized=fl["optimized"].value,
         config=fl["config"].value, iterate=fl["iterate"].value, run=fl["run"].value,
         seed_index=fl["seed_index"].value, demonstrator=fl["demonstrator"].value,
         single_replay=fl["single_replay"].value)


if __name__ == "__main__":
  _FL = define_flags()
  cli.app_run(lambda argv: main(argv, _FL))
