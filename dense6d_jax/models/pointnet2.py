"""PointNet++ segmentation backbone (Flax linen) with ToolFlowNet's sizes.

Architecture (Qi et al. 2017, as in PyG's `pointnet2_segmentation.py`, which ToolFlowNet copies):

  SA1   FPS ratio 0.5,  ball r 0.2, K 64, MLP [F+3 -> 64, 64, 128], max over the ball
  SA2   FPS ratio 0.25, ball r 0.4, K 64, MLP [128+3 -> 128, 128, 256], max
  SA3   global: MLP [256+3 -> 256, 512, 1024] on (features, position), max over all points
  FP3   global feature broadcast (k = 1 from one point) ++ SA2 -> MLP [256, 256]
  FP2   3-NN inverse-squared-distance interpolation ++ SA1 -> MLP [256, 128]
  FP1   3-NN interpolation ++ input features -> MLP [128, 128, 128]
  head  MLP [128, 128, D], dropout 0.5 after each hidden layer, no normalisation

Every MLP's last layer is linear (PyG's `plain_last`); hidden layers are Dense -> norm -> ReLU.
Grouping concatenates neighbour features with neighbour-minus-centre positions.

Units. Positions enter the network as `points * config.position_scale`, and radii are in those units.
ToolFlowNet stored clouds multiplied by 250 but divided them back by 250 inside the network before
PointNet++ ran (`PointNet2_Segm.forward`: `data.pos /= self.scale_pcl_val`), so its radii 0.2 / 0.4
are metres; the default `position_scale = 1.0` keeps that.

Fixed shapes. N points per cloud with a validity mask. SA1 keeps S1 = ceil(0.5 N) FPS slots, SA2
keeps S2 = ceil(0.25 S1); of those, the first ceil(ratio x valid count) are real (PyG's ratio applies
to the real count; an FPS prefix is exactly FPS with fewer samples) and the rest are padding that the
global max-pool and the interpolations ignore. Masked points never become centres, neighbours or
interpolation sources, so they cannot change the outputs of valid points; their own outputs are 0.

Precomputed indices. All sampling, grouping and kNN indices depend only on positions, mask and the
FPS start. `precompute_indices` computes them for one cloud (vmap it over a dataset once); pass the
batched result as `indices=` to skip FPS / ball query / kNN in every training step.

FPS start (`fps_start`). "fixed": both levels start at their first valid point (index 0, the pivot,
in our clouds), torch_cluster's `fps(random_start=False)`. "random": each level starts at a point
drawn uniformly among its valid points from a key, torch_cluster's default `random_start=True`,
which ToolFlowNet's PointNet++ uses (its SAModule calls `fps(pos, batch, ratio=...)`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from dense6d_jax import ops
from dense6d_jax.models import _fused_mlp

_NORMS = ("layer", "none")
FPS_STARTS = ("fixed", "random")
FPS_REDRAWS = ("step", "sample")
_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


# --------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------

def _check_widths(name: str, widths) -> None:
  if not (isinstance(widths, tuple) and widths and all(isinstance(w, int) and w > 0
                                                       for w in widths)):
    raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {widths!r}")


@dataclasses.dataclass(frozen=True)
class SetAbstractionConfig:
  """One local set-abstraction level.

  ratio: fraction of the previous level's points kept by FPS (0, 1].
  radius: ball radius in network units (metres x position_scale).
  max_neighbors: K, neighbours per ball (first K by index, PointNet++ / torch_cluster semantics).
  mlp: output widths of the shared MLP applied to each (neighbour feature, relative position).
  """
  ratio: float
  radius: float
  max_neighbors: int
  mlp: tuple[int, ...]

  def __post_init__(self):
    if not 0.0 < self.ratio <= 1.0:
      raise ValueError(f"SetAbstractionConfig.ratio must be in (0, 1], got {self.ratio}")
    if not self.radius > 0.0:
      raise ValueError(f"SetAbstractionConfig.radius must be > 0, got {self.radius}")
    if not (isinstance(self.max_neighbors, int) and self.max_neighbors >= 1):
      raise ValueError(f"SetAbstractionConfig.max_neighbors must be an int >= 1, "
                       f"got {self.max_neighbors!r}")
    _check_widths("SetAbstractionConfig.mlp", self.mlp)


@dataclasses.dataclass(frozen=True)
class PointNet2Config:
  """PointNet++ segmentation sizes. The defaults are ToolFlowNet's (REFERENCE.md section 2).

  norm: "layer" (LayerNorm over channels, per point) or "none", on hidden layers of the SA/FP
    MLPs. ToolFlowNet used PyG's BatchNorm there; LayerNorm needs no batch statistics, so the
    network stays a pure function (no mutable collections, same in train and eval) and masked
    points cannot leak into valid ones through batch statistics.
  position_scale: positions are multiplied by this before the network; radii are in those units.
  dtype: activation/compute dtype of the MLPs ("float32" or "bfloat16"); parameters, positions,
    interpolation weights and the output stay float32.
  fused: if True (and norm == "layer", dtype == "float32"), the two local SA levels run their
    per-neighbour MLP after the first layer, and the max over neighbours, through
    `_fused_mlp.grouped_mlp_max`: on a GPU one Pallas (Triton) kernel per direction that keeps the
    grouped (centres x K, C) activations on chip (the backward recomputes them), elsewhere the
    same math in XLA. Same parameter tree and initialisation as fused=False (checkpoints load
    either way); other norm/dtype settings, or on the Pallas path widths/K that are not powers of two
    or wider than `_fused_mlp.MAX_NETWORK_WIDTH` (128: SA2's backward does not fit in shared memory
    on an H200), use the unfused layers. So with ToolFlowNet's sizes only SA1 is fused.
  fused_impl: grouped_mlp_max's `impl` when fused: "auto" (Pallas on GPU, XLA elsewhere),
    "xla", "pallas" or "interpret" (Pallas kernels interpreted on the CPU, for tests).
  fused_first_layer: when SA1 is fused, its first Dense layer runs inside the kernels too (its
    input, the gathered one-hot features and relative positions, has 6 channels; its output, the
    (B S1 K, 64) pre-activation, would be the largest array of the step, written and read in both
    directions). Same parameters and math; SA1's path then passes no gradient to `features` (the
    one-hot classes are data; positions never had one); FP1's use of them still does.
  fps_impl: `ops.farthest_point_sample`'s `impl` for both SA levels' sampling (in
    `precompute_indices` and on the fly): "xla" (the default: the lax.fori_loop), "pallas" (one
    Triton kernel per cloud, GPU), "interpret" (that kernel interpreted, CPU tests) or "auto"
    (Pallas on GPU, XLA elsewhere). Same semantics; the indices can differ from XLA's only between
    near-equidistant points (rounding of the squared distances, see `ops._fps_pallas`).
  fps_start: "fixed" (both SA levels' FPS starts at the first valid point: index 0) or "random"
    (each level starts at a valid point drawn uniformly from a key, as torch_cluster's default
    `fps(random_start=True)` that ToolFlowNet uses). With "random", `precompute_indices` needs a
    key and the network called without `indices` draws from the "fps" rng stream.
  fps_redraw: with fps_start "random", when the training starts are drawn (read by
    `train.step`): "step" (every update draws new starts for its minibatch from the seed's key and
    computes its indices, as torch_geometric's `fps` does in every forward pass) or "sample" (drawn
    once per stored sample when the dataset's indices are precomputed, then fixed for the run).
    Ignored with "fixed". The policy draws new starts at every policy step either way.
  """
  sa1: SetAbstractionConfig = SetAbstractionConfig(0.5, 0.2, 64, (64, 64, 128))
  sa2: SetAbstractionConfig = SetAbstractionConfig(0.25, 0.4, 64, (128, 128, 256))
  global_mlp: tuple[int, ...] = (256, 512, 1024)
  fp3_mlp: tuple[int, ...] = (256, 256)
  fp2_mlp: tuple[int, ...] = (256, 128)
  fp2_k: int = 3
  fp1_mlp: tuple[int, ...] = (128, 128, 128)
  fp1_k: int = 3
  head_mlp: tuple[int, ...] = (128, 128)
  dropout: float = 0.5
  norm: str = "layer"
  position_scale: float = 1.0
  dtype: str = "float32"
  fused: bool = False
  fused_impl: str = "auto"
  fused_first_layer: bool = True
  fps_impl: str = "xla"
  fps_start: str = "fixed"
  fps_redraw: str = "step"

  def __post_init__(self):
    for name in ("global_mlp", "fp3_mlp", "fp2_mlp", "fp1_mlp"):
      _check_widths(f"PointNet2Config.{name}", getattr(self, name))
    if not (isinstance(self.head_mlp, tuple) and all(isinstance(w, int) and w > 0
                                                      for w in self.head_mlp)):
      raise ValueError(f"PointNet2Config.head_mlp must be a tuple of positive ints, "
                       f"got {self.head_mlp!r}")
    for name in ("fp2_k", "fp1_k"):
      v = getattr(self, name)
      if not (isinstance(v, int) and v >= 1):
        raise ValueError(f"PointNet2Config.{name} must be an int >= 1, got {v!r}")
    if not 0.0 <= self.dropout < 1.0:
      raise ValueError(f"PointNet2Config.dropout must be in [0, 1), got {self.dropout}")
    if self.norm not in _NORMS:
      raise ValueError(f"PointNet2Config.norm must be one of {_NORMS}, got {self.norm!r}")
    if not self.position_scale > 0.0:
      raise ValueError(f"PointNet2Config.position_scale must be > 0, got {self.position_scale}")
    if self.dtype not in _DTYPES:
      raise ValueError(f"PointNet2Config.dtype must be one of {tuple(_DTYPES)}, got {self.dtype!r}")
    if not isinstance(self.fused, bool):
      raise ValueError(f"PointNet2Config.fused must be a bool, got {self.fused!r}")
    if not isinstance(self.fused_first_layer, bool):
      raise ValueError(f"PointNet2Config.fused_first_layer must be a bool, "
                       f"got {self.fused_first_layer!r}")
    if self.fused_impl not in _fused_mlp.IMPLS:
      raise ValueError(f"PointNet2Config.fused_impl must be one of {_fused_mlp.IMPLS}, "
                       f"got {self.fused_impl!r}")
    if self.fps_impl not in ops.FPS_IMPLS:
      raise ValueError(f"PointNet2Config.fps_impl must be one of {ops.FPS_IMPLS}, "
                       f"got {self.fps_impl!r}")
    if self.fps_start not in FPS_STARTS:
      raise ValueError(f"PointNet2Config.fps_start must be one of {FPS_STARTS}, "
                       f"got {self.fps_start!r}")
    if self.fps_redraw not in FPS_REDRAWS:
      raise ValueError(f"PointNet2Config.fps_redraw must be one of {FPS_REDRAWS}, "
                       f"got {self.fps_redraw!r}")

  def replace(self, **changes) -> "PointNet2Config":
    """A copy with fields changed; unknown names raise ValueError naming them."""
    unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
    if unknown:
      raise ValueError(f"unknown PointNet2Config field(s) {unknown}; valid: "
                       f"{[f.name for f in dataclasses.fields(self)]}")
    return dataclasses.replace(self, **changes)

  def sizes(self, num_points: int) -> tuple[int, int]:
    """Static sample counts (S1, S2) for clouds of `num_points` slots."""
    s1 = _num_samples(self.sa1.ratio, num_points)
    return s1, _num_samples(self.sa2.ratio, s1)


def default_config() -> PointNet2Config:
  """ToolFlowNet's PointNet++ sizes (radii in metres, LayerNorm, float32)."""
  return PointNet2Config()


PRESETS: dict[str, PointNet2Config] = {
    "default": PointNet2Config(),
    # CPU tests and quick training: same structure, ~16x fewer channels, K = 16.
    "small": PointNet2Config(
        sa1=SetAbstractionConfig(0.5, 0.2, 16, (16, 16, 32)),
        sa2=SetAbstractionConfig(0.25, 0.4, 16, (32, 32, 64)),
        global_mlp=(64, 128, 256),
        fp3_mlp=(64, 64),
        fp2_mlp=(64, 32),
        fp1_mlp=(32, 32, 32),
        head_mlp=(32, 32),
    ),
    # Twice "small"'s channels (the width axis of the CPU-scale sweep, experiments.scale_sweep).
    "medium": PointNet2Config(
        sa1=SetAbstractionConfig(0.5, 0.2, 16, (32, 32, 64)),
        sa2=SetAbstractionConfig(0.25, 0.4, 16, (64, 64, 128)),
        global_mlp=(128, 256, 512),
        fp3_mlp=(128, 128),
        fp2_mlp=(128, 64),
        fp1_mlp=(64, 64, 64),
        head_mlp=(64, 64),
    ),
}


def _num_samples(ratio: float, n):
  """ceil(ratio * n) (torch_cluster's fps count), for a Python int or a traced int array."""
  if isinstance(n, int):
    return max(1, math.ceil(ratio * n - 1e-4))
  return jnp.ceil(ratio * n.astype(jnp.float32) - 1e-4).astype(jnp.int32)


# --------------------------------------------------------------------------------------------------
# Sampling / grouping indices
# --------------------------------------------------------------------------------------------------

@flax.struct.dataclass
class PointNet2Indices:
  """Every data-dependent index of the network for one cloud (add a leading batch dim for a batch).

  sa1_centers (S1,) int32 into the N input points; sa1_valid (S1,) bool (padding slots repeat slot 0)
  sa1_neighbors (S1, K1) int32 into the N input points (ball query, padding repeats the first)
  sa2_centers (S2,) int32 into the S1 SA1 centres; sa2_valid (S2,) bool
  sa2_neighbors (S2, K2) int32 into the S1 SA1 centres
  fp2_neighbors (S1, fp2_k) int32: nearest valid SA2 centres of each SA1 centre
  fp1_neighbors (N, fp1_k) int32: nearest valid SA1 centres of each input point
  (A kNN slot is real iff its position < the number of valid sources; interpolation weights are
  recomputed from positions, which is cheap.)
  """
  sa1_centers: jax.Array
  sa1_valid: jax.Array
  sa1_neighbors: jax.Array
  sa2_centers: jax.Array
  sa2_valid: jax.Array
  sa2_neighbors: jax.Array
  fp2_neighbors: jax.Array
  fp1_neighbors: jax.Array


def _sample(pos, mask, ratio, impl="xla", key=None):
  """FPS slots of one level: the first ceil(ratio x valid count) are real. `key`: None starts at the
  first valid point, else at a valid point drawn from it."""
  s = _num_samples(ratio, pos.shape[0])
  start = 0 if key is None else ops.random_start_index(key, mask)
  idx, valid = ops.farthest_point_sample(pos, s, mask, start, impl=impl)
  valid = valid & (jnp.arange(s) < _num_samples(ratio, jnp.sum(mask, dtype=jnp.int32)))
  return jnp.where(valid, idx, idx[0]), valid


def precompute_indices(points: jax.Array, mask: jax.Array | None, config: PointNet2Config,
                       key: jax.Array | None = None) -> PointNet2Indices:
  """All sampling/grouping/kNN indices of the network for ONE cloud.

  Args:
    points: (N, 3) float, world frame, metres.
    mask: (N,) bool, True for real points (None: all real).
    config: the network's config (ratios, radii, K, k, position_scale, fps_impl, fps_start).
    key: PRNG key of the FPS starts, needed with `config.fps_start == "random"` (SA1 and SA2 draw
      from its two halves of `jax.random.split`); ignored with "fixed".

  Returns:
    PointNet2Indices for this cloud. For a dataset: `jax.vmap(lambda p, m: precompute_indices(p, m,
    cfg))(points, mask)`; the network accepts the batched pytree as `indices=`.
  """
  if jnp.ndim(points) != 2 or jnp.shape(points)[-1] != 3:
    raise ValueError(f"points must have shape (N, 3) (one cloud; vmap for a batch), "
                     f"got {jnp.shape(points)}")
  n = points.shape[0]
  if mask is None:
    mask = jnp.ones((n,), bool)
  elif jnp.shape(mask) != (n,):
    raise ValueError(f"mask must have shape ({n},), got {jnp.shape(mask)}")
  mask = jnp.asarray(mask, bool)
  k1 = k2 = None
  if config.fps_start == "random":
    if key is None:
      raise ValueError("PointNet2Config.fps_start='random' needs a key: precompute_indices(points, "
                       "mask, config, key)")
    k1, k2 = jax.random.split(key)
  s1, s2 = config.sizes(n)
  if s1 < config.fp1_k or s2 < config.fp2_k:
    raise ValueError(f"N = {n} points give S1 = {s1}, S2 = {s2} samples, fewer than the kNN sizes "
                     f"fp1_k = {config.fp1_k}, fp2_k = {config.fp2_k}; use more points")
  pos = jax.lax.stop_gradient(jnp.asarray(points, jnp.float32)) * config.position_scale
  c1, v1 = _sample(pos, mask, config.sa1.ratio, config.fps_impl, k1)
  p1 = ops.gather(pos, c1)
  nb1, _ = ops.ball_query(pos, p1, config.sa1.radius, config.sa1.max_neighbors, mask)
  c2, v2 = _sample(p1, v1, config.sa2.ratio, config.fps_impl, k2)
  p2 = ops.gather(p1, c2)
  nb2, _ = ops.ball_query(p1, p2, config.sa2.radius, config.sa2.max_neighbors, v1)
  fp2, _ = ops.knn_indices(p2, p1, config.fp2_k, v2)
  fp1, _ = ops.knn_indices(p1, pos, config.fp1_k, v1)
  return PointNet2Indices(sa1_centers=c1, sa1_valid=v1, sa1_neighbors=nb1, sa2_centers=c2,
                          sa2_valid=v2, sa2_neighbors=nb2, fp2_neighbors=fp2, fp1_neighbors=fp1)


def precompute_indices_batched(points: jax.Array, mask: jax.Array | None, config: PointNet2Config,
                               chunk_size: int = 64, key: jax.Array | None = None
                               ) -> PointNet2Indices:
  """`precompute_indices` over a leading dataset axis, `chunk_size` clouds at a time.

  points (M, N, 3), mask (M, N) -> PointNet2Indices with leading dim M. With `config.fps_start ==
  "random"`, cloud i draws its starts from `jax.random.fold_in(key, i)` (so a cloud's indices do not
  depend on `chunk_size`); `key` is ignored with "fixed". Peak memory is about
  chunk_size x S1 x N x 8 bytes (one distance matrix and one running count per cloud): 1 GB for
  chunk 64 at N = 2000. Jit it (the config is static), e.g.
  `jax.jit(precompute_indices_batched, static_argnums=(2, 3))`.
  """
  if jnp.ndim(points) != 3 or jnp.shape(points)[-1] != 3:
    raise ValueError(f"points must have shape (M, N, 3), got {jnp.shape(points)}")
  if mask is None:
    mask = jnp.ones(points.shape[:2], bool)
  if jnp.shape(mask) != points.shape[:2]:
    raise ValueError(f"mask must have shape {points.shape[:2]}, got {jnp.shape(mask)}")
  if config.fps_start == "fixed":
    return jax.lax.map(lambda pm: precompute_indices(pm[0], pm[1], config), (points, mask),
                       batch_size=chunk_size)
  if key is None:
    raise ValueError("PointNet2Config.fps_start='random' needs a key: precompute_indices_batched("
                     "points, mask, config, chunk_size, key)")
  keys = cloud_keys(key, points.shape[0])
  return jax.lax.map(lambda pmk: precompute_indices(pmk[0], pmk[1], config, pmk[2]),
                     (points, mask, keys),
                     batch_size=chunk_size)


def cloud_keys(key: jax.Array, num_clouds: int, offset: int | jax.Array = 0) -> jax.Array:
  """(num_clouds,) keys `fold_in(key, offset + i)`: the FPS-start key of cloud `offset + i` of a
  dataset (the same cloud gets the same key whatever the chunking)."""
  return jax.vmap(lambda i: jax.random.fold_in(key, i))(
      jnp.arange(num_clouds, dtype=jnp.uint32) + jnp.asarray(offset, jnp.uint32))


# --------------------------------------------------------------------------------------------------
# Network
# --------------------------------------------------------------------------------------------------

_bgather = jax.vmap(ops.gather)  # (B, N, C), (B, ...) -> (B, ..., C)


@jax.custom_vjp
def _max_over_neighbors(h: jax.Array) -> jax.Array:
  """max over axis 2 of (B, S, K, C) -> (B, S, C), with a gradient routed to the first argmax.

  JAX's own max gradient splits the cotangent among ties, which costs two more passes over the
  largest activation of the network (a tie count, then a divide). Ties here are padding slots that
  repeat the same neighbour, i.e. identical rows: sending the whole cotangent to the first copy
  gives the same parameter gradient, and the backward pass never reads `h` again.
  """
  return jnp.max(h, axis=2)


def _max_over_neighbors_fwd(h):
  return jnp.max(h, axis=2), (jnp.argmax(h, axis=2).astype(jnp.int32), h.shape[2])


def _max_over_neighbors_bwd(res, g):
  arg, k = res
  hit = jnp.arange(k, dtype=jnp.int32)[None, None, :, None] == arg[:, :, None, :]
  return (jnp.where(hit, g[:, :, None, :], jnp.zeros((), g.dtype)),)


_max_over_neighbors.defvjp(_max_over_neighbors_fwd, _max_over_neighbors_bwd)


def _knn_weights(src_pos, dst_pos, idx, src_valid):
  """(B, M, 3), (B, N, 3), (B, N, k), (B, M) -> normalised weights (B, N, k) float32."""
  k = idx.shape[-1]
  valid = jnp.arange(k) < jnp.sum(src_valid, axis=-1, dtype=jnp.int32)[:, None, None]
  valid = jnp.broadcast_to(valid, idx.shape)
  return jax.vmap(ops.interpolation_weights)(src_pos, dst_pos, idx, valid)


def _interpolate(feats, idx, weights):
  """(B, M, C) features, (B, N, k) indices and weights -> (B, N, C)."""
  return jnp.einsum("bnk,bnkc->bnc", weights.astype(feats.dtype), _bgather(feats, idx))


class _SplitDense(nn.Module):
  """One Dense layer on concat(a, b) (params "kernel" (Ca + Cb, F) and "bias" (F,), exactly those
  of `nn.Dense` on the concatenation), applied without materialising the concatenation.

  `split=True` returns (a @ Wa, b @ Wb + bias) so each part can be projected at the resolution
  where it is cheapest (per point before a gather, once per cloud before a broadcast);
  `split=False` returns concat(a, b) @ W + bias as one matmul (same leading shapes)."""
  features: int
  dtype: Any

  @nn.compact
  def __call__(self, a, b, split: bool):
    ca = a.shape[-1]
    w = self.param("kernel", nn.initializers.lecun_normal(), (ca + b.shape[-1], self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.features,))
    w, bias = w.astype(self.dtype), bias.astype(self.dtype)
    a, b = a.astype(self.dtype), b.astype(self.dtype)
    if split:
      return a @ w[:ca], b @ w[ca:] + bias
    return jnp.concatenate([a, b], axis=-1) @ w + bias


class _MLP(nn.Module):
  """Dense -> [norm] -> ReLU [-> dropout] per hidden layer; last layer linear unless `act_last`.

  If `first_done`, the input is already the first layer's pre-activation (from a _SplitDense)."""
  widths: tuple[int, ...]
  norm: str
  dtype: Any
  dropout: float = 0.0
  act_last: bool = False
  first_done: bool = False

  @nn.compact
  def __call__(self, x, train: bool = False):
    for i, w in enumerate(self.widths):
      if not (i == 0 and self.first_done):
        x = nn.Dense(w, dtype=self.dtype, name=f"dense_{i}")(x)
      if i == len(self.widths) - 1 and not self.act_last:
        break
      if self.norm == "layer":
        x = nn.LayerNorm(dtype=self.dtype, name=f"norm_{i}")(x)
      x = nn.relu(x)
      if self.dropout > 0.0:
        x = nn.Dropout(self.dropout, deterministic=not train)(x)
    return x


class _DenseParams(nn.Module):
  """The params of `nn.Dense(features)` (same names, shapes, initialisers and rng order), returned
  instead of applied."""
  features: int

  @nn.compact
  def __call__(self, in_features: int):
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (in_features, self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.features,))
    return kernel, bias


class _LayerNormParams(nn.Module):
  """The params of `nn.LayerNorm()` on `features` channels (scale then bias, as flax creates them)."""

  @nn.compact
  def __call__(self, features: int):
    scale = self.param("scale", nn.initializers.ones, (features,))
    bias = self.param("bias", nn.initializers.zeros, (features,))
    return scale, bias


class _FusedMLPMax(nn.Module):
  """`_MLP(widths, "layer", float32, first_done=True)` + `_max_over_neighbors` as one
  `grouped_mlp_max` call, with _MLP's parameter tree (norm_i, dense_i)."""
  widths: tuple[int, ...]
  impl: str

  @nn.compact
  def __call__(self, h0, first=None):
    """h0 (B, S, K, widths[0]) first-layer pre-activation -> (B, S, widths[-1]); or, with `first`
    = the first Dense's (kernel, bias), h0 is that layer's input (treated as data)."""
    norms, denses = [], []
    for i in range(len(self.widths) - 1):
      norms.append(_LayerNormParams(name=f"norm_{i}")(self.widths[i]))
      denses.append(_DenseParams(self.widths[i + 1], name=f"dense_{i + 1}")(self.widths[i]))
    b, s, k, c = h0.shape
    out = _fused_mlp.grouped_mlp_max(h0.reshape(b * s, k, c), norms, denses, first=first,
                                     impl=self.impl)
    return out.reshape(b, s, -1)


def _use_fused(cfg: SetAbstractionConfig, norm: str, dtype, fused: bool, impl: str) -> bool:
  if not (fused and norm == "layer" and dtype == jnp.float32 and len(cfg.mlp) >= 2):
    return False
  return _fused_mlp.resolve_impl(impl) == "xla" or (
      _fused_mlp.pallas_supported(cfg.max_neighbors, cfg.mlp)
      and max(cfg.mlp) <= _fused_mlp.MAX_NETWORK_WIDTH)


class _SetAbstraction(nn.Module):
  """Local SA: per centre, shared MLP over (neighbour feature, neighbour - centre position), max."""
  cfg: SetAbstractionConfig
  norm: str
  dtype: Any
  fused: bool = False
  fused_impl: str = "auto"
  first_on_chip: bool = False   # fused: the first Dense inside the kernels (inputs must be data)

  @nn.compact
  def __call__(self, feats, pos, centers, neighbors):
    """feats (B, M, C), pos (B, M, 3), centers (B, S), neighbors (B, S, K) -> (B, S, mlp[-1])."""
    center_pos = _bgather(pos, centers)                                  # (B, S, 3)
    rel = _bgather(pos, neighbors) - center_pos[:, :, None, :]            # (B, S, K, 3)
    width = self.cfg.mlp[0]
    fused = _use_fused(self.cfg, self.norm, self.dtype, self.fused, self.fused_impl)
    if fused and self.first_on_chip and feats.shape[-1] < width:
      # The same params as the _SplitDense below ("dense_0": kernel (C + 3, width), bias), applied
      # by the kernels to the (B, S, K, C + 3) gathered inputs: no (B S K, width) array in HBM.
      first = _DenseParams(width, name="dense_0")(feats.shape[-1] + 3)
      x = jnp.concatenate([_bgather(feats, neighbors), rel], axis=-1).astype(jnp.float32)
      return _FusedMLPMax(self.cfg.mlp, self.fused_impl, name="mlp")(x, first), center_pos
    if feats.shape[-1] >= width:
      # Project the features per point first, then gather: saves a (B S K, C) x (C, width) matmul.
      ya, yb = _SplitDense(width, self.dtype, name="dense_0")(feats, rel, split=True)
      h = _bgather(ya, neighbors) + yb
    else:
      # Few input channels (SA1: one-hot classes): gather the raw inputs (they need no gradient)
      # and apply the first layer as one (B S K, C + 3) x (C + 3, width) matmul.
      h = _SplitDense(width, self.dtype, name="dense_0")(_bgather(feats, neighbors), rel,
                                                         split=False)
    if fused:
      return _FusedMLPMax(self.cfg.mlp, self.fused_impl, name="mlp")(h), center_pos
    h = _MLP(self.cfg.mlp, self.norm, self.dtype, first_done=True, name="mlp")(h)
    return _max_over_neighbors(h), center_pos


class PointNet2Seg(nn.Module):
  """PointNet++ segmentation network: per-point D outputs.

  Attributes:
    config: PointNet2Config (see `PRESETS`).
    out_dim: D, output channels per point.

  Call: `net.apply(variables, points, features, mask, indices=None, train=False,
  rngs={"dropout": key})`
    points (B, N, 3) float32 world frame, metres; features (B, N, F) (one-hot classes, F = 3);
    mask (B, N) bool; indices: None (computed inside, FPS included; with fps_start "random" the
    starts come from the "fps" rng, `rngs={"fps": key}`, except in `init`, where the parameters do
    not depend on them and the first valid point is used) or a PointNet2Indices with a leading
    batch dim from `precompute_indices`; train: enables dropout (needs the "dropout" rng).
  Returns (B, N, D) float32, in the same units the loss trains it in; rows of masked points are 0.
  """
  config: PointNet2Config
  out_dim: int

  @nn.compact
  def __call__(self, points, features, mask, indices: PointNet2Indices | None = None,
               train: bool = False):
    cfg = self.config
    if jnp.ndim(points) != 3 or jnp.shape(points)[-1] != 3:
      raise ValueError(f"points must have shape (B, N, 3), got {jnp.shape(points)}")
    b, n, _ = points.shape
    if jnp.ndim(features) != 3 or jnp.shape(features)[:2] != (b, n):
      raise ValueError(f"features must have shape ({b}, {n}, F), got {jnp.shape(features)}")
    if jnp.shape(mask) != (b, n):
      raise ValueError(f"mask must have shape ({b}, {n}), got {jnp.shape(mask)}")
    if not (isinstance(self.out_dim, int) and self.out_dim >= 1):
      raise ValueError(f"out_dim must be an int >= 1, got {self.out_dim!r}")
    dtype = _DTYPES[cfg.dtype]
    mask = jnp.asarray(mask, bool)
    if indices is None:
      if cfg.fps_start == "random" and not self.is_initializing():
        if not self.has_rng("fps"):
          raise ValueError("PointNet2Config.fps_start='random' without precomputed indices needs an "
                           "'fps' rng: net.apply(..., rngs={'fps': key})")
        keys = jax.random.split(self.make_rng("fps"), b)
        indices = jax.vmap(lambda p, m, k: precompute_indices(p, m, cfg, k))(points, mask, keys)
      else:
        fixed = cfg if cfg.fps_start == "fixed" else cfg.replace(fps_start="fixed")
        indices = jax.vmap(lambda p, m: precompute_indices(p, m, fixed))(points, mask)
    else:
      s1, s2 = cfg.sizes(n)
      want = {"sa1_centers": (b, s1), "sa1_neighbors": (b, s1, cfg.sa1.max_neighbors),
              "sa2_centers": (b, s2), "sa2_neighbors": (b, s2, cfg.sa2.max_neighbors),
              "fp2_neighbors": (b, s1, cfg.fp2_k), "fp1_neighbors": (b, n, cfg.fp1_k)}
      for name, shape in want.items():
        if getattr(indices, name).shape != shape:
          raise ValueError(f"indices.{name} has shape {getattr(indices, name).shape}, expected "
                           f"{shape} for B = {b}, N = {n} and this config")
    # int16 storage of precomputed indices is fine (N < 32768): gather with int32.
    indices = jax.tree.map(lambda x: x if x.dtype == jnp.bool_ else x.astype(jnp.int32), indices)
    pos = jax.lax.stop_gradient(jnp.asarray(points, jnp.float32)) * cfg.position_scale
    x0 = jnp.asarray(features, dtype)

    # ---- encoder -----------------------------------------------------------------------------
    # SA1's inputs (one-hot features, positions) are data: its first layer may run on chip.
    x1, p1 = _SetAbstraction(cfg.sa1, cfg.norm, dtype, cfg.fused, cfg.fused_impl,
                             first_on_chip=cfg.fused_first_layer, name="sa1")(
        x0, pos, indices.sa1_centers, indices.sa1_neighbors)              # (B, S1, C1), (B, S1, 3)
    x2, p2 = _SetAbstraction(cfg.sa2, cfg.norm, dtype, cfg.fused, cfg.fused_impl, name="sa2")(
        x1, p1, indices.sa2_centers, indices.sa2_neighbors)               # (B, S2, C2), (B, S2, 3)
    h = _MLP(cfg.global_mlp, cfg.norm, dtype, name="sa3")(
        jnp.concatenate([x2, p2.astype(dtype)], axis=-1))                  # (B, S2, C3)
    v2 = indices.sa2_valid
    g = jnp.max(jnp.where(v2[..., None], h, -jnp.inf), axis=1)            # (B, C3)
    g = jnp.where(jnp.any(v2, axis=1)[:, None], g, 0.0)

    # ---- decoder -----------------------------------------------------------------------------
    # FP3: k = 1 from the single global point = broadcast; project g once per cloud.
    ya, yb = _SplitDense(cfg.fp3_mlp[0], dtype, name="fp3_dense_0")(g, x2, split=True)
    y2 = _MLP(cfg.fp3_mlp, cfg.norm, dtype, first_done=True, name="fp3")(ya[:, None, :] + yb)
    w2 = _knn_weights(p2, p1, indices.fp2_neighbors, v2)
    y1 = _MLP(cfg.fp2_mlp, cfg.norm, dtype, name="fp2")(
        jnp.concatenate([_interpolate(y2, indices.fp2_neighbors, w2), x1], axis=-1))
    w1 = _knn_weights(p1, pos, indices.fp1_neighbors, indices.sa1_valid)
    y0 = _MLP(cfg.fp1_mlp, cfg.norm, dtype, name="fp1")(
        jnp.concatenate([_interpolate(y1, indices.fp1_neighbors, w1), x0], axis=-1))

    # ---- head (no normalisation, dropout after each hidden layer, as ToolFlowNet's) -----------
    y = _MLP(cfg.head_mlp, "none", dtype, dropout=cfg.dropout, act_last=True, name="head")(
        y0, train=train)
    out = nn.Dense(self.out_dim, dtype=jnp.float32, name="out")(y)
    return jnp.where(mask[..., None], out, 0.0)
