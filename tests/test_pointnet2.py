"""PointNet++ backbone: a NumPy float64 forward pass as reference, mask invariance, precomputed
indices, no retracing."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import ops
from dense6d_jax.models import pointnet2
from test_ops import _ball_ref, _fps_ref, _knn_ref  # brute-force float64 point-op references

CFG = pointnet2.PRESETS["small"]
RANDOM = CFG.replace(fps_start="random")
B, N, F = 2, 64, 3


def _batch(seed, n_valid=(N, 40)):
  rng = np.random.default_rng(seed)
  pts = rng.uniform(-0.25, 0.25, size=(B, N, 3)).astype(np.float32)
  feats = np.eye(3, dtype=np.float32)[rng.integers(0, 3, size=(B, N))]
  mask = np.zeros((B, N), bool)
  for b, nv in enumerate(n_valid):
    mask[b, rng.permutation(N)[:nv]] = True
  return pts, feats, mask


_precompute = jax.jit(jax.vmap(lambda p, m: pointnet2.precompute_indices(p, m, CFG)))
TRACES = []  # one entry per trace of `apply`


@pytest.fixture(scope="module")
def model():
  net = pointnet2.PointNet2Seg(config=CFG, out_dim=6)
  pts, feats, mask = _batch(0)
  variables = jax.jit(net.init)({"params": jax.random.key(0)}, pts, feats, mask,
                                indices=_precompute(pts, mask))

  @jax.jit
  def apply(variables, pts, feats, mask, indices=None):
    TRACES.append(indices is None)
    return net.apply(variables, pts, feats, mask, indices=indices)

  return net, variables, apply


# ----------------------------------------------------------------------------- float64 reference

def _dense(p, x):
  y = x @ np.asarray(p["kernel"], np.float64)
  return y + np.asarray(p["bias"], np.float64) if "bias" in p else y


def _ln(p, x, eps=1e-6):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + eps) * np.asarray(p["scale"]) + np.asarray(p["bias"])


def _mlp(p, x, widths, first=None, norm=True, act_last=False):
  for i in range(len(widths)):
    x = first if (i == 0 and first is not None) else _dense(p[f"dense_{i}"], x)
    if i == len(widths) - 1 and not act_last:
      break
    x = np.maximum(_ln(p[f"norm_{i}"], x) if norm else x, 0.0)
  return x


def _ceil(r, n):
  return int(np.ceil(r * n - 1e-4))


def _reference_forward(params, pts, feats, mask, cfg, start_keys=None):
  """One cloud, float64, straight from the PointNet++ definition (concatenations, no tricks).
  `start_keys`: None (FPS from the first valid point) or SA1's and SA2's keys of a random start."""
  pos = np.asarray(pts, np.float64) * cfg.position_scale
  x0 = np.asarray(feats, np.float64)
  n = len(pos)
  start = lambda lvl, m: 0 if start_keys is None else int(ops.random_start_index(start_keys[lvl], m))
  s1 = _ceil(cfg.sa1.ratio, n)
  c1, v1 = _fps_ref(pos, s1, mask, start(0, mask))
  v1 &= np.arange(s1) < _ceil(cfg.sa1.ratio, mask.sum())
  p1 = pos[c1]
  nb1, _ = _ball_ref(pos, p1, cfg.sa1.radius, cfg.sa1.max_neighbors, mask)
  s2 = _ceil(cfg.sa2.ratio, s1)
  c2, v2 = _fps_ref(p1, s2, v1, start(1, v1))
  v2 &= np.arange(s2) < _ceil(cfg.sa2.ratio, v1.sum())
  p2 = p1[c2]
  nb2, _ = _ball_ref(p1, p2, cfg.sa2.radius, cfg.sa2.max_neighbors, v1)

  def sa(p, feats_src, pos_src, centers_pos, nb, widths):
    grouped = np.concatenate([feats_src[nb], pos_src[nb] - centers_pos[:, None]], -1)
    return _mlp(p["mlp"], None, widths, first=_dense(p["dense_0"], grouped)).max(1)

  x1 = sa(params["sa1"], x0, pos, p1, nb1, cfg.sa1.mlp)
  x2 = sa(params["sa2"], x1, p1, p2, nb2, cfg.sa2.mlp)
  h = _mlp(params["sa3"], np.concatenate([x2, p2], -1), cfg.global_mlp)
  g = h[v2].max(0)
  cat = np.concatenate([np.broadcast_to(g, (s2, g.size)), x2], -1)
  y2 = _mlp(params["fp3"], None, cfg.fp3_mlp, first=_dense(params["fp3_dense_0"], cat))
  y1 = _mlp(params["fp2"], np.concatenate([_knn_ref(p2, y2, p1, cfg.fp2_k, v2)[1], x1], -1), cfg.fp2_mlp)
  y0 = _mlp(params["fp1"], np.concatenate([_knn_ref(p1, y1, pos, cfg.fp1_k, v1)[1], x0], -1), cfg.fp1_mlp)
  y = _mlp(params["head"], y0, cfg.head_mlp, norm=False, act_last=True)
  return np.where(mask[:, None], _dense(params["out"], y), 0.0)


def test_matches_float64_reference(model):
  net, variables, apply = model
  pts, feats, mask = _batch(1)  # cloud 0 full, cloud 1 with 40 of 64 points valid
  out = np.asarray(apply(variables, pts, feats, mask))
  assert out.shape == (B, N, 6) and np.isfinite(out).all()
  for b in range(B):
    want = _reference_forward(variables["params"], pts[b], feats[b], mask[b], CFG)
    np.testing.assert_allclose(out[b], want, rtol=2e-4, atol=2e-5)


def test_masked_points_do_not_change_valid_outputs(model):
  net, variables, apply = model
  pts, feats, mask = _batch(2)
  rng = np.random.default_rng(3)
  pts2 = np.where(mask[..., None], pts, rng.uniform(-0.3, 0.3, size=pts.shape)).astype(np.float32)
  feats2 = np.where(mask[..., None], feats, rng.normal(size=feats.shape)).astype(np.float32)
  out1 = np.asarray(apply(variables, pts, feats, mask))
  out2 = np.asarray(apply(variables, pts2, feats2, mask))
  np.testing.assert_array_equal(out1[mask], out2[mask])
  assert not out1[~mask].any()


def test_precomputed_indices_equal_computed_inside(model):
  net, variables, apply = model
  pts, feats, mask = _batch(4)
  inside = apply(variables, pts, feats, mask)
  given = apply(variables, pts, feats, mask, indices=_precompute(pts, mask))
  np.testing.assert_array_equal(np.asarray(inside), np.asarray(given))


def test_indices_semantics_few_valid_points():
  # 7 valid points of 64: SA1 keeps ceil(0.5 * 7) = 4 real centres of 32 slots, SA2 ceil(0.25 * 4) = 1.
  pts, _, masks = _batch(5)
  mask = np.zeros(N, bool)
  mask[[3, 9, 20, 21, 40, 41, 63]] = True
  masks[0] = mask
  idx = jax.tree.map(lambda x: x[0], _precompute(pts, masks))
  v1, c1 = np.asarray(idx.sa1_valid), np.asarray(idx.sa1_centers)
  assert v1.sum() == 4 and v1[:4].all() and mask[c1].all()
  assert (c1[4:] == c1[0]).all()
  want_c1, _ = _fps_ref(pts[0].astype(np.float64), 32, mask)
  np.testing.assert_array_equal(c1[:4], want_c1[:4])
  assert np.asarray(idx.sa2_valid).sum() == 1
  assert mask[np.asarray(idx.sa1_neighbors)].all()
  assert v1[np.asarray(idx.sa2_neighbors)].all()
  # kNN from the 4 real SA1 centres: the 3 nearest are real centres.
  assert v1[np.asarray(idx.fp1_neighbors)].all()


def test_gradients_match_float64_and_masked_points_get_none(model):
  """The gradient of a random linear functional of the outputs: equal to central differences of the float64
  reference along random directions (parameters, valid points' features), unchanged when the masked points
  are moved and re-featured, and exactly zero at the masked points' features (positions are data: none)."""
  net, variables, apply = model
  pts, feats, mask = _batch(6)  # cloud 0 full, cloud 1 with 40 of 64 points valid
  rng = np.random.default_rng(7)
  w = rng.normal(size=(B, N, 6))

  def loss(params, p, f, idx):
    return jnp.sum(jnp.asarray(w, jnp.float32) * net.apply({"params": params}, p, f, mask, indices=idx))

  grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
  g_params, g_pts, g_feats = grad(variables["params"], pts, feats, _precompute(pts, mask))
  # masked points moved and re-featured: the same gradients, none at them
  pts2 = np.where(mask[..., None], pts, rng.uniform(-0.3, 0.3, size=pts.shape)).astype(np.float32)
  feats2 = np.where(mask[..., None], feats, rng.normal(size=feats.shape)).astype(np.float32)
  g2_params, g2_pts, g2_feats = grad(variables["params"], pts2, feats2, _precompute(pts2, mask))
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), g_params, g2_params)
  np.testing.assert_array_equal(np.asarray(g2_pts)[mask], np.asarray(g_pts)[mask])
  np.testing.assert_array_equal(np.asarray(g2_feats)[mask], np.asarray(g_feats)[mask])
  for g in (g_pts, g_feats, g2_pts, g2_feats):
    np.testing.assert_array_equal(np.asarray(g)[~mask], 0.0)

  # central differences of the float64 reference (its ReLUs and max-pools: a step of 1e-6 crosses no kink here)
  params64 = jax.tree.map(lambda x: np.asarray(x, np.float64), variables["params"])

  def loss64(params, p, f=feats):
    return sum(float(np.sum(w[b] * _reference_forward(params, p[b], f[b], mask[b], CFG))) for b in range(B))

  h = 1e-6
  for seed in range(2):
    d = jax.tree.map(lambda x: np.random.default_rng(seed).normal(size=x.shape), params64)
    fd = (loss64(jax.tree.map(lambda x, y: x + h * y, params64, d), pts)
          - loss64(jax.tree.map(lambda x, y: x - h * y, params64, d), pts)) / (2 * h)
    got = sum(float(np.sum(np.asarray(g, np.float64) * y)) for g, y in zip(jax.tree.leaves(g_params),
                                                                            jax.tree.leaves(d)))
    assert abs(fd) > 1.0
    np.testing.assert_allclose(got, fd, rtol=1e-4)
    df = np.where(mask[..., None], np.random.default_rng(10 + seed).normal(size=feats.shape), 0.0)
    f64 = np.asarray(feats, np.float64)
    fd = (loss64(params64, pts, f64 + h * df) - loss64(params64, pts, f64 - h * df)) / (2 * h)
    assert abs(fd) > 0.1
    np.testing.assert_allclose(float(np.sum(np.asarray(g_feats, np.float64) * df)), fd, rtol=1e-4)
  np.testing.assert_array_equal(np.asarray(g_pts), 0.0)  # positions are data (stop_gradient): no gradient


