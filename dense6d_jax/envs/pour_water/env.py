"""PourWater: a kinematic pouring box (MJX mocap body) pours PBF water into a static target box.

z is up, the target sits at +x. One policy step = ``action_repeat`` simulator steps of ``dt`` seconds,
each split into ``substeps`` PBF substeps. Pure single-environment functions; batch with ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from dense6d_jax import overrides as overrides_lib
from dense6d_jax import sim
from dense6d_jax.envs.pour_water import _geometry, _scene, _start

# The rules a move must pass (SoftGym's rejection), in the order `PourWater._rules` returns them. With
# ``Config.rejection_rules`` the metrics hold ``"rejected_" + name`` for each: the move was refused because
# the box would go below the ground, leave the fluid domain, or overlap the target box.
REJECTION_RULES = ("ground", "domain", "target")


def _moved_pose(pivot, quat, inc):
  """The mocap pose (pivot (3,), unit quaternion (4,)) after one simulator-step increment inc (6,)."""
  new_pivot = pivot + inc[:3]
  new_quat = _geometry.quat_mul(_geometry.quat_from_rotvec(inc[3:]), quat)
  return new_pivot, new_quat / jnp.linalg.norm(new_quat)


@dataclasses.dataclass(frozen=True)
class Config:
  """PourWater settings (static). Lengths in metres, times in seconds, angles in radians."""
  dof: int = 3                       # 3: (t_x, t_z, r_y) only; 6: full 6D delta
  num_particles: int = 4000          # particle cap P (>= largest count the dim range can sample)
  water_dim_range: tuple[int, int] = (4, 10)   # SoftGym dim_x, dim_z (ours: x, y), inclusive
  max_fill: float = 0.7              # pouring box is made tall enough that the water fills <= this
  dt: float = 0.01                   # simulator step
  substeps: int = 2
  action_repeat: int = 8
  episode_length: int = 100
  settle_steps: int = 100            # simulator steps of settling inside reset
  translation_bound: float = 0.01    # per simulator step (SoftGym)
  rotation_bound: float = 0.015      # per simulator step (SoftGym)
  success_threshold: float = 0.75
  # The water: the PBF solver's settings (sim.PBFParams, FleX's as SoftGym uses them), with cohesion 0.6 on the
  # tensile side of the constraint (the solver alone has none). neighbour_search may also be "auto" here:
  # "all_pairs" when num_particles <= all_pairs_max_particles, else "grid". The default stays "grid" until a
  # GPU benchmark shows all-pairs faster there (BUILD_NOTES "Simulator speed"); on the 2-core CPU at 256
  # particles it was 1.35x faster at 25 envs and 0.8x at 1 env. unroll_walls=False: a fori_loop over walls,
  # same results, ~2x shorter CPU compile.
  pbf: sim.PBFParams = sim.PBFParams(cohesion=0.6)
  all_pairs_max_particles: int = 1024
  # The pouring box's workspace (the move rule "domain"): every corner of its hull stays within x, y in
  # [workspace_lo, workspace_hi[:2]] and below z = workspace_hi[2]. Kept apart from the fluid domain
  # (pbf.domain_lo/hi, metres larger on every side), so water thrown or slid out to the domain's faces is out of
  # the box's reach and never counted in a box again (benchmarks.robustness). These are the bounds the box had
  # when they were the fluid domain less 5 cm.
  workspace_lo: tuple[float, float] = (-0.95, -0.95)
  workspace_hi: tuple[float, float, float] = (2.45, 0.95, 1.95)
  # True: metrics also say which rule rejected a move (REJECTION_RULES). Off by default:
  # it changes the compiled step, and every recorded demo set and run was made without it.
  rejection_rules: bool = False
  # The box's pose when the episode starts: "upright" on the ground (SoftGym's PourWater), "tilted" (SoftGym's
  # PourWater6D: the water settles upright on the ground, then the box is raised, shifted along y and tilted
  # about x and z, see _start.py), or "auto": "tilted" when dof == 6, else "upright".
  initial_pose: str = "auto"

  def start_tilted(self) -> bool:
    return self.initial_pose == "tilted" or (self.initial_pose == "auto" and self.dof == 6)

  def neighbour_mode(self) -> str:
    if self.pbf.neighbour_search != "auto":
      return self.pbf.neighbour_search
    return "all_pairs" if self.num_particles <= self.all_pairs_max_particles else "grid"

  def max_water(self) -> int:
    hi = self.water_dim_range[1]
    return hi * hi * 4 * hi

  def pbf_params(self) -> sim.PBFParams:
    """The solver's settings as the env runs them (neighbour_search "auto" resolved)."""
    return dataclasses.replace(self.pbf, neighbour_search=self.neighbour_mode())

  def replace(self, **overrides) -> "Config":
    """This config with `overrides` ({field: value}) set, as `envs.make("pour_water", **overrides)` takes
    them: env fields, `pbf=PBFParams(...)` or `pbf={...}`, and the PBF settings also by their own names
    (`unroll_walls=False`, the form the datasets' meta.json records). Unknown name -> ValueError listing the
    valid ones."""
    own = {f.name for f in dataclasses.fields(self)}
    solver = {f.name for f in dataclasses.fields(sim.PBFParams)}
    unknown = sorted(set(overrides) - own - solver)
    if unknown:
      raise ValueError(f"pour_water: unknown config field(s) {unknown}; valid fields: {sorted(own)} and the PBF "
                       f"settings {sorted(solver)}")
    pbf = overrides.get("pbf", {})
    pbf = overrides_lib.to_dict(pbf) if dataclasses.is_dataclass(pbf) else dict(pbf)
    pbf.update({k: v for k, v in overrides.items() if k in solver})
    env = {k: v for k, v in overrides.items() if k in own and k != "pbf"}
    if pbf:
      env["pbf"] = pbf
    return overrides_lib.from_dict(self, env)

  def overrides(self) -> dict[str, Any]:
    """The settings that differ from the defaults, as `replace` takes them (the PBF settings by their own
    names; JSON-ready). `Config().replace(**c.overrides()) == c`."""
    out = overrides_lib.changed(self)
    out.update(out.pop("pbf", {}))
    return out

  def validate(self) -> "Config":
    lo, hi = self.water_dim_range
    checks = {
        "dof": self.dof in (3, 6),
        "initial_pose": self.initial_pose in ("auto", "upright", "tilted"),
        "water_dim_range": 2 <= lo <= hi <= 16,
        "max_fill": 0.1 <= self.max_fill <= 0.95,
        "dt": 0 < self.dt <= 0.05,
        "substeps": self.substeps >= 1,
        "action_repeat": self.action_repeat >= 1,
        "episode_length": self.episode_length >= 1,
        "settle_steps": self.settle_steps >= 0,
        "translation_bound": self.translation_bound > 0,
        "rotation_bound": self.rotation_bound > 0,
        "success_threshold": 0 <= self.success_threshold <= 1,
        "pbf.rest_distance": 0.002 <= self.pbf.rest_distance <= 0.1,
        "pbf.neighbour_search": self.pbf.neighbour_search in ("auto", *sim.NEIGHBOUR_SEARCHES),
        "all_pairs_max_particles": self.all_pairs_max_particles >= 0,
        "pbf.domain_lo": all(d >= c - h for d, c, h in zip(self.pbf.domain_lo[:2], _scene.GROUND_CENTER, _scene.GROUND_HALF)),
        "pbf.domain_hi": all(d <= c + h for d, c, h in zip(self.pbf.domain_hi[:2], _scene.GROUND_CENTER, _scene.GROUND_HALF)),
        "workspace_lo": all(w >= d + 0.05 for w, d in zip(self.workspace_lo, self.pbf.domain_lo[:2])),
        "workspace_hi": (all(h > l for h, l in zip(self.workspace_hi[:2], self.workspace_lo))
                         and all(w <= d - 0.05 for w, d in zip(self.workspace_hi, self.pbf.domain_hi))),
    }
    for name, ok in checks.items():
      if not ok:
        value = getattr(self.pbf, name[4:]) if name.startswith("pbf.") else getattr(self, name)
        inside = (" (workspace_hi must exceed workspace_lo, and the workspace lie 5 cm inside the fluid domain "
                  f"pbf.domain_lo/hi = {self.pbf.domain_lo} / {self.pbf.domain_hi})") if "workspace" in name else ""
        if name.startswith("pbf.domain"):
          inside = (f" (the fluid domain's floor must lie on the ground, x, y within {_scene.GROUND_CENTER[:2]} +- "
                    f"{_scene.GROUND_HALF[:2]})")
        raise ValueError(f"pour_water config: {name}={value!r} is out of range{inside}")
    if self.num_particles < self.max_water():
      raise ValueError(
          f"pour_water config: num_particles={self.num_particles} is below the largest water block "
          f"water_dim_range={self.water_dim_range} can sample ({self.max_water()} particles)")
    self.pbf_params().validate()
    return self


