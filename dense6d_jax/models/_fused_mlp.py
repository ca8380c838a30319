"""Fused per-neighbour MLP + max over neighbours for the PointNet++ set-abstraction levels.

`grouped_mlp_max(h0, norms, denses)` computes, for G groups (centres) of K rows (neighbour slots),

    a_l     = relu(LayerNorm_l(h_l))            l = 0 .. L-2   (flax.linen.LayerNorm, eps 1e-6)
    h_{l+1} = a_l @ W_{l+1} + b_{l+1}
    out     = max over K of h_{L-1}             -> (G, C_{L-1})

which is exactly `_MLP(widths, norm="layer", first_done=True)` followed by `_max_over_neighbors` in
pointnet2.py, given h0 = the first layer's pre-activation. The gradient of the max goes to the FIRST
argmax over K (ties are duplicated padding rows there, so the parameter gradient equals jnp.max's).

Implementations (`impl`):
  "xla"       plain jnp, differentiated by JAX (the reference; what CPUs run).
  "pallas"    Pallas Triton kernels (GPU). Forward: one program per tile of `tile` centres loads its
              (tile x K, C0) rows, runs the MLP on chip, writes the max and the first argmax (int32,
              G x C_last, kept as the only residual besides the inputs). Backward: each program owns a
              contiguous range of tiles; per tile it recomputes the forward up to the last hidden
              activation, routes the output cotangent to the saved argmax rows, back-propagates
              through the layers, writes dh0 for the tile and accumulates the weight/bias/scale
              gradients of its tiles in registers; the per-program partial sums are summed in XLA.
              The grouped (G K, C) activations never reach HBM.
  "interpret" the same Pallas kernels with interpret=True (CPU tests).
  "auto"      "pallas" on a GPU backend, "xla" elsewhere.

The Pallas path needs K and every width to be powers of two (Triton block shapes); G is padded to
whole tiles inside the wrapper (zero rows with a zero cotangent contribute nothing). Matmuls run at
the backend's default float32 precision (TF32 on the GPU, like XLA's default there).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
from jax import lax

try:  # Pallas is optional at import time: the XLA path must work without it.
  from jax.experimental import pallas as pl
except ImportError:  # pragma: no cover
  pl = None
try:
  from jax.experimental.pallas import triton as _pltriton
  _TritonParams = getattr(_pltriton, "CompilerParams", None) or getattr(
      _pltriton, "TritonCompilerParams")
except (ImportError, AttributeError):  # pragma: no cover
  _TritonParams = None

IMPLS = ("auto", "xla", "pallas", "interpret")


@dataclasses.dataclass(frozen=True)
class KernelConfig:
  """Launch parameters of the Pallas kernels.

  fwd_tile / bwd_tile: centres per tile (rows per tile = tile x K); powers of two.
  fwd_warps / bwd_warps: Triton num_warps. num_stages: Triton software-pipelining stages.
  bwd_programs: target number of backward programs (each loops over a contiguous range of tiles
    and writes one partial sum of the parameter gradients); ~2 per SM of an H100 (132 SMs).
  """
  fwd_tile: int = 2
  fwd_warps: int = 4
  bwd_tile: int = 1
  bwd_warps: int = 4
  bwd_programs: int = 264
  num_stages: int = 1

  def __post_init__(self):
    for name in ("fwd_tile", "bwd_tile", "fwd_warps", "bwd_warps"):
      v = getattr(self, name)
      if not (isinstance(v, int) and v >= 1 and v & (v - 1) == 0):
        raise ValueError(f"KernelConfig.{name} must be a power of two, got {v!r}")
    if not (isinstance(self.bwd_programs, int) and self.bwd_programs >= 1):
      raise ValueError(f"KernelConfig.bwd_programs must be an int >= 1, got {self.bwd_programs!r}")


def default_kernel_config(widths: Sequence[int], k: int) -> KernelConfig:
  """Defaults per size: ~128 rows per forward tile; the widest level (SA2: 128 -> 128 -> 256) gets
  more warps so the (rows x 256) activations and the 128 x 256 weight gradient fit in registers."""
  widest = max(widths)
  rows_fwd = 128 if widest <= 128 else 64
  warps = 4 if widest <= 128 else 8
  return KernelConfig(fwd_tile=max(1, rows_fwd // k), fwd_warps=warps,
                      bwd_tile=max(1, 64 // k), bwd_warps=warps)


# --------------------------------------------------------------------------------------------------
# XLA reference
# --------------------------------------------------------------------------------------------------

@jax.custom_vjp
def _max_first_argmax(h):
  """max over axis 1 of (G, K, C); gradient to the first argmax (as pointnet2._max_over_neighbors)."""
  return jnp.max(h, axis=1)


def _max_first_argmax_fwd(h):
  return jnp.max(h, axis=1), (jnp.argmax(h, axis=1).astype(jnp.int32), h.shape[1])


def _max_first_argmax_bwd(res, g):
  arg, k = res
  hit = jnp.arange(k, dtype=jnp.int32)[None, :, None] == arg[:, None, :]
  return (jnp.where(hit, g[:, None, :], jnp.zeros((), g.dtype)),)


_max_first_argmax.defvjp(_max_first_argmax_fwd, _max_first_argmax_bwd)


def _layer_norm(x, scale, bias, eps):
  """flax.linen.LayerNorm (use_fast_variance=True) on the last axis, float32."""
  mu = jnp.mean(x, axis=-1, keepdims=True)
  mu2 = jnp.mean(lax.square(x), axis=-1, keepdims=True)
  var = jnp.maximum(0.0, mu2 - lax.square(mu))
  mul = lax.rsqrt(var + eps) * scale
  return (x - mu) * mul + bias


def _reference(h0, norms, denses, eps):
  h = h0
  for (s, b), (w, c) in zip(norms, denses):
    a = jax.nn.relu(_layer_norm(h, s, b, eps))
    h = a @ w + c
  return _max_first_argmax(h)


# --------------------------------------------------------------------------------------------------
# Pallas kernels
# --------------------------------------------------------------------------------------------------

def _dot(a, b, ta=False, tb=False):
  """2-D matmul, float32 accumulate, default precision (TF32 allowed on the GPU)."""
  dims = (((0 if ta else 1,), (1 if tb else 0,)), ((), ()))
  return lax.dot_general(a, b, dims, preferred_element_type=jnp.float32)


def _ln_fwd_tile(h, s, b, eps):
  """LayerNorm + ReLU on a (R, C) tile exactly as flax: returns (relu output, xhat)."""
  c = h.shape[1]
  mu = jnp.sum(h, axis=1) * (1.0 / c)
  mu2 = jnp.sum(h * h, axis=1) * (1.0 / c)
  var = jnp.maximum(mu2 - mu * mu, 0.0)
  r = lax.rsqrt(var + eps)
  d = h - mu[:, None]
  y = d * (r[:, None] * s[None, :]) + b[None, :]
  return jnp.maximum(y, 0.0), d * r[:, None]


def _fwd_kernel(*refs, num_layers, eps, tile, k, with_arg):
  nl = num_layers - 1  # LayerNorm + Dense pairs after h0
  h0_ref = refs[0]
  prm = refs[1:1 + 4 * nl]
  out_ref = refs[1 + 4 * nl]
  c0 = h0_ref.shape[-1]
  h = h0_ref[...].reshape(tile * k, c0)
  for l in range(nl):
    s, b, w, c = (prm[4 * l + i][...] for i in range(4))
    a, _ = _ln_fwd_tile(h, s, b, eps)
    h = _dot(a, w) + c[None, :]
  cl = h.shape[1]
  h3 = h.reshape(tile, k, cl)
  m = jnp.max(h3, axis=1)
  out_ref[...] = m
  if with_arg:
    arg_ref = refs[2 + 4 * nl]
    kk = lax.broadcasted_iota(jnp.int32, (tile, k, cl), 1)
    arg_ref[...] = jnp.min(jnp.where(h3 == m[:, None, :], kk, k), axis=1)


def _bwd_kernel(*refs, num_layers, eps, tile, k, tiles_per_prog):
  nl = num_layers - 1
  h0_ref, g_ref, arg_ref = refs[:3]
  prm = refs[3:3 + 4 * nl]
  dh0_ref = refs[3 + 4 * nl]
  part_refs = refs[4 + 4 * nl:]          # per layer l: dscale_l, dbias_l, dW_{l+1}, db_{l+1}
  c0 = h0_ref.shape[-1]
  rows = tile * k
  pid = pl.program_id(0)
  params = [tuple(prm[4 * l + i][...] for i in range(4)) for l in range(nl)]

  def body(j, accs):
    start = (pid * tiles_per_prog + j) * tile
    h = h0_ref[pl.ds(start, tile)].reshape(rows, c0)
    acts, xhats, rstds = [], [], []
    for l in range(nl):
      s, b, w, c = params[l]
      cw = h.shape[1]
      mu = jnp.sum(h, axis=1) * (1.0 / cw)
      mu2 = jnp.sum(h * h, axis=1) * (1.0 / cw)
      r = lax.rsqrt(jnp.maximum(mu2 - mu * mu, 0.0) + eps)
      d = h - mu[:, None]
      a = jnp.maximum(d * (r[:, None] * s[None, :]) + b[None, :], 0.0)
      acts.append(a)
      xhats.append(d * r[:, None])
      rstds.append(r)
      if l < nl - 1:  # the last layer's output is not needed: its argmax was saved
        h = _dot(a, w) + c[None, :]
    g = g_ref[pl.ds(start, tile)]                                   # (tile, C_last)
    arg = arg_ref[pl.ds(start, tile)]
    cl = g.shape[1]
    kk = lax.broadcasted_iota(jnp.int32, (tile, k, cl), 1)
    dh = jnp.where(kk == arg[:, None, :], g[:, None, :], 0.0).reshape(rows, cl)
    new = list(accs)
    for l in reversed(range(nl)):
      s, b, w, c = params[l]
      a, xhat, r = acts[l], xhats[l], rstds[l]
      new[4 * l + 2] = accs[4 * l + 2] + _dot(a, dh, ta=True)       # dW_{l+1}
      new[4 * l + 3] = accs[4 * l + 3] + jnp.sum(dh, axis=0)         # db_{l+1}
      da = _dot(dh, w, tb=True)                                      # (rows, C_l)
      dy = jnp.where(a > 0.0, da, 0.0)
      new[4 * l + 0] = accs[4 * l + 0] + jnp.sum(dy * xhat, axis=0)  # dscale_l
      new[4 * l + 1] = accs[4 * l + 1] + jnp.sum(dy, axis=0)         # dbias_l
      dxh = dy * s[None, :]
      cw = dxh.shape[1]
      m1 = jnp.sum(dxh, axis=1) * (1.0 / cw)
      m2 = jnp.sum(dxh * xhat, axis=1) * (1.0 / cw)
      dh = r[:, None] * (dxh - m1[:, None] - xhat * m2[:, None])
    dh0_ref[pl.ds(start, tile)] = dh.reshape(tile, k, c0)
    return tuple(new)

  init = []
  for l in range(nl):
    s, b, w, c = params[l]
    init += [jnp.zeros(s.shape, jnp.float32), jnp.zeros(b.shape, jnp.float32),
             jnp.zeros(w.shape, jnp.float32), jnp.zeros(c.shape, jnp.float32)]
  accs = lax.fori_loop(0, tiles_per_prog, body, tuple(init))
  for ref, acc in zip(part_refs, accs):
    ref[...] = acc[None]


def _full_spec(shape):
  nd = len(shape)
  return pl.BlockSpec(block_shape=tuple(shape), index_map=lambda i, _n=nd: (0,) * _n)


def _compiler_params(warps, stages, interpret):
  if interpret or _TritonParams is None:
    return {}
  return {"compiler_params": _TritonParams(num_warps=warps, num_stages=stages)}


def _flat_params(norms, denses):
  out = []
  for (s, b), (w, c) in zip(norms, denses):
    out += [s, b, w, c]
  return out


def _pad_rows(x, n):
  if x.shape[0] == n:
    return x
  return jnp.pad(x, [(0, n - x.shape[0])] + [(0, 0)] * (x.ndim - 1))


def _pallas_fwd(h0, norms, denses, eps, kc: KernelConfig, interpret, with_arg):
  g, k, c0 = h0.shape
  cl = denses[-1][0].shape[1]
  t = kc.fwd_tile
  n_tiles = -(-g // t)
  hp = _pad_rows(h0, n_tiles * t)
  flat = _flat_params(norms, denses)
  in_specs = [pl.BlockSpec(block_shape=(t, k, c0), index_map=lambda i: (i, 0, 0))]
  in_specs += [_full_spec(p.shape) for p in flat]
  out_spec = pl.BlockSpec(block_shape=(t, cl), index_map=lambda i: (i, 0))
  out_shape = [jax.ShapeDtypeStruct((n_tiles * t, cl), jnp.float32)]
  out_specs = [out_spec]
  if with_arg:
    out_shape.append(jax.ShapeDtypeStruct((n_tiles * t, cl), jnp.int32))
    out_specs.append(out_spec)
  kern = functools.partial(_fwd_kernel, num_layers=len(denses) + 1, eps=eps, tile=t, k=k,
                           with_arg=with_arg)
  outs = pl.pallas_call(kern, out_shape=out_shape, grid=(n_tiles,), in_specs=in_specs,
                        out_specs=out_specs, interpret=interpret, name="grouped_mlp_max_fwd",
                        **_compiler_params(kc.fwd_warps, kc.num_stages, interpret))(hp, *flat)
  if with_arg:
    return outs[0][:g], outs[1][:g]
  return outs[0][:g], None


def _pallas_bwd(h0, norms, denses, arg, gout, eps, kc: KernelConfig, interpret):
  g, k, c0 = h0.shape
  t = kc.bwd_tile
  n_tiles = -(-g // t)
  tpp = -(-n_tiles // kc.bwd_programs)
  progs = -(-n_tiles // tpp)
  gp = progs * tpp * t
  hp, argp = _pad_rows(h0, gp), _pad_rows(arg, gp)
  goutp = _pad_rows(gout.astype(jnp.float32), gp)   # zero cotangent on padding rows
  flat = _flat_params(norms, denses)
  in_specs = [_full_spec(hp.shape), _full_spec(goutp.shape), _full_spec(argp.shape)]
  in_specs += [_full_spec(p.shape) for p in flat]
  out_shape = [jax.ShapeDtypeStruct(hp.shape, jnp.float32)]
  out_specs = [_full_spec(hp.shape)]
  for p in flat:
    shp = (1,) + tuple(p.shape)
    out_shape.append(jax.ShapeDtypeStruct((progs,) + tuple(p.shape), jnp.float32))
    out_specs.append(pl.BlockSpec(block_shape=shp,
                                  index_map=lambda i, _n=len(shp): (i,) + (0,) * (_n - 1)))
  kern = functools.partial(_bwd_kernel, num_layers=len(denses) + 1, eps=eps, tile=t, k=k,
                           tiles_per_prog=tpp)
  outs = pl.pallas_call(kern, out_shape=out_shape, grid=(progs,), in_specs=in_specs,
                        out_specs=out_specs, interpret=interpret, name="grouped_mlp_max_bwd",
                        **_compiler_params(kc.bwd_warps, kc.num_stages, interpret))(
                            hp, goutp, argp, *flat)
  dh0 = outs[0][:g]
  sums = [jnp.sum(p, axis=0) for p in outs[1:]]
  dnorms = [(sums[4 * l], sums[4 * l + 1]) for l in range(len(norms))]
  ddenses = [(sums[4 * l + 2], sums[4 * l + 3]) for l in range(len(denses))]
  return dh0, dnorms, ddenses


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def _fused(h0, norms, denses, eps, kc, interpret):
  return _pallas_fwd(h0, norms, denses, eps, kc, interpret, with_arg=False)[0]


def _fused_fwd(h0, norms, denses, eps, kc, interpret):
  out, arg = _pallas_fwd(h0, norms, denses, eps, kc, interpret, with_arg=True)
  return out, (h0, norms, denses, arg)


def _fused_bwd(eps, kc, interpret, res, gout):
  h0, norms, denses, arg = res
  dh0, dnorms, ddenses = _pallas_bwd(h0, norms, denses, arg, gout, eps, kc, interpret)
  dnorms = tuple((ds.astype(s.dtype), db.astype(b.dtype)) for (ds, db), (s, b) in zip(dnorms, norms))
  ddenses = tuple((dw.astype(w.dtype), dc.astype(c.dtype))
                  for (dw, dc), (w, c) in zip(ddenses, denses))
  return dh0.astype(h0.dtype), dnorms, ddenses


_fused.defvjp(_fused_fwd, _fused_bwd)


# --------------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------------

def _pow2(n):
  return n >= 1 and n & (n - 1) == 0


# Widest layer the network routes through the kernels. Measured on an NVIDIA H200 (jax 0.11.2): SA1's
# 64 -> 64 -> 128 compiles and runs; SA2's 128 -> 128 -> 256 backward asks for 416 KiB of shared memory
# (227 KiB available) and fails to compile, so PointNet2Seg keeps such levels unfused.
MAX_NETWORK_WIDTH = 128


def pallas_supported(k: int, widths: Sequence[int]) -> bool:
  """Whether the Pallas kernels take K neighbours and these widths (powers of two, >= 2 layers)."""
  return len(widths) >= 2 and _pow2(k) and all(_pow2(w) for w in widths)


def random_problem(g: int, k: int, widths: Sequence[int], seed: int = 0, dup_from: int | None = None):
  """A random `grouped_mlp_max` problem for tests and benchmarks: (h0 (G, K, C0), norms, denses,
  cotangent (G, C_last)), float32, with non-trivial LayerNorm scales/biases and Dense weights of unit
  gain. `dup_from`: neighbour slots >= dup_from repeat slot 0 (ties, like PointNet++'s padding)."""
  import numpy as np
  rng = np.random.default_rng(seed)
  h0 = rng.normal(size=(g, k, widths[0])).astype(np.float32)
  if dup_from is not None:
    h0[:, dup_from:] = h0[:, :1]
  norms, denses = [], []
  for a, b in zip(widths[:-1], widths[1:]):
    norms.append((jnp.asarray(1 + 0.2 * rng.normal(size=a), jnp.float32),
                  jnp.asarray(0.2 * rng.normal(size=a), jnp.float32)))
    denses.append((jnp.asarray(rng.normal(size=(a, b)) / np.sqrt(a), jnp.float32),
                   jnp.asarray(0.2 * rng.normal(size=b), jnp.float32)))
  cot = jnp.asarray(rng.normal(size=(g, widths[-1])), jnp.float32)
  return jnp.asarray(h0), tuple(norms), tuple(denses), cot


def lower_for_cuda(fn, *args, device_kind: str = "NVIDIA H100 80GB HBM3"):
  """Lower `jax.jit(fn)(*args)` for CUDA without a GPU (jax.export), Pallas -> Triton IR included.

  Returns the jax.export.Exported. The Triton custom call is allowed through the export's safety
  check (it is not a stable custom call); lowering is what this proves, not PTX compilation (that
  happens in XLA on the GPU, where register/shared-memory limits show). jax >= 0.11 looks up the
  GPU's compute capability during lowering and needs an abstract device when none is present:
  it is retried under `jax.sharding.use_abstract_mesh` with `device_kind`.
  """
  checks = [jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
  export = lambda: jax.export.export(jax.jit(fn), platforms=["cuda"], disabled_checks=checks)(*args)
  try:
    return export()
  except RuntimeError as e:
    if "GPU" not in str(e) or not hasattr(jax.sharding, "AbstractDevice"):
      raise
    dev = jax.sharding.AbstractDevice(device_kind=device_kind, num_cores=132, platform="gpu")
    mesh = jax.sharding.AbstractMesh((1,), ("_fused_x",), abstract_device=dev)
    with jax.sharding.use_abstract_mesh(mesh):
      return export()


def resolve_impl(impl: str) -> str:
  """"auto" -> "pallas" on a GPU backend, else "xla"; other names are checked and returned."""
  if impl not in IMPLS:
    raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
  if impl == "auto":
    return "pallas" if jax.default_backend() in ("gpu", "cuda", "rocm") else "xla"
  return impl


def grouped_mlp_max(h0: jax.Array, norms, denses, *, eps: float = 1e-6, impl: str = "auto",
                    kernel_config: KernelConfig | None = None) -> jax.Array:
  """Per-row MLP (LayerNorm -> ReLU -> Dense, repeated) on h0, then max over axis 1.

  Args:
    h0: (G, K, C0) float32, the first layer's pre-activation (bias added), one row per
      (centre, neighbour slot).
    norms: sequence of (scale (C_l,), bias (C_l,)) for l = 0 .. L-2 (flax LayerNorm params).
    denses: sequence of (kernel (C_l, C_{l+1}), bias (C_{l+1},)) for l = 0 .. L-2 (the MLP's
      dense_1 .. dense_{L-1}).
    eps: LayerNorm epsilon (flax's default 1e-6).
    impl: "auto" | "xla" | "pallas" | "interpret" (module docstring).
    kernel_config: Pallas launch parameters (default: `default_kernel_config(widths, K)`).

  Returns:
    (G, C_{L-1}) float32: max over the K rows of the MLP's (linear) last layer. Differentiable
    w.r.t. h0 and every parameter; the max's cotangent goes to the first argmax over K.
  """
  norms = tuple((jnp.asarray(s), jnp.asarray(b)) for s, b in norms)
  denses = tuple((jnp.asarray(w), jnp.asarray(c)) for w, c in denses)
  if h0.ndim != 3:
    raise ValueError(f"h0 must have shape (G, K, C0), got {h0.shape}")
  if len(norms) != len(denses) or not denses:
    raise ValueError(f"need as many norms as denses (>= 1), got {len(norms)} and {len(denses)}")
  widths = [h0.shape[2]]
  for (s, b), (w, c) in zip(norms, denses):
    if s.shape != (widths[-1],) or b.shape != (widths[-1],) or w.ndim != 2 \
        or w.shape[0] != widths[-1] or c.shape != (w.shape[1],):
      raise ValueError(f"parameter shapes do not chain: width {widths[-1]}, scale {s.shape}, "
                       f"bias {b.shape}, kernel {w.shape}, dense bias {c.shape}")
    widths.append(w.shape[1])
  impl = resolve_impl(impl)
  if impl == "xla":
    return _reference(h0, norms, denses, eps)
  if pl is None:
    raise RuntimeError("jax.experimental.pallas is unavailable; use impl='xla'")
  if h0.dtype != jnp.float32 or any(p.dtype != jnp.float32 for p in _flat_params(norms, denses)):
    raise ValueError("the Pallas path is float32 only")
  if not pallas_supported(h0.shape[1], widths):
    raise ValueError(f"the Pallas path needs K and every width to be powers of two, got "
                     f"K = {h0.shape[1]}, widths {widths}")
  kc = kernel_config or default_kernel_config(widths, h0.shape[1])
  return _fused(h0, norms, denses, float(eps), kc, impl == "interpret")