def test_neighbor_max_gradient_equals_jax_max_on_duplicate_rows():
  # Padding repeats a neighbour, so grouped rows can be identical: the custom max VJP (all of the
  # cotangent to the first argmax) must give the same weight gradient as jnp.max (split evenly).
  rng = np.random.default_rng(12)
  x = rng.normal(size=(2, 5, 8, 4)).astype(np.float32)
  x[:, :, 5:] = x[:, :, :1]  # slots 5..7 repeat slot 0
  w = rng.normal(size=(4, 6)).astype(np.float32)
  c = rng.normal(size=(2, 5, 6)).astype(np.float32)
  ours = jax.grad(lambda w: jnp.sum(c * pointnet2._max_over_neighbors(jnp.tanh(x @ w))))(w)
  ref = jax.grad(lambda w: jnp.sum(c * jnp.max(jnp.tanh(x @ w), axis=2)))(w)
  np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(pointnet2._max_over_neighbors(jnp.asarray(x))),
                                x.max(axis=2))


def test_no_retrace_with_same_shapes(model):
  net, variables, apply = model
  pts, feats, mask = _batch(8)
  jax.block_until_ready(apply(variables, pts, feats, mask))
  jax.block_until_ready(apply(variables, pts, feats, mask, indices=_precompute(pts, mask)))
  before = len(TRACES)
  for seed in (9, 10):
    pts, feats, mask = _batch(seed, n_valid=(seed * 5, N))
    jax.block_until_ready(apply(variables, pts, feats, mask))
    jax.block_until_ready(apply(variables, pts, feats, mask, indices=_precompute(pts, mask)))
  assert len(TRACES) == before, "apply retraced for inputs of the same shapes"
  assert TRACES.count(True) == 1, TRACES  # computed-inside was traced exactly once in this module


