"""Fused grouped MLP + max (dense6d_jax.models._fused_mlp): the Pallas kernels (interpret mode on the
CPU) == the XLA reference == the unfused flax `_MLP` + `_max_over_neighbors` path, values and every
gradient; ties; the network with fused=True; and the Pallas -> Triton lowering for CUDA.

Tolerances. All paths compute the same float32 expressions, in different orders: the unfused and
XLA paths let XLA fuse / reassociate the LayerNorm sums and matmuls, the kernels sum per tile and
accumulate the parameter gradients per program before a final sum. Each result is a short chain
(2 layers) of O(C)-term float32 sums, so the error is a few ulps of the largest term: we compare
|a - b| <= 2e-5 * max|b| + 1e-6 per array (float32 eps is 1.2e-7; measured errors are ~1e-7 relative
at these sizes), i.e. far below any real bug (a wrong term is O(1) relative).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax.models import _fused_mlp as fm
from dense6d_jax.models import pointnet2

RTOL = 2e-5


def _close(a, b, what, rtol=RTOL):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  assert a.shape == b.shape, (what, a.shape, b.shape)
  err = np.max(np.abs(a - b)) if a.size else 0.0
  tol = rtol * np.max(np.abs(b)) + 1e-6
  assert err <= tol, f"{what}: max |a - b| = {err:.3g} > {tol:.3g} (max |b| = {np.max(np.abs(b)):.3g})"


def _problem(g, k, widths, seed=0, dup_from=None):
  h0, norms, denses, cot = fm.random_problem(g, k, widths, seed, dup_from)
  return h0, list(norms), list(denses), cot


def _flax_unfused(h0, norms, denses, widths):
  """The network's own unfused layers: _MLP(first_done=True) + _max_over_neighbors."""
  mlp = pointnet2._MLP(tuple(widths), "layer", jnp.float32, first_done=True)
  params = {}
  for i, ((s, b), (w, c)) in enumerate(zip(norms, denses)):
    params[f"norm_{i}"] = {"scale": s, "bias": b}
    params[f"dense_{i + 1}"] = {"kernel": w, "bias": c}
  h = mlp.apply({"params": params}, h0[None])
  return pointnet2._max_over_neighbors(h)[0]


def _value_and_grads(fn, h0, norms, denses, cot):
  out, vjp = jax.vjp(fn, h0, norms, denses)
  return out, vjp(cot)


def _compare_all(widths, g, k, seed=0, dup_from=None, impls=("xla", "interpret")):
  h0, norms, denses, cot = _problem(g, k, widths, seed, dup_from)
  ref = _value_and_grads(jax.jit(lambda h, n, d: _flax_unfused(h, n, d, widths)),
                         h0, norms, denses, cot)
  results = {}
  for impl in impls:
    fn = jax.jit(lambda h, n, d, impl=impl: fm.grouped_mlp_max(h, n, d, impl=impl))
    results[impl] = _value_and_grads(fn, h0, norms, denses, cot)
  for impl, (out, grads) in results.items():
    _close(out, ref[0], f"{impl} output")
    names = ["dh0"] + [f"{kind}{i}" for i in range(len(norms)) for kind in ("dscale", "dbias")] \
        + [f"{kind}{i + 1}" for i in range(len(denses)) for kind in ("dW", "db")]
    for name, a, b in zip(names, jax.tree.leaves(grads), jax.tree.leaves(ref[1])):
      _close(a, b, f"{impl} {name}")
  return h0, results


def test_small_not_a_tile_multiple():
  # G = 10 is not a multiple of the default tiles (16 centres at K = 8): padding is sliced off.
  _compare_all((16, 16, 32), g=10, k=8)


def test_three_layers_after_h0():
  _compare_all((16, 32, 16, 32), g=5, k=4, seed=1, impls=("interpret",))


@pytest.mark.parametrize("widths,g", [((128, 128, 256), 3), ((64, 64, 128), 3)])
def test_real_widths(widths, g):
  _compare_all(widths, g=g, k=64, seed=2, impls=("interpret",) if widths[0] == 64 else
               ("xla", "interpret"))


