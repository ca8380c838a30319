"""Rigid-motion geometry: axis-angle <-> matrix, Procrustes with a stable VJP, flow <-> transform.

Conventions (BUILD_NOTES "the contract"): world frame, z up, metres and radians. An *action*
``a = (t_x, t_y, t_z, r_x, r_y, r_z)`` is a rigid motion about the pivot ``o`` (the pouring box's
floor centre): a point moves ``p -> R(r) (p - o) + o + t`` with ``R(r) = exp([r]_x)``.

* flow of a point under an action:      ``f(p) = t + (R - I)(p - o)``
* dense 6D label at a point ``p_i``:    ``T_i = (r, t + (R - I)(p_i - o))``  (axis-angle first)

Every function here is written for a single instance (one rotation, one point set); ``jax.vmap``
them for a batch. ``axis_angle_to_matrix`` and ``matrix_to_axis_angle`` also broadcast over
leading dimensions.

Example:
  >>> import jax, jax.numpy as jnp
  >>> from dense6d_jax import geometry
  >>> pts = jax.random.normal(jax.random.PRNGKey(0), (50, 3))
  >>> act = jnp.array([0.01, 0.0, 0.02, 0.0, 0.1, 0.0])
  >>> flow = geometry.transform_to_flow(act, pts, pivot=pts[0])
  >>> geometry.flow_to_transform(pts, flow, jnp.ones(50, bool), pivot=pts[0])  # ~= act
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "rotation_angle",
    "procrustes",
    "flow_to_transform",
    "transform_to_flow",
    "dense_labels",
    "dense_to_action",
]

# Below this angle (rad) the Rodrigues coefficients use their Taylor series (error < theta^4/120).
_SMALL_ANGLE = 1e-3
# Relative floor on s_k + s_l in the Procrustes VJP (times s_1, plus an absolute 1e-30). Only
# active when two singular values sum to ~0, i.e. a rank-<=1 (collinear/coincident) point set
# where that rotation component is undetermined; the loss through the points is unaffected.
_GRAD_EPS = 1e-6
# Added to the diagonal of the correlation matrix: selects R = I for coincident point sets
# (M = 0) and is far below float32 resolution for any real set.
_PROCRUSTES_REG = 1e-20


def _check_last(x: jax.Array, size: int, name: str, fn: str) -> None:
  if x.shape[-1:] != (size,):
    raise ValueError(f"{fn}: {name} must have last dimension {size}, got shape {x.shape}")


def _hat(r: jax.Array) -> jax.Array:
  """Skew matrix [r]_x with [r]_x v = r x v.  (..., 3) -> (..., 3, 3)."""
  x, y, z = r[..., 0], r[..., 1], r[..., 2]
  zero = jnp.zeros_like(x)
  return jnp.stack(
      [
          jnp.stack([zero, -z, y], -1),
          jnp.stack([z, zero, -x], -1),
          jnp.stack([-y, x, zero], -1),
      ],
      -2,
  )


def _rodrigues_coefficients(r: jax.Array) -> tuple[jax.Array, jax.Array]:
  """A = sin(th)/th, B = (1 - cos th)/th^2 for th = |r|, accurate and differentiable at th = 0."""
  th2 = jnp.sum(r * r, axis=-1)
  small = th2 < _SMALL_ANGLE**2
  th = jnp.sqrt(jnp.where(small, 1.0, th2))  # safe: no sqrt(0) in the gradient
  a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
  # (1 - cos th)/th^2 = 0.5 (sin(th/2)/(th/2))^2 avoids the 1 - cos cancellation in float32.
  half = jnp.sin(0.5 * th) / (0.5 * th)
  b = jnp.where(small, 0.5 - th2 / 24.0, 0.5 * half * half)
  return a, b


def _rotation_minus_identity(r: jax.Array) -> jax.Array:
  """exp([r]_x) - I computed without the 1 - 1 cancellation.  (..., 3) -> (..., 3, 3)."""
  a, b = _rodrigues_coefficients(r)
  k = _hat(r)
  return a[..., None, None] * k + b[..., None, None] * (k @ k)


def axis_angle_to_matrix(r: jax.Array) -> jax.Array:
  """Rotation matrix of an axis-angle vector (Rodrigues).

  Args:
    r: (..., 3) axis-angle, radians (direction = axis, norm = angle).

  Returns:
    (..., 3, 3) rotation matrix R with R v = rotation of v about r by |r|. Accurate and with
    finite gradients at r = 0.
  """
  _check_last(r, 3, "r", "axis_angle_to_matrix")
  return jnp.eye(3, dtype=r.dtype) + _rotation_minus_identity(r)


def _matrix_to_quaternion(m: jax.Array) -> jax.Array:
  """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
  m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
  tr = m00 + m11 + m22
  # 4 q_i^2 for each of w, x, y, z; the largest gives the best-conditioned formula.
  sq = jnp.stack([1.0 + tr, 1.0 + 2 * m00 - tr, 1.0 + 2 * m11 - tr, 1.0 + 2 * m22 - tr], -1)
  big = 0.5 * jnp.sqrt(jnp.maximum(sq, 1e-12))  # clamped: unselected branches stay finite
  d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
  s10, s20, s21 = m[..., 1, 0] + m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2]
  qw, qx, qy, qz = (big[..., i] for i in range(4))
  cands = jnp.stack(
      [
          jnp.stack([qw, d21 / (4 * qw), d02 / (4 * qw), d10 / (4 * qw)], -1),
          jnp.stack([d21 / (4 * qx), qx, s10 / (4 * qx), s20 / (4 * qx)], -1),
          jnp.stack([d02 / (4 * qy), s10 / (4 * qy), qy, s21 / (4 * qy)], -1),
          jnp.stack([d10 / (4 * qz), s20 / (4 * qz), s21 / (4 * qz), qz], -1),
      ],
      -2,
  )  # (..., 4 candidates, 4)
  sel = jnp.argmax(sq, axis=-1)
  q = jnp.take_along_axis(cands, sel[..., None, None], axis=-2)[..., 0, :]
  q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
  return jnp.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(m: jax.Array) -> jax.Array:
  """Axis-angle vector of a rotation matrix (inverse of `axis_angle_to_matrix`).

  Goes through a Shepperd quaternion, so it is accurate near 0 and near pi (no acos of a trace).

  Args:
    m: (..., 3, 3) rotation matrix (orthonormal, det +1).

  Returns:
    (..., 3) axis-angle in radians, angle in [0, pi]. At exactly pi the sign of the axis is
    arbitrary (both are correct). Finite gradients at the identity.
  """
  if m.shape[-2:] != (3, 3):
    raise ValueError(f"matrix_to_axis_angle: m must have trailing shape (3, 3), got {m.shape}")
  q = _matrix_to_quaternion(m)
  w, v = q[..., 0], q[..., 1:]
  n2 = jnp.sum(v * v, axis=-1)
  small = n2 < _SMALL_ANGLE**2
  n = jnp.sqrt(jnp.where(small, 1.0, n2))
  # angle / sin(angle/2) = 2 atan2(n, w) / n; series for small n (w ~ 1 there).
  f = jnp.where(small, (2.0 / w) * (1.0 - n2 / (3.0 * w * w)), 2.0 * jnp.arctan2(n, w) / n)
  return v * f[..., None]


