"""dense6d_jax: dense 6D transformation vs flow for tool manipulation, in JAX.

The public surface is a handful of subpackages, imported lazily so that, e.g., reading a dataset with
``dense6d_jax.data.dataset`` needs only NumPy:

  envs      ``envs.make("pour_water", **overrides)``: MJX rigid scene + position-based-fluid water
  sim       the PBF fluid core (neighbour grid, density constraint, oriented-box walls)
  ops       point-set ops: farthest point sampling, ball query, kNN interpolation
  models    ``models.pointnet2``: PointNet++ segmentation backbone (Flax)
  geometry  axis-angle, Procrustes with a stable gradient, flow <-> rigid transform
  heads     ``heads.get("rp_dense")``: flow, sfp_single, rp_dense, sfp_dense, lwp_dense
  data      observations, labels, demo collection, the dataset format
  train     config presets, update step, checkpoints, batched evaluation
  viz       headless pictures of a pour
"""

import importlib

from dense6d_jax import _warp_probe

__version__ = "0.1.0"

_warp_probe.install()  # before anything imports mujoco.mjx: its "Failed to import warp" stays off the console

_SUBMODULES = ("envs", "sim", "ops", "models", "geometry", "heads", "data", "train", "viz")
__all__ = list(_SUBMODULES) + ["__version__"]


def __getattr__(name):
  if name in _SUBMODULES:
    return importlib.import_module(f"dense6d_jax.{name}")
  raise AttributeError(f"module 'dense6d_jax' has no attribute {name!r}")
