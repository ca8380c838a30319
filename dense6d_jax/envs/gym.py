"""Gymnasium interface to pour_water: a `gymnasium.vector.VectorEnv` over the batched, jitted environment.

Install the extra: ``pip install -e ".[gym]"`` (gymnasium 1.x).

  from dense6d_jax.envs import gym as pour_gym
  envs = pour_gym.PourWaterVectorEnv(8, num_points=256, water_dim_range=(4, 4), num_particles=256)
  obs, info = envs.reset(seed=0)            # obs: {"points" (8, N, 3), "classes" (8, N, 3), "mask" (8, N)}
  obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())

One `step` is one jitted program for all environments (``jax.vmap`` of `PourWater.step` and
`observation.observe`); the host sees the batch once per policy step. Conventions:

* observation: `observation.observe`'s segmented cloud as a ``Dict`` space: ``points`` (N, 3) float32 world frame
  (metres, z up; point 0 the pivot; bounded by the fluid domain), ``classes`` (N, 3) float32 one-hot
  ``[tool, target, water]``, ``mask`` (N,) bool. A fresh subsample every step: step t of env i observes with
  ``fold_in(obs_keys[i], t)``, the keys fixed per episode. ``observation="surface"`` (the default: points fixed
  on every wall) or ``"camera"`` (ToolFlowNet's depth camera, ``camera_width`` x ``camera_height`` pixels).
* task: any `pour_water.Config` field as an override, e.g. ``dof=6`` for SoftGym's PourWater6D (its tilted start).
  `PourWaterVectorEnv.paper` is the seed paper's task and observation, the ``paper`` collection preset's
  (`collect.PRESETS["paper"]`: PourWater6D, the 128 x 128 depth camera, N = 2000, 100-step episodes), registered
  as ``"dense6d_jax/PourWaterPaper-v0"``.
* action: per policy step, SoftGym's bounds (``translation_bound``, ``rotation_bound`` x ``action_repeat``).
  ``dof=3``: the 3-vector ``(dx, dz, dtheta)`` of SoftGym's PourWater (its ``(dx, dy, dtheta)`` with our z up;
  dtheta about +y, positive tilts the box toward the target); ``dof=6``: the env's full 6-vector ``(t, r)``.
  `full_action` maps a 3-DoF action to the env's 6-vector and `from_full_action` back.
* reward: the change of ``performance`` over the policy step (SoftGym's ``delta_reward``), 0 on a reset step.
* termination: never (the task has no terminal state); ``truncated`` is True on the ``episode_length``-th step
  (SoftGym ends its episodes there by a time limit).
* autoreset: ``AutoresetMode.NEXT_STEP`` (Gymnasium's default): the `step` call after a truncation starts new
  episodes (new configurations from the key stream), ignores the actions and returns the first observations
  with reward 0, terminated and truncated False. All environments truncate together (every episode has
  ``episode_length`` steps and `reset` starts them all), so they are reset together, in one batched call.
* info: the env's metrics of every environment, each a (num_envs,) array: ``performance``, ``spilled``,
  ``in_tool``, ``success`` (1.0 above ``success_threshold``), ``rejected`` (1.0 if the env refused any simulator
  step of the move), ``overflow``, ``nan_action``, ``nan``; SoftGym's rejection by rule with
  ``rejection_rules=True``.
* arrays: NumPy by default (read-only views of the device arrays on the CPU, a device-to-host copy on a GPU);
  ``array_backend="jax"`` gives the JAX arrays; ``array_backend="torch"`` hands observations, rewards and infos
  to PyTorch through DLPack (``torch.from_dlpack``, on the JAX arrays' device) and takes torch actions the same
  way. Nothing done to a returned array changes the env: observations and rewards are the step's own buffers,
  which the env never reads again (NumPy's read-only views, torch's zero-copy tensors), and infos are copies of
  the env state's metrics in every backend (writing a torch info, or deleting a JAX one, leaves the state as it was).
* spaces print one line per key: shape, dtype and the bounds (a scalar when uniform, the last axis' vector when
  every point shares it).
* render: ``render_mode="rgb_array"``: one (H, W, 3) uint8 image per environment (`viz.draw_frame`: side view and
  3/4 view; needs matplotlib, the ``viz`` extra), with the view fixed over an episode.

`PourWaterEnv` is the single-environment `gymnasium.Env` view (one environment, no autoreset, NumPy), for
libraries that take a `gymnasium.Env` and for `gymnasium.utils.env_checker.check_env`. Both are registered as
``"dense6d_jax/PourWater-v0"`` and, with the paper's settings, ``"dense6d_jax/PourWaterPaper-v0"``
(`gymnasium.make` / `gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`).
"""

