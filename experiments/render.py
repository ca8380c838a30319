r"""Render a scripted-demonstrator pour headless on the CPU (matplotlib Agg; no OpenGL needed).

  python -m experiments.render --out=pour.gif                       # full config sampling, seed 0
  python -m experiments.render --out=docs/pour.gif --still=docs/pour.png --particles=medium --stride=2
  python -m experiments.render --out=/tmp/p.gif --particles=small --steps=3 --frames_dir=/tmp/frames
  python -m experiments.render --out=/tmp/c.gif --still=/tmp/c.png --particles=small --camera  # + camera
  python -m experiments.render --optimized=results/optimize_pour/demonstrator --config=0 --iterate=-1 \
      --out=/tmp/opt.gif --still=/tmp/opt.png     # an iterate of experiments.optimize_pour, replayed
  python -m experiments.render --observation_figure=docs/figures/observation.png --particles=medium \
      --config=0 --step=61                      # the policy's input, validation configuration 0
  python -m experiments.render --run=runs/quick_flow_s0 --config=3 --out=/tmp/flow.gif --still=/tmp/flow.png
  python -m experiments.render --run=runs/quick_flow_s0 --config=3 --demonstrator --out=/tmp/demo.gif

Each frame: side view (x-z, the pouring plane) and a 3/4 3D view; walls are the env's colliders
(``env.walls``, oriented boxes), particles coloured in the pouring box / in the target / spilled (the
env's own tests, ``env.water_in_boxes``); the title has the policy step and the metrics. ``--out`` ending in
.mp4 needs imageio-ffmpeg. ``--still`` also writes one frame as PNG (``--still_step``; default mid-pour:
the first frame with < 70% of the water left in the pouring box).

``--optimized=DIR`` replays, open loop, the action sequence of one iterate (``--iterate``; 0 = the start, -1 =
the last) of one sequence (``--config``, its row in the record: configuration x start x learning rate) that ``experiments.optimize_pour`` wrote
into DIR, on that record's env and validation configuration, instead of running the demonstrator.

``--run=WORKDIR`` pours validation configuration ``--config`` of that training run (its dataset's validation
configurations, its env) with the run's trained policy (seed ``--seed_index``, latest checkpoint, what its
evaluation rolls out: the same per-episode key, observation and head), or with ``--demonstrator`` the scripted
demonstrator on the same configuration; the log prints the run's recorded outcome of that episode beside the
replay's. A single rollout is another XLA program than the batched evaluation: it equals it to round-off, which
a closed loop with the move rules can amplify until the episode ends otherwise (results/runs/quick_2026-12-24/).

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
  """(env, params, (act, init), title, num_steps, recorded success or None) for validation configuration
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
    return env, ep["params"], None, f"scripted demonstrator, {where}", steps, None
  step_keys = jax.random.split(ep["key"], steps)  # as evaluate.rollout splits them

  def act(env_state, t):
    return policy_fn(variables, env_state, step_keys[t]), t + 1

  recorded = trace_episode.recorded_success(workdir, "validation", cfg.num_seeds, seed_index, config)
  title = f"{cfg.head} ({cfg.preset} preset, epoch {ep['epoch']}, seed {cfg.seeds[seed_index]}), {where}"
  return env, ep["params"], (act, lambda env_state: jnp.zeros((), jnp.int32)), title, steps, recorded


def render(out: str, *, particles: str = "full", seed: int = 0, steps: int | None = None, stride: int = 1,
           fps: float = 10.0, still: str | None = None, still_step: int | None = None,
           frames_dir: str | None = None, npz: str | None = None, env_overrides: dict | None = None,
           camera: bool = False, optimized: str | None = None, config: int = 0, iterate: int = -1,
           run: str | None = None, seed_index: int = 0, demonstrator: bool = False, log=print) -> dict:
  """Run the demonstrator on the config sampled from ``seed`` (or, with ``optimized``, replay an optimiser's
  iterate: ``optimized_episode``) and write the animation (and still).

  Returns a summary dict: frames drawn, final metrics, record / draw seconds, the still frame's step,
  and ``recording`` (the ``viz.record_pour`` arrays).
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
  if optimized:
    env, params, policy, title, length = optimized_episode(optimized, config, iterate)
    steps = length if steps is None else min(int(steps), length)
  elif run:
    env, params, policy, title, length, recorded = run_episode(run, config, seed_index, demonstrator)
    steps = length if steps is None else min(int(steps), length)
  else:
    env = envs.make("pour_water", **{**PARTICLES[particles], **(env_overrides or {})})
    params = env.sample_params(jax.random.key(seed))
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
  if npz:
    viz.pour.write_npz(npz, rec)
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
  return dict(frames=len(images), performance=float(rec["performance"][-1]),
              spilled=float(rec["spilled"][-1]), in_tool=float(rec["in_tool"][-1]), record_s=t_rec,
              draw_s=t_draw, still_step=s, particles=n_valid, recording=rec)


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
                                 "work directory with its trained policy (as its evaluation does).", **fv),
      "seed_index": flags.DEFINE_integer("seed_index", 0, "With --run: which of the run's seeds.", **fv),
      "demonstrator": flags.DEFINE_boolean("demonstrator", False, "With --run: the scripted demonstrator on "
                                           "that configuration instead of the policy.", **fv),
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
  if fl["observation_figure"].value:
    observation_figure(fl["observation_figure"].value, particles=fl["particles"].value, config=fl["config"].value,
                       step=fl["step"].value, env_overrides=overrides)
    return
  render(fl["out"].value, particles=fl["particles"].value, seed=fl["seed"].value, steps=fl["steps"].value,
         stride=fl["stride"].value, fps=fl["fps"].value, still=fl["still"].value,
         still_step=fl["still_step"].value, frames_dir=fl["frames_dir"].value, npz=fl["npz"].value,
         env_overrides=overrides, camera=fl["camera"].value, optimized=fl["optimized"].value,
         config=fl["config"].value, iterate=fl["iterate"].value, run=fl["run"].value,
         seed_index=fl["seed_index"].value, demonstrator=fl["demonstrator"].value)


if __name__ == "__main__":
  _FL = define_flags()
  cli.app_run(lambda argv: main(argv, _FL))