def test_bad_inputs_and_config_errors(model):
  net, variables, apply = model
  pts, feats, mask = _batch(0)
  shape_only = lambda *a, **k: jax.eval_shape(lambda: net.apply(variables, *a, **k))
  with pytest.raises(ValueError, match="features must have shape"):
    shape_only(pts, feats[:, :10], mask)
  with pytest.raises(ValueError, match="mask must have shape"):
    shape_only(pts, feats, mask[:, :10])
  with pytest.raises(ValueError, match="points must have shape"):
    jax.eval_shape(lambda: pointnet2.precompute_indices(pts, None, CFG))
  idx = _precompute(pts, mask)
  with pytest.raises(ValueError, match="indices.sa1_neighbors"):
    shape_only(pts, feats, mask, indices=idx.replace(sa1_neighbors=idx.sa1_neighbors[..., :3]))
  with pytest.raises(ValueError, match="unknown PointNet2Config field"):
    CFG.replace(widths=3)
  with pytest.raises(ValueError, match="norm must be one of"):
    CFG.replace(norm="batch")
  with pytest.raises(ValueError, match="ratio"):
    pointnet2.SetAbstractionConfig(1.5, 0.2, 8, (8,))


def test_precompute_batched_and_int16_indices(model):
  net, variables, apply = model
  pts, feats, mask = _batch(11)
  per_cloud = _precompute(pts, mask)
  chunked = jax.jit(pointnet2.precompute_indices_batched, static_argnums=(2, 3))(pts, mask, CFG, 1)
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
               per_cloud, chunked)
  small = jax.tree.map(lambda x: x if x.dtype == bool else x.astype(jnp.int16), chunked)
  np.testing.assert_array_equal(np.asarray(apply(variables, pts, feats, mask, indices=per_cloud)),
                                np.asarray(apply(variables, pts, feats, mask, indices=small)))


