"""ToolFlowNet's head: per-point flow on the tool points -> Procrustes (SVD) -> action."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dense6d_jax import geometry
from dense6d_jax.heads import _common


@dataclasses.dataclass(frozen=True)
class FlowHead:
  """Flow + SVD head (ToolFlowNet).

  The network predicts a flow per point (3 channels, units of `trans_scale` metres). The tool
  points' predicted flows go through weighted-uniform Procrustes (about the pivot = point 0) to a
  rigid transform; its implied flow ``f_svd(p) = t + (R - I)(p - o)`` is what the loss
  supervises:

    loss = MSE_tool(f_svd, f*) + consistency_weight * MSE_tool(f_pred, f_svd)

  MSE is the mean over tool points and the 3 components, in network units (flow / trans_scale),
  per sample, then the mean over the batch. f* is the label flow built from ``batch["action"]``.
  Non-tool points' outputs are ignored (ToolFlowNet gives them zero label flow; both losses are
  restricted to tool points, so they never matter).

  Attributes:
    trans_scale: metres per network unit of flow.
    rot_scale: radians per unit (unused by this head, kept so every head has the same fields).
    consistency_weight: lambda of the consistency term (ToolFlowNet: 0.1).
  """

  trans_scale: float = 0.02
  rot_scale: float = 0.05
  consistency_weight: float = 0.1
  name: str = dataclasses.field(default="flow", init=False)
  out_dim: int = dataclasses.field(default=3, init=False)

  def __post_init__(self):
    if not self.consistency_weight >= 0:
      raise ValueError(f"flow: consistency_weight must be >= 0, got {self.consistency_weight!r}")
    self.normalizer  # validates the scales

  @property
  def normalizer(self) -> _common.Normalizer:
    return _common.Normalizer(trans=self.trans_scale, rot=self.rot_scale)

  def _svd(self, outputs, points, tool, pivot):
    """(action (6,), implied flow (N,3) [m], predicted flow (N,3) [m]) for one instance."""
    flow = self.normalizer.decode_flow(outputs)
    rel = points - pivot
    rot, t = geometry.procrustes(rel, rel + flow, mask=tool)
    implied = rel @ (rot - jnp.eye(3, dtype=rot.dtype)).T + t
    action = jnp.concatenate([t, geometry.matrix_to_axis_angle(rot)])
    return action, implied, flow

  def loss(self, outputs: jax.Array, batch: dict) -> tuple[jax.Array, dict]:
    """Training loss.

    Args:
      outputs: (B, N, 3) network output (flow in units of trans_scale).
      batch: dict with points (B,N,3) [m, world], classes (B,N,3) one-hot [tool,target,water],
        mask (B,N) bool, action (B,6) label (t [m], r [rad]) about pivot, pivot (B,3) [m].

    Returns:
      (scalar loss, metrics) with metrics: loss, loss_match, loss_consistency, trans_err [m],
      rot_err [rad] (of the SVD action vs the label action, batch means).
    """
    _common.check_batch(self.name, self.out_dim, outputs, batch)
    enc = self.normalizer.encode_flow

    def one(out, points, classes, mask, action, pivot):
      tool = _common.tool_mask(classes, mask)
      pred_action, implied, flow = self._svd(out, points, tool, pivot)
      label = geometry.transform_to_flow(action, points, pivot)
      match = _common.masked_mean(jnp.mean(enc(implied - label) ** 2, -1), tool)
      consist = _common.masked_mean(jnp.mean(enc(flow - implied) ** 2, -1), tool)
      t_err, r_err = _common.action_errors(pred_action, action)
      return match, consist, t_err, r_err

    match, consist, t_err, r_err = jax.vmap(one)(
        outputs, batch["points"], batch["classes"], batch["mask"], batch["action"], batch["pivot"]
    )
    loss = jnp.mean(match) + self.consistency_weight * jnp.mean(consist)
    metrics = {
        "loss": loss,
        "loss_match": jnp.mean(match),
        "loss_consistency": jnp.mean(consist),
        "trans_err": jnp.mean(t_err),
        "rot_err": jnp.mean(r_err),
    }
    return loss, metrics

  def action(self, outputs, points, classes, mask, key=None) -> jax.Array:
    """Action for one observation.

    Args:
      outputs: (N, 3) network output. points: (N, 3) [m] world, point 0 = pivot.
      classes: (N, 3) one-hot. mask: (N,) bool. key: unused (deterministic head).

    Returns:
      (6,) action (t [m], r [rad]) about points[0], world frame.
    """
    _common.check_single(self.name, self.out_dim, outputs, points, classes, mask)
    tool = _common.tool_mask(classes, mask)
    return self._svd(outputs, points, tool, points[0])[0]
