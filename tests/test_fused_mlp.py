"""Fused grouped MLP + max (dense6d_jax.models._fused_mlp): the Pallas kernels (interpret mode on the
CPU) == the XLA reference == the unfused flax `_MLP` + `_max_over_neighbors` path, values and every
gradient; ties; other kernel configurations (split / unsplit last-layer gradient, column blocks,
hoisted weights, program counts); bf16 dot operands; the shared-memory footprint model; the network
with fused=True; and the Pallas -> Triton lowering for CUDA.

Coverage in the default run: every kernel (fwd, the main bwd, wgrad, and all three with the first layer on
chip) against the XLA reference in float32 and with bf16 dot operands (test_kernel_configs_agree: each
KernelConfig knob in both dtypes; test_first_layer_on_chip_bf16; test_bf16_dots at SA1 widths), and the
network with both local SA levels fused (test_network_fused_equals_unfused_tiny, SA1's first layer on chip and
not); the "small" preset's network is the slow test_network_fused_equals_unfused. The network has no bf16 option
on the fused path (dtype "bfloat16" uses the unfused layers; dot_dtype is a kernel option only).

Tolerances. All float32 paths compute the same float32 expressions, in different orders: the
unfused and XLA paths let XLA fuse / reassociate the LayerNorm sums and matmuls, the kernels sum per
tile and accumulate the parameter gradients per program before a final sum. Each result is a short
chain (2 layers) of O(C)-term float32 sums, so the error is a few ulps of the largest term: we compare
|a - b| <= 2e-5 * max|b| + 1e-6 per array (float32 eps is 1.2e-7; measured errors are ~1e-7 relative
at these sizes), i.e. far below any real bug (a wrong term is O(1) relative).
bf16 dot operands (dot_dtype="bfloat16"), SA1 widths, G = 4 (test_bf16_dots): the kernels match the
XLA reference with the same operand rounding to <= 3.5e-3 max-rel (measured; bound 1e-2: values
near a bf16 rounding boundary round differently after float32 reassociation, and one bf16 ulp is
2^-8 = 3.9e-3 relative); at widths (16, 16, 32), G = 13, every KernelConfig of test_kernel_configs_agree
<= 5.8e-3 (dh0; 1.5 bf16 ulps), the first layer on chip (G = 10) <= 5.3e-3, same bound. Against float32 the
forward output differs by 3.9e-3 max-rel (bound 1e-2), the gradients by 5e-2 .. 2.6e-1 max-rel
(bound 0.5) and 3.7e-2 .. 7.6e-2 relative L2 (bound 0.1): the recomputed pre-activations flip ReLU
masks (and near-tied argmaxes), which LayerNorm's backward spreads over the row; the bf16 XLA
reference shows the same errors, so they belong to bf16, not to the kernels.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax.models import _fused_mlp as fm
from dense6d_jax.models import pointnet2

RTOL = 2e-5
BF16_SAME_RTOL = 1e-2   # bf16 kernels vs the bf16 XLA reference, max rel
BF16_OUT_RTOL = 1e-2    # bf16 vs float32: forward values, max rel
BF16_RTOL = 0.5         # bf16 vs float32: gradients, max rel (mask / argmax flips)
BF16_L2_RTOL = 0.1      # bf16 vs float32: every array, relative L2


def _rel_err(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30)) if a.size else 0.0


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


def _names(nl):
  return ["out", "dh0"] + [f"{kind}{i}" for i in range(nl) for kind in ("dscale", "dbias")] \
      + [f"{kind}{i + 1}" for i in range(nl) for kind in ("dW", "db")]


def _compare_all(widths, g, k, seed=0, dup_from=None, impls=("xla", "interpret"), kc=None):
  h0, norms, denses, cot = _problem(g, k, widths, seed, dup_from)
  ref = _value_and_grads(jax.jit(lambda h, n, d: _flax_unfused(h, n, d, widths)),
                         h0, norms, denses, cot)
  results = {}
  for impl in impls:
    fn = jax.jit(lambda h, n, d, impl=impl: fm.grouped_mlp_max(h, n, d, impl=impl,
                                                              kernel_config=kc))
    results[impl] = _value_and_grads(fn, h0, norms, denses, cot)
  for impl, got in results.items():
    for name, a, b in zip(_names(len(norms)), jax.tree.leaves(got), jax.tree.leaves(ref)):
      _close(a, b, f"{impl} {name}")
  return h0, results


def test_small_not_a_tile_multiple():
  # G = 10 is not a multiple of the tiles (2 centres at K = 8 here): padding is sliced off.
  _compare_all((16, 16, 32), g=10, k=8)


@pytest.mark.parametrize("reload", [False, True])
def test_three_layers_after_h0(reload):
  # Two inner Dense layers (their kernel gradients are carried through the tile loop) + the last.
  kc = fm.default_kernel_config((16, 32, 16, 32), 4).replace(reload_h0=reload, bwd_programs=2)
  _compare_all((16, 32, 16, 32), g=5, k=4, seed=1, impls=("interpret",), kc=kc)


def test_one_layer_after_h0():
  # LayerNorm -> ReLU -> Dense -> max: no inner layer; the last-layer kernel recomputes LN only.
  _compare_all((16, 32), g=7, k=8, seed=5, impls=("interpret",))


@pytest.mark.parametrize("widths,g", [((128, 128, 256), 3), ((64, 64, 128), 3)])
def test_real_widths(widths, g):
  # The default configs of the real levels (SA1: 64 -> 64 -> 128, SA2: 128 -> 128 -> 256).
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


def _first_problem(g, k, widths, cx, seed):
  _, norms, denses, cot = _problem(g, k, widths, seed)
  x, w0, b0 = fm.random_first_layer(g, k, cx, widths[0], seed + 100)
  return x, w0, b0, norms, denses, cot


@pytest.mark.parametrize("widths,g,k,cx,kc_changes", [
    ((16, 16, 32), 10, 8, 6, {}),                                    # SA1-like: 6 input channels
    ((16, 32, 16, 32), 5, 4, 5, {"reload_h0": True, "bwd_programs": 2}),
    ((16, 16, 32), 6, 8, 17, {"split_last": False, "col_block": 16}),  # 17 -> 32 padded channels
])
def test_first_layer_on_chip(widths, g, k, cx, kc_changes):
  # first=(W0, b0): h0 = x @ W0 + b0 inside the kernels. Against the unfused flax layers applied to
  # that h0: same output and the same gradients for W0, b0 and every other parameter; x gets none.
  x, w0, b0, norms, denses, cot = _first_problem(g, k, widths, cx, seed=7)
  kc = fm.default_kernel_config(widths, k).replace(**kc_changes)

  def ref_fn(x, w0, b0, n, d):
    return _flax_unfused(jnp.einsum("gkc,cd->gkd", x, w0) + b0, n, d, widths)

  out_ref, vjp = jax.vjp(jax.jit(ref_fn), x, w0, b0, norms, denses)
  ref = vjp(cot)
  for impl in ("xla", "interpret"):
    fn = jax.jit(lambda x, w0, b0, n, d, impl=impl: fm.grouped_mlp_max(
        x, n, d, first=(w0, b0), impl=impl, kernel_config=kc))
    out, vjp = jax.vjp(fn, x, w0, b0, norms, denses)
    got = vjp(cot)
    _close(out, out_ref, f"{impl} out")
    assert float(jnp.max(jnp.abs(got[0]))) == 0.0, "x is data: no gradient"
    names = ["dW0", "db0"] + _names(len(norms))[2:]
    for name, a, b in zip(names, jax.tree.leaves(got[1:]), jax.tree.leaves(ref[1:])):
      _close(a, b, f"{impl} {name}")


def test_first_layer_argument_errors():
  x, w0, b0, norms, denses, _ = _first_problem(4, 8, (16, 16, 32), 6, seed=0)
  with pytest.raises(ValueError, match="first = \\(kernel, bias\\)"):
    fm.grouped_mlp_max(x, norms, denses, first=(w0[:5], b0), impl="xla")
  with pytest.raises(ValueError, match="parameter shapes do not chain"):
    fm.grouped_mlp_max(x, norms, denses, first=(w0[:, :8], b0[:8]), impl="xla")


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
  with pytest.raises(ValueError, match="col_block"):
    fm.KernelConfig(col_block=48)
  with pytest.raises(ValueError, match="dot_dtype"):
    fm.KernelConfig(dot_dtype="float16")
  assert fm.resolve_impl("auto") == ("pallas" if jax.default_backend() == "gpu" else "xla")


# Every knob of the backward (and the forward's column blocks) on one small problem, G = 13 (not a
# multiple of any tile), against the XLA reference.
_CONFIGS = (
    # 2 tiles / program, h0 re-read, last-layer kernel with its own tile and a single program row
    fm.KernelConfig(fwd_tile=1, bwd_tile=2, bwd_programs=3, reload_h0=True, wgrad_tile=4,
                    wgrad_programs=1),
    # one program, 4 column blocks (forward 2), hoisted weights (split into column blocks on chip)
    fm.KernelConfig(bwd_tile=1, bwd_programs=1, col_block=8, fwd_col_block=16, hoist_weights=True,
                    wgrad_warps=8),
    # one tile per program, dW_last carried in the main kernel, in column blocks
    fm.KernelConfig(bwd_tile=2, bwd_programs=1000, split_last=False, col_block=16),
    # dW_last carried whole, hoisted weights
    fm.KernelConfig(bwd_tile=4, bwd_programs=2, split_last=False, col_block=0, hoist_weights=True),
)


@pytest.mark.parametrize("dot_dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("kc", _CONFIGS, ids=[f"config{i}" for i in range(len(_CONFIGS))])
def test_kernel_configs_agree(kc, dot_dtype):
  # float32: each config's kernels == the XLA reference to RTOL. bfloat16: the same config with bf16 dot
  # operands == the XLA reference with the same operand rounding (impl="xla" honours dot_dtype), every
  # array to BF16_SAME_RTOL max-rel (module docstring).
  widths = (16, 16, 32)
  kc = kc.replace(dot_dtype=dot_dtype)
  h0, norms, denses, cot = _problem(13, 8, widths, seed=4)
  base = _value_and_grads(
      jax.jit(lambda h, n, d: fm.grouped_mlp_max(h, n, d, impl="xla",
                                                 kernel_config=None if dot_dtype == "float32" else kc)),
      h0, norms, denses, cot)
  got = _value_and_grads(
      jax.jit(lambda h, n, d: fm.grouped_mlp_max(h, n, d, impl="interpret", kernel_config=kc)),
      h0, norms, denses, cot)
  for name, a, b in zip(_names(2), jax.tree.leaves(got), jax.tree.leaves(base)):
    if dot_dtype == "float32":
      _close(a, b, f"{name} {kc}")
    else:
      assert _rel_err(a, b) <= BF16_SAME_RTOL, (name, _rel_err(a, b), kc)


def test_first_layer_on_chip_bf16():
  # The first Dense on chip with bf16 dot operands (x @ W0 rounded too) == the XLA reference with the same
  # rounding, output and the gradients of W0, b0 and every other parameter, to BF16_SAME_RTOL max-rel.
  widths, g, k, cx = (16, 16, 32), 10, 8, 6
  x, w0, b0, norms, denses, cot = _first_problem(g, k, widths, cx, seed=8)
  kc = fm.default_kernel_config(widths, k).replace(dot_dtype="bfloat16")
  res = {}
  for impl in ("xla", "interpret"):
    fn = jax.jit(lambda w0, b0, n, d, impl=impl: fm.grouped_mlp_max(
        x, n, d, first=(w0, b0), impl=impl, kernel_config=kc))
    out, vjp = jax.vjp(fn, w0, b0, norms, denses)
    res[impl] = [out] + jax.tree.leaves(vjp(cot))
  names = ["out", "dW0", "db0"] + _names(len(norms))[2:]
  for name, a, b in zip(names, res["interpret"], res["xla"]):
    assert _rel_err(a, b) <= BF16_SAME_RTOL, (name, _rel_err(a, b))
  f32 = jax.jit(lambda: fm.grouped_mlp_max(x, norms, denses, first=(w0, b0), impl="xla"))()
  assert _rel_err(res["interpret"][0], f32) >= 1e-4   # the option really rounds the dots


def test_bf16_dots():
  # SA1's widths at small G. (1) The kernels with bf16 dot operands == the XLA reference with the
  # same rounding (impl="xla" honours dot_dtype), values and every gradient. (2) Against float32:
  # the forward's values move by ~2^-9 relative, and the recomputation flips ReLU masks of
  # pre-activations within that of zero (and argmaxes of neighbours that close), which LayerNorm's
  # backward spreads over the row: bound and measured errors are in the module docstring.
  widths = (64, 64, 128)
  h0, norms, denses, cot = _problem(4, 64, widths, seed=6)
  kc16 = fm.default_kernel_config(widths, 64).replace(dot_dtype="bfloat16")
  res = {}
  for impl, kc in (("xla", None), ("xla16", kc16), ("interpret", kc16)):
    fn = jax.jit(lambda h, n, d, i=impl[:3] if impl != "interpret" else impl, kc=kc:
                 fm.grouped_mlp_max(h, n, d, impl=i, kernel_config=kc))
    res[impl] = jax.tree.leaves(_value_and_grads(fn, h0, norms, denses, cot))
  errs16, errs32, l2_32 = {}, {}, {}
  for i, nm in enumerate(_names(2)):
    a, b32 = np.asarray(res["interpret"][i], np.float64), np.asarray(res["xla"][i], np.float64)
    errs16[nm] = _rel_err(a, res["xla16"][i])
    errs32[nm] = _rel_err(a, b32)
    l2_32[nm] = float(np.linalg.norm(a - b32) / max(np.linalg.norm(b32), 1e-30))
  print("bf16 kernel vs bf16 xla, max rel:", {k: f"{v:.1e}" for k, v in errs16.items()})
  print("bf16 kernel vs f32 xla, max rel: ", {k: f"{v:.1e}" for k, v in errs32.items()})
  print("bf16 kernel vs f32 xla, L2 rel:  ", {k: f"{v:.1e}" for k, v in l2_32.items()})
  for nm in errs16:
    assert errs16[nm] <= BF16_SAME_RTOL, (nm, errs16[nm])
    assert errs32[nm] <= (BF16_OUT_RTOL if nm == "out" else BF16_RTOL), (nm, errs32[nm])
    assert l2_32[nm] <= BF16_L2_RTOL, (nm, l2_32[nm])
  assert errs32["out"] >= 1e-4   # the option really rounds the dots


# ----------------------------------------------------------------------------- footprint model

SA1, SA2 = ((64, 64, 128), 64), ((128, 128, 256), 64)


@pytest.mark.parametrize("widths,k", [SA1, SA2, ((16, 16, 32), 8), ((128, 256), 32)])
def test_default_configs_fit(widths, k):
  kc = fm.default_kernel_config(widths, k)
  fps = fm.kernel_footprints(widths, k, kc)
  assert {f.kernel for f in fps} >= {"fwd", "bwd"}
  for f in fps:
    assert 0 < f.smem_bytes <= fm.SMEM_BUDGET, f
  fm.check_fits(widths, k, kc)   # does not raise


def test_oversized_config_is_refused_with_sizes():
  # SA2 with the whole 128 x 256 last layer at once, its gradient carried through the loop and
  # every weight hoisted: the estimate exceeds the budget, and the error names the sizes.
  widths, k = SA2
  kc = fm.KernelConfig(fwd_tile=1, fwd_warps=8, bwd_tile=2, bwd_warps=8, col_block=0,
                       split_last=False, hoist_weights=True)
  with pytest.raises(ValueError, match=r"bwd.*KiB.*widths \(128, 128, 256\).*K = 64"):
    fm.check_fits(widths, k, kc)
  h0, n, d = _specs(16, k, widths)
  with pytest.raises(ValueError, match="shared memory"):
    jax.eval_shape(lambda h, n, d: fm.grouped_mlp_max(h, n, d, impl="pallas", kernel_config=kc),
                   h0, n, d)
  # The XLA path and the interpreter do not care.
  jax.eval_shape(lambda h, n, d: fm.grouped_mlp_max(h, n, d, impl="interpret", kernel_config=kc),
                 h0, n, d)


def test_sweep_candidates():
  for widths, k in (SA1, SA2):
    cands = fm.candidate_configs(widths, k)
    assert cands[0] == fm.default_kernel_config(widths, k)
    assert len(cands) == len(set(cands)) and 4 <= len(cands) <= 12
    assert {c.dot_dtype for c in cands} == {"float32", "bfloat16"}
    for kc in cands:
      fm.check_fits(widths, k, kc)


# ----------------------------------------------------------------------------- network level

def _net_batch(b=2, n=64, seed=0, masked=20):
  rng = np.random.default_rng(seed)
  pts = rng.uniform(-0.25, 0.25, size=(b, n, 3)).astype(np.float32)
  feats = np.eye(3, dtype=np.float32)[rng.integers(0, 3, size=(b, n))]
  mask = np.ones((b, n), bool)
  mask[1, rng.permutation(n)[:masked]] = False
  return jnp.asarray(pts), jnp.asarray(feats), jnp.asarray(mask)


# The network at the smallest sizes that still fuse both local SA levels on the Pallas path (K and widths
# powers of two): SA1 with its first layer on chip or not (3 input channels < 16), SA2 with the projected
# features gathered (its input has as many channels as its first layer).
TINY_NET = pointnet2.PointNet2Config(
    sa1=pointnet2.SetAbstractionConfig(0.5, 0.2, 8, (16, 16, 32)),
    sa2=pointnet2.SetAbstractionConfig(0.25, 0.4, 8, (32, 32, 32)),
    global_mlp=(32, 64), fp3_mlp=(32,), fp2_mlp=(32,), fp1_mlp=(16, 16), head_mlp=(16,))


def _check_network_fused_equals_unfused(cfg, b, n, masked, out_dim=6, init_values=True):
  """fused=True with the Pallas kernels interpreted (the CPU's "auto" runs the XLA reference, covered
  above) against fused=False: same params, output and parameter gradients. `init_values`: also the same
  initial values (else the same parameter tree, from jax.eval_shape: one compile fewer)."""
  impl = "interpret"
  pts, feats, mask = _net_batch(b, n, masked=masked)
  idx = jax.jit(jax.vmap(lambda p, m: pointnet2.precompute_indices(p, m, cfg)))(pts, mask)
  nets = {f: pointnet2.PointNet2Seg(cfg.replace(fused=f, fused_impl=impl), out_dim=out_dim)
          for f in (False, True)}
  assert all(pointnet2._use_fused(sa, cfg.norm, jnp.float32, True, impl) for sa in (cfg.sa1, cfg.sa2)) or \
      cfg.sa2.mlp[-1] > fm.MAX_NETWORK_WIDTH
  # (init does not depend on impl: check the fused tree with the cheaper XLA path.)
  init_nets = {False: nets[False], True: pointnet2.PointNet2Seg(cfg.replace(fused=True,
                                                                            fused_impl="xla"), out_dim)}
  init = lambda net, **kw: (jax.jit(net.init) if init_values else functools.partial(jax.eval_shape, net.init))(
      {"params": jax.random.key(0)}, pts, feats, mask, indices=idx)
  params = {False: jax.jit(init_nets[False].init)({"params": jax.random.key(0)}, pts, feats, mask, indices=idx),
            True: init(init_nets[True])}
  # Same parameter tree and identical initial values (checkpoints load either way).
  assert jax.tree.structure(params[True]) == jax.tree.structure(params[False])
  for a, b_ in zip(jax.tree.leaves(params[True]), jax.tree.leaves(params[False])):
    if init_values:
      np.testing.assert_array_equal(a, b_)
    else:
      assert a.shape == b_.shape and a.dtype == b_.dtype
  # Perturb every parameter so LayerNorm scales/biases are not trivially 1/0.
  # (NumPy draws: an eager jax.random call per parameter shape would compile one program each.)
  rng = np.random.default_rng(1)
  p = jax.tree.map(lambda x: jnp.asarray(x + 0.1 * rng.normal(size=x.shape), jnp.float32), params[False])
  target = jnp.asarray(rng.normal(size=(b, n, out_dim)), jnp.float32)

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
  for (path, a), b_ in zip(flat1, flat0):
    _close(a, b_, f"grad {jax.tree_util.keystr(path)}", rtol=1e-4)


@pytest.mark.parametrize("first_layer", [True, False])
def test_network_fused_equals_unfused_tiny(first_layer):
  # Both local SA levels on the interpreted kernels, SA1's first layer on chip or in XLA.
  cfg = TINY_NET.replace(fused_first_layer=first_layer)
  _check_network_fused_equals_unfused(cfg, b=2, n=32, masked=10, init_values=False)


@pytest.mark.slow
def test_network_fused_equals_unfused():
  # The "small" preset (the quick preset's backbone, K = 16, SA2 64 wide) at N = 64.
  _check_network_fused_equals_unfused(pointnet2.PRESETS["small"], b=2, n=64, masked=20)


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
  # SA2 stays unfused on the Pallas path until its new backward is timed on a GPU
  # (MAX_NETWORK_WIDTH); the XLA path takes any width.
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


def _fns(kc):
  def fwd(h0, n, d):
    return fm.grouped_mlp_max(h0, n, d, impl="pallas", kernel_config=kc)

  def fwd_bwd(h0, n, d):
    out, vjp = jax.vjp(fwd, h0, n, d)
    return out, vjp(jnp.ones_like(out))

  return fwd, fwd_bwd


def test_first_layer_lowers_to_triton_for_cuda(lower_for_cuda_or_skip):
  # SA1 at the real size with its first layer on chip: x (16000, 64, 6) padded to 16 channels.
  g, k, widths = 16000, 64, (64, 64, 128)
  kc = fm.default_kernel_config(widths, k)
  _, norms, denses = _specs(g, k, widths)
  f32 = jnp.float32
  x = jax.ShapeDtypeStruct((g, k, 6), f32)
  first = (jax.ShapeDtypeStruct((6, 64), f32), jax.ShapeDtypeStruct((64,), f32))

  def fwd_bwd(x, first, n, d):
    fn = lambda first, n, d: fm.grouped_mlp_max(x, n, d, first=first, impl="pallas",
                                               kernel_config=kc)
    out, vjp = jax.vjp(fn, first, n, d)
    return out, vjp(jnp.ones_like(out))

  text = lower_for_cuda_or_skip(fwd_bwd, x, first, norms, denses).mlir_module()
  assert text.count("__gpu$xla.gpu.triton") == 3, text[:2000]


@pytest.mark.parametrize("name,g,k,widths", [("small", 10, 8, (16, 16, 32)),
                                             ("sa1", 16000, 64, (64, 64, 128)),
                                             ("sa2", 4000, 64, (128, 128, 256))])
def test_pallas_lowers_to_triton_for_cuda(name, g, k, widths, lower_for_cuda_or_skip):
  # The default config at the real sizes (the sweep's other configs: check_fused_gpu --lower_only).
  kc = fm.default_kernel_config(widths, k)
  fwd, fwd_bwd = _fns(kc)
  for fn, n_calls in ((fwd, 1), (fwd_bwd, 3 if kc.split_last else 2)):
    text = lower_for_cuda_or_skip(fn, *_specs(g, k, widths)).mlir_module()
    assert text.count("__gpu$xla.gpu.triton") == n_calls, (name, text[:2000])
    assert "grouped_mlp_max" in text