from __future__ import annotations

from typing import Any

try:
  import gymnasium
  from gymnasium import spaces
  from gymnasium.vector import AutoresetMode, VectorEnv
  from gymnasium.vector.utils import batch_space
except ImportError as err:  # gymnasium is the optional "gym" extra
  raise ImportError('dense6d_jax.envs.gym needs gymnasium 1.x: pip install -e ".[gym]" '
                    '(or pip install "gymnasium>=1.0,<2")') from err
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import envs as envs_lib
from dense6d_jax.data import camera as camera_lib
from dense6d_jax.data import collect
from dense6d_jax.data import observation as obs_lib

ENV_ID = "dense6d_jax/PourWater-v0"
PAPER_ENV_ID = "dense6d_jax/PourWaterPaper-v0"  # `PourWaterVectorEnv.paper`'s settings
ARRAY_BACKENDS = ("numpy", "jax", "torch")
# The components of the env's 6-vector (t_x, t_y, t_z, r_x, r_y, r_z) a 3-DoF action sets: (dx, dz, dtheta).
DOF3_COMPONENTS = (0, 2, 4)


def full_action(action) -> jax.Array:
  """The env's 6-vector(s) ``(..., 6)`` of 3-DoF action(s) ``(..., 3)`` ``(dx, dz, dtheta)``."""
  action = jnp.asarray(action, jnp.float32)
  return jnp.zeros(action.shape[:-1] + (6,), jnp.float32).at[..., DOF3_COMPONENTS].set(action)


def from_full_action(action) -> jax.Array:
  """The 3-DoF action(s) ``(..., 3)`` of env 6-vector(s) ``(..., 6)`` (drops t_y, r_x, r_z, which the 3-DoF env
  ignores)."""
  return jnp.asarray(action, jnp.float32)[..., DOF3_COMPONENTS]


def paper_settings() -> dict[str, Any]:
  """`PourWaterVectorEnv`'s arguments for the seed paper's task and observation: those of the ``paper`` demo
  collection preset (`collect.PRESETS["paper"]`, the data the ``paper`` training preset trains on): its env config
  (PourWater6D), episode length, N, points per wall, observation ("camera") and camera size."""
  data = collect.PRESETS["paper"]
  return dict(config=data.env, episode_length=data.num_steps, num_points=data.num_points,
              points_per_wall=data.points_per_wall, observation=data.observation, camera_width=data.camera_width,
              camera_height=data.camera_height)


# ---------------------------------------------------------------------- spaces that print in short
def _bound_repr(bound: np.ndarray) -> str:
  """A Box bound in short: the scalar when uniform, the last axis' vector when every leading index shares it
  (it broadcasts to the shape), else its range ``min..max``."""
  def num(x):
    return str(bool(x)) if bound.dtype == np.bool_ else f"{x:.6g}"
  flat = bound.reshape(-1, bound.shape[-1]) if bound.ndim else bound.reshape(1, 1)
  if (flat == flat.flat[0]).all():
    return num(flat.flat[0])
  if (flat == flat[0]).all():
    return "[" + ", ".join(num(x) for x in flat[0]) + "]"
  return f"{num(flat.min())}..{num(flat.max())}"


class _Box(spaces.Box):
  """A `spaces.Box` whose repr is one short line (Box's own prints every element of a non-uniform bound)."""

  def __repr__(self) -> str:
    return f"Box({_bound_repr(self.low)}, {_bound_repr(self.high)}, {self.shape}, {self.dtype})"


class _Dict(spaces.Dict):
  """A `spaces.Dict` printed one line per key."""

  def __repr__(self) -> str:
    return "Dict(\n" + "".join(f"  {k!r}: {s!r},\n" for k, s in self.spaces.items()) + ")"


def _short(space):
  """``space`` (a Box or a Dict of Boxes) as the short-printing classes, with the same bounds."""
  if isinstance(space, spaces.Dict):
    return _Dict({k: _short(s) for k, s in space.spaces.items()})
  return _Box(space.low, space.high, dtype=space.dtype)