def test_ties_duplicated_rows():
  # Slots 3.. repeat slot 0 (ball-query padding): the max ties; the cotangent goes to the first copy
  # exactly as the unfused path, and the parameter gradients equal jnp.max's even split.
  widths = (16, 16, 32)
  h0, results = _compare_all(widths, g=6, k=8, seed=3, dup_from=3, impls=("interpret",))
  _, norms, denses, cot = _problem(6, 8, widths, 3, dup_from=3)

  def plain_max(h, n, d):  # jnp.max's own gradient (split among ties)
    mlp = pointnet2._MLP(widths, "layer", jnp.float32, first_done=True)
    params = {}
    for i, ((s, b), (w, c)) in enumerate(zip(n, d)):
      params[f"norm_{i}"] = {"scale": s, "bias": b}
      params[f"dense_{i + 1}"] = {"kernel": w, "bias": c}
    return jnp.max(mlp.apply({"params": params}, h[None]), axis=2)[0]

  _, (dh_plain, dn_plain, dd_plain) = _value_and_grads(plain_max, h0, norms, denses, cot)
  _, (dh_fused, dn_fused, dd_fused) = results["interpret"]
  for a, b in zip(jax.tree.leaves((dn_fused, dd_fused)), jax.tree.leaves((dn_plain, dd_plain))):
    _close(a, b, "param grad vs jnp.max")
  # Per group, the duplicated rows' dh0 sums to the plain max's (split) total.
  _close(jnp.sum(dh_fused, axis=1), jnp.sum(dh_plain, axis=1), "dh0 summed over slots")
  # and only the first copy receives it: slots 3.. get nothing.
  assert float(jnp.max(jnp.abs(dh_fused[:, 3:]))) <= 1e-6 * float(jnp.max(jnp.abs(dh_fused)))


def test_pallas_path_argument_errors():
  h0, norms, denses, _ = _problem(4, 6, (16, 16, 32))   # K = 6: not a power of two
  with pytest.raises(ValueError, match="powers of two"):
    fm.grouped_mlp_max(h0, norms, denses, impl="interpret")
  out = fm.grouped_mlp_max(h0, norms, denses, impl="xla")   # the reference takes any size
  assert out.shape == (4, 32)
  with pytest.raises(ValueError, match="impl"):
    fm.grouped_mlp_max(h0, norms, denses, impl="triton")
  with pytest.raises(ValueError, match="chain"):
    fm.grouped_mlp_max(h0, norms, denses[::-1], impl="xla")
  with pytest.raises(ValueError, match="power of two"):
    fm.KernelConfig(fwd_tile=3)
  assert fm.resolve_impl("auto") == ("pallas" if jax.default_backend() == "gpu" else "xla")


def test_kernel_configs_agree():
  # Other tile sizes / program counts (the GPU sweep's knobs) give the same values and gradients.
  widths = (16, 16, 32)
  h0, norms, denses, cot = _problem(13, 8, widths, seed=4)
  base = _value_and_grads(lambda h, n, d: fm.grouped_mlp_max(h, n, d, impl="xla"),
                          h0, norms, denses, cot)
  for kc in (fm.KernelConfig(fwd_tile=1, bwd_tile=2, bwd_programs=3),):
    got = _value_and_grads(
        lambda h, n, d, kc=kc: fm.grouped_mlp_max(h, n, d, impl="interpret", kernel_config=kc),
        h0, norms, denses, cot)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(base)):
      _close(a, b, f"{kc}")


# ----------------------------------------------------------------------------- network level

def _net_batch(b=2, n=64, seed=0):
  rng = np.random.default_rng(seed)
  pts = rng.uniform(-0.25, 0.25, size=(b, n, 3)).astype(np.float32)
  feats = np.eye(3, dtype=np.float32)[rng.integers(0, 3, size=(b, n))]
  mask = np.ones((b, n), bool)
  mask[1, rng.permutation(n)[:20]] = False
  return jnp.asarray(pts), jnp.asarray(feats), jnp.asarray(mask)


