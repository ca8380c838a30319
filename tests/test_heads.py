"""Action heads: exact labels give back the action, loss 0 there and > 0 elsewhere, finite grads."""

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


def exact_outputs(head, batch, logits=None):
  """Network outputs that encode the labels exactly (through the head's own normalizer)."""
  norm = head.normalizer
  if head.name == "flow":
    flow = jax.vmap(geometry.transform_to_flow)(batch["action"], batch["points"], batch["pivot"])
    return norm.encode_flow(flow)
  dense = jax.vmap(geometry.dense_labels)(batch["action"], batch["points"], batch["pivot"])
  out = norm.encode_dense(dense)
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
  with pytest.raises(ValueError, match="trans must be a positive"):
    heads.get("flow", trans_scale=0.0)
  assert heads.get("flow", consistency_weight=0.3).consistency_weight == 0.3
  hash(heads.get("lwp_dense"))  # usable as a jit static argument


@pytest.mark.parametrize("name", ALL)
def test_exact_labels_give_back_the_action_and_zero_loss(name):
  head = heads.get(name)
  batch = make_batch()
  out = exact_outputs(head, batch, logits=jnp.asarray(RNG.normal(size=(B, N)), jnp.float32))
  loss_fn, grad_fn, act_fn = _jitted(head)
  for seed in range(3):  # rp_dense draws a random tool point per key
    got = act_fn(out, batch, jax.random.PRNGKey(seed))
    np.testing.assert_allclose(np.asarray(got), np.asarray(batch["action"]), atol=2e-6)
  loss, metrics = loss_fn(out, batch)
  if name == "flow":
    # SVD in float32: residual flow ~1e-7 m, i.e. ~1e-5 network units, squared ~1e-10.
    assert 0 <= float(loss) < 1e-8
  else:
    # Labels are O(1) in network units; the test builds them eagerly and the jitted loss rebuilds
    # them fused, so they agree to a few float32 ulp (1.2e-7 each), not bit for bit.
    assert 0 <= float(loss) < 1e-6
  assert float(metrics["trans_err"]) < 2e-6 and float(metrics["rot_err"]) < 2e-5
  g = grad_fn(out, batch)
  assert g.shape == out.shape and np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("name", ALL)
def test_loss_positive_away_from_labels_and_grads_finite(name):
  head = heads.get(name)
  batch = make_batch(1)
  out = exact_outputs(head, batch)
  loss_fn, grad_fn, _ = _jitted(head)
  noisy = out + 0.3 * jnp.asarray(RNG.normal(size=out.shape), jnp.float32)
  loss, metrics = loss_fn(noisy, batch)
  assert float(loss) > 1e-3
  assert float(metrics["trans_err"]) > 1e-4 and float(metrics["rot_err"]) > 1e-4
  assert np.all(np.isfinite(np.asarray(grad_fn(noisy, batch))))
  # a wrong action label (same outputs) is penalised too
  shifted = dict(batch, action=batch["action"] + jnp.array([0.01, 0, 0, 0, 0.02, 0]))
  assert float(loss_fn(out, shifted)[0]) > 1e-3


def test_which_points_are_supervised():
  batch = make_batch(2)
  tool = np.asarray(batch["classes"][..., 0] > 0.5) & np.asarray(batch["mask"])
  for name, dense_points in (("sfp_single", "tool"), ("rp_dense", "tool"), ("sfp_dense", "all"), ("lwp_dense", "tool")):
    head = heads.get(name, dense_points=dense_points)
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
        expect = dense_points == "all" and name != "lwp_dense"
      else:
        expect = True
      assert changed == expect, (name, kind)


