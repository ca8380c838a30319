r"""The depth camera's cost: slab ray casting against ``mjx.ray``, and its share of a policy step.

  python -m benchmarks.camera                                   # CPU: 1 and 25 envs, 64^2 and 128^2 pixels
  python -m benchmarks.camera --envs=25,1024 --resolutions=128  # a GPU
  python -m benchmarks.camera --stages=policy --envs=1          # only the policy-step table

Two tables, each timed over ``--repeats`` jitted calls after one compile (compile apart), for ``E``
environments batched with ``jax.vmap``; the functions compared in a table row are called in turn and the
minimum over the calls is reported (the median too, in the JSON), so that load from other processes on a
shared CPU falls on all alike:

  render   the depth + segmentation images of every env's boxes (11 boxes), one ray per pixel:
             slab     ``data.camera.render``: analytic ray / oriented-box slab test, all pixels, box by box
             mjx.ray  ``mujoco.mjx.ray`` per pixel (vmapped over pixels and envs) on the env's MJX model
                      and data: nearest geom and distance; the same pixel rays, so distance = z-depth
           and the largest depth difference between the two (m) as a check that they see the same.
  policy   one policy step's simulation and observation at the env size given (default the quick preset's:
           256 particles, N = 256 points): env.step, observe "surface", observe "camera" at each resolution,
           and the camera's share of a policy step, observe_camera / (env.step + observe_camera) (the
           network, the same for both observations, is left out).

``--out`` also writes the rows as JSON.
"""

from __future__ import annotations

import json
import time

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs
from dense6d_jax.data import camera as camera_lib
from dense6d_jax import hardware
from dense6d_jax.data import observation
from experiments import cli
from mujoco import mjx  # after dense6d_jax, whose import keeps MJX's "Failed to import warp" off the console

_ENVS = flags.DEFINE_list("envs", ["1", "25"], "batch sizes E (environments, vmapped)")
_RES = flags.DEFINE_list("resolutions", ["64", "128"], "square image sizes (pixels a side)")
_PARTICLES = flags.DEFINE_integer("particles", 256, "particle slots (water_dim_range (4, 4) holds 224-256)")
_POINTS = flags.DEFINE_integer("num_points", 256, "N, observation points")
_REPEATS = flags.DEFINE_integer("repeats", 20, "timed calls per row (median)")
_STAGES = flags.DEFINE_list("stages", ["render", "policy"], "tables to run: render, policy")
_OUT = flags.DEFINE_string("out", None, "optional JSON path for the rows")


def _time(fns, *args, repeats: int):
  """Time several functions of the same arguments, interleaved call by call so that load from other
  processes falls on all alike: per function (compile + first call seconds, min seconds, median seconds)
  over `repeats` further calls. The minimum is the figure to read on a shared machine."""
  first = []
  for fn in fns:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first.append(time.perf_counter() - t0)
  times = [[] for _ in fns]
  for _ in range(repeats):
    for i, fn in enumerate(fns):
      t0 = time.perf_counter()
      jax.block_until_ready(fn(*args))
      times[i].append(time.perf_counter() - t0)
  return [(f, float(np.min(t)), float(np.median(t))) for f, t in zip(first, times)]


_STATES = {}


def _states(env, num_envs: int):
  """Reset states of ``num_envs`` envs (keys split from key 0), made once per size (reset compiles slowly)."""
  if num_envs not in _STATES:
    if "reset" not in _STATES:
      _STATES["reset"] = jax.jit(jax.vmap(env.reset))
    _STATES[num_envs] = _STATES["reset"](jax.random.split(jax.random.key(0), num_envs))
  return _STATES[num_envs]


def render_mjx(camera: camera_lib.Camera, model, data):
  """Depth (H, W) and segmentation (H, W) by ``mjx.ray`` from the camera centre along each pixel ray."""
  h, w = camera.height, camera.width
  dirs = jnp.asarray(camera_lib.pixel_rays(camera).reshape(h * w, 3), jnp.float32)
  origin = jnp.asarray(camera.position(), jnp.float32)
  if model.mat_rgba.shape[0] == 0:
    # mjx.ray (mujoco-mjx 3.17.0) indexes mat_rgba[geom_matid] even where geom_matid = -1, which fails on a
    # model without materials (ours): give it one row; geoms without a material never read it.
    model = model.replace(mat_rgba=np.ones((1, 4), np.float32))
  dist, geom = jax.vmap(lambda v: mjx.ray(model, data, origin, v))(dirs)
  hit = geom >= 0
  return jnp.where(hit, dist, 0.0).reshape(h, w), geom.reshape(h, w)