def rotation_angle(m: jax.Array) -> jax.Array:
  """Rotation angle in [0, pi] of (..., 3, 3) rotation matrices (e.g. geodesic error R_a^T R_b)."""
  q = _matrix_to_quaternion(m)
  return 2.0 * jnp.arctan2(jnp.linalg.norm(q[..., 1:], axis=-1), q[..., 0])


# ---------------------------------------------------------------------------------------------
# Procrustes
# ---------------------------------------------------------------------------------------------


def _det3(a: jax.Array) -> jax.Array:
  """Determinant of a (3, 3) matrix by cofactors (no LU: cheaper, batch-friendly on GPUs)."""
  return jnp.dot(a[0], jnp.cross(a[1], a[2]))


def _polar_svd(m: jax.Array):
  """SVD with the reflection folded in: m = U' diag(s') V^T, det(U' V^T) = +1, s'_3 signed."""
  u, s, vt = jnp.linalg.svd(m)
  d = jnp.sign(_det3(u) * _det3(vt))
  d = jnp.where(d == 0, 1.0, d).astype(m.dtype)
  flip = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])
  u = u * flip[None, :]
  s = s * flip
  return u, s, vt.T


@jax.custom_vjp
def _special_polar(m: jax.Array) -> jax.Array:
  """The rotation R in SO(3) maximising tr(R^T m) (m = U S V^T -> R = U diag(1,1,det UV^T) V^T)."""
  u, _, v = _polar_svd(m)
  return u @ v.T