def test_dense_loss_values_match_numpy():
  """Eq. 1 / Eq. 2 (mean over tool points) / Eq. 3 against an independent float64 computation."""
  batch = make_batch(3)
  pts, act, piv = (np.asarray(batch[k], np.float64) for k in ("points", "action", "pivot"))
  tool = np.asarray(batch["classes"][..., 0] > 0.5) & np.asarray(batch["mask"])
  ts, rs = 0.004, 0.2  # non-default scales (shared with the normalisation test: one compile)
  out = RNG.normal(size=(B, N, 7))
  err = np.zeros((B, N))
  for b in range(B):
    rm = np_rodrigues(act[b, 3:])
    lab = np.concatenate([np.tile(act[b, 3:], (N, 1)), act[b, :3] + (pts[b] - piv[b]) @ (rm - np.eye(3)).T], -1)
    err[b] = np.linalg.norm(out[b, :, :6] - lab / np.array([rs] * 3 + [ts] * 3), axis=-1)
  logit = np.where(tool, out[..., 6], -np.inf)
  w = np.exp(logit - logit.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  want = {
      "sfp_single": err[:, 0].mean(),
      "rp_dense": np.mean([err[b][tool[b]].mean() for b in range(B)]),
      "lwp_dense": np.sum(w * err, -1).mean(),
  }
  for name, ref in want.items():
    head = heads.get(name, trans_scale=ts, rot_scale=rs)
    o = jnp.asarray(out[..., : head.out_dim], jnp.float32)
    np.testing.assert_allclose(float(_jitted(head)[0](o, batch)[0]), ref, rtol=1e-5)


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


def test_rp_dense_selects_valid_tool_points_only():
  head = heads.get("rp_dense")
  batch = make_batch(6)
  pts, cls, mask = batch["points"][1], batch["classes"][1], batch["mask"][1]
  idx = jax.vmap(lambda k: head.select_point(pts, cls, mask, k))(jax.random.split(jax.random.PRNGKey(0), 200))
  tool = np.asarray(cls[:, 0] > 0.5) & np.asarray(mask)
  idx = np.asarray(idx)
  assert tool[idx].all()
  assert len(np.unique(idx)) == tool.sum()  # 200 draws hit every one of the few tool points
  with pytest.raises(ValueError, match="needs a PRNG key"):
    head.action(jnp.zeros((N, 6)), pts, cls, mask, None)


def test_lwp_argmax_and_modes():
  batch = make_batch(7)
  head = heads.get("lwp_dense")
  out = exact_outputs(head, batch)
  # Point 3 has the largest weight but a wrong transform: the action must come from it.
  bad = out.at[:, 3, 6].set(10.0).at[:, 3, 3].add(5.0)
  a = _jitted(head)[2](bad, batch, jax.random.PRNGKey(0))
  assert np.abs(np.asarray(a[:, 0] - batch["action"][:, 0])).min() > 0.05
  # paper mode: the weight gradient moves mass towards the accurate points (the collapse path).
  g = _jitted(head)[1](bad, batch)
  assert np.all(np.asarray(g[:, 3, 6]) > 0)
  # decoupled mode: zero loss needs uniform weights over tool points at a perfect fit ...
  dec = heads.get("lwp_dense", mode="decoupled")
  assert float(_jitted(dec)[0](out, batch)[0]) < 1e-6
  skew = out.at[:, 4, 6].set(3.0)
  assert float(_jitted(dec)[0](skew, batch)[0]) > 1e-3
  # ... and the transform channels' gradient does not depend on the weights.
  noisy = bad + 0.1 * jnp.asarray(RNG.normal(size=bad.shape), jnp.float32)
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


def test_flow_head_grad_finite_on_a_symmetric_box_at_exact_labels():
  """A square box's tool points have coincident singular values (jax#8732's NaN case)."""
  head = heads.get("flow")
  batch = make_batch(8)
  corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (0.0, 1.0)]) * 0.1
  pts = np.asarray(batch["points"]).copy()
  pts[:, 1:9] = pts[:, :1] + corners  # points 1..8: the box corners (tool); point 0: floor centre
  is_tool = np.asarray(batch["classes"][..., 0] > 0.5)
  mask = np.asarray(batch["mask"]) & ((np.arange(N) < 9) | ~is_tool)  # tool = centre + corners only
  mask[:, :9] = True
  batch = dict(batch, points=jnp.asarray(pts, jnp.float32), mask=jnp.asarray(mask))
  out = exact_outputs(head, batch)
  g = _jitted(head)[1](out, batch)
  assert np.all(np.isfinite(np.asarray(g)))
  got = _jitted(head)[2](out, batch, jax.random.PRNGKey(0))
  np.testing.assert_allclose(np.asarray(got), np.asarray(batch["action"]), atol=2e-6)


def test_readme_example_runs():
  import pathlib

  text = (pathlib.Path(__file__).parents[1] / "README.md").read_text()
  section = text.split("### Heads and the Procrustes layer", 1)[1]
  code = section.split("```python\n", 1)[1].split("```", 1)[0]
  scope = {}
  exec(compile(code, "README.md", "exec"), scope)
  np.testing.assert_allclose(np.asarray(scope["R"]), np_rodrigues(np.asarray(scope["action"][0, 3:], np.float64)), atol=2e-6)
  assert scope["a"].shape == (6,) and np.isfinite(float(scope["loss"]))


@pytest.mark.parametrize("name", ["flow", "rp_dense", "lwp_dense"])
def test_loss_gradient_matches_finite_differences_float64(name):
  """(lwp's decoupled mode stops the gradient through its target on purpose: tested above.)"""
  head = heads.get(name)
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