class PourWaterVectorEnv(VectorEnv):
  """``num_envs`` pour-water environments stepped together (see the module docstring for the conventions).

  Args:
    num_envs: environments (>= 1).
    config: a `pour_water.Config` (default: its defaults); ``overrides`` replace its fields as
      ``envs.make("pour_water", config, **overrides)`` does (e.g. ``num_particles=256, water_dim_range=(4, 4)``;
      ``dof=6``: SoftGym's PourWater6D, 6-vector actions and its tilted start).
    num_points: N, observation points per environment, the pivot included (>= 1).
    points_per_wall: surface candidates per wall ("surface" only).
    observation: `observation.OBSERVATIONS`: "surface" (the default) or "camera" (the depth camera).
    camera_width, camera_height: the camera's image size in pixels ("camera" only).
    array_backend: "numpy" (default), "jax" or "torch" (DLPack; needs torch installed).
    render_mode: None or "rgb_array".

  `PourWaterVectorEnv.paper(num_envs, **kwargs)` builds one with the ``paper`` collection preset's task and
  observation (`paper_settings`).

  Attributes: ``env`` (the `PourWater`), ``state`` (the batched env state after the last call; read it, e.g. for
  the scripted demonstrator, but do not replace it), ``params`` (the batched `TaskParams` of the episodes),
  ``obs_keys`` (the episodes' observation keys), ``observe_kwargs`` (`observation.observe`'s mode arguments).
  """

  # render_fps: one policy step of the default config (dt * action_repeat = 0.08 s); each instance sets its own.
  metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"], "render_fps": 12.5}

  def __init__(self, num_envs: int = 1, config=None, *, num_points: int = obs_lib.DEFAULT_NUM_POINTS,
               points_per_wall: int = obs_lib.DEFAULT_POINTS_PER_WALL,
               observation: str = obs_lib.DEFAULT_OBSERVATION, camera_width: int = camera_lib.DEFAULT_WIDTH,
               camera_height: int = camera_lib.DEFAULT_HEIGHT, array_backend: str = "numpy",
               render_mode: str | None = None, **overrides):
    super().__init__()
    if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
      raise ValueError(f"PourWaterVectorEnv: num_envs must be an integer >= 1, got {num_envs!r}")
    if not isinstance(num_points, (int, np.integer)) or num_points < 1:
      raise ValueError(f"PourWaterVectorEnv: num_points must be an integer >= 1 (point 0 is the pivot), "
                       f"got {num_points!r}")
    if array_backend not in ARRAY_BACKENDS:
      raise ValueError(f"PourWaterVectorEnv: unknown array_backend {array_backend!r}; valid: {ARRAY_BACKENDS}")
    if render_mode not in (None, "rgb_array"):
      raise ValueError(f"PourWaterVectorEnv: render_mode must be None or 'rgb_array', got {render_mode!r}")
    self.observe_kwargs = obs_lib.observe_kwargs(observation, camera_width, camera_height)
    self._torch = None
    if array_backend == "torch":
      try:
        import torch  # optional: only the torch hand-over needs it
      except ImportError as err:
        raise ImportError("PourWaterVectorEnv(array_backend='torch') needs PyTorch (pip install torch)") from err
      self._torch = torch
    self.env = envs_lib.make("pour_water", config, **overrides)
    c = self.env.config
    self.num_envs = int(num_envs)
    self.num_points = int(num_points)
    self.points_per_wall = int(points_per_wall)
    self.array_backend = array_backend
    self.render_mode = render_mode
    self.metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"],
                     "render_fps": 1.0 / (c.dt * c.action_repeat)}

    n = self.num_points
    lo = np.broadcast_to(np.asarray(c.pbf.domain_lo, np.float32), (n, 3))
    hi = np.broadcast_to(np.asarray(c.pbf.domain_hi, np.float32), (n, 3))
    self.single_observation_space = _Dict({
        "points": _Box(lo, hi, dtype=np.float32),
        "classes": _Box(0.0, 1.0, (n, obs_lib.NUM_CLASSES), dtype=np.float32),
        "mask": _Box(0, 1, (n,), dtype=np.bool_),
    })
    bound = np.array([c.translation_bound] * 3 + [c.rotation_bound] * 3, np.float32) * c.action_repeat
    if c.dof == 3:
      bound = bound[list(DOF3_COMPONENTS)]
    self.single_action_space = _Box(-bound, bound, dtype=np.float32)
    self.observation_space = _short(batch_space(self.single_observation_space, self.num_envs))
    self.action_space = _short(batch_space(self.single_action_space, self.num_envs))

    self._build()
    # Every array entering the jitted programs is committed to this device: a torch action through DLPack
    # arrives committed, and a program called with committed and uncommitted inputs in turn compiles twice.
    self._device = next(iter(jnp.zeros(()).devices()))  # JAX's default device
    self._key = None
    self.state = None
    self.params = None
    self._obs_keys = None
    self._steps = np.zeros(self.num_envs, np.int64)
    self._autoreset = np.zeros(self.num_envs, bool)
    self._views = {}  # env -> (lo, hi) of its rendered view, for the current episode

  @classmethod
  def paper(cls, num_envs: int = 1, **kwargs) -> "PourWaterVectorEnv":
    """The ``paper`` collection preset's task and observation (`paper_settings`: PourWater6D, ToolFlowNet's
    128 x 128 depth camera, N = 2000, 100-step episodes); ``kwargs`` replace any of them or add env overrides,
    e.g. ``num_points=256, num_particles=256, water_dim_range=(4, 4)`` (a ``config`` replaces PourWater6D's
    whole config)."""
    return cls(num_envs, **{**paper_settings(), **kwargs})

  @property
  def obs_keys(self) -> jax.Array | None:
    """(num_envs,) keys of this episode's observation subsamples: step t of env i observes
    ``observation.observe(env, state_i, jax.random.fold_in(obs_keys[i], t), ...)``."""
    return self._obs_keys

  # ------------------------------------------------------------------ the jitted programs
  def _build(self):
    env, c = self.env, self.env.config
    n, ppw, mode = self.num_points, self.points_per_wall, self.observe_kwargs

    def observe(states, keys):  # per env: fold the policy step into the episode's key
      step_keys = jax.vmap(jax.random.fold_in)(keys, states.step)
      obs = jax.vmap(lambda st, k: obs_lib.observe(env, st, k, n, ppw, **mode))(states, step_keys)
      return {"points": obs.points, "classes": obs.classes, "mask": obs.mask}

    def reset(params, obs_keys):
      states = jax.vmap(env.reset_from_params)(params)
      return states, observe(states, obs_keys)

    def step(states, actions, obs_keys):
      a6 = full_action(actions) if c.dof == 3 else actions
      new = jax.vmap(env.step)(states, a6)
      reward = new.metrics["performance"] - states.metrics["performance"]
      return new, observe(new, obs_keys), reward

    def snapshot(states):  # what viz.draw_frame reads, per env
      in_target, in_tool = jax.vmap(env.water_in_boxes)(states)
      pivot, rot = jax.vmap(env.tool_pose)(states)
      walls = states.walls
      m = states.metrics
      return dict(pos=states.fluid.pos, region=jnp.where(in_tool, 0, jnp.where(in_target, 1, 2)).astype(jnp.int8),
                  valid=states.fluid.valid, wall_center=walls.center, wall_rot=walls.rot, wall_half=walls.half_size,
                  wall_owner=walls.owner, wall_valid=walls.valid, pivot=pivot, tool_rot=rot,
                  performance=m["performance"], spilled=m["spilled"], in_tool=m["in_tool"], step=states.step)

    self._sample_fn = jax.jit(jax.vmap(env.sample_params))
    self._reset_fn = jax.jit(reset)
    self._step_fn = jax.jit(step)
    self._snapshot_fn = jax.jit(snapshot)

  # ------------------------------------------------------------------ array hand-over
  def _out(self, tree, env_owned: bool = False):
    """``tree``'s arrays in the array backend. ``env_owned``: buffers the env reads again (its state's metrics),
    handed out as copies: a torch tensor through DLPack aliases its JAX buffer and is writable, a JAX array can
    be deleted or donated, and NumPy's array may be the JAX array's own cached host copy."""
    if self.array_backend == "numpy":
      return jax.tree.map(np.array if env_owned else np.asarray, tree)
    if self.array_backend == "torch":
      to_torch = self._torch.from_dlpack
      return jax.tree.map((lambda x: to_torch(x).clone()) if env_owned else to_torch, tree)
    return jax.tree.map(jnp.copy, tree) if env_owned else tree

  def _flags(self, flags: np.ndarray):
    if self.array_backend == "torch":
      return self._torch.from_numpy(flags)
    return jnp.asarray(flags) if self.array_backend == "jax" else flags

  def _actions(self, actions) -> jax.Array:
    if self._torch is not None and isinstance(actions, self._torch.Tensor):
      actions = jnp.from_dlpack(actions.detach().contiguous())
    shape = (self.num_envs,) + self.single_action_space.shape
    dtype = getattr(actions, "dtype", None)
    actions = jnp.asarray(actions)
    if actions.shape != shape:
      raise ValueError(f"PourWaterVectorEnv.step: actions must have shape {shape} (num_envs, "
                       f"{'(dx, dz, dtheta)' if self.env.config.dof == 3 else '(t_x, t_y, t_z, r_x, r_y, r_z)'}), "
                       f"got {actions.shape}")
    if not jnp.issubdtype(actions.dtype, jnp.floating):
      raise ValueError(f"PourWaterVectorEnv.step: actions must be floats, got dtype {dtype}")
    return jax.device_put(actions.astype(jnp.float32), self._device)

  # ------------------------------------------------------------------ reset / step
  def _fresh(self, params=None):
    """New episodes for every env: (states, obs, obs_keys); configurations sampled from the key stream
    unless ``params`` (batched TaskParams) are given."""
    self._key, k_params, k_obs = jax.random.split(self._key, 3)
    if params is None:
      params = self._sample_fn(jax.random.split(k_params, self.num_envs))
    params = jax.device_put(params, self._device)
    obs_keys = jax.random.split(k_obs, self.num_envs)
    states, obs = self._reset_fn(params, obs_keys)
    return states, obs, obs_keys

  def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
    """New episodes for all environments. ``seed`` restarts the key stream (configurations and observation
    subsamples); ``options={"params": TaskParams}`` (batched, leading dim num_envs) sets the configurations of
    these episodes (later autoresets sample from the key stream). Returns (obs, info)."""
    super().reset(seed=seed)
    options = dict(options or {})
    params = options.pop("params", None)
    if options:
      raise ValueError(f"PourWaterVectorEnv.reset: unknown option(s) {sorted(options)}; valid: ['params']")
    if seed is not None:
      self._key = jax.device_put(jax.random.PRNGKey(seed), self._device)
    elif self._key is None:
      self._key = jax.device_put(jax.random.PRNGKey(self.np_random.integers(0, 2**31 - 1)), self._device)
    if params is not None:
      lead = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree.leaves(params)}
      if lead != {self.num_envs}:
        raise ValueError(f"PourWaterVectorEnv.reset: options['params'] must be TaskParams batched over "
                         f"num_envs={self.num_envs} (leading dims {sorted(lead, key=str)})")
    self.state, obs, self._obs_keys = self._fresh(params)
    self.params = self.state.params
    self._steps[:] = 0
    self._autoreset[:] = False
    self._views = {}
    return self._out(obs), self._out(dict(self.state.metrics), env_owned=True)

  def _advance(self, actions, autoreset: bool):
    if self.state is None:
      raise RuntimeError("PourWaterVectorEnv.step: call reset() first")
    actions = self._actions(actions)
    # Every episode has episode_length steps and reset() starts them all, so the batch moves in lockstep: the
    # environments truncate, and are reset, together.
    if autoreset and self._autoreset.any():
      states, obs, self._obs_keys = self._fresh()
      reward = jnp.zeros(self.num_envs, jnp.float32)
      self._steps[:] = 0
      self._views = {}
    else:
      states, obs, reward = self._step_fn(self.state, actions, self._obs_keys)
      self._steps += 1
    self.state, self.params = states, states.params
    truncated = self._steps >= self.env.config.episode_length
    terminated = np.zeros(self.num_envs, bool)
    self._autoreset = truncated | terminated
    return (self._out(obs), self._out(reward), self._flags(terminated), self._flags(truncated),
            self._out(dict(states.metrics), env_owned=True))

  def step(self, actions):
    """One policy step of every environment: (obs, reward, terminated, truncated, info); NEXT_STEP autoreset."""
    return self._advance(actions, autoreset=True)

  # ------------------------------------------------------------------ render
  def render(self):
    """One (H, W, 3) uint8 image per environment (a tuple), ``render_mode="rgb_array"`` only."""
    if self.render_mode != "rgb_array":
      raise ValueError(f"PourWaterVectorEnv.render needs render_mode='rgb_array' (got {self.render_mode!r})")
    if self.state is None:
      raise RuntimeError("PourWaterVectorEnv.render: call reset() first")
    from dense6d_jax import viz  # matplotlib (the viz extra) is needed only to draw
    snap = jax.device_get(self._snapshot_fn(self.state))
    frames = []
    for i in range(self.num_envs):
      rec = {k: (np.asarray(v[i]) if k in ("valid", "wall_half", "wall_owner", "wall_valid")
                 else np.asarray(v[i])[None]) for k, v in snap.items()}
      if i not in self._views:  # the view is fixed from the first frame drawn in an episode
        self._views[i] = _view_limits(rec, jax.tree.map(lambda x: np.asarray(x)[i], self.params))
      frames.append(viz.draw_frame(rec, 0, self._views[i]))
    return tuple(frames)

  def close_extras(self, **kwargs):
    self.state = None