def test_bfloat16_compute_close_to_float32(model):
  # bf16 keeps 8 mantissa bits (relative rounding 2^-9 per op); ~12 layers deep, a few % is expected.
  net, variables, apply = model
  pts, feats, mask = _batch(13)
  idx = _precompute(pts, mask)
  bf16 = pointnet2.PointNet2Seg(config=CFG.replace(dtype="bfloat16"), out_dim=6)
  got = jax.jit(bf16.apply)(variables, pts, feats, mask, indices=idx)
  want = np.asarray(apply(variables, pts, feats, mask, indices=idx))
  assert got.dtype == jnp.float32 and np.isfinite(np.asarray(got)).all()
  assert np.abs(np.asarray(got) - want).max() < 0.05 * np.abs(want).max()


def test_presets():
  assert pointnet2.default_config() == pointnet2.PRESETS["default"]
  d = pointnet2.default_config()
  assert (d.sa1.ratio, d.sa1.radius, d.sa1.max_neighbors, d.sa1.mlp) == (0.5, 0.2, 64, (64, 64, 128))
  assert (d.sa2.ratio, d.sa2.radius, d.sa2.max_neighbors, d.sa2.mlp) == (0.25, 0.4, 64, (128, 128, 256))
  assert (d.global_mlp, d.fp3_mlp, d.fp2_mlp, d.fp1_mlp) == ((256, 512, 1024), (256, 256), (256, 128), (128, 128, 128))
  assert d.sizes(2000) == (1000, 250)


# ----------------------------------------------------------------------------- FPS start

_precompute_keyed = jax.jit(jax.vmap(lambda p, m, k: pointnet2.precompute_indices(p, m, RANDOM, k)))


def _keys(seed):
  return jax.random.split(jax.random.key(seed), B)