def default_config() -> Config:
  return Config()


@struct.dataclass
class TaskParams:
  """One sampled task configuration (all arrays; a leading batch dim when batched). Metres.

  water_dims: (3,) int32 water block in particles (x, y, layers; SoftGym's dim_x, dim_z, dim_y).
  num_water: () int32 valid particles = prod(water_dims).
  box_size: (3,) pouring box interior length x, width y, wall height above the floor.
  box_wall: () pouring box wall/floor thickness.
  target_size: (3,) target box interior length, width, height. target_wall: () its thickness.
  target_x: () x of the target floor centre (pouring box starts at x = 0).
  init_pos: (3,) initial pivot (pouring box floor centre; the box hovers ``_clearance()`` above the ground).
  init_rotvec: (3,) initial orientation (axis-angle, rad).
  """
  water_dims: jax.Array
  num_water: jax.Array
  box_size: jax.Array
  box_wall: jax.Array
  target_size: jax.Array
  target_wall: jax.Array
  target_x: jax.Array
  init_pos: jax.Array
  init_rotvec: jax.Array


@struct.dataclass
class State:
  """Env state. data: mjx.Data of the rigid scene; fluid: sim.Fluid; walls: colliders at the current
  poses; step: () int32 policy steps taken; metrics: dict of scalars of the last policy step."""
  data: Any
  fluid: sim.Fluid
  walls: sim.Walls
  params: TaskParams
  step: jax.Array
  metrics: dict


