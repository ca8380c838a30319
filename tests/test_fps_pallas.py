"""The Pallas FPS kernel (dense6d_jax.ops._fps_pallas): interpreted on the CPU it equals the XLA loop
exactly (indices and valid) on random clouds, masks, ties, padding and batching contexts; the impl
plumbing (ops.farthest_point_sample, PointNet2Config.fps_impl); its CUDA lowering at the real size;
and the GPU check script's CPU smoke run.

Random clouds have no near-equidistant pairs, so every rounding order of the squared distances gives
the same indices there; exact duplicates are exact ties under any rounding (lowest index wins).

No bf16 option: the kernel and the XLA loop take float32 points (`farthest_point_sample` casts them) and
compute float32 squared distances, and their output is integer indices, so there is no bf16 case to compare.
Every test here runs in the default test run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import ops
from dense6d_jax.models import pointnet2
from dense6d_jax.ops import _fps_pallas


def _cloud(seed, n, frac_valid=1.0, dup_from=None):
  rng = np.random.default_rng(seed)
  pts = rng.uniform(-0.3, 0.3, size=(n, 3)).astype(np.float32)
  if dup_from is not None:   # points dup_from.. repeat points 0.. (exact ties)
    pts[dup_from:] = pts[:n - dup_from]
  mask = rng.uniform(size=n) < frac_valid
  return jnp.asarray(pts), jnp.asarray(mask)


def _fps(impl, s, start=0, **kw):
  return jax.jit(lambda p, m: ops.farthest_point_sample(p, s, m, start, impl=impl, **kw))


def _assert_same(got, want):
  np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
  np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))


@pytest.mark.parametrize("seed,n,s,frac,start,dup_from", [
    (0, 256, 64, 1.0, 0, None),     # plain, N a power of two
    (1, 300, 100, 0.6, 5, None),    # masked, N not a power of two, a start index given
    (2, 40, 32, 0.5, 0, None),      # fewer valid points (~20) than samples: padding slots
    (3, 64, 64, 1.0, 7, None),      # S == N: every point once
    (4, 100, 100, 0.7, 3, None),    # S == N with masked points
    (5, 200, 150, 1.0, 0, 100),     # duplicates: exact ties, lowest index first
    (6, 129, 200, 0.9, 0, 64),      # S > N, duplicates, N = 2^7 + 1 (padded to 256)
])
def test_interpret_equals_xla(seed, n, s, frac, start, dup_from):
  pts, mask = _cloud(seed, n, frac, dup_from)
  want = _fps("xla", s, start)(pts, mask)
  got = _fps("interpret", s, start)(pts, mask)
  _assert_same(got, want)
  if dup_from is not None and frac == 1.0:
    # ties go to the lowest index: a copy (index >= dup_from) is never chosen over its original;
    # once every distinct point is in, all distances are 0 and the slots repeat index 0
    idx = np.asarray(got[0])
    assert idx.max() < dup_from and (idx[dup_from:] == 0).all()


def test_masked_start_and_all_masked_cloud():
  pts, mask = _cloud(7, 50, 0.8)
  start = int(np.flatnonzero(~np.asarray(mask))[0])   # a masked start -> the first valid point
  want = _fps("xla", 20, start)(pts, mask)
  got = _fps("interpret", 20, start)(pts, mask)
  _assert_same(got, want)
  assert int(got[0][0]) == int(np.flatnonzero(np.asarray(mask))[0])
  none = jnp.zeros((50,), bool)
  got = _fps("interpret", 20, 3)(pts, none)
  _assert_same(got, _fps("xla", 20, 3)(pts, none))
  assert not np.asarray(got[1]).any() and not np.asarray(got[0]).any()


def test_kernel_variants_equal_xla():
  pts, mask = _cloud(8, 300, 0.8, dup_from=200)
  want = _fps("xla", 120)(pts, mask)
  for coords, argmax, order in (("load", "maxmin", "xzy"), ("sum", "fused", "zyx"),
                                ("load", "fused", "xyz")):
    got = _fps("interpret", 120, pallas_options=dict(coords=coords, argmax=argmax, num_warps=8,
                                                     dist_order=order))(pts, mask)
    _assert_same(got, want)


def _batch(b, n, frac, seed=20):
  clouds = [_cloud(seed + i, n, frac) for i in range(b)]
  pts = jnp.stack([c[0] for c in clouds])
  mask = jnp.stack([c[1] for c in clouds]).at[-1].set(False)   # the last cloud: all masked
  return pts, mask


def test_vmap_and_scan():
  pts, mask = _batch(4, 120, 0.7)
  f = lambda impl: jax.vmap(lambda p, m: ops.farthest_point_sample(p, 40, m, impl=impl))
  want = jax.jit(f("xla"))(pts, mask)
  _assert_same(jax.jit(f("interpret"))(pts, mask), want)

  # inside lax.scan (as the evaluation rollouts run FPS on the fly): each step samples perturbed clouds
  def rollout(impl):
    def step(p, _):
      p = p * 1.01 + 0.001
      return p, f(impl)(p, mask)
    return jax.jit(lambda p: jax.lax.scan(step, p, None, length=2)[1])

  want = rollout("xla")(pts)
  _assert_same(rollout("interpret")(pts), want)
  # (a vmap inside lax.map: test_pointnet2_config_fps_impl_interpret_equals_default)


def test_impl_and_option_errors():
  pts, mask = _cloud(9, 30)
  with pytest.raises(ValueError, match=r"impl must be one of \('xla', 'pallas', 'interpret', 'auto'\)"):
    ops.farthest_point_sample(pts, 8, mask, impl="triton")
  with pytest.raises(ValueError, match="pallas_options .* with impl 'xla'"):
    ops.farthest_point_sample(pts, 8, mask, impl="xla", pallas_options={"num_warps": 4})
  with pytest.raises(ValueError, match="dist_order must be one of"):
    ops.farthest_point_sample(pts, 8, mask, impl="interpret", pallas_options={"dist_order": "zzz"})
  with pytest.raises(ValueError, match="needs the GPU kernel"):
    ops.farthest_point_sample(pts, 8, mask, impl="interpret", pallas_options={"dist_order": "fma_xyz"})
  with pytest.raises(ValueError, match="coords must be one of"):
    ops.farthest_point_sample(pts, 8, mask, impl="interpret", pallas_options={"coords": "gather"})
  with pytest.raises(ValueError, match="num_warps must be a power of two"):
    ops.farthest_point_sample(pts, 8, mask, impl="interpret", pallas_options={"num_warps": 3})
  with pytest.raises(ValueError, match="PointNet2Config.fps_impl must be one of"):
    pointnet2.PointNet2Config(fps_impl="cuda")
  assert ops.FPS_IMPLS == ("xla", "pallas", "interpret", "auto")
  # off the GPU "auto" is the XLA loop; the kernel's rounding order defaults per backend
  assert jax.default_backend() != "cpu" or ops._sampling.resolve_impl("auto") == "xla"
  assert _fps_pallas.resolve_dist_order("auto", interpret=True) == "xyz"


@pytest.mark.parametrize("fps_start", ["fixed", "random"])
def test_pointnet2_config_fps_impl_interpret_equals_default(fps_start):
  # "random": the kernel takes the drawn start index (a traced scalar) as its first input
  cfg = pointnet2.PointNet2Config(fps_start=fps_start)
  assert cfg.fps_impl == "xla"   # the default stays the XLA loop
  pts, mask = _batch(4, 128, 0.9, seed=40)   # chunks of 2: a vmap inside lax.map
  run = lambda c: jax.jit(pointnet2.precompute_indices_batched, static_argnums=(2, 3))(
      pts, mask, c, 2, jax.random.key(3))
  want = run(cfg)
  got = run(cfg.replace(fps_impl="interpret"))
  for name, a, b in zip(("sa1_centers", "sa1_valid", "sa1_neighbors", "sa2_centers", "sa2_valid",
                         "sa2_neighbors", "fp2_neighbors", "fp1_neighbors"),
                        jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
  if fps_start == "random":   # the starts drawn are valid points (0 in the all-masked cloud)
    first, m = np.asarray(got.sa1_centers[:, 0]), np.asarray(mask)
    rows = np.flatnonzero(m.any(1))
    assert m[rows, first[rows]].all() and first[rows].any() and not first[~m.any(1)].any()


def test_lowers_to_one_triton_call_per_level_for_cuda(lower_for_cuda_or_skip):
  # The real sizes: SA1's N = 2000 -> S = 1000 for a batch of 25 clouds under vmap (one Triton call,
  # the batch a grid dimension), and precompute_indices with both levels on the kernel.
  f32 = jnp.float32
  pts = jax.ShapeDtypeStruct((25, 2000, 3), f32)
  mask = jax.ShapeDtypeStruct((25, 2000), jnp.bool_)
  fps = jax.vmap(lambda p, m: ops.farthest_point_sample(p, 1000, m, impl="pallas"))
  text = lower_for_cuda_or_skip(fps, pts, mask).mlir_module()
  assert text.count("__gpu$xla.gpu.triton") == 1, text[:2000]
  assert "grid_y = 25" in text and "farthest_point_sample" in text
  cfg = pointnet2.PointNet2Config(fps_impl="pallas")
  pre = jax.vmap(lambda p, m: pointnet2.precompute_indices(p, m, cfg))
  text = lower_for_cuda_or_skip(pre, pts, mask).mlir_module()
  assert text.count("__gpu$xla.gpu.triton") == 2, text[:2000]


def test_check_fps_gpu_small_runs_on_cpu(tmp_path, capsys):
  from benchmarks import check_fps_gpu
  out = tmp_path / "fps.json"
  assert check_fps_gpu.main(["--small", "--repeats=1", "--batches=2", "--precompute_clouds=2",
                               "--orders=auto,xzy", f"--out={out}"]) == 0
  text = capsys.readouterr().out
  data = json.loads(out.read_text())
  assert data["impl"] == ("pallas" if jax.default_backend() == "gpu" else "interpret")
  assert data["jax"] == jax.__version__ and data["device"]
  rows = data["timings"]
  assert {(r["level"], r["batch"]) for r in rows} == {(lv, b) for lv in ("sa1", "sa2")
                                                     for b in data["batches"]}
  for r in rows:
    assert r["equal_fraction"] == 1.0 and r["xla_ms"] > 0 and r["kernel_ms"] > 0
    assert r["ratio"] == pytest.approx(r["xla_ms"] / r["kernel_ms"])
  assert data["precompute"]["equal_fraction"] == 1.0
  assert [o["dist_order"] for o in data["orders"]] == ["xyz", "xzy"]   # auto first, resolved
  assert all(o["random_equal_fraction"] == 1.0 for o in data["orders"])
  assert "| device | jax | level | B | N | S |" in text and data["device"] in text
