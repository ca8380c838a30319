r"""The same PointNet++ in PyTorch + torch_geometric (ToolFlowNet's way), updates/s side by side.

Not a dependency of dense6d_jax: run it where torch and torch_geometric are installed.
Architecture and sizes are those of `dense6d_jax.models.pointnet2.default_config()`: PyG's
`PointNetConv` (max aggregation, `add_self_loops=False` as ToolFlowNet's SAModule), `MLP` with
per-node LayerNorm on hidden layers and a plain last layer, `knn_interpolate` feature propagation,
a dropout-0.5 head. Each step recomputes FPS and the ball query, as ToolFlowNet's SAModule does
(`--precompute` reuses the first batch's graph instead, for an index-free comparison).

Point ops backend (printed with the results, say it beside any figure):
  torch_cluster   `fps`, `radius`, `knn` from torch-cluster (compiled CUDA/C++ ops, ToolFlowNet's);
  pyg-lib         the same ops from pyg-lib >= 0.6 through torch_geometric;
  plain-torch     fallback written here in batched, vectorised PyTorch (dense distance matrices;
                  FPS is a Python loop over samples, a few kernels per sample).
`--ops auto` picks the first available. Building torch-cluster on a GPU machine with nvcc:
  pip wheel --no-build-isolation --no-deps torch-cluster==1.6.3 -w wheels/ && pip install wheels/*

  python -m benchmarks.torch_pointnet2 --batch 16 --num_points 2000 --out results/torch_bench.json
  python -m benchmarks.torch_pointnet2 --batch 2 --num_points 256 --small   # CPU smoke test
  python -m benchmarks.torch_pointnet2 --check   # same function as the JAX network (shared weights)
"""

from __future__ import annotations

import json
import math
import sys
import time
import types

import torch
import torch_geometric
from absl import flags
from torch import nn
from torch_geometric.nn import MLP, PointNetConv, global_max_pool

from dense6d_jax import atomic
from experiments.cli import parse_flags

# ------------------------------------------------------------------------------------------------
# point ops: three backends
# ------------------------------------------------------------------------------------------------


def _num_samples(ratio, n):
  return max(1, math.ceil(ratio * n - 1e-4))


class PlainOps:
  """Batched, vectorised PyTorch point ops for B clouds of equal size (flattened PyG layout)."""
  name = "plain-torch"

  @staticmethod
  def fps(pos, b, ratio):
    """pos (B*N, 3) -> global indices (B*S,), start at each cloud's point 0 (PyG random_start=False)."""
    n = pos.shape[0] // b
    s = _num_samples(ratio, n)
    p = pos.view(b, n, 3)
    idx = torch.zeros(b, s, dtype=torch.long, device=pos.device)
    dist = torch.full((b, n), float("inf"), device=pos.device)
    last = torch.zeros(b, dtype=torch.long, device=pos.device)
    ar = torch.arange(b, device=pos.device)
    for j in range(1, s):
      d = ((p - p[ar, last][:, None, :]) ** 2).sum(-1)
      dist = torch.minimum(dist, d)
      last = dist.argmax(dim=1)
      idx[:, j] = last
    return (idx + ar[:, None] * n).reshape(-1)

  @staticmethod
  def radius(pos, centers, b, r, k):
    """First k in-radius points (by index) of each centre -> (row = centre, col = point) edges."""
    n, s = pos.shape[0] // b, centers.shape[0] // b
    p, c = pos.view(b, n, 3), centers.view(b, s, 3)
    d2 = torch.cdist(c, p).square_()                                 # (B, S, N)
    ar = torch.arange(n, 0, -1, device=pos.device, dtype=torch.float32)
    key = torch.where(d2 < r * r, ar, torch.zeros((), device=pos.device))
    val, col = key.topk(min(k, n), dim=2)                            # smallest indices first
    ok = val > 0
    row = torch.arange(b * s, device=pos.device).view(b, s, 1).expand_as(col)
    col = col + (torch.arange(b, device=pos.device) * n).view(b, 1, 1)
    return row[ok], col[ok]

  @staticmethod
  def knn_interpolate(x, pos_x, pos_y, b, k):
    m, n = pos_x.shape[0] // b, pos_y.shape[0] // b
    d2 = torch.cdist(pos_y.view(b, n, 3), pos_x.view(b, m, 3)).square_()
    d2, idx = d2.topk(k, dim=2, largest=False)
    w = 1.0 / d2.clamp_min(1e-16)
    w = w / w.sum(-1, keepdim=True)
    xs = x.view(b, m, -1)
    g = xs[torch.arange(b, device=x.device)[:, None, None], idx]      # (B, N, k, C)
    return (w[..., None] * g).sum(2).reshape(b * n, -1)


