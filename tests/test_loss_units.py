"""The dense heads' per-point error in network units (the default) and in raw units (`loss_units="raw"`, Eqs. 1-3
as written), against a float64 NumPy transcription of the label T*_i = (r, t + (R - I)(p_i - o))."""

from __future__ import annotations

import numpy as np
import pytest

from dense6d_jax import heads

TRANS, ROT = 0.02, 0.05  # the heads' default metres / radians per network unit


def _rodrigues(r):
  theta = np.linalg.norm(r)
  k = r / theta
  kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
  return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def _case(seed=0, n=12):
  rng = np.random.default_rng(seed)
  points = rng.uniform(-0.2, 0.2, (1, n, 3))
  pivot = points[:, 0]
  action = np.concatenate([rng.uniform(-0.01, 0.01, 3), rng.uniform(-0.05, 0.05, 3)])[None]
  out = rng.normal(0, 0.5, (1, n, 7))
  classes = np.zeros((1, n, 3)); classes[0, :4, 0] = 1; classes[0, 4:8, 1] = 1; classes[0, 8:, 2] = 1
  mask = np.ones((1, n), bool); mask[0, -2:] = False
  return points, pivot, action, out, classes, mask


def _reference_errors(points, pivot, action, out6, units):
  """(N,) float64 per-point errors of one instance."""
  t, r = action[:3], action[3:]
  rot = _rodrigues(r)
  labels = np.concatenate([np.broadcast_to(r, points.shape), t + (points - pivot) @ (rot - np.eye(3)).T], -1)
  scale = np.array([ROT] * 3 + [TRANS] * 3)
  if units == "raw":
    return np.linalg.norm(out6 * scale - labels, axis=-1)
  return np.linalg.norm(out6 - labels / scale, axis=-1)


@pytest.mark.parametrize("units", ["network", "raw"])
@pytest.mark.parametrize("name", ["rp_dense", "sfp_single", "lwp_dense"])
def test_dense_losses_in_either_unit_match_the_float64_reference(name, units):
  points, pivot, action, out, classes, mask = _case()
  head = heads.get(name, loss_units=units)
  out = out[..., :head.out_dim]
  batch = dict(points=points.astype(np.float32), classes=classes.astype(np.float32), mask=mask,
               action=action.astype(np.float32), pivot=pivot.astype(np.float32))
  loss, _ = head.loss(out.astype(np.float32), batch)
  err = _reference_errors(points[0], pivot[0], action[0], out[0, :, :6], units)
  if name == "rp_dense":
    want = err[mask[0]].mean()
  elif name == "sfp_single":
    want = err[0]
  else:  # Eq. 3, the literal weights softplus(a_i) over every valid point
    w = np.log1p(np.exp(out[0, :, 6]))
    want = np.sum(np.where(mask[0], w * err, 0.0))
  np.testing.assert_allclose(float(loss), want, rtol=2e-5)


def test_the_units_weigh_translation_and_rotation_differently():
  """A millimetre of translation error and a milliradian of rotation error: 2.5 : 1 in network units
  (1 / 0.02 against 1 / 0.05 per unit), 1 : 1 raw."""
  points, pivot, action, _, classes, mask = _case(n=4)
  mask[:] = True
  label_head = heads.get("sfp_single")
  import jax.numpy as jnp
  from dense6d_jax import geometry
  labels = np.asarray(geometry.dense_labels(jnp.asarray(action[0], jnp.float32), jnp.asarray(points[0], jnp.float32),
                                            jnp.asarray(pivot[0], jnp.float32)))
  exact = np.asarray(label_head.normalizer.encode_dense(jnp.asarray(labels)))
  batch = dict(points=points.astype(np.float32), classes=classes.astype(np.float32), mask=mask,
               action=action.astype(np.float32), pivot=pivot.astype(np.float32))
  losses = {}
  for units in ("network", "raw"):
    head = heads.get("sfp_single", loss_units=units)
    off_t = exact.copy(); off_t[0, 3] += 1e-3 / TRANS   # 1 mm along x at the pivot
    off_r = exact.copy(); off_r[0, 0] += 1e-3 / ROT     # 1 mrad about x
    losses[units] = [float(head.loss(o[None].astype(np.float32), batch)[0]) for o in (off_t, off_r)]
  np.testing.assert_allclose(losses["network"], [0.05, 0.02], rtol=2e-3)
  np.testing.assert_allclose(losses["raw"], [1e-3, 1e-3], rtol=2e-3)


def test_unknown_units_are_refused():
  with pytest.raises(ValueError, match="loss_units must be one of"):
    heads.get("rp_dense", loss_units="metres")
