"""MJCF of the pour-water scene, generated from task parameters.

Geom order (= wall order in ``Walls``, MuJoCo's body order): ground, target box (floor, -x, +x, -y, +y
walls, static in the world), pouring box (same five on one mocap body whose origin is the floor centre). A hidden body with
one slide joint exists only because MJX refuses models with zero degrees of freedom. No geom takes part in
MuJoCo contacts (``contype=0 conaffinity=0``): the rigid bodies are kinematic and the water is ours.
"""

from __future__ import annotations

import numpy as np

from dense6d_jax.envs.pour_water import _geometry

# The ground: a slab whose top is z = 0, wider than the fluid domain's floor (sim.PBFParams.domain_lo/hi, checked by
# pour_water Config.validate), so water slides on it to the domain's faces and never off its edge.
GROUND_CENTER = (0.75, 0.0, -0.1)
GROUND_HALF = (6.25, 5.5, 0.1)
NUM_GEOMS = 11
TARGET_GEOMS = slice(1, 6)
TOOL_GEOMS = slice(6, 11)


def geom_layout(params):
  """Geom positions (in their body frame) and half sizes for a TaskParams, (11, 3) each (jnp)."""
  import jax.numpy as jnp
  tc, th = _geometry.box_layout(params.box_size, params.box_wall)
  gc, gh = _geometry.box_layout(params.target_size, params.target_wall)
  target_origin = jnp.stack([params.target_x, jnp.zeros_like(params.target_x), params.target_wall / 2])
  pos = jnp.concatenate([jnp.asarray(GROUND_CENTER, jnp.float32)[None], gc + target_origin, tc])
  size = jnp.concatenate([jnp.asarray(GROUND_HALF, jnp.float32)[None], gh, th])
  return pos.astype(jnp.float32), size.astype(jnp.float32)


def mjcf(params=None) -> str:
  """MJCF XML string. With ``params`` (an unbatched TaskParams) the geoms have that config's sizes;
  without, nominal sizes (the env overwrites ``geom_pos``/``geom_size`` per config)."""
  if params is None:
    pos = np.zeros((NUM_GEOMS, 3))
    size = np.full((NUM_GEOMS, 3), 0.05)
    pos[0], size[0] = GROUND_CENTER, GROUND_HALF
    init_pos = np.zeros(3)
  else:
    pos, size = (np.asarray(a, np.float64) for a in geom_layout(params))
    init_pos = np.asarray(params.init_pos, np.float64)

  def fmt(v):
    return " ".join(f"{float(x):.6g}" for x in v)

  def geom(name, i, rgba):
    return (f'<geom name="{name}" type="box" pos="{fmt(pos[i])}" size="{fmt(size[i])}" '
            f'rgba="{rgba}" contype="0" conaffinity="0"/>')

  names = ["floor", "wall_mx", "wall_px", "wall_my", "wall_py"]
  tool = "\n      ".join(geom(f"tool_{n}", 6 + k, "0.8 0.5 0.3 0.6") for k, n in enumerate(names))
  target = "\n    ".join(geom(f"target_{n}", 1 + k, "0.3 0.6 0.8 0.6") for k, n in enumerate(names))
  return f"""<mujoco model="pour_water">
  <option gravity="0 0 -9.8"/>
  <worldbody>
    <light pos="0.5 -1 2" dir="0 0.5 -1"/>
    {geom("ground", 0, "0.9 0.9 0.9 1")}
    {target}
    <body name="tool" mocap="true" pos="{fmt(init_pos)}">
      {tool}
    </body>
    <body name="dof_anchor" pos="0 0 -5">
      <joint name="dummy" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
    </body>
  </worldbody>
</mujoco>
"""