def _special_polar_fwd(m):
  u, s, v = _polar_svd(m)
  return u @ v.T, (u, s, v)


def _special_polar_bwd(res, g):
  # With R = U' V^T, m = R P and P = V diag(s') V^T: R^T dm - dm^T R = Omega P + P Omega where
  # R^T dR = V Omega' V^T ... giving Omega'_kl = (B - B^T)_kl / (s'_k + s'_l), B = U'^T dm V.
  # The adjoint is dL/dm = U' K V^T with K = (G~ - G~^T) / (s'_k + s'_l), G~ = U'^T G V
  # (RoMa's formulation). Well conditioned unless two signed singular values sum to ~0.
  u, s, v = res
  gt = u.T @ g @ v
  denom = s[:, None] + s[None, :]
  floor = _GRAD_EPS * jnp.abs(s[0]) + 1e-30
  denom = jnp.where(jnp.abs(denom) < floor, floor, denom)
  k = (gt - gt.T) / denom
  return (u @ k @ v.T,)


_special_polar.defvjp(_special_polar_fwd, _special_polar_bwd)


def procrustes(
    src: jax.Array,
    dst: jax.Array,
    weights: jax.Array | None = None,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
  """Weighted Kabsch: the rigid motion (R, t) minimising sum_i w_i |R src_i + t - dst_i|^2.

  Reflection-corrected (det R = +1). The gradient is a custom VJP of the polar factor that stays
  finite and correct when singular values coincide (an exact rotation: jnp.linalg.svd's own
  gradient is NaN there, jax#8732). Degenerate sets (collinear or coincident points, or all
  weight on one point) give a finite result and gradient; the undetermined rotation component
  (about the line, or all of it) is then arbitrary but does not move the given points.

  Args:
    src: (N, 3) source points (any frame, metres).
    dst: (N, 3) corresponding target points, same frame.
    weights: optional (N,) non-negative weights (need not be normalised). Default uniform.
    mask: optional (N,) bool; False points get weight 0.

  Returns:
    R: (3, 3) rotation, t: (3,) translation, so dst_i ~= R @ src_i + t.
  """
  if src.ndim != 2 or src.shape[-1] != 3 or dst.shape != src.shape:
    raise ValueError(f"procrustes: src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
  n = src.shape[0]
  w = jnp.ones((n,), src.dtype) if weights is None else jnp.asarray(weights, src.dtype)
  if w.shape != (n,):
    raise ValueError(f"procrustes: weights must be ({n},), got {w.shape}")
  if mask is not None:
    if mask.shape != (n,):
      raise ValueError(f"procrustes: mask must be ({n},), got {mask.shape}")
    w = jnp.where(mask, w, 0.0)
  w = w / jnp.maximum(jnp.sum(w), jnp.finfo(src.dtype).tiny)
  mu_s = w @ src
  mu_d = w @ dst
  sc = src - mu_s
  dc = dst - mu_d
  m = (dc * w[:, None]).T @ sc  # (3, 3) = sum_i w_i dc_i sc_i^T
  m = m + _PROCRUSTES_REG * jnp.eye(3, dtype=m.dtype)
  r = _special_polar(m)
  t = mu_d - r @ mu_s
  return r, t


# ---------------------------------------------------------------------------------------------
# Flow, dense labels, actions (all about the pivot o)
# ---------------------------------------------------------------------------------------------


def _split_action(action: jax.Array, fn: str) -> tuple[jax.Array, jax.Array]:
  if action.shape != (6,):
    raise ValueError(f"{fn}: action must be (6,) = (t_xyz [m], r_xyz [rad]), got {action.shape}")
  return action[:3], action[3:]


def _check_points(points: jax.Array, pivot: jax.Array, fn: str) -> None:
  if points.ndim != 2 or points.shape[-1] != 3:
    raise ValueError(f"{fn}: points must be (N, 3), got {points.shape}")
  if pivot.shape != (3,):
    raise ValueError(f"{fn}: pivot must be (3,), got {pivot.shape}")


def transform_to_flow(action: jax.Array, points: jax.Array, pivot: jax.Array) -> jax.Array:
  """Per-point flow of an action: f(p) = t + (R - I)(p - o).

  Args:
    action: (6,) (t [m], r [rad]) world frame, about the pivot.
    points: (N, 3) world-frame points [m].
    pivot: (3,) pivot o (pouring box floor centre) [m].

  Returns:
    (N, 3) displacement of each point [m] (no masking: zero non-tool points yourself).
  """
  _check_points(points, pivot, "transform_to_flow")
  t, r = _split_action(action, "transform_to_flow")
  return t + (points - pivot) @ _rotation_minus_identity(r).T


def flow_to_transform(
    points: jax.Array,
    flow: jax.Array,
    mask: jax.Array,
    weights: jax.Array | None = None,
    *,
    pivot: jax.Array,
) -> jax.Array:
  """The action whose flow best explains `flow` on the masked points (weighted Procrustes).

  Args:
    points: (N, 3) world-frame points [m].
    flow: (N, 3) per-point displacements [m].
    mask: (N,) bool, points that take part (e.g. tool points).
    weights: optional (N,) non-negative per-point weights.
    pivot: (3,) pivot o [m] the rotation is expressed about (keyword-only).

  Returns:
    (6,) action (t [m], r [rad]) about the pivot: p -> R (p - o) + o + t.
  """
  _check_points(points, pivot, "flow_to_transform")
  if flow.shape != points.shape:
    raise ValueError(f"flow_to_transform: flow must match points {points.shape}, got {flow.shape}")
  # Procrustes in pivot-centred coordinates: then its translation is the action's t directly.
  rel = points - pivot
  r, t = procrustes(rel, rel + flow, weights=weights, mask=mask)
  return jnp.concatenate([t, matrix_to_axis_angle(r)])


def dense_labels(action: jax.Array, points: jax.Array, pivot: jax.Array) -> jax.Array:
  """Dense 6D transformation labels T_i = (r, t + (R - I)(p_i - o)) at every point.

  Args:
    action: (6,) (t [m], r [rad]) about the pivot.
    points: (N, 3) world-frame points [m].
    pivot: (3,) pivot o [m].

  Returns:
    (N, 6): [:, :3] axis-angle r [rad] (the same at every point), [:, 3:] translation of the
    tool's motion expressed at p_i [m] (= the flow of p_i).
  """
  _check_points(points, pivot, "dense_labels")
  _, r = _split_action(action, "dense_labels")
  flow = transform_to_flow(action, points, pivot)
  return jnp.concatenate([jnp.broadcast_to(r, flow.shape), flow], axis=-1)


def dense_to_action(transform: jax.Array, point: jax.Array, pivot: jax.Array) -> jax.Array:
  """The action implied by a dense 6D transformation predicted at one point.

  Args:
    transform: (6,) T_i = (r_i [rad], tau_i [m]) expressed at point p_i.
    point: (3,) p_i [m].
    pivot: (3,) pivot o [m].

  Returns:
    (6,) action (t, r) about the pivot with r = r_i, t = tau_i - (R - I)(p_i - o).
  """
  if transform.shape != (6,) or point.shape != (3,) or pivot.shape != (3,):
    raise ValueError(
        "dense_to_action: expected transform (6,), point (3,), pivot (3,), got "
        f"{transform.shape}, {point.shape}, {pivot.shape}"
    )
  r, tau = transform[:3], transform[3:]
  t = tau - _rotation_minus_identity(r) @ (point - pivot)
  return jnp.concatenate([t, r])