def _tree_equal(a, b):
  return all(np.array_equal(np.asarray(x), np.asarray(y))
             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_random_fps_start_differs_between_keys_and_is_reproducible_for_one_key():
  pts, _, mask = _batch(21)
  a = _precompute_keyed(pts, mask, _keys(0))
  assert _tree_equal(a, _precompute_keyed(pts, mask, _keys(0)))
  assert not _tree_equal(a, _precompute_keyed(pts, mask, _keys(1)))
  # the first centre over 8 keys: several values per cloud, each a valid point; SA2's first centre
  # is a real SA1 slot
  draws = [_precompute_keyed(pts, mask, _keys(s)) for s in range(8)]
  firsts = np.stack([np.asarray(d.sa1_centers[:, 0]) for d in draws])        # (8, B)
  for b in range(B):
    assert mask[b, firsts[:, b]].all() and len(set(firsts[:, b].tolist())) > 1
    for d in draws:
      assert np.asarray(d.sa1_valid)[b, int(d.sa2_centers[b, 0])]


def test_fixed_start_is_the_first_valid_point_and_ignores_a_key():
  pts, _, mask = _batch(22)
  mask[1, 0] = False    # cloud 1's index 0 masked: FPS starts at its first valid point
  fixed = _precompute(pts, mask)
  keyed = jax.vmap(lambda p, m, k: pointnet2.precompute_indices(p, m, CFG, k))(pts, mask, _keys(3))
  assert _tree_equal(fixed, keyed)
  np.testing.assert_array_equal(np.asarray(fixed.sa1_centers[:, 0]), np.argmax(mask, axis=1))
  np.testing.assert_array_equal(np.asarray(fixed.sa2_centers[:, 0]), 0)


def test_random_start_forward_matches_float64_reference(model):
  net, variables, apply = model
  pts, feats, mask = _batch(23)  # cloud 0 full, cloud 1 with 40 of 64 points valid
  keys = _keys(5)
  out = np.asarray(apply(variables, pts, feats, mask, indices=_precompute_keyed(pts, mask, keys)))
  for b in range(B):
    want = _reference_forward(variables["params"], pts[b], feats[b], mask[b], CFG,
                              start_keys=jax.random.split(keys[b]))
    np.testing.assert_allclose(out[b], want, rtol=2e-4, atol=2e-5)


@pytest.mark.slow
def test_random_start_without_indices_uses_the_fps_rng():
  net = pointnet2.PointNet2Seg(config=RANDOM, out_dim=6)
  pts, feats, mask = _batch(24)
  variables = net.init({"params": jax.random.key(0)}, pts, feats, mask)  # init needs no "fps" rng
  apply = jax.jit(lambda v, k, idx=None: net.apply(v, pts, feats, mask, indices=idx,
                                                   rngs={"fps": k}))
  k = jax.random.key(7)
  inside = np.asarray(apply(variables, k))
  np.testing.assert_array_equal(inside, np.asarray(apply(variables, k)))
  assert not np.array_equal(inside, np.asarray(apply(variables, jax.random.key(8))))
  with pytest.raises(ValueError, match="needs an 'fps' rng"):
    jax.eval_shape(lambda: net.apply(variables, pts, feats, mask))
  with pytest.raises(ValueError, match="needs a key"):
    jax.eval_shape(lambda: pointnet2.precompute_indices(pts[0], mask[0], RANDOM))
  with pytest.raises(ValueError, match="fps_start must be one of"):
    CFG.replace(fps_start="first")
  with pytest.raises(ValueError, match="fps_redraw must be one of"):
    CFG.replace(fps_redraw="epoch")


def test_random_start_batched_precompute_is_independent_of_the_chunking():
  pts, _, mask = _batch(25)
  key = jax.random.key(9)
  run = jax.jit(pointnet2.precompute_indices_batched, static_argnums=(2, 3))
  one, two = run(pts, mask, RANDOM, 1, key), run(pts, mask, RANDOM, 2, key)
  assert _tree_equal(one, two)
  assert _tree_equal(one, _precompute_keyed(pts, mask, pointnet2.cloud_keys(key, B)))
  with pytest.raises(ValueError, match="needs a key"):
    run(pts, mask, RANDOM, 1)