class ClusterOps:
  """torch_cluster's compiled ops (what ToolFlowNet used through torch_geometric)."""
  name = "torch_cluster"

  def __init__(self):
    import torch_cluster  # noqa: F401
    self.tc = torch_cluster

  def _batch(self, total, b, device):
    return torch.arange(b, device=device).repeat_interleave(total // b)

  def fps(self, pos, b, ratio):
    return self.tc.fps(pos, self._batch(pos.shape[0], b, pos.device), ratio=ratio,
                       random_start=False)

  def radius(self, pos, centers, b, r, k):
    row, col = self.tc.radius(pos, centers, r, self._batch(pos.shape[0], b, pos.device),
                              self._batch(centers.shape[0], b, pos.device), max_num_neighbors=k)
    return row, col

  def knn_interpolate(self, x, pos_x, pos_y, b, k):
    """torch_geometric's `knn_interpolate` (inverse squared distance weights over the k nearest) on
    torch_cluster's `knn`: torch_geometric >= 2.7 routes its own `knn` through pyg-lib, not torch_cluster."""
    with torch.no_grad():
      y_idx, x_idx = self.tc.knn(pos_x, pos_y, k, self._batch(pos_x.shape[0], b, x.device),
                                 self._batch(pos_y.shape[0], b, x.device))
      w = 1.0 / (pos_x[x_idx] - pos_y[y_idx]).square().sum(-1, keepdim=True).clamp_min(1e-16)
    n = pos_y.shape[0]
    num = torch.zeros(n, x.shape[1], device=x.device, dtype=x.dtype).index_add_(0, y_idx, x[x_idx] * w)
    den = torch.zeros(n, 1, device=x.device, dtype=x.dtype).index_add_(0, y_idx, w)
    return num / den


class PygLibOps(ClusterOps):
  """torch_geometric's own fps/radius/knn (need pyg-lib >= 0.6)."""
  name = "pyg-lib"

  def __init__(self):  # pylint: disable=super-init-not-called
    from torch_geometric.nn import fps, radius
    self._fps, self._radius = fps, radius

  def knn_interpolate(self, x, pos_x, pos_y, b, k):
    from torch_geometric.nn import knn_interpolate
    return knn_interpolate(x, pos_x, pos_y, self._batch(pos_x.shape[0], b, x.device),
                           self._batch(pos_y.shape[0], b, x.device), k=k)

  def fps(self, pos, b, ratio):
    return self._fps(pos, self._batch(pos.shape[0], b, pos.device), ratio=ratio,
                     random_start=False)

  def radius(self, pos, centers, b, r, k):
    return self._radius(pos, centers, r, self._batch(pos.shape[0], b, pos.device),
                        self._batch(centers.shape[0], b, pos.device), max_num_neighbors=k)


def make_ops(which):
  if which in ("auto", "torch_cluster"):
    try:
      return ClusterOps()
    except ImportError:
      if which == "torch_cluster":
        raise
  if which in ("auto", "pyg-lib"):
    import torch_geometric.typing as tgt
    if tgt.WITH_FPS and tgt.WITH_RADIUS and tgt.WITH_KNN:
      return PygLibOps()
    if which == "pyg-lib":
      raise ImportError("torch_geometric has no fps/radius/knn here (needs pyg-lib >= 0.6)")
  return PlainOps()


# ------------------------------------------------------------------------------------------------
# network
# ------------------------------------------------------------------------------------------------

SIZES = {
    "default": dict(sa1=(0.5, 0.2, 64, [64, 64, 128]), sa2=(0.25, 0.4, 64, [128, 128, 256]),
                    glob=[256, 512, 1024], fp3=[256, 256], fp2=[256, 128], fp1=[128, 128, 128],
                    head=[128, 128]),
    "small": dict(sa1=(0.5, 0.2, 16, [16, 16, 32]), sa2=(0.25, 0.4, 16, [32, 32, 64]),
                  glob=[64, 128, 256], fp3=[64, 64], fp2=[64, 32], fp1=[32, 32, 32], head=[32, 32]),
}


def _mlp(channels, norm):
  # per-node LayerNorm with flax's epsilon, so --check can compare against the JAX network exactly
  kw = dict(norm="layer_norm", norm_kwargs={"mode": "node", "eps": 1e-6}) if norm == "layer" else \
      dict(norm="batch_norm") if norm == "batch" else dict(norm=None)
  return MLP(channels, plain_last=True, **kw)


class SAModule(nn.Module):
  def __init__(self, ratio, r, k, channels, norm, ops):
    super().__init__()
    self.ratio, self.r, self.k, self.ops = ratio, r, k, ops
    self.conv = PointNetConv(_mlp(channels, norm), add_self_loops=False)

  def forward(self, x, pos, b, graph=None):
    if graph is None:
      idx = self.ops.fps(pos, b, self.ratio)
      row, col = self.ops.radius(pos, pos[idx], b, self.r, self.k)
      graph = (idx, torch.stack([col, row], dim=0))
    idx, edge_index = graph
    x = self.conv((x, x[idx]), (pos, pos[idx]), edge_index)
    return x, pos[idx], graph


class PointNet2Seg(nn.Module):
  def __init__(self, in_feats, out_dim, sizes, norm, ops):
    super().__init__()
    s = sizes
    self.ops = ops
    self.sa1 = SAModule(*s["sa1"][:3], [in_feats + 3] + s["sa1"][3], norm, ops)
    self.sa2 = SAModule(*s["sa2"][:3], [s["sa1"][3][-1] + 3] + s["sa2"][3], norm, ops)
    self.sa3 = _mlp([s["sa2"][3][-1] + 3] + s["glob"], norm)
    self.fp3 = _mlp([s["glob"][-1] + s["sa2"][3][-1]] + s["fp3"], norm)
    self.fp2 = _mlp([s["fp3"][-1] + s["sa1"][3][-1]] + s["fp2"], norm)
    self.fp1 = _mlp([s["fp2"][-1] + in_feats] + s["fp1"], norm)
    self.head = MLP([s["fp1"][-1]] + s["head"] + [out_dim], dropout=0.5, norm=None)

  def forward(self, x, pos, b, graphs=(None, None)):
    x1, p1, g1 = self.sa1(x, pos, b, graphs[0])
    x2, p2, g2 = self.sa2(x1, p1, b, graphs[1])
    s2 = p2.shape[0] // b
    batch2 = torch.arange(b, device=x.device).repeat_interleave(s2)
    g = global_max_pool(self.sa3(torch.cat([x2, p2], dim=1)), batch2)        # (B, C)
    y2 = self.fp3(torch.cat([g.repeat_interleave(s2, dim=0), x2], dim=1))    # FP3: k=1 broadcast
    y1 = self.fp2(torch.cat([self.ops.knn_interpolate(y2, p2, p1, b, 3), x1], dim=1))
    y0 = self.fp1(torch.cat([self.ops.knn_interpolate(y1, p1, pos, b, 3), x], dim=1))
    return self.head(y0), (g1, g2)


# ------------------------------------------------------------------------------------------------
# benchmark
# ------------------------------------------------------------------------------------------------


def _sync(device):
  if device.type == "cuda":
    torch.cuda.synchronize()


def bench(out_dim, args, ops, device):
  torch.manual_seed(0)
  b, n = args.batch, args.num_points
  net = PointNet2Seg(3, out_dim, SIZES["small" if args.small else "default"], args.norm,
                     ops).to(device)
  opt = torch.optim.Adam(net.parameters(), lr=1e-4)
  batches = []
  for _ in range(args.num_batches):
    pos = (torch.rand(b * n, 3, device=device) - 0.5) * 0.5
    x = torch.nn.functional.one_hot(torch.randint(0, 3, (b * n,), device=device), 3).float()
    y = torch.randn(b * n, out_dim, device=device)
    batches.append((x, pos, y))
  graphs = [(None, None)] * len(batches)
  if args.precompute:
    with torch.no_grad():
      graphs = [net(x, pos, b)[1] for x, pos, _ in batches]

  def step(i):
    x, pos, y = batches[i % len(batches)]
    out, _ = net(x, pos, b, graphs[i % len(batches)])
    loss = ((out - y) ** 2).sum(-1).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss

  for i in range(args.warmup):
    step(i)
  _sync(device)
  t0 = time.perf_counter()
  for i in range(args.steps):
    loss = step(i)
  _sync(device)
  dt = time.perf_counter() - t0
  if not torch.isfinite(loss):
    raise RuntimeError(f"non-finite loss {loss}")
  return {"out_dim": out_dim, "updates_per_s": args.steps / dt, "ms_per_update": 1e3 * dt / args.steps}


def check_against_jax(args):
  """Loads the JAX network's parameters into this one and compares outputs (small preset, eval)."""
  import jax
  import numpy as np
  from dense6d_jax.models import pointnet2

  b, n = 2, 128
  cfg = pointnet2.PRESETS["small"]
  rng = np.random.default_rng(0)
  pos = rng.uniform(-0.25, 0.25, size=(b, n, 3)).astype(np.float32)
  x = np.eye(3, dtype=np.float32)[rng.integers(0, 3, size=(b, n))]
  mask = np.ones((b, n), bool)
  jnet = pointnet2.PointNet2Seg(config=cfg, out_dim=6)
  params = jax.jit(jnet.init)({"params": jax.random.key(0)}, pos, x, mask)["params"]
  want = np.asarray(jax.jit(jnet.apply)({"params": params}, pos, x, mask))

  tnet = PointNet2Seg(3, 6, SIZES["small"], "layer", PlainOps()).eval()

  def load(mlp, p, names):
    for i, name in enumerate(names):
      mlp.lins[i].weight.data = torch.tensor(np.asarray(p[name]["kernel"]).T.copy())
      mlp.lins[i].bias.data = torch.tensor(np.asarray(p[name]["bias"]))
      if f"norm_{i}" in p:
        mlp.norms[i].weight.data = torch.tensor(np.asarray(p[f"norm_{i}"]["scale"]))
        mlp.norms[i].bias.data = torch.tensor(np.asarray(p[f"norm_{i}"]["bias"]))

  for sa in ("sa1", "sa2"):
    p = dict(params[sa]["mlp"], dense_0=params[sa]["dense_0"])
    load(getattr(tnet, sa).conv.local_nn, p, [f"dense_{i}" for i in range(3)])
  load(tnet.sa3, params["sa3"], [f"dense_{i}" for i in range(3)])
  load(tnet.fp3, dict(params["fp3"], dense_0=params["fp3_dense_0"]), ["dense_0", "dense_1"])
  load(tnet.fp2, params["fp2"], ["dense_0", "dense_1"])
  load(tnet.fp1, params["fp1"], ["dense_0", "dense_1", "dense_2"])
  load(tnet.head, dict(params["head"], out=params["out"]), ["dense_0", "dense_1", "out"])
  with torch.no_grad():
    got, _ = tnet(torch.tensor(x.reshape(b * n, 3)), torch.tensor(pos.reshape(b * n, 3)), b)
  err = float(np.abs(got.numpy().reshape(b, n, 6) - want).max())
  scale = float(np.abs(want).max())
  print(f"check: max |torch - jax| = {err:.2e} (max |output| {scale:.2e}), B = {b}, N = {n}, "
        f"small preset, plain-torch ops")
  if not err <= 1e-4 * max(scale, 1.0):
    raise SystemExit("check FAILED: the PyTorch network differs from dense6d_jax's")
  print("check passed: same function as dense6d_jax.models.pointnet2")


def define_flags(flag_values=None) -> dict:
  """The script's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "batch": flags.DEFINE_integer("batch", 16, "clouds per update", **fv),
      "num_points": flags.DEFINE_integer("num_points", 2000, "points per cloud", **fv),
      "out_dims": flags.DEFINE_string("out_dims", "3,6", "comma-separated output dims D", **fv),
      "norm": flags.DEFINE_enum("norm", "layer", ["layer", "batch", "none"], "normalisation", **fv),
      "ops": flags.DEFINE_enum("ops", "auto", ["auto", "torch_cluster", "pyg-lib", "plain-torch"], "point ops",
                               **fv),
      "precompute": flags.DEFINE_bool("precompute", False, "reuse FPS/radius graphs across steps", **fv),
      "small": flags.DEFINE_bool("small", False, "the `small` preset's widths", **fv),
      "steps": flags.DEFINE_integer("steps", 30, "timed updates", **fv),
      "warmup": flags.DEFINE_integer("warmup", 5, "untimed updates first", **fv),
      "num_batches": flags.DEFINE_integer("num_batches", 4, "distinct batches cycled through", **fv),
      "device": flags.DEFINE_string("device", "cuda" if torch.cuda.is_available() else "cpu", "torch device",
                                    **fv),
      "tf32": flags.DEFINE_bool("tf32", False, "allow TF32 matmuls (JAX's GPU default)", **fv),
      "out": flags.DEFINE_string("out", None, "optional JSON path", **fv),
      "check": flags.DEFINE_bool("check", False, "only compare against dense6d_jax's network with shared weights "
                                 "(CPU)", **fv),
  }


def main(argv=None):
  fl = parse_flags(define_flags, "benchmarks.torch_pointnet2", sys.argv[1:] if argv is None else argv)
  args = types.SimpleNamespace(**{name: holder.value for name, holder in fl.items()})
  if args.check:
    check_against_jax(args)
    return
  device = torch.device(args.device)
  if args.tf32:
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
  ops = make_ops(args.ops)
  rows = [bench(int(d), args, ops, device) for d in args.out_dims.split(",")]
  dev = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
  print(f"\nPyTorch {torch.__version__} + torch_geometric {torch_geometric.__version__} PointNet++ "
        f"({'small' if args.small else 'default'}, norm={args.norm}) fwd+bwd+Adam, batch "
        f"{args.batch}, N = {args.num_points}; point ops: {ops.name}; graphs "
        f"{'precomputed' if args.precompute else 'recomputed every step'}; device {dev}, "
        f"{torch.get_num_threads()} CPU threads; tf32 {args.tf32}\n")
  print("| D | updates/s | ms/update |")
  print("|---|---|---|")
  for r in rows:
    print(f"| {r['out_dim']} | {r['updates_per_s']:.1f} | {r['ms_per_update']:.2f} |")
  if args.out:
    atomic.write_text(args.out, json.dumps({
        "device": dev, "torch": torch.__version__, "pyg": torch_geometric.__version__, "ops": ops.name,
        "precompute": args.precompute, "norm": args.norm, "batch": args.batch, "num_points": args.num_points,
        "tf32": args.tf32, "rows": rows}, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
  main()
