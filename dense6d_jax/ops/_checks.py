"""Static shape checks shared by the point ops (trace-time, so they cost nothing under jit)."""

from __future__ import annotations

import jax.numpy as jnp


def points(name: str, x, ndim: int = 2) -> None:
  """Raises ValueError unless `x` has shape (..., 3) with `ndim` dims."""
  shape = jnp.shape(x)
  if len(shape) != ndim or shape[-1] != 3:
    want = "(N, 3)" if ndim == 2 else f"{ndim}-d (..., 3)"
    raise ValueError(f"{name} must have shape {want}, got {shape}")


def mask(name: str, m, n: int):
  """Returns `m` as a bool (n,) array (all True when None); raises on a wrong shape."""
  if m is None:
    return jnp.ones((n,), bool)
  if jnp.shape(m) != (n,):
    raise ValueError(f"{name} must have shape ({n},), got {jnp.shape(m)}")
  return jnp.asarray(m, bool)


def positive_int(name: str, v) -> int:
  if not isinstance(v, int) or isinstance(v, bool) or v < 1:
    raise ValueError(f"{name} must be a positive Python int (a static size), got {v!r}")
  return v
