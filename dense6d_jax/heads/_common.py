"""Pieces shared by the action heads: output normalisation, batch checks, metrics."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dense6d_jax import geometry

TOOL_CLASS = 0  # index of "tool" in the one-hot classes [tool, target, water]
BATCH_KEYS = ("points", "classes", "mask", "action", "pivot")


@dataclasses.dataclass(frozen=True)
class Normalizer:
  """Network units <-> physical units. The *only* place the scales are applied, both ways.

  A network output z maps to a physical quantity x = z * scale; labels are encoded as
  x / scale. Translations (and flows) use `trans` [m per unit], axis-angles use `rot`
  [rad per unit]. Because loss (encode) and action (decode) read the same two constants,
  ToolFlowNet's mismatch (normalise by 0.004, un-normalise by 0.01) cannot happen.
  """

  trans: float
  rot: float

  def __post_init__(self):
    for name in ("trans", "rot"):
      v = getattr(self, name)
      if not (isinstance(v, (int, float)) and v > 0):
        raise ValueError(f"Normalizer.{name} must be a positive float, got {v!r}")

  def _dense_scale(self, dtype) -> jax.Array:
    return jnp.array([self.rot] * 3 + [self.trans] * 3, dtype)

  def encode_dense(self, x: jax.Array) -> jax.Array:
    """(..., 6) physical (r [rad], tau [m]) -> network units."""
    return x / self._dense_scale(x.dtype)

  def decode_dense(self, z: jax.Array) -> jax.Array:
    """(..., 6) network units -> physical (r [rad], tau [m])."""
    return z * self._dense_scale(z.dtype)

  def encode_flow(self, x: jax.Array) -> jax.Array:
    """(..., 3) flow [m] -> network units."""
    return x / jnp.asarray(self.trans, x.dtype)

  def decode_flow(self, z: jax.Array) -> jax.Array:
    """(..., 3) network units -> flow [m]."""
    return z * jnp.asarray(self.trans, z.dtype)


def tool_mask(classes: jax.Array, mask: jax.Array) -> jax.Array:
  """(..., N) bool: valid points whose one-hot class is tool."""
  return jnp.logical_and(classes[..., TOOL_CLASS] > 0.5, mask)


def check_batch(head_name: str, out_dim: int, outputs: jax.Array, batch: dict) -> None:
  """Static shape checks for `head.loss`; raises ValueError naming the offending entry."""
  missing = [k for k in BATCH_KEYS if k not in batch]
  if missing:
    raise ValueError(f"{head_name}.loss: batch is missing {missing} (needs {list(BATCH_KEYS)})")
  if outputs.ndim != 3 or outputs.shape[-1] != out_dim:
    raise ValueError(f"{head_name}.loss: outputs must be (B, N, {out_dim}), got {outputs.shape}")
  b, n, _ = outputs.shape
  want = {"points": (b, n, 3), "classes": (b, n, 3), "mask": (b, n), "action": (b, 6), "pivot": (b, 3)}
  for k, shape in want.items():
    if tuple(batch[k].shape) != shape:
      raise ValueError(f"{head_name}.loss: batch['{k}'] must be {shape}, got {tuple(batch[k].shape)}")


def check_single(head_name: str, out_dim: int, outputs, points, classes, mask) -> None:
  """Static shape checks for `head.action` (one instance)."""
  if outputs.ndim != 2 or outputs.shape[-1] != out_dim:
    raise ValueError(f"{head_name}.action: outputs must be (N, {out_dim}), got {outputs.shape}")
  n = outputs.shape[0]
  for name, x, shape in (("points", points, (n, 3)), ("classes", classes, (n, 3)), ("mask", mask, (n,))):
    if tuple(x.shape) != shape:
      raise ValueError(f"{head_name}.action: {name} must be {shape}, got {tuple(x.shape)}")


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
  """Euclidean norm with gradient 0 (not NaN) at x = 0."""
  sq = jnp.sum(x * x, axis=axis)
  pos = sq > 0
  return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def masked_mean(x: jax.Array, m: jax.Array, axis: int = -1) -> jax.Array:
  """Mean of x over entries where m (bool, same shape) is True; 0 if none."""
  m = m.astype(x.dtype)
  return jnp.sum(x * m, axis=axis) / jnp.maximum(jnp.sum(m, axis=axis), 1.0)


def action_errors(pred: jax.Array, label: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Translation error [m] (Euclidean) and rotation error [rad] (geodesic) of (..., 6) actions."""
  pred = jax.lax.stop_gradient(pred)
  t_err = jnp.linalg.norm(pred[..., :3] - label[..., :3], axis=-1)
  rp = geometry.axis_angle_to_matrix(pred[..., 3:])
  rl = geometry.axis_angle_to_matrix(label[..., 3:])
  r_err = geometry.rotation_angle(jnp.swapaxes(rp, -1, -2) @ rl)
  return t_err, r_err