def render_rows(env, num_envs: int, res: int, repeats: int) -> dict:
  cam = camera_lib.Camera(width=res, height=res)
  states = _states(env, num_envs)
  slab = jax.jit(jax.vmap(lambda s: camera_lib.render(cam, env.walls(s))))
  # the env's MJX model with this env's geom sizes (env._model), the state's kinematics
  ray = jax.jit(jax.vmap(lambda s: render_mjx(cam, env._model(s.params), s.data)))
  (c_slab, t_slab, m_slab), (c_ray, t_ray, m_ray) = _time([slab, ray], states, repeats=repeats)
  d_slab, _ = slab(states)
  d_ray, _ = ray(states)
  diff = float(jnp.max(jnp.abs(d_slab - d_ray)))
  return dict(envs=num_envs, pixels=res * res, slab_ms=t_slab * 1e3, mjx_ray_ms=t_ray * 1e3,
              slab_median_ms=m_slab * 1e3, mjx_ray_median_ms=m_ray * 1e3, speedup=t_ray / t_slab,
              slab_compile_s=c_slab, mjx_ray_compile_s=c_ray, max_depth_diff_m=diff)


def policy_rows(env, num_envs: int, resolutions, num_points: int, repeats: int) -> dict:
  states = _states(env, num_envs)
  keys = jax.random.split(jax.random.key(1), num_envs)
  action = jnp.zeros((num_envs, 6), jnp.float32).at[:, 0].set(0.003)
  step = jax.jit(jax.vmap(env.step))
  observes = {"surface": jax.jit(jax.vmap(lambda s, k: observation.observe(env, s, k, num_points)))}
  for res in resolutions:
    cam = camera_lib.Camera(width=res, height=res)
    observes[f"camera{res}"] = jax.jit(jax.vmap(
        lambda s, k, cam=cam: observation.observe(env, s, k, num_points, observation="camera", camera=cam)))
  fns = [lambda s, k: step(s, action)] + list(observes.values())
  timed = _time(fns, states, keys, repeats=repeats)
  t_step = timed[0][1]
  row = dict(envs=num_envs, particles=env.config.num_particles, num_points=num_points, step_ms=t_step * 1e3,
             step_median_ms=timed[0][2] * 1e3)
  for name, (_, t, m) in zip(observes, timed[1:]):
    row[f"{name}_ms"] = t * 1e3
    row[f"{name}_median_ms"] = m * 1e3
    row[f"{name}_share"] = t / (t_step + t)
  return row


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  env_sizes = [int(e) for e in _ENVS.value]
  resolutions = [int(r) for r in _RES.value]
  unknown = set(_STAGES.value) - {"render", "policy"}
  if unknown:
    raise app.UsageError(f"unknown --stages {sorted(unknown)}; choose from render, policy")
  env = envs.make("pour_water", water_dim_range=(4, 4), num_particles=_PARTICLES.value)
  hw = (f"{jax.default_backend()} {jax.devices()[0].device_kind}, host CPU {hardware.cpu_model()} "
        f"({__import__('os').cpu_count()} cores), jax {jax.__version__}")
  print(f"hardware: {hw}")
  print(f"sizes: {_PARTICLES.value} particle slots, N = {_POINTS.value}, 11 boxes; min of "
        f"{_REPEATS.value} interleaved calls after compile")
  out = {"hardware": hw, "render": [], "policy": []}
  if "render" in _STAGES.value:
    print("\nrender (depth + segmentation of every env's boxes), ms per call for E envs")
    print(f"{'E':>6} {'pixels':>7} {'slab':>9} {'mjx.ray':>9} {'ray/slab':>8} {'compile s':>14} {'max |dz| m':>10}")
    for e in env_sizes:
      for r in resolutions:
        row = render_rows(env, e, r, _REPEATS.value)
        out["render"].append(row)
        print(f"{e:>6} {row['pixels']:>7} {row['slab_ms']:>9.2f} {row['mjx_ray_ms']:>9.2f} "
              f"{row['speedup']:>8.1f} {row['slab_compile_s']:>6.1f}/{row['mjx_ray_compile_s']:<7.1f} "
              f"{row['max_depth_diff_m']:>10.1e}", flush=True)
  if "policy" in _STAGES.value:
    print("\npolicy step (ms per call for E envs; share = observe / (env.step + observe))")
    head = f"{'E':>6} {'env.step':>9} {'surface':>9}"
    for r in resolutions:
      head += f" {f'camera{r}':>10} {'share':>6}"
    print(head + f" {'surf. share':>11}")
    for e in env_sizes:
      row = policy_rows(env, e, resolutions, _POINTS.value, _REPEATS.value)
      out["policy"].append(row)
      line = f"{e:>6} {row['step_ms']:>9.2f} {row['surface_ms']:>9.2f}"
      for r in resolutions:
        line += f" {row[f'camera{r}_ms']:>10.2f} {row[f'camera{r}_share']:>6.1%}"
      print(line + f" {row['surface_share']:>11.1%}", flush=True)
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      json.dump(out, f, indent=1)
    print(f"wrote {_OUT.value}")


if __name__ == "__main__":
  cli.app_run(main)