class PourWater:
  """The pour-water environment. Construct through ``dense6d_jax.envs.make("pour_water", ...)``."""

  def __init__(self, config: Config | None = None):
    self.config = (config or default_config()).validate()
    self._pbf = self.config.pbf_params()
    mj_model = mujoco.MjModel.from_xml_string(_scene.mjcf())
    tool_body = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "tool")
    assert mj_model.body_mocapid[tool_body] == 0, "tool must be mocap body 0"
    order = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in
             ["ground"] + [f"target_{k}" for k in ("floor", "wall_mx", "wall_px", "wall_my", "wall_py")]
             + [f"tool_{k}" for k in ("floor", "wall_mx", "wall_px", "wall_my", "wall_py")]]
    assert order == list(range(_scene.NUM_GEOMS)), order
    self._tool_body = tool_body
    self.mj_model = mj_model
    self._mjx_model = mjx.put_model(mj_model)
    owner = np.array([sim.OWNER_GROUND] + [sim.OWNER_TARGET] * 5 + [sim.OWNER_TOOL] * 5, np.int32)
    self._owner = owner
    c = self.config
    self._bound = np.array([c.translation_bound] * 3 + [c.rotation_bound] * 3, np.float32) * c.action_repeat
    self._dof_mask = (np.ones(6, np.float32) if c.dof == 6
                      else np.array([1, 0, 1, 0, 1, 0], np.float32))

  # ------------------------------------------------------------------ task sampling
  def sample_params(self, key: jax.Array) -> TaskParams:
    """SoftGym's PourWater variation (REFERENCE §1), z up, target toward +x."""
    c = self.config
    s = c.pbf.rest_distance
    lo, hi = c.water_dim_range
    k = jax.random.split(key, 8)
    nx = jax.random.randint(k[0], (), lo, hi + 1)
    ny = jax.random.randint(k[1], (), lo, hi + 1)
    m = jnp.minimum(nx, ny)
    large = jax.random.uniform(k[2]) >= 0.5
    nz = jnp.where(large, 4 * m, (3.5 * m).astype(jnp.int32))
    n = nx * ny * nz
    v = n.astype(jnp.float32)
    u = jax.random.uniform(k[3])
    per_cell = v / ((nx + 1) * (ny + 1)).astype(jnp.float32)
    height = jnp.where(large, per_cell * s / 3 + (m + u) * 0.001, per_cell * s / 2 + (u - 0.5) * 0.001)
    lx = nx * s + 0.1
    ly = ny * s + 0.1
    wall = jnp.float32(0.02)
    # Our PBF water keeps its rest density (FleX's settled denser): make the box tall enough.
    layers = self._layers(lx, ly, wall, n)
    water_h = layers * s + self._pbf.margin
    height = jnp.maximum(height, water_h / c.max_fill)
    t_height = height + jax.random.uniform(k[4]) * 0.1
    t_wall = jax.random.uniform(k[5], (), minval=0.008, maxval=0.01)
    dist = jax.random.uniform(k[6], (), minval=0.05, maxval=0.09) * m + (nx + 4) * s / 2
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    init_pos, init_rotvec = f32(jnp.stack([0.0, 0.0, wall / 2 + self._clearance()])), jnp.zeros(3, jnp.float32)
    if c.start_tilted():  # from k[7], so the other draws are the upright start's
      init_pos, init_rotvec = _start.sample(k[7], init_pos)
    return TaskParams(
        water_dims=jnp.stack([nx, ny, nz]).astype(jnp.int32), num_water=n.astype(jnp.int32),
        box_size=f32(jnp.stack([lx, ly, height])), box_wall=f32(wall),
        target_size=f32(jnp.stack([nx * s + 0.07, ny * s + 0.07, t_height])), target_wall=f32(t_wall),
        target_x=f32(dist), init_pos=init_pos, init_rotvec=init_rotvec)

  def _lattice_extent(self, lx, ly, wall):
    s, m = self._pbf.rest_distance, self._pbf.margin * 1.2
    nxl = jnp.floor((lx - 2 * m) / s).astype(jnp.int32) + 1
    nyl = jnp.floor((ly - 2 * m) / s).astype(jnp.int32) + 1
    return nxl, nyl, m

  def _layers(self, lx, ly, wall, n):
    nxl, nyl, _ = self._lattice_extent(lx, ly, wall)
    return jnp.ceil(n / (nxl * nyl)).astype(jnp.float32)

  # ------------------------------------------------------------------ rigid scene
  def _model(self, params: TaskParams):
    pos, size = _scene.geom_layout(params)
    return self._mjx_model.replace(geom_pos=pos, geom_size=size)

  def _walls(self, data, params: TaskParams) -> sim.Walls:
    _, size = _scene.geom_layout(params)
    return sim.Walls(center=data.geom_xpos, rot=data.geom_xmat.reshape(-1, 3, 3), half_size=size,
                     owner=jnp.asarray(self._owner), valid=jnp.ones(_scene.NUM_GEOMS, bool))

  def _clearance(self) -> float:
    """Gap (m) the pouring box keeps from the ground and the target: room for one particle between
    two inflated walls, so a moving box never squeezes water into a wall."""
    return 2.0 * self._pbf.margin + 1e-3

  def _rules(self, pivot, rot, params: TaskParams):
    """SoftGym's rejection, rule by rule: (above, in_domain, hit) () bools of a candidate pose (pivot
    (3,), rot (3, 3)), in REJECTION_RULES order; a move is allowed when above & in_domain & ~hit. above:
    every corner of the box's hull at least ``_clearance()`` above the ground; in_domain: every corner
    inside the workspace (``Config.workspace_lo/hi``: x, y within it, z below its top); hit: the hull,
    inflated by ``_clearance()``, overlaps the target box's."""
    hc, he = _geometry.hull(params.box_size, params.box_wall)
    center = pivot + rot @ hc
    signs = jnp.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], jnp.float32)
    corners = center + (signs * he) @ rot.T
    gap = self._clearance()
    above = jnp.all(corners[:, 2] >= gap - 1e-4)
    lo = jnp.asarray(self.config.workspace_lo, jnp.float32)
    hi = jnp.asarray(self.config.workspace_hi, jnp.float32)
    in_domain = jnp.all((corners[:, :2] >= lo[:2]) & (corners[:, :2] <= hi[:2])) & jnp.all(corners[:, 2] <= hi[2])
    tgt_e = jnp.stack([params.target_size[0] / 2 + params.target_wall,
                       params.target_size[1] / 2 + params.target_wall,
                       (params.target_size[2] + params.target_wall) / 2])
    tgt_c = jnp.stack([params.target_x, 0.0, tgt_e[2]])
    tgt_e = tgt_e + gap
    hit = _geometry.boxes_overlap(center, rot, he, tgt_c, jnp.eye(3), tgt_e)
    return above, in_domain, hit

  def rejection_rules(self, state: State, inc: jax.Array):
    """Which rules would reject moving the pouring box by one simulator-step increment ``inc`` (6,)
    (world-frame delta about the pivot, as `step` applies it) from ``state``: a dict of () bools keyed by
    REJECTION_RULES, True where that rule fails. The move is rejected when any is True."""
    data = state.data
    new_pivot, new_quat = _moved_pose(data.mocap_pos[0], data.mocap_quat[0], jnp.asarray(inc, jnp.float32))
    above, in_domain, hit = self._rules(new_pivot, _geometry.quat_to_mat(new_quat), state.params)
    return dict(zip(REJECTION_RULES, (~above, ~in_domain, hit)))

  # ------------------------------------------------------------------ reset
  def reset(self, key: jax.Array) -> State:
    return self.reset_from_params(self.sample_params(key))

  def reset_from_params(self, params: TaskParams) -> State:
    """Water as a lattice on the pouring box floor, then ``settle_steps`` simulator steps at rest. With a tilted
    start (``Config.start_tilted``) the box settles upright on the ground and is then moved to ``init_pos``,
    ``init_rotvec`` as SoftGym's PourWater6D moves it (`_start.motion`: raise and shift, tilt, rest), the water
    simulated throughout; ``metrics['rejected']`` is then 1 if the env refused any of those moves."""
    c = self.config
    s = c.pbf.rest_distance
    model = self._model(params)
    data = mjx.make_data(model)
    # The mocap pose and the water in the rigid scene's float type (float32; float64 when the env is built and
    # reset under x64), so the carries of the simulator steps keep their dtype.
    dtype = data.xpos.dtype
    tilted = c.start_tilted()
    ground = jnp.stack([0.0, 0.0, params.box_wall / 2 + self._clearance()]).astype(jnp.float32)
    start_pos = ground if tilted else params.init_pos
    start_quat = jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32) if tilted else _geometry.quat_from_rotvec(params.init_rotvec)
    data = data.replace(mocap_pos=start_pos[None].astype(dtype), mocap_quat=start_quat[None].astype(dtype))
    data = mjx.kinematics(model, data)
    nxl, nyl, m = self._lattice_extent(params.box_size[0], params.box_size[1], params.box_wall)
    i = jnp.arange(c.num_particles, dtype=jnp.int32)
    ix, iy, iz = i % nxl, (i // nxl) % nyl, i // (nxl * nyl)
    local = jnp.stack([-params.box_size[0] / 2 + m + ix * s, -params.box_size[1] / 2 + m + iy * s,
                       params.box_wall / 2 + m + iz * s], -1)
    rot = data.xmat[self._tool_body].reshape(3, 3)
    valid = i < params.num_water
    pos = jnp.where(valid[:, None], local @ rot.T + data.xpos[self._tool_body], jnp.array([0.0, 0.0, -0.5]))
    fluid = sim.Fluid(pos=pos.astype(dtype), vel=jnp.zeros_like(pos, dtype), valid=valid, overflow=jnp.int32(0))
    walls = self._walls(data, params)
    state = State(data=data, fluid=fluid, walls=walls, params=params, step=jnp.int32(0), metrics={})
    zero = jnp.zeros(6, jnp.float32)
    if c.settle_steps:
      def body(st, _):
        return self._sim_step(st, zero, model)[0], None
      state, _ = jax.lax.scan(body, state, None, length=c.settle_steps)
    rejected = jnp.bool_(False)
    if tilted:
      lift, tilt = _start.motion(params.init_pos, params.init_rotvec, ground)
      for inc, steps in ((lift, _start.LIFT_STEPS), (tilt, _start.TILT_STEPS), (zero, _start.REST_STEPS)):
        def move(st, _, inc=inc):
          st, failed = self._sim_step(st, inc, model)
          return st, jnp.any(failed)
        state, failed = jax.lax.scan(move, state, None, length=steps)
        rejected = rejected | jnp.any(failed)
    state = state.replace(fluid=state.fluid.replace(overflow=jnp.int32(0)))
    by_rule = jnp.zeros(len(REJECTION_RULES), bool) if c.rejection_rules else None
    metrics = self._metrics(state, rejected=rejected, nan_action=jnp.bool_(False), by_rule=by_rule)
    return state.replace(metrics=metrics)

  # ------------------------------------------------------------------ step
  def _sim_step(self, state: State, inc: jax.Array, model):
    """One simulator step: move the mocap body by ``inc`` (6,) about the pivot unless rejected,
    kinematics, then ``substeps`` PBF substeps with walls interpolated between the two poses."""
    c = self.config
    data = state.data
    pivot, quat = data.mocap_pos[0], data.mocap_quat[0]
    new_pivot, new_quat = _moved_pose(pivot, quat, inc)
    above, in_domain, hit = self._rules(new_pivot, _geometry.quat_to_mat(new_quat), state.params)
    ok = above & in_domain & ~hit
    pivot = jnp.where(ok, new_pivot, pivot)
    quat = jnp.where(ok, new_quat, quat)
    data = mjx.kinematics(model, data.replace(mocap_pos=pivot[None], mocap_quat=quat[None]))
    walls0 = state.walls
    walls1 = self._walls(data, state.params)
    sub_dt = c.dt / c.substeps

    def lerp(a):  # wall pose a fraction a into the step: centres blended linearly, rotations blended
      # then re-orthonormalised by one Newton step of the polar decomposition (error O(angle^4)).
      rot = walls0.rot + a * (walls1.rot - walls0.rot)
      rot = rot @ (1.5 * jnp.eye(3) - 0.5 * jnp.swapaxes(rot, -1, -2) @ rot)
      return walls1.replace(center=walls0.center + a * (walls1.center - walls0.center), rot=rot)

    def substep(k, fluid):
      return sim.substep(fluid, lerp(k / c.substeps), lerp((k + 1) / c.substeps), sub_dt, self._pbf)

    fluid = jax.lax.fori_loop(0, c.substeps, substep, state.fluid)
    failed = jnp.stack([~above, ~in_domain, hit]) if c.rejection_rules else ~ok  # (3,) by rule, or () any
    return state.replace(data=data, fluid=fluid, walls=walls1), failed

  def _check_action(self, action):
    action = jnp.asarray(action)
    if action.shape != (6,):
      raise ValueError(f"pour_water.step: action must have shape (6,) (t_x, t_y, t_z, r_x, r_y, r_z), "
                       f"got {action.shape}; vmap over a batch")
    if not jnp.issubdtype(action.dtype, jnp.floating):
      raise ValueError(f"pour_water.step: action must be a float array (float32), got dtype {action.dtype}")
    return action.astype(jnp.promote_types(action.dtype, jnp.float32))  # float32; float64 stays (x64 tests)

  def step(self, state: State, action: jax.Array) -> State:
    """One policy step. ``action`` (6,) float: world-frame delta about the pouring box floor centre
    (t in m, axis-angle r in rad), clipped to ``bound * action_repeat`` and split into
    ``action_repeat`` equal simulator-step increments. Non-finite components are replaced by 0 (no
    motion) and flagged in ``metrics['nan_action']``."""
    c = self.config
    a = self._check_action(action)
    finite = jnp.isfinite(a)
    a = jnp.where(finite, a, 0.0) * self._dof_mask
    a = jnp.clip(a, -self._bound, self._bound)
    inc = a / c.action_repeat
    model = self._model(state.params)
    st = state.replace(fluid=state.fluid.replace(overflow=jnp.int32(0)))

    def body(st, _):
      return self._sim_step(st, inc, model)

    st, rejected = jax.lax.scan(body, st, None, length=c.action_repeat)
    st = st.replace(step=state.step + 1)
    by_rule = jnp.any(rejected, axis=0) if c.rejection_rules else None
    metrics = self._metrics(st, rejected=jnp.any(rejected), nan_action=~jnp.all(finite), by_rule=by_rule)
    return st.replace(metrics=metrics)

  # ------------------------------------------------------------------ observations of the state
  def tool_pose(self, state: State):
    """Pouring box floor centre (3,) and rotation (3, 3), world frame."""
    return state.data.xpos[self._tool_body], state.data.xmat[self._tool_body].reshape(3, 3)

  def walls(self, state: State) -> sim.Walls:
    """Every collider as an oriented box (W = 11: ground, target x5, pouring box x5), world frame."""
    return state.walls

  def water(self, state: State):
    """Particle positions (P, 3) world frame and validity (P,) bool."""
    return state.fluid.pos, state.fluid.valid

  def water_in_boxes(self, state: State):
    """(in_target (P,), in_tool (P,)) bool, SoftGym's tests: inside the box's outer hull up to its rim
    (target: axis-aligned; pouring box: in its own frame)."""
    p = state.params
    pos = state.fluid.pos
    e = jnp.stack([p.target_size[0] / 2 + p.target_wall, p.target_size[1] / 2 + p.target_wall])
    in_target = ((jnp.abs(pos[:, 0] - p.target_x) <= e[0]) & (jnp.abs(pos[:, 1]) <= e[1])
                 & (pos[:, 2] >= 0.0) & (pos[:, 2] <= p.target_size[2] + p.target_wall))
    pivot, rot = self.tool_pose(state)
    hc, he = _geometry.hull(p.box_size, p.box_wall)
    loc = (pos - pivot) @ rot - hc
    in_tool = jnp.all(jnp.abs(loc) <= he, axis=-1)
    return in_target, in_tool

  def _metrics(self, state: State, rejected, nan_action, by_rule=None):
    valid = state.fluid.valid
    n = jnp.maximum(jnp.sum(valid), 1).astype(jnp.float32)
    in_target, in_tool = self.water_in_boxes(state)
    perf = jnp.sum(valid & in_target & ~in_tool) / n
    spilled = jnp.sum(valid & ~in_target & ~in_tool) / n
    bad = ~jnp.all(jnp.isfinite(state.fluid.pos) | ~valid[:, None])
    metrics = {
        "performance": perf.astype(jnp.float32),
        "spilled": spilled.astype(jnp.float32),
        "in_tool": (jnp.sum(valid & in_tool) / n).astype(jnp.float32),
        "success": (perf > self.config.success_threshold).astype(jnp.float32),
        "overflow": state.fluid.overflow.astype(jnp.int32),
        "rejected": jnp.asarray(rejected, jnp.float32),
        "nan_action": jnp.asarray(nan_action, jnp.float32),
        "nan": bad.astype(jnp.float32),
    }
    if by_rule is not None:  # Config.rejection_rules: 1.0 where that rule refused a simulator step
      metrics.update({f"rejected_{name}": by_rule[i].astype(jnp.float32)
                      for i, name in enumerate(REJECTION_RULES)})
    return metrics

  # ------------------------------------------------------------------ rollout
  def rollout(self, state: State, policy_fn: Callable, policy_state: Any, num_steps: int):
    """``num_steps`` policy steps under ``lax.scan``. ``policy_fn(env_state, policy_state) ->
    (action (6,), policy_state)``. Returns (final_state, metrics dict of (num_steps,) arrays)."""
    def body(carry, _):
      st, ps = carry
      action, ps = policy_fn(st, ps)
      st = self.step(st, action)
      return (st, ps), st.metrics

    (state, _), metrics = jax.lax.scan(body, (state, policy_state), None, length=num_steps)
    return state, metrics
