"""The seed paper's dense 6D transformation heads: SFP-Single, RP-Dense, SFP-Dense, LWP-Dense.

Per point i the network outputs T_i = (r_i, tau_i) (6 channels; LWP adds a 7th, its weight's
pre-activation): the tool's motion expressed in a frame centred at p_i. Label (BUILD_NOTES contract):
``T*_i = (r, t + (R - I)(p_i - o))``, o = pivot = point 0, defined at every point of the cloud (for a
target or water point it is the tool's rigid motion expressed about that point). The action implied
by point i is ``dense_to_action(T_i, p_i, o)``. All quantities in network units: r / rot_scale,
tau / trans_scale (see `_common.Normalizer`).

Per-point error (paper Eq. 1-3): ``e_i = || z_i - encode(T*_i) ||_2`` (Euclidean norm of the
6-vector in network units, not squared), `loss_units="network"`, the default. Eqs. 1-3 write the raw
||T^ - T*||; in network units a radian weighs 1 / rot_scale = 20 and a metre 1 / trans_scale = 50, so a
millimetre and a milliradian of error count 2.5 : 1 instead of 1 : 1 (BUILD_NOTES, Deviations). With
`loss_units="raw"` the error is ``|| decode(z_i) - T*_i ||_2`` in metres and radians, the equations as
written; the network still outputs network units.

Which points the dense loss covers *and* the test-time rule chooses among (`dense_points`):
  * ``"all"`` (default, the paper's reading): every valid point, tool, target and water. Eq. 2 and
    Eq. 3 sum over i = 0..N, RP-Dense draws its point "among all possible N points" and Eq. 4 takes
    the arg-max over all i.
  * ``"tool"``: the valid tool points only (point 0 included), the set ToolFlowNet's flow loss covers;
    every selectable point is then attached to the tool.

RP-Dense and SFP-Dense take the *mean* of e_i over that set where Eq. 2 writes the sum: with N fixed
the two differ by the constant factor N (per sample: the number of valid points), which Adam's
update does not see. LWP-Dense's Eq. 3 keeps the sum (see `LWPHead`), since there the weights'
scale is the point.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dense6d_jax import geometry
from dense6d_jax.heads import _common

DENSE_POINTS = ("all", "tool")
_TRAIN_ON = ("pivot", "dense")
_SELECT = ("pivot", "random", "mean", "tool_mean")
_LWP_MODES = ("paper", "decoupled")
_LWP_WEIGHTINGS = ("literal", "softmax")
LOSS_UNITS = ("network", "raw")


def point_set(dense_points: str, classes: jax.Array, mask: jax.Array) -> jax.Array:
  """(..., N) bool: the points a dense head supervises and selects among (module docstring)."""
  return mask if dense_points == "all" else _common.tool_mask(classes, mask)


def _errors(head, out6, points, action, pivot):
  """(N,) per-point errors e_i of one instance, in network units or, with `head.loss_units="raw"`, in
  metres and radians (module docstring)."""
  labels = geometry.dense_labels(action, points, pivot)
  if head.loss_units == "raw":
    return _common.safe_norm(head.normalizer.decode_dense(out6) - labels)
  return _common.safe_norm(out6 - head.normalizer.encode_dense(labels))


def _actions_at(head, out6, points, pivot):
  """Actions (..., 6) implied by (..., 6) outputs at (..., 3) points (no gradient; metrics)."""
  phys = head.normalizer.decode_dense(jax.lax.stop_gradient(out6))
  if phys.ndim == 1:
    return geometry.dense_to_action(phys, points, pivot)
  return jax.vmap(geometry.dense_to_action, in_axes=(0, 0, None))(phys, points, pivot)


def mean_action(actions: jax.Array, on: jax.Array) -> jax.Array:
  """(6,) mean of (N, 6) per-point actions over the points `on` (N,) bool; the pivot's action if none is on.
  Rotations are averaged as axis-angle vectors: a policy step turns by ~0.07 rad, where that mean and the
  rotations' Frechet mean differ by O(|r|^3)."""
  n = jnp.sum(on)
  mean = jnp.sum(jnp.where(on[:, None], actions, 0.0), axis=0) / jnp.maximum(n, 1)
  return jnp.where(n > 0, mean, actions[0])


def _check_dense_points(name, value):
  if value not in DENSE_POINTS:
    raise ValueError(f"{name}: dense_points must be one of {DENSE_POINTS}, got {value!r}")


