"""Action heads against float64 NumPy references: losses, the test-time point rule, gradients.

The "exact outputs" tests give a head outputs that are the correct transform only at the points its
rule may read out, and garbage elsewhere, so a wrong selection rule gives a wrong action.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import geometry, heads

B, N = 3, 24
RNG = np.random.default_rng(1)


def np_rodrigues(r):
  th = np.linalg.norm(r)
  k = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
  if th == 0:
    return np.eye(3)
  return np.eye(3) + np.sin(th) / th * k + (1 - np.cos(th)) / th**2 * (k @ k)


def make_batch(seed=0):
  """Tiny batch: point 0 = pivot (tool); ~10 tool points on a box, the rest target/water; some invalid."""
  rng = np.random.default_rng(seed)
  pivot = rng.uniform(-0.2, 0.2, (B, 3))
  points = pivot[:, None] + rng.uniform(-0.12, 0.12, (B, N, 3)) * np.array([1, 1, 2])
  points[:, 0] = pivot
  points[:, 12:] += np.array([0.3, 0.0, 0.0])  # target / water further along +x
  cls = np.zeros((B, N), int)
  cls[:, 12:18] = 1
  cls[:, 18:] = 2
  mask = np.ones((B, N), bool)
  mask[:, [5, 20]] = False
  mask[1, 10:] = False
  actions = np.concatenate([rng.uniform(-0.08, 0.08, (B, 3)), rng.uniform(-0.12, 0.12, (B, 3))], -1)
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  return {
      "points": f32(points),
      "classes": f32(np.eye(3)[cls]),
      "mask": jnp.asarray(mask),
      "action": f32(actions),
      "pivot": f32(pivot),
  }


def exact_outputs(head, batch, logits=None, exact_at=None):
  """Network outputs that encode the labels exactly (through the head's own normalizer).

  exact_at: optional (B, N) bool; outside it the transform channels are garbage (O(10) units).
  """
  norm = head.normalizer
  if head.name == "flow":
    flow = jax.vmap(geometry.transform_to_flow)(batch["action"], batch["points"], batch["pivot"])
    out = norm.encode_flow(flow)
  else:
    dense = jax.vmap(geometry.dense_labels)(batch["action"], batch["points"], batch["pivot"])
    out = norm.encode_dense(dense)
  if exact_at is not None:
    garbage = jnp.asarray(np.random.default_rng(11).normal(scale=10.0, size=out.shape), out.dtype)
    out = jnp.where(jnp.asarray(exact_at)[..., None], out, garbage)
  if head.out_dim == 7:
    logits = jnp.zeros(out.shape[:2]) if logits is None else logits
    out = jnp.concatenate([out, logits[..., None]], -1)
  return out


def batched_action(head, out, batch, key):
  keys = jax.random.split(key, out.shape[0])
  return jax.vmap(head.action)(out, batch["points"], batch["classes"], batch["mask"], keys)


@functools.lru_cache(maxsize=None)
def _jitted(head):
  """(loss_fn -> (loss, metrics), grad_fn -> d loss / d outputs, batched action fn).

  loss and grad share one compiled value_and_grad (compiles dominate this file's run time).
  """
  vg = jax.jit(jax.value_and_grad(head.loss, has_aux=True))
  loss = lambda o, b: vg(o, b)[0]
  grad = lambda o, b: vg(o, b)[1]
  act = jax.jit(functools.partial(batched_action, head))
  return loss, grad, act


ALL = heads.names()
# (name, options): every registered head and its named variants, spelt out (test_registry checks
# which of them are the defaults).
VARIANTS = [
    ("flow", {}),
    ("sfp_single", {}),
    ("rp_dense", {"dense_points": "all"}),
    ("rp_dense", {"dense_points": "tool"}),
    ("sfp_dense", {"dense_points": "all"}),
    ("sfp_dense", {"dense_points": "tool"}),
    ("lwp_dense", {"weighting": "literal", "dense_points": "all"}),
    ("lwp_dense", {"weighting": "literal", "dense_points": "tool"}),
    ("lwp_dense", {"weighting": "softmax", "dense_points": "all"}),
    ("lwp_dense", {"weighting": "softmax", "dense_points": "tool"}),
    ("lwp_dense", {"mode": "decoupled", "dense_points": "all"}),
]
VARIANT_IDS = [n + "".join(f"-{v}" for v in o.values()) for n, o in VARIANTS]


def np_sets(batch):
  """(tool, valid) (B, N) bool masks of a batch, NumPy."""
  valid = np.asarray(batch["mask"])
  return np.asarray(batch["classes"][..., 0] > 0.5) & valid, valid


def np_point_set(head, batch):
  tool, valid = np_sets(batch)
  return valid if getattr(head, "dense_points", "tool") == "all" else tool


def np_softmax(a, on):
  x = np.where(on, a, -np.inf)
  w = np.exp(x - x.max(-1, keepdims=True))
  return w / w.sum(-1, keepdims=True)


def np_softplus(a):
  return np.logaddexp(0.0, a)


def lwp_logits(batch):
  """(B, N) weight pre-activations whose largest value sits on an invalid tool point (5), then a
  valid non-tool point (14), then a tool point (3): each point set has a different arg-max."""
  a = np.random.default_rng(12).normal(size=(B, N))
  a[:, 5], a[:, 14], a[:, 3] = 9.0, 8.0, 7.0
  return a


def test_registry():
  assert set(ALL) == {"flow", "sfp_single", "rp_dense", "sfp_dense", "lwp_dense"}
  assert [heads.get(n).out_dim for n in ALL] == [3, 6, 6, 6, 7]
  with pytest.raises(ValueError, match="valid heads: flow, sfp_single, rp_dense, sfp_dense, lwp_dense"):
    heads.get("nope")
  with pytest.raises(ValueError, match=r"unknown option\(s\) \['lamda'\]"):
    heads.get("flow", lamda=0.2)
  with pytest.raises(ValueError, match="select"):
    heads.get("rp_dense", select="pivot")  # would make the name lie
  with pytest.raises(ValueError, match="dense_points must be one of"):
    heads.get("sfp_dense", dense_points="water")
  with pytest.raises(ValueError, match="dense_points must be one of"):
    heads.get("lwp_dense", dense_points="water")
  with pytest.raises(ValueError, match=r"\['dense_points'\] have no effect on it"):
    heads.get("sfp_single", dense_points="tool")  # Eq. 1: point 0 only, for loss and readout
  with pytest.raises(ValueError, match="weighting must be one of"):
    heads.get("lwp_dense", weighting="relu")
  with pytest.raises(ValueError, match="mode='decoupled' needs weighting='softmax'"):
    heads.get("lwp_dense", mode="decoupled", weighting="literal")
  with pytest.raises(ValueError, match="trans must be a positive"):
    heads.get("flow", trans_scale=0.0)
  assert heads.get("flow", consistency_weight=0.3).consistency_weight == 0.3
  # The registered defaults are the paper's readings; the others are named options.
  assert heads.get("rp_dense").dense_points == heads.get("sfp_dense").dense_points == "all"
  lwp = heads.get("lwp_dense")
  assert (lwp.mode, lwp.weighting, lwp.dense_points) == ("paper", "literal", "all")
  assert heads.get("lwp_dense", mode="decoupled") == heads.get("lwp_dense", mode="decoupled", weighting="softmax")
  hash(lwp)  # usable as a jit static argument


@pytest.mark.parametrize("name,options", VARIANTS, ids=VARIANT_IDS)
def test_exact_labels_give_zero_loss(name, options):
  head = heads.get(name, **options)
  batch = make_batch()
  decoupled = getattr(head, "mode", "") == "decoupled"
  # decoupled: zero loss needs uniform weights at a perfect fit (its KL target is uniform there).
  logits = np.zeros((B, N)) if decoupled else RNG.normal(size=(B, N))
  out = exact_outputs(head, batch, logits=jnp.asarray(logits, jnp.float32))
  loss_fn, grad_fn, _ = _jitted(head)
  loss, metrics = loss_fn(out, batch)
  if name == "flow":
    # SVD in float32: residual flow ~1e-7 m, i.e. ~1e-5 network units, squared ~1e-10.
    assert 0 <= float(loss) < 1e-8
  else:
    # Labels are O(1) in network units; the test builds them eagerly and the jitted loss rebuilds
    # them fused, so each e_i is a few float32 ulp (1.2e-7 each), not 0. LWP's literal loss sums
    # w_i e_i over the points, so its bound is that per-point bound times the weights' sum.
    scale = 1.0
    if getattr(head, "weighting", "") == "literal":
      scale = np.max(np.sum(np.where(np_point_set(head, batch), np_softplus(logits), 0.0), -1))
    assert 0 <= float(loss) < 1e-6 * scale
  assert float(metrics["trans_err"]) < 2e-6 and float(metrics["rot_err"]) < 2e-5
  g = grad_fn(out, batch)
  assert g.shape == out.shape and np.all(np.isfinite(np.asarray(g)))


def readout_points(head, batch, logits):
  """(B, N) bool: the points whose output the head's test-time rule may read (NumPy)."""
  tool, valid = np_sets(batch)
  if head.name == "flow":
    return tool  # Procrustes over the valid tool points
  if head.name in ("sfp_single", "sfp_dense"):
    return np.broadcast_to(np.arange(N) == 0, (B, N))
  on = np_point_set(head, batch)
  if head.name == "rp_dense":
    return on
  return np.arange(N)[None] == np.argmax(np.where(on, logits, -np.inf), -1)[:, None]  # Eq. 4


@pytest.mark.parametrize("name,options", VARIANTS, ids=VARIANT_IDS)
def test_action_reads_out_the_rule_s_point(name, options):
  """Outputs exact only where the rule may read, garbage elsewhere: the action is the label iff the
  rule reads the right point (a point outside the set, or the wrong arg-max, gives garbage)."""
  head = heads.get(name, **options)
  batch = make_batch()
  logits = lwp_logits(batch)
  where = readout_points(head, batch, logits)
  if head.name == "lwp_dense":  # the three point sets have three different arg-maxes
    assert (np.argmax(where, -1) == (14 if head.dense_points == "all" else 3))[[0, 2]].all()
  out = exact_outputs(head, batch, logits=jnp.asarray(logits, jnp.float32), exact_at=where)
  act_fn = _jitted(head)[2]
  for seed in range(4):  # rp_dense draws a random point of its set per key
    got = act_fn(out, batch, jax.random.PRNGKey(seed))
    np.testing.assert_allclose(np.asarray(got), np.asarray(batch["action"]), atol=3e-6)


@pytest.mark.parametrize("dense_points", ["all", "tool"])
def test_rp_dense_draws_every_point_of_its_set_and_nothing_else(dense_points):
  head = heads.get("rp_dense", dense_points=dense_points)
  batch = make_batch(6)
  tool, valid = np_sets(batch)
  want = valid if dense_points == "all" else tool
  draw = jax.jit(jax.vmap(head.select_point, in_axes=(None, None, None, 0)))
  keys = jax.random.split(jax.random.PRNGKey(0), 400)
  for b in range(B):
    idx = np.asarray(draw(batch["points"][b], batch["classes"][b], batch["mask"][b], keys))
    # 400 draws among <= 22 points miss one with probability < 22 (21/22)^400 ~ 2e-7.
    assert set(idx.tolist()) == set(np.flatnonzero(want[b]).tolist()), b
  with pytest.raises(ValueError, match="needs a PRNG key"):
    head.action(jnp.zeros((N, 6)), batch["points"][0], batch["classes"][0], batch["mask"][0], None)


def test_which_points_are_supervised():
  batch = make_batch(2)
  tool, _ = np_sets(batch)
  cases = [("sfp_single", {}), ("rp_dense", {"dense_points": "tool"}), ("sfp_dense", {"dense_points": "all"}),
           ("lwp_dense", {"weighting": "literal", "dense_points": "all"}),
           ("lwp_dense", {"weighting": "literal", "dense_points": "tool"}),
           ("lwp_dense", {"weighting": "softmax", "dense_points": "all"}),
           ("lwp_dense", {"mode": "decoupled", "dense_points": "tool"})]
  for name, options in cases:
    head = heads.get(name, **options)
    out = exact_outputs(head, batch)
    loss_fn = _jitted(head)[0]
    base = float(loss_fn(out, batch)[0])
    for i, kind in ((3, "tool"), (14, "nontool"), (5, "invalid"), (0, "pivot")):
      assert kind != "tool" or tool[0, i]
      bumped = out.at[0, i, :6].add(1.0)
      changed = abs(float(loss_fn(bumped, batch)[0]) - base) > 1e-3
      if kind == "invalid":
        expect = False
      elif name == "sfp_single":
        expect = kind == "pivot"
      elif kind == "nontool":
        expect = head.dense_points == "all"
      else:
        expect = True
      assert changed == expect, (name, options, kind)


def test_dense_loss_values_match_numpy():
  """Eq. 1, Eq. 2 (mean over the point set), Eq. 3 (each weighting, each set) and the decoupled
  loss, with LWP's weight metrics, against an independent float64 computation."""
  batch = make_batch(3)
  pts, act, piv = (np.asarray(batch[k], np.float64) for k in ("points", "action", "pivot"))
  tool, valid = np_sets(batch)
  ts, rs = 0.004, 0.2  # non-default scales (shared with the normalisation test: one compile)
  out = RNG.normal(size=(B, N, 7))
  err = np.zeros((B, N))
  for b in range(B):
    rm = np_rodrigues(act[b, 3:])
    lab = np.concatenate([np.tile(act[b, 3:], (N, 1)), act[b, :3] + (pts[b] - piv[b]) @ (rm - np.eye(3)).T], -1)
    err[b] = np.linalg.norm(out[b, :, :6] - lab / np.array([rs] * 3 + [ts] * 3), axis=-1)
  a = out[..., 6]
  mean_over = lambda on: np.mean([err[b][on[b]].mean() for b in range(B)])
  cases = [("sfp_single", {}, err[:, 0].mean(), None),
           ("rp_dense", {"dense_points": "all"}, mean_over(valid), None),
           ("rp_dense", {"dense_points": "tool"}, mean_over(tool), None)]
  for on, dense_points in ((valid, "all"), (tool, "tool")):
    for weighting, w in (("literal", np.where(on, np_softplus(a), 0.0)), ("softmax", np_softmax(a, on))):
      cases.append(("lwp_dense", {"weighting": weighting, "dense_points": dense_points}, np.sum(w * err, -1).mean(), w))
  w = np_softmax(a, valid)
  q = np_softmax(-err / 0.1, valid)
  kl = np.sum(np.where(valid, q * (np.log(np.where(valid, q, 1)) - np.log(np.where(valid, w, 1))), 0), -1)
  cases.append(("lwp_dense", {"mode": "decoupled", "dense_points": "all"}, mean_over(valid) + 0.1 * kl.mean(), w))
  for name, options, ref, w in cases:
    head = heads.get(name, trans_scale=ts, rot_scale=rs, **options)
    o = jnp.asarray(out[..., : head.out_dim], jnp.float32)
    loss, metrics = _jitted(head)[0](o, batch)
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5, err_msg=f"{name} {options}")
    if w is not None:
      total = w.sum(-1)
      share = w / total[:, None]
      ent = -np.sum(np.where(share > 0, share * np.log(np.where(share > 0, share, 1)), 0), -1)
      np.testing.assert_allclose(float(metrics["w_sum"]), total.mean(), rtol=1e-5)
      np.testing.assert_allclose(float(metrics["w_max"]), share.max(-1).mean(), rtol=1e-5)
      np.testing.assert_allclose(float(metrics["w_entropy"]), ent.mean(), rtol=1e-5)


def test_flow_loss_matches_numpy():
  batch = make_batch(4)
  pts, act, piv = (np.asarray(batch[k], np.float64) for k in ("points", "action", "pivot"))
  tool = np.asarray(batch["classes"][..., 0] > 0.5) & np.asarray(batch["mask"])
  head = heads.get("flow", trans_scale=0.01, consistency_weight=0.25)
  z = RNG.normal(size=(B, N, 3))
  match, cons = [], []
  for b in range(B):
    p = pts[b][tool[b]] - piv[b]
    f = z[b][tool[b]] * 0.01
    q = p + f
    h = (p - p.mean(0)).T @ (q - q.mean(0))
    u, _, vt = np.linalg.svd(h)
    r = vt.T @ np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
    implied = (p - p.mean(0)) @ r.T + q.mean(0) - p
    rm = np_rodrigues(act[b, 3:])
    label = act[b, :3] + p @ (rm - np.eye(3)).T
    match.append(np.mean(((implied - label) / 0.01) ** 2))
    cons.append(np.mean(((f - implied) / 0.01) ** 2))
  ref = np.mean(match) + 0.25 * np.mean(cons)
  loss, metrics = _jitted(head)[0](jnp.asarray(z, jnp.float32), batch)
  np.testing.assert_allclose(float(loss), ref, rtol=1e-4)
  np.testing.assert_allclose(float(metrics["loss_match"]), np.mean(match), rtol=1e-4)


def test_normalisation_round_trip_and_single_constant():
  norm = heads.Normalizer(trans=0.013, rot=0.07)
  x = jnp.asarray(RNG.normal(size=(5, 6)), jnp.float32)
  np.testing.assert_allclose(np.asarray(norm.decode_dense(norm.encode_dense(x))), np.asarray(x), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(norm.decode_flow(norm.encode_flow(x[:, :3]))), np.asarray(x[:, :3]), rtol=1e-6)
  batch = make_batch(5)
  for name in ("flow", "rp_dense", "lwp_dense"):  # one per head class
    head = heads.get(name, trans_scale=0.004, rot_scale=0.2)
    out = exact_outputs(head, batch)  # encoded with this head's constants
    got = _jitted(head)[2](out, batch, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(got), np.asarray(batch["action"]), atol=2e-6)
    # Flow: squared residual of a float32 SVD. Dense: unsquared norm of O(10)-unit labels
    # (0.08 m / 0.004) rebuilt under jit, a few ulp of 10 each.
    assert float(_jitted(head)[0](out, batch)[0]) < (1e-8 if name == "flow" else 1e-5)
    # The same outputs read by a head with another scale give a different (scaled) action:
    # decode really uses the constant, so a 0.004 / 0.01 mismatch would show up.
    other = heads.get(name, trans_scale=0.01, rot_scale=0.2)
    got2 = _jitted(other)[2](out, batch, jax.random.PRNGKey(0))
    if name != "flow":  # dense: t = tau - (R - I)(p - o), tau scaled by 2.5, r unchanged
      np.testing.assert_allclose(np.asarray(got2[:, 3:]), np.asarray(batch["action"][:, 3:]), atol=2e-6)
    assert np.abs(np.asarray(got2[:, :3] - batch["action"][:, :3])).max() > 1e-3


@pytest.mark.parametrize("dense_points", ["all", "tool"])
def test_lwp_weight_gradient_is_the_known_one(dense_points):
  """d loss / d a_i against float64 NumPy, for both weightings: the literal one is sigmoid(a_i) e_i / B
  > 0 on every point of the set (every weight pushed towards 0: the trivial minimiser), the softmax
  one w_i (e_i - sum_j w_j e_j) / B (mass moved towards the points of least error)."""
  batch = make_batch(7)
  pts, act, piv = (np.asarray(batch[k], np.float64) for k in ("points", "action", "pivot"))
  tool, valid = np_sets(batch)
  on = valid if dense_points == "all" else tool
  out = RNG.normal(size=(B, N, 7))
  err = np.zeros((B, N))
  for b in range(B):
    rm = np_rodrigues(act[b, 3:])
    lab = np.concatenate([np.tile(act[b, 3:], (N, 1)), act[b, :3] + (pts[b] - piv[b]) @ (rm - np.eye(3)).T], -1)
    err[b] = np.linalg.norm(out[b, :, :6] - lab / np.array([0.05] * 3 + [0.02] * 3), axis=-1)
  a = out[..., 6]
  w = np_softmax(a, on)
  want = {"literal": np.where(on, err / (1 + np.exp(-a)), 0.0) / B,
          "softmax": np.where(on, w * (err - np.sum(w * err, -1, keepdims=True)), 0.0) / B}
  for weighting, ref in want.items():
    head = heads.get("lwp_dense", weighting=weighting, dense_points=dense_points)
    g = np.asarray(_jitted(head)[1](jnp.asarray(out, jnp.float32), batch))
    np.testing.assert_allclose(g[..., 6], ref, rtol=1e-5, atol=1e-7, err_msg=weighting)
  assert np.all(want["literal"][on] > 0)


def test_lwp_decoupled_targets_and_gradients():
  batch = make_batch(7)
  for dense_points in ("all", "tool"):
    dec = heads.get("lwp_dense", mode="decoupled", dense_points=dense_points)
    out = exact_outputs(dec, batch)
    # zero loss needs uniform weights over the point set at a perfect fit ...
    assert float(_jitted(dec)[0](out, batch)[0]) < 1e-6
    for i in (4, 14):  # a tool point, a non-tool point: only the set's points carry weight
      skewed = float(_jitted(dec)[0](out.at[:, i, 6].set(3.0), batch)[0])
      assert (skewed > 1e-3) == (i == 4 or dense_points == "all"), (dense_points, i)
  # ... and the transform channels' gradient does not depend on the weights.
  noisy = out + 0.1 * jnp.asarray(RNG.normal(size=out.shape), jnp.float32)
  g1 = _jitted(dec)[1](noisy, batch)
  g2 = _jitted(dec)[1](noisy.at[..., 6].set(0.0), batch)
  np.testing.assert_allclose(np.asarray(g1[..., :6]), np.asarray(g2[..., :6]), atol=1e-7)
  assert not np.allclose(np.asarray(g1[..., 6]), 0.0)


def test_bad_shapes_name_the_problem():
  head = heads.get("rp_dense")
  batch = make_batch()
  with pytest.raises(ValueError, match=r"outputs must be \(B, N, 6\)"):
    head.loss(jnp.zeros((B, N, 3)), batch)
  with pytest.raises(ValueError, match="missing \\['pivot'\\]"):
    head.loss(jnp.zeros((B, N, 6)), {k: v for k, v in batch.items() if k != "pivot"})
  with pytest.raises(ValueError, match=r"batch\['mask'\] must be"):
    head.loss(jnp.zeros((B, N, 6)), dict(batch, mask=batch["mask"][:, :-1]))
  with pytest.raises(ValueError, match="classes must be"):
    heads.get("flow").action(jnp.zeros((N, 3)), batch["points"][0], batch["classes"][0, :3], batch["mask"][0])


def test_flow_head_gradient_on_a_symmetric_box():
  """A square box's tool points have coincident singular values (jax#8732's NaN case). At exact labels
  the loss is at its minimum, so its gradient is 0; next to them it matches float64 finite
  differences."""
  head = heads.get("flow")
  batch = make_batch(8)
  corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (0.0, 1.0)]) * 0.1
  pts = np.asarray(batch["points"]).copy()
  pts[:, 1:9] = pts[:, :1] + corners  # points 1..8: the box corners (tool); point 0: floor centre
  is_tool = np.asarray(batch["classes"][..., 0] > 0.5)
  mask = np.asarray(batch["mask"]) & ((np.arange(N) < 9) | ~is_tool)  # tool = centre + corners only
  mask[:, :9] = True
  batch = dict(batch, points=jnp.asarray(pts, jnp.float32), mask=jnp.asarray(mask))
  got = _jitted(head)[2](exact_outputs(head, batch), batch, jax.random.PRNGKey(0))
  np.testing.assert_allclose(np.asarray(got), np.asarray(batch["action"]), atol=2e-6)
  with jax.enable_x64(True):
    b64 = {k: (jnp.asarray(np.asarray(v), jnp.float64) if v.dtype == jnp.float32 else v)
           for k, v in batch.items()}
    b64 = {k: v[:1] for k, v in b64.items()}
    out = exact_outputs(head, b64)
    grad = jax.jit(jax.grad(lambda o: head.loss(o, b64)[0]))
    np.testing.assert_allclose(np.asarray(grad(out)), 0.0, atol=1e-12)
    near = out + 1e-3 * jnp.asarray(RNG.normal(size=out.shape))
    f = jax.jit(lambda o: head.loss(o, b64)[0])
    x = np.asarray(near)
    fd = np.zeros_like(x)
    for i in np.ndindex(x.shape):
      e = np.zeros_like(x)
      e[i] = 1e-6
      fd[i] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / 2e-6
    np.testing.assert_allclose(np.asarray(grad(near)), fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


def _readme_library_block():
  import pathlib

  text = (pathlib.Path(__file__).parents[1] / "README.md").read_text()
  section = text.split("## The library", 1)[1]
  return section.split("```python\n", 1)[1].split("```", 1)[0].splitlines()


def test_readme_example_runs():
  """The README's backbone, heads and Procrustes lines, run as written (the env and training lines are slow)."""
  lines = _readme_library_block()
  first = next(i for i, l in enumerate(lines) if l.startswith("pts = "))
  last = next(i for i, l in enumerate(lines) if l.startswith("R, t = "))
  code = "\n".join([l for l in lines[:first] if l.startswith(("import", "from"))] + lines[first:last + 1])
  scope = {}
  exec(compile(code, "README.md", "exec"), scope)
  assert scope["out"].shape == (2, 512, 6) and scope["action"].shape == (6,)
  idx = np.asarray(scope["idx"])
  assert np.asarray(scope["valid"]).all() and len(set(idx.tolist())) == 128
  np.testing.assert_allclose(np.asarray(scope["R"]), np.eye(3), atol=1e-5)
  np.testing.assert_allclose(np.asarray(scope["t"]), np.full(3, 0.01), atol=1e-5)


@pytest.mark.parametrize("name,options", [("flow", {}), ("rp_dense", {"dense_points": "all"}),
                                          ("lwp_dense", {"weighting": "literal", "dense_points": "all"}),
                                          ("lwp_dense", {"weighting": "softmax", "dense_points": "tool"})])
def test_loss_gradient_matches_finite_differences_float64(name, options):
  """(lwp's decoupled mode stops the gradient through its target on purpose: tested above.)"""
  head = heads.get(name, **options)
  with jax.enable_x64(True):
    batch = {k: (v.astype(jnp.float64) if v.dtype == jnp.float32 else v) for k, v in make_batch(9).items()}
    batch = {k: v[:1] for k, v in batch.items()}
    out = exact_outputs(head, batch) + 0.5 * jnp.asarray(RNG.normal(size=(1, N, head.out_dim)))
    f = jax.jit(lambda o: head.loss(o, batch)[0])
    g = np.asarray(jax.jit(jax.grad(lambda o: head.loss(o, batch)[0]))(out))
    x = np.asarray(out)
    fd = np.zeros_like(x)
    eps = 1e-6
    for i in np.ndindex(x.shape):
      e = np.zeros_like(x)
      e[i] = eps
      fd[i] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * eps)
  np.testing.assert_allclose(g, fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("select,dense_points", [("mean", "all"), ("mean", "tool"), ("tool_mean", "all")])
def test_averaging_readouts_against_numpy(select, dense_points):
  """select="mean" / "tool_mean" (readouts of ours): the mean of the actions implied at every point of the
  set, each decoded in float64 NumPy (t = tau - (R - I)(p - o), r), over arbitrary outputs; the points
  outside the set must not count, and loss's trans_err / rot_err are those of that mean action."""
  import dataclasses
  head = dataclasses.replace(heads.get("rp_dense", dense_points=dense_points), name="rp_mean", select=select)
  batch = make_batch(4)
  out = jnp.asarray(np.random.default_rng(3).normal(scale=1.5, size=(B, N, 6)), jnp.float32)
  tool, valid = np_sets(batch)
  on = tool if (select == "tool_mean" or dense_points == "tool") else valid
  pts, piv = np.asarray(batch["points"], np.float64), np.asarray(batch["pivot"], np.float64)
  phys = np.asarray(out, np.float64) * np.array([head.rot_scale] * 3 + [head.trans_scale] * 3)
  want = np.zeros((B, 6))
  for b in range(B):
    acts = [np.concatenate([phys[b, i, 3:] - (np_rodrigues(phys[b, i, :3]) - np.eye(3)) @ (pts[b, i] - piv[b]),
                            phys[b, i, :3]]) for i in np.flatnonzero(on[b])]
    want[b] = np.mean(acts, axis=0)
  got = np.asarray(batched_action(head, out, batch, jax.random.PRNGKey(0)))
  np.testing.assert_allclose(got, want, atol=2e-6)
  _, metrics = head.loss(out, batch)
  t_err = np.linalg.norm(want[:, :3] - np.asarray(batch["action"][:, :3]), axis=-1).mean()
  r_err = np.linalg.norm(want[:, 3:] - np.asarray(batch["action"][:, 3:]), axis=-1).mean()
  np.testing.assert_allclose([float(metrics["trans_err"]), float(metrics["rot_err"])], [t_err, r_err], rtol=1e-4)
  with pytest.raises(ValueError, match="no single point"):
    head.select_point(batch["points"][0], batch["classes"][0], batch["mask"][0], None)


def test_averaging_readouts_are_not_registered_names():
  with pytest.raises(ValueError, match="select"):
    heads.get("rp_dense", select="tool_mean")
  with pytest.raises(ValueError, match="select must be one of"):
    heads.DenseHead(select="median")
