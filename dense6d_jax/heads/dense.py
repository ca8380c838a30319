"""The seed paper's dense 6D transformation heads: SFP-Single, RP-Dense, SFP-Dense, LWP-Dense.

Per point i the network outputs T_i = (r_i, tau_i) (6 channels; LWP adds a 7th, a weight logit):
the tool's motion expressed in a frame centred at p_i. Label (BUILD_NOTES contract):
``T*_i = (r, t + (R - I)(p_i - o))``, o = pivot = point 0. The action implied by point i is
``dense_to_action(T_i, p_i, o)``. All quantities in network units: r / rot_scale,
tau / trans_scale (see `_common.Normalizer`).

Per-point error (paper Eq. 1-3): ``e_i = || z_i - encode(T*_i) ||_2`` (Euclidean norm of the
6-vector in network units, not squared). The paper *sums* over points; we take the *mean* over
the supervised points so the loss scale does not depend on the point count (a constant factor
per sample otherwise, since N is fixed; the tool-point count varies, which a sum would turn into
a per-sample weighting nobody asked for).

Which points the dense loss covers (`dense_points`):
  * ``"tool"`` (default): the valid tool points, point 0 included. Every point the heads can
    select at test time is a tool point, the label is the physical motion of the point it is
    attached to, and ToolFlowNet's flow loss covers the same set, so flow and dense heads are
    supervised on the same points.
  * ``"all"``: every valid point, with the rigid extension of the tool's motion as label (the
    paper's Eq. 2 sums over all i). Water/target points far from the tool then regress large
    lever-arm translations that the selected (tool) points never use.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dense6d_jax import geometry
from dense6d_jax.heads import _common

_DENSE_POINTS = ("tool", "all")
_TRAIN_ON = ("pivot", "dense")
_SELECT = ("pivot", "random")
_LWP_MODES = ("paper", "decoupled")


def _per_point(head, out6, points, classes, mask, action, pivot):
  """Shared per-instance quantities: errors e (N,), tool mask (N,), dense-loss mask (N,)."""
  tool = _common.tool_mask(classes, mask)
  dense = tool if head.dense_points == "tool" else mask
  labels = head.normalizer.encode_dense(geometry.dense_labels(action, points, pivot))
  return _common.safe_norm(out6 - labels), tool, dense


def _actions_at(head, out6, points, pivot):
  """Actions (..., 6) implied by (..., 6) outputs at (..., 3) points (no gradient; metrics)."""
  phys = head.normalizer.decode_dense(jax.lax.stop_gradient(out6))
  if phys.ndim == 1:
    return geometry.dense_to_action(phys, points, pivot)
  return jax.vmap(geometry.dense_to_action, in_axes=(0, 0, None))(phys, points, pivot)


@dataclasses.dataclass(frozen=True)
class DenseHead:
  """SFP-Single, RP-Dense and SFP-Dense: one 6D transform per point, no weights.

  Attributes:
    name: registry name.
    train_on: "pivot" (loss on point 0 only, Eq. 1) or "dense" (mean over `dense_points`, Eq. 2).
    select: test-time point, "pivot" (point 0) or "random" (a uniformly random valid tool point
      drawn from the key).
    dense_points: "tool" or "all" (module docstring).
    trans_scale: metres per network unit. rot_scale: radians per network unit.
  """

  name: str = "rp_dense"
  train_on: str = "dense"
  select: str = "random"
  dense_points: str = "tool"
  trans_scale: float = 0.02
  rot_scale: float = 0.05
  out_dim: int = dataclasses.field(default=6, init=False)

  def __post_init__(self):
    for field, allowed in (("train_on", _TRAIN_ON), ("select", _SELECT), ("dense_points", _DENSE_POINTS)):
      if getattr(self, field) not in allowed:
        raise ValueError(f"{self.name}: {field} must be one of {allowed}, got {getattr(self, field)!r}")
    self.normalizer  # validates the scales

  @property
  def normalizer(self) -> _common.Normalizer:
    return _common.Normalizer(trans=self.trans_scale, rot=self.rot_scale)

  def loss(self, outputs: jax.Array, batch: dict) -> tuple[jax.Array, dict]:
    """Training loss.

    Args:
      outputs: (B, N, 6) network output in network units.
      batch: points (B,N,3) [m], classes (B,N,3), mask (B,N), action (B,6) about the pivot,
        pivot (B,3) [m] (= points[:, 0]).

    Returns:
      (scalar, metrics): loss, trans_err [m], rot_err [rad] of the test-time action vs the label
      (for select="random": the expectation over the uniformly chosen tool point).
    """
    _common.check_batch(self.name, self.out_dim, outputs, batch)

    def one(out, points, classes, mask, action, pivot):
      err, tool, dense = _per_point(self, out, points, classes, mask, action, pivot)
      loss = err[0] if self.train_on == "pivot" else _common.masked_mean(err, dense)
      if self.select == "pivot":
        t_err, r_err = _common.action_errors(_actions_at(self, out[0], points[0], pivot), action)
      else:
        t_err, r_err = _common.action_errors(_actions_at(self, out, points, pivot), action[None])
        t_err, r_err = _common.masked_mean(t_err, tool), _common.masked_mean(r_err, tool)
      return loss, t_err, r_err

    loss, t_err, r_err = jax.vmap(one)(
        outputs, batch["points"], batch["classes"], batch["mask"], batch["action"], batch["pivot"]
    )
    loss = jnp.mean(loss)
    return loss, {"loss": loss, "trans_err": jnp.mean(t_err), "rot_err": jnp.mean(r_err)}

  def select_point(self, points, classes, mask, key) -> jax.Array:
    """Index of the test-time frame-centre point (int32 scalar)."""
    if self.select == "pivot":
      return jnp.zeros((), jnp.int32)
    if key is None:
      raise ValueError(f"{self.name}.action: select='random' needs a PRNG key, got None")
    tool = _common.tool_mask(classes, mask)
    logits = jnp.where(tool, 0.0, -jnp.inf)
    idx = jax.random.categorical(key, jnp.where(jnp.any(tool), logits, 0.0))
    return jnp.where(jnp.any(tool), idx, 0).astype(jnp.int32)

  def action(self, outputs, points, classes, mask, key=None) -> jax.Array:
    """Action for one observation.

    Args:
      outputs: (N, 6) network output. points: (N, 3) [m] world, point 0 = pivot.
      classes: (N, 3) one-hot. mask: (N,) bool. key: PRNG key (needed for select="random").

    Returns:
      (6,) action (t [m], r [rad]) about points[0], world frame.
    """
    _common.check_single(self.name, self.out_dim, outputs, points, classes, mask)
    i = self.select_point(points, classes, mask, key)
    return geometry.dense_to_action(self.normalizer.decode_dense(outputs[i]), points[i], points[0])


@dataclasses.dataclass(frozen=True)
class LWPHead:
  """LWP-Dense: 6D transform plus a weight logit per point; test time uses the argmax weight.

  w = softmax of channel 6 over the valid tool points.

  mode="paper" (the seed paper, Eq. 3): loss = sum_i w_i e_i. Nothing stops the weights from
    putting all mass on one easy point, after which the other points get no supervision and the
    argmax point on a new observation need not be an accurate one; the paper's run collapsed
    (0 % success, train loss 0.0045 vs test 0.0356).
  mode="decoupled" (our remedy): the transforms get the uniform dense loss (as RP/SFP-Dense),
    and the weights are trained separately to predict which points are accurate:
      loss = mean_dense(e) + weight_coef * KL(q || w),  q = softmax_tool(-stop_grad(e) / temperature)
    so argmax w is a learned estimate of the lowest-error point, and the transform gradient no
    longer depends on the weights. KL (not cross-entropy) so the loss is 0 at a perfect fit.

  Attributes:
    mode: "paper" or "decoupled". temperature: error scale (network units) of the target q.
    weight_coef: weight of the KL term (decoupled). dense_points: "tool"/"all" for the uniform
    dense term (decoupled). trans_scale, rot_scale: as `DenseHead`.
  """

  mode: str = "paper"
  temperature: float = 0.1
  weight_coef: float = 0.1
  dense_points: str = "tool"
  trans_scale: float = 0.02
  rot_scale: float = 0.05
  name: str = dataclasses.field(default="lwp_dense", init=False)
  out_dim: int = dataclasses.field(default=7, init=False)

  def __post_init__(self):
    if self.mode not in _LWP_MODES:
      raise ValueError(f"lwp_dense: mode must be one of {_LWP_MODES}, got {self.mode!r}")
    if self.dense_points not in _DENSE_POINTS:
      raise ValueError(f"lwp_dense: dense_points must be one of {_DENSE_POINTS}, got {self.dense_points!r}")
    if not self.temperature > 0:
      raise ValueError(f"lwp_dense: temperature must be > 0, got {self.temperature!r}")
    if not self.weight_coef >= 0:
      raise ValueError(f"lwp_dense: weight_coef must be >= 0, got {self.weight_coef!r}")
    self.normalizer

  @property
  def normalizer(self) -> _common.Normalizer:
    return _common.Normalizer(trans=self.trans_scale, rot=self.rot_scale)

  @staticmethod
  def _log_weights(logits, tool):
    """log softmax of (N,) logits over the tool points; 0 (not -inf) elsewhere, NaN-free grads."""
    top = jax.lax.stop_gradient(jnp.max(jnp.where(tool, logits, -jnp.inf)))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    x = jnp.where(tool, logits, top) - top  # <= 0 on tool points, 0 elsewhere (masked below)
    lse = jnp.log(jnp.maximum(jnp.sum(jnp.where(tool, jnp.exp(x), 0.0)), 1e-30))
    return jnp.where(tool, x - lse, 0.0)

  def loss(self, outputs: jax.Array, batch: dict) -> tuple[jax.Array, dict]:
    """Training loss.

    Args:
      outputs: (B, N, 7) network output: [..., :6] transform (network units), [..., 6] logit.
      batch: as `DenseHead.loss`.

    Returns:
      (scalar, metrics): loss, trans_err [m], rot_err [rad] of the argmax-weight action,
      w_max (mean largest weight), w_entropy (mean weight entropy, nats).
    """
    _common.check_batch(self.name, self.out_dim, outputs, batch)

    def one(out, points, classes, mask, action, pivot):
      err, tool, dense = _per_point(self, out[:, :6], points, classes, mask, action, pivot)
      logw = self._log_weights(out[:, 6], tool)
      w = jnp.where(tool, jnp.exp(logw), 0.0)
      if self.mode == "paper":
        loss = jnp.sum(w * err)
      else:
        logq = self._log_weights(-jax.lax.stop_gradient(err) / self.temperature, tool)
        kl = jnp.sum(jnp.where(tool, jnp.exp(logq) * (logq - logw), 0.0))
        loss = _common.masked_mean(err, dense) + self.weight_coef * kl
      i = jnp.argmax(jnp.where(tool, out[:, 6], -jnp.inf))
      t_err, r_err = _common.action_errors(_actions_at(self, out[i, :6], points[i], pivot), action)
      entropy = -jnp.sum(jnp.where(tool, w * logw, 0.0))
      return loss, t_err, r_err, jnp.max(w), entropy

    loss, t_err, r_err, w_max, ent = jax.vmap(one)(
        outputs, batch["points"], batch["classes"], batch["mask"], batch["action"], batch["pivot"]
    )
    loss = jnp.mean(loss)
    metrics = {
        "loss": loss,
        "trans_err": jnp.mean(t_err),
        "rot_err": jnp.mean(r_err),
        "w_max": jnp.mean(w_max),
        "w_entropy": jnp.mean(ent),
    }
    return loss, metrics

  def action(self, outputs, points, classes, mask, key=None) -> jax.Array:
    """Action at the valid tool point of largest weight (key unused).

    Args:
      outputs: (N, 7). points: (N, 3) [m] world, point 0 = pivot. classes: (N, 3). mask: (N,).

    Returns:
      (6,) action (t [m], r [rad]) about points[0], world frame.
    """
    _common.check_single(self.name, self.out_dim, outputs, points, classes, mask)
    tool = _common.tool_mask(classes, mask)
    i = jnp.argmax(jnp.where(tool, outputs[:, 6], -jnp.inf))
    return geometry.dense_to_action(self.normalizer.decode_dense(outputs[i, :6]), points[i], points[0])