def _check_loss_units(name, value):
  if value not in LOSS_UNITS:
    raise ValueError(f"{name}: loss_units must be one of {LOSS_UNITS}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class DenseHead:
  """SFP-Single, RP-Dense and SFP-Dense: one 6D transform per point, no weights.

  Attributes:
    name: registry name.
    train_on: "pivot" (loss on point 0 only, Eq. 1) or "dense" (mean over `dense_points`, Eq. 2).
    select: test-time rule: "pivot" (the action implied at point 0), "random" (at a uniformly random
      point of the `dense_points` set, drawn from the key), or, readouts of ours that no registered head
      uses (`experiments.evaluate --readouts`), "mean" (the mean of the actions implied at every point of
      the set) and "tool_mean" (the same over the valid tool points, whatever the set).
    dense_points: "all" or "tool" (module docstring).
    loss_units: "network" (the default: errors in network units) or "raw" (metres and radians, Eqs. 1-2
      as written; module docstring).
    trans_scale: metres per network unit. rot_scale: radians per network unit.
  """

  name: str = "rp_dense"
  train_on: str = "dense"
  select: str = "random"
  dense_points: str = "all"
  loss_units: str = "network"
  trans_scale: float = 0.02
  rot_scale: float = 0.05
  out_dim: int = dataclasses.field(default=6, init=False)

  def __post_init__(self):
    for field, allowed in (("train_on", _TRAIN_ON), ("select", _SELECT)):
      if getattr(self, field) not in allowed:
        raise ValueError(f"{self.name}: {field} must be one of {allowed}, got {getattr(self, field)!r}")
    _check_dense_points(self.name, self.dense_points)
    _check_loss_units(self.name, self.loss_units)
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
      (for select="random": the expectation over the uniformly chosen point of the set).
    """
    _common.check_batch(self.name, self.out_dim, outputs, batch)

    def one(out, points, classes, mask, action, pivot):
      err = _errors(self, out, points, action, pivot)
      dense = point_set(self.dense_points, classes, mask)
      loss = err[0] if self.train_on == "pivot" else _common.masked_mean(err, dense)
      if self.select == "pivot":
        t_err, r_err = _common.action_errors(_actions_at(self, out[0], points[0], pivot), action)
      elif self.select in ("mean", "tool_mean"):
        t_err, r_err = _common.action_errors(self._mean_action(_actions_at(self, out, points, pivot),
                                                               classes, mask), action)
      else:
        t_err, r_err = _common.action_errors(_actions_at(self, out, points, pivot), action[None])
        t_err, r_err = _common.masked_mean(t_err, dense), _common.masked_mean(r_err, dense)
      return loss, t_err, r_err

    loss, t_err, r_err = jax.vmap(one)(
        outputs, batch["points"], batch["classes"], batch["mask"], batch["action"], batch["pivot"]
    )
    loss = jnp.mean(loss)
    return loss, {"loss": loss, "trans_err": jnp.mean(t_err), "rot_err": jnp.mean(r_err)}

  def _mean_action(self, actions, classes, mask) -> jax.Array:
    """(6,) `mean_action` over the readout's points ("mean": the `dense_points` set; "tool_mean": the valid
    tool points)."""
    on = (point_set(self.dense_points, classes, mask) if self.select == "mean"
          else _common.tool_mask(classes, mask))
    return mean_action(actions, on)

  def select_point(self, points, classes, mask, key) -> jax.Array:
    """Index of the test-time frame-centre point (int32 scalar); 0 if the set is empty. Not defined for the
    averaging readouts ("mean", "tool_mean"), which read every point of theirs."""
    if self.select in ("mean", "tool_mean"):
      raise ValueError(f"{self.name}: select={self.select!r} averages over points; it has no single point")
    if self.select == "pivot":
      return jnp.zeros((), jnp.int32)
    if key is None:
      raise ValueError(f"{self.name}.action: select='random' needs a PRNG key, got None")
    pts = point_set(self.dense_points, classes, mask)
    logits = jnp.where(pts, 0.0, -jnp.inf)
    idx = jax.random.categorical(key, jnp.where(jnp.any(pts), logits, 0.0))
    return jnp.where(jnp.any(pts), idx, 0).astype(jnp.int32)

  def action(self, outputs, points, classes, mask, key=None) -> jax.Array:
    """Action for one observation.

    Args:
      outputs: (N, 6) network output. points: (N, 3) [m] world, point 0 = pivot.
      classes: (N, 3) one-hot. mask: (N,) bool. key: PRNG key (needed for select="random").

    Returns:
      (6,) action (t [m], r [rad]) about points[0], world frame.
    """
    _common.check_single(self.name, self.out_dim, outputs, points, classes, mask)
    if self.select in ("mean", "tool_mean"):
      phys = self.normalizer.decode_dense(outputs)
      acts = jax.vmap(geometry.dense_to_action, in_axes=(0, 0, None))(phys, points, points[0])
      return self._mean_action(acts, classes, mask)
    i = self.select_point(points, classes, mask, key)
    return geometry.dense_to_action(self.normalizer.decode_dense(outputs[i]), points[i], points[0])


@dataclasses.dataclass(frozen=True)
class LWPHead:
  """LWP-Dense: 6D transform plus a weight per point; test time uses the largest-weight point (Eq. 4).

  Channel 6 is the weight's pre-activation a_i; every sum, normalisation and arg-max runs over the
  `dense_points` set S (the paper's: all N points).

  weighting (what w_i is):
    "literal" (the paper's Eq. 3 as written): w_i = softplus(a_i), no normalisation. The paper calls
      w_i a weight and gives no normalisation; a non-negative map is the least that keeps Eq. 3
      bounded below (with w_i = a_i the loss would fall without bound by driving every a_i to
      -inf). softplus rather than relu: it is smooth, every w_i keeps a gradient (a relu point at
      w_i = 0 is dead for good), and w_i > 0 keeps Eq. 4's arg-max defined (relu can tie every
      point at 0). Nothing in this loss stops sum_i w_i -> 0: the trivial minimiser.
    "softmax": w = softmax(a) over S, so sum_i w_i = 1; the minimiser then puts all mass on the
      point of smallest error instead.

  mode (what the loss is):
    "paper": loss = sum_{i in S} w_i e_i (Eq. 3), transforms and weights trained together.
    "decoupled" (our remedy; softmax weights only): the transforms get the uniform dense loss (as
      RP/SFP-Dense) and the weights are trained separately to predict which points are accurate:
        loss = mean_S(e) + weight_coef * KL(q || w),  q = softmax_S(-stop_grad(e) / temperature)
      so arg-max w is a learned estimate of the lowest-error point and the transform gradient does
      not depend on the weights. KL (not cross-entropy) so the loss is 0 at a perfect fit.

  Attributes:
    mode: "paper" or "decoupled". weighting: "literal" or "softmax"; None (the default) picks the
      mode's own, "literal" for "paper" and "softmax" for "decoupled". temperature: error scale
      (network units) of the target q. weight_coef: weight of the KL term (decoupled).
    dense_points: "all" or "tool", the set S (module docstring). loss_units, trans_scale, rot_scale:
      as `DenseHead` (the errors e_i; temperature is in the same units).
  """

  mode: str = "paper"
  weighting: str | None = None
  temperature: float = 0.1
  weight_coef: float = 0.1
  dense_points: str = "all"
  loss_units: str = "network"
  trans_scale: float = 0.02
  rot_scale: float = 0.05
  name: str = dataclasses.field(default="lwp_dense", init=False)
  out_dim: int = dataclasses.field(default=7, init=False)

  def __post_init__(self):
    if self.mode not in _LWP_MODES:
      raise ValueError(f"lwp_dense: mode must be one of {_LWP_MODES}, got {self.mode!r}")
    if self.weighting is None:
      object.__setattr__(self, "weighting", "literal" if self.mode == "paper" else "softmax")
    if self.weighting not in _LWP_WEIGHTINGS:
      raise ValueError(f"lwp_dense: weighting must be one of {_LWP_WEIGHTINGS}, got {self.weighting!r}")
    if self.mode == "decoupled" and self.weighting != "softmax":
      raise ValueError("lwp_dense: mode='decoupled' needs weighting='softmax' (its KL target is a distribution), "
                       f"got weighting={self.weighting!r}")
    _check_dense_points("lwp_dense", self.dense_points)
    _check_loss_units("lwp_dense", self.loss_units)
    if not self.temperature > 0:
      raise ValueError(f"lwp_dense: temperature must be > 0, got {self.temperature!r}")
    if not self.weight_coef >= 0:
      raise ValueError(f"lwp_dense: weight_coef must be >= 0, got {self.weight_coef!r}")
    self.normalizer

  @property
  def normalizer(self) -> _common.Normalizer:
    return _common.Normalizer(trans=self.trans_scale, rot=self.rot_scale)

  @staticmethod
  def _log_softmax(logits, on):
    """log softmax of (N,) logits over the points `on`; 0 (not -inf) elsewhere, NaN-free grads."""
    top = jax.lax.stop_gradient(jnp.max(jnp.where(on, logits, -jnp.inf)))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    x = jnp.where(on, logits, top) - top  # <= 0 on the set, 0 elsewhere (masked below)
    lse = jnp.log(jnp.maximum(jnp.sum(jnp.where(on, jnp.exp(x), 0.0)), 1e-30))
    return jnp.where(on, x - lse, 0.0)

  def weights(self, logits: jax.Array, classes: jax.Array, mask: jax.Array) -> jax.Array:
    """(N,) weights w_i of one instance from channel 6 (`weighting`); 0 outside the point set."""
    on = point_set(self.dense_points, classes, mask)
    if self.weighting == "literal":
      return jnp.where(on, jax.nn.softplus(logits), 0.0)
    return jnp.where(on, jnp.exp(self._log_softmax(logits, on)), 0.0)

  def select_point(self, outputs, classes, mask) -> jax.Array:
    """Eq. 4: index (int32) of the largest weight in the point set; 0 if the set is empty."""
    on = point_set(self.dense_points, classes, mask)
    return jnp.argmax(jnp.where(on, outputs[:, 6], -jnp.inf)).astype(jnp.int32)

  def loss(self, outputs: jax.Array, batch: dict) -> tuple[jax.Array, dict]:
    """Training loss.

    Args:
      outputs: (B, N, 7) network output: [..., :6] transform (network units), [..., 6] weight
        pre-activation.
      batch: as `DenseHead.loss`.

    Returns:
      (scalar, metrics): loss, trans_err [m], rot_err [rad] of the largest-weight action,
      w_sum (mean sum of the weights; 1 under softmax), w_max (mean share of the largest weight,
      max w / sum w), w_entropy (mean entropy of w / sum w, nats).
    """
    _common.check_batch(self.name, self.out_dim, outputs, batch)

    def one(out, points, classes, mask, action, pivot):
      err = _errors(self, out[:, :6], points, action, pivot)
      on = point_set(self.dense_points, classes, mask)
      w = self.weights(out[:, 6], classes, mask)
      if self.mode == "paper":
        loss = jnp.sum(w * err)
      else:
        logw = self._log_softmax(out[:, 6], on)
        logq = self._log_softmax(-jax.lax.stop_gradient(err) / self.temperature, on)
        kl = jnp.sum(jnp.where(on, jnp.exp(logq) * (logq - logw), 0.0))
        loss = _common.masked_mean(err, on) + self.weight_coef * kl
      i = self.select_point(out, classes, mask)
      t_err, r_err = _common.action_errors(_actions_at(self, out[i, :6], points[i], pivot), action)
      total = jnp.sum(jax.lax.stop_gradient(w))
      share = jax.lax.stop_gradient(w) / jnp.maximum(total, 1e-30)
      entropy = -jnp.sum(jnp.where(share > 0, share * jnp.log(jnp.where(share > 0, share, 1.0)), 0.0))
      return loss, t_err, r_err, total, jnp.max(share), entropy

    loss, t_err, r_err, w_sum, w_max, ent = jax.vmap(one)(
        outputs, batch["points"], batch["classes"], batch["mask"], batch["action"], batch["pivot"]
    )
    loss = jnp.mean(loss)
    metrics = {
        "loss": loss,
        "trans_err": jnp.mean(t_err),
        "rot_err": jnp.mean(r_err),
        "w_sum": jnp.mean(w_sum),
        "w_max": jnp.mean(w_max),
        "w_entropy": jnp.mean(ent),
    }
    return loss, metrics

  def action(self, outputs, points, classes, mask, key=None) -> jax.Array:
    """Action at the largest-weight point of the point set (Eq. 4; key unused).

    Args:
      outputs: (N, 7). points: (N, 3) [m] world, point 0 = pivot. classes: (N, 3). mask: (N,).

    Returns:
      (6,) action (t [m], r [rad]) about points[0], world frame.
    """
    _common.check_single(self.name, self.out_dim, outputs, points, classes, mask)
    i = self.select_point(outputs, classes, mask)
    return geometry.dense_to_action(self.normalizer.decode_dense(outputs[i, :6]), points[i], points[0])