def _view_limits(rec, params):
  """`viz.frame_limits` of one frame, its top raised to leave room for the pouring box carried over the
  target's rim (rim + box height + 15 cm)."""
  from dense6d_jax import viz
  lo, hi = viz.frame_limits(rec)
  rim = params.target_size[2] + params.target_wall
  hi[2] = max(hi[2], float(rim + params.box_size[2] + params.box_wall + 0.15))
  return lo, hi


class PourWaterEnv(gymnasium.Env):
  """One pour-water environment as a `gymnasium.Env` (NumPy arrays, no autoreset: call `reset` after
  ``truncated``). Same arguments, spaces and conventions as `PourWaterVectorEnv` with ``num_envs=1``; ``state``
  and ``params`` keep the leading batch dim of 1; ``options={"params": ...}`` takes unbatched TaskParams."""

  metadata = {"render_modes": ["rgb_array"], "render_fps": 12.5}  # gymnasium.make reads the class's

  def __init__(self, config=None, *, num_points: int = obs_lib.DEFAULT_NUM_POINTS,
               points_per_wall: int = obs_lib.DEFAULT_POINTS_PER_WALL, observation: str = obs_lib.DEFAULT_OBSERVATION,
               camera_width: int = camera_lib.DEFAULT_WIDTH, camera_height: int = camera_lib.DEFAULT_HEIGHT,
               render_mode: str | None = None, **overrides):
    self.vector = PourWaterVectorEnv(1, config, num_points=num_points, points_per_wall=points_per_wall,
                                     observation=observation, camera_width=camera_width,
                                     camera_height=camera_height, render_mode=render_mode, **overrides)
    self.env = self.vector.env
    self.observation_space = self.vector.single_observation_space
    self.action_space = self.vector.single_action_space
    self.metadata = {k: v for k, v in self.vector.metadata.items() if k != "autoreset_mode"}
    self.render_mode = render_mode

  @classmethod
  def paper(cls, **kwargs) -> "PourWaterEnv":
    """`PourWaterVectorEnv.paper`'s settings, one environment."""
    return cls(**{**paper_settings(), **kwargs})

  @property
  def state(self):
    return self.vector.state

  @property
  def params(self):
    return self.vector.params

  @staticmethod
  def _first(tree):
    return {k: v[0] for k, v in tree.items()}

  def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
    super().reset(seed=seed)
    options = dict(options or {})
    if "params" in options:
      options["params"] = jax.tree.map(lambda x: jnp.asarray(x)[None], options["params"])
    if seed is None and self.vector._key is None:
      seed = int(self.np_random.integers(0, 2**31 - 1))
    obs, info = self.vector.reset(seed=seed, options=options)
    return self._first(obs), self._first(info)

  def step(self, action):
    action = np.asarray(action)
    if action.shape != self.action_space.shape:
      raise ValueError(f"PourWaterEnv.step: action must have shape {self.action_space.shape}, got {action.shape}")
    obs, reward, terminated, truncated, info = self.vector._advance(action[None], autoreset=False)
    return self._first(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), self._first(info)

  def render(self):
    return self.vector.render()[0]

  def close(self):
    self.vector.close()


gymnasium.register(ENV_ID, entry_point=PourWaterEnv, vector_entry_point=PourWaterVectorEnv)
gymnasium.register(PAPER_ENV_ID, entry_point=PourWaterEnv, vector_entry_point=PourWaterVectorEnv,
                   kwargs=paper_settings())

__all__ = ["ARRAY_BACKENDS", "DOF3_COMPONENTS", "ENV_ID", "PAPER_ENV_ID", "PourWaterEnv", "PourWaterVectorEnv",
           "from_full_action", "full_action", "paper_settings"]