def test_network_fused_equals_unfused():
  # fused=True with the Pallas kernels interpreted (the CPU's "auto" runs the XLA reference,
  # covered above) against fused=False: same params, output and parameter gradients.
  impl = "interpret"
  cfg = pointnet2.PRESETS["small"]
  pts, feats, mask = _net_batch()
  idx = jax.jit(jax.vmap(lambda p, m: pointnet2.precompute_indices(p, m, cfg)))(pts, mask)
  nets = {f: pointnet2.PointNet2Seg(cfg.replace(fused=f, fused_impl=impl), out_dim=6)
          for f in (False, True)}
  # (init does not depend on impl: check the fused tree with the cheaper XLA path.)
  init_nets = {False: nets[False], True: pointnet2.PointNet2Seg(cfg.replace(fused=True,
                                                                            fused_impl="xla"), 6)}
  params = {f: jax.jit(net.init)({"params": jax.random.key(0)}, pts, feats, mask, indices=idx)
            for f, net in init_nets.items()}
  # Same parameter tree and identical initial values (checkpoints load either way).
  assert jax.tree.structure(params[True]) == jax.tree.structure(params[False])
  for a, b in zip(jax.tree.leaves(params[True]), jax.tree.leaves(params[False])):
    np.testing.assert_array_equal(a, b)
  # Perturb every parameter so LayerNorm scales/biases are not trivially 1/0.
  leaves, tree = jax.tree.flatten(params[False])
  keys = jax.random.split(jax.random.key(1), len(leaves))
  p = jax.tree.unflatten(tree, [x + 0.1 * jax.random.normal(k_, x.shape) for x, k_ in
                                zip(leaves, keys)])
  target = jax.random.normal(jax.random.key(2), (2, 64, 6))

  def loss(p, net):
    out = net.apply(p, pts, feats, mask, indices=idx)
    return jnp.sum(jnp.square(out - target) * mask[..., None]), out

  res = {f: jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=1)(p, net)
         for f, net in nets.items()}
  (l1, o1), g1 = res[True]
  (l0, o0), g0 = res[False]
  _close(o1, o0, "network output")
  _close(l1, l0, "loss")
  flat1 = jax.tree_util.tree_flatten_with_path(g1)[0]
  flat0 = jax.tree.leaves(g0)
  for (path, a), b in zip(flat1, flat0):
    _close(a, b, f"grad {jax.tree_util.keystr(path)}", rtol=1e-4)


def test_config_validation():
  cfg = pointnet2.default_config()
  assert cfg.fused is False and cfg.fused_impl == "auto"
  with pytest.raises(ValueError, match="fused must be a bool"):
    cfg.replace(fused=1)
  with pytest.raises(ValueError, match="fused_impl"):
    cfg.replace(fused_impl="cuda")
  # bf16 / norm none / non-power-of-two K fall back to the unfused layers.
  sa = pointnet2.SetAbstractionConfig(0.5, 0.2, 12, (16, 16, 32))
  assert not pointnet2._use_fused(sa, "layer", jnp.float32, True, "pallas")
  assert pointnet2._use_fused(sa, "layer", jnp.float32, True, "xla")
  assert not pointnet2._use_fused(cfg.sa1, "none", jnp.float32, True, "pallas")
  assert not pointnet2._use_fused(cfg.sa1, "layer", jnp.bfloat16, True, "pallas")
  assert pointnet2._use_fused(cfg.sa1, "layer", jnp.float32, True, "pallas")
  # SA2's 256-wide backward does not fit in an H200's shared memory: kept unfused on the Pallas path.
  assert not pointnet2._use_fused(cfg.sa2, "layer", jnp.float32, True, "pallas")
  assert pointnet2._use_fused(cfg.sa2, "layer", jnp.float32, True, "xla")


# ----------------------------------------------------------------------------- CUDA lowering

def _specs(g, k, widths):
  f32 = jnp.float32
  h0 = jax.ShapeDtypeStruct((g, k, widths[0]), f32)
  norms = [(jax.ShapeDtypeStruct((a,), f32),) * 2 for a in widths[:-1]]
  denses = [(jax.ShapeDtypeStruct((a, b), f32), jax.ShapeDtypeStruct((b,), f32))
            for a, b in zip(widths[:-1], widths[1:])]
  return h0, norms, denses


def _fwd(h0, n, d):
  return fm.grouped_mlp_max(h0, n, d, impl="pallas")


def _fwd_bwd(h0, n, d):
  out, vjp = jax.vjp(_fwd, h0, n, d)
  return out, vjp(jnp.ones_like(out))


@pytest.mark.parametrize("widths,g", [((16, 16, 32), 10), ((128, 128, 256), 12)])
def test_pallas_lowers_to_triton_for_cuda(widths, g):
  for fn, n_calls in ((_fwd, 1), (_fwd_bwd, 2)):
    try:
      exp = fm.lower_for_cuda(fn, *_specs(g, 64 if widths[0] == 128 else 8, widths))
    except Exception as e:  # noqa: BLE001 - only "this jax cannot target CUDA here" is a skip
      msg = str(e)
      if any(s in msg for s in ("Unknown backend", "platform", "No supported GPU",
                                "not supported for platform")):
        pytest.skip(f"jax {jax.__version__} cannot lower for cuda on this machine: {msg[:200]}")
      raise
    text = exp.mlir_module()
    assert text.count("__gpu$xla.gpu.triton") == n_calls, text[:2000]
    assert "grouped_mlp_max" in text
