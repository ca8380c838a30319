r"""How a trained LWP-Dense network spreads its per-point weights over the cloud.

  python -m experiments.lwp_weights --workdirs=runs/quick_lwp_dense_s0[,OTHER...] [--split=train] \
      [--num_samples=256] [--epoch=N] [--out=weights.json]

For each work directory (an `lwp_dense` run), rebuilds the network and head from its stored config
(`load_policy`), runs it in eval mode on `num_samples` observations of the dataset split it trained on (a
fixed random subset) and reports, per observation and then as the mean (and median) over them, on the
head's point set S (`dense_points`):

  w_sum       sum of the weights over S (1 under the softmax weighting; the literal one is free)
  top_share   largest weight / w_sum
  entropy     entropy of the shares w / w_sum (nats); eff_points = exp(entropy)
  n90         fewest points that carry 90 % of w_sum
  w_mean      mean weight per class (tool, target, water)
  argmax      the class of the arg-max point (Eq. 4's point) and how often it is point 0 (the pivot)
  err_argmax  the per-point error e_i (network units) at the arg-max point, beside err_mean (the mean over
              S) and err_min (the smallest): is the largest-weight point an accurate one?
  trans/rot   action error [m] / [rad] of the arg-max point's action against the label

Prints one table and, with --out, writes the figures as JSON. Exit status 1 with the reason on stderr
for a work directory that is not an lwp_dense run or holds no checkpoint.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import geometry
from dense6d_jax.heads import dense as dense_heads
from dense6d_jax.train import load_policy
from experiments.cli import app_main, run_main
from experiments.point_errors import network_outputs, observation_batch, observation_flags, run_measure

_CLASSES = ("tool", "target", "water")


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  return observation_flags(flag_values, "lwp_dense", "train")


def weight_stats(head, outputs, batch) -> dict[str, np.ndarray]:
  """Per-observation weight figures (module docstring) of (B, N, 7) `outputs` on `batch` (points,
  classes, mask, action, pivot), as NumPy arrays of leading dim B."""

  def one(out, points, classes, mask, action, pivot):
    on = dense_heads.point_set(head.dense_points, classes, mask)
    w = head.weights(out[:, 6], classes, mask)
    total = jnp.sum(w)
    share = w / jnp.maximum(total, 1e-30)
    entropy = -jnp.sum(jnp.where(share > 0, share * jnp.log(jnp.where(share > 0, share, 1.0)), 0.0))
    cum = jnp.cumsum(jnp.sort(share)[::-1])
    n90 = jnp.sum(cum < 0.9) + 1
    labels = head.normalizer.encode_dense(geometry.dense_labels(action, points, pivot))
    err = jnp.linalg.norm(out[:, :6] - labels, axis=-1)
    i = head.select_point(out, classes, mask)
    a = geometry.dense_to_action(head.normalizer.decode_dense(out[i, :6]), points[i], pivot)
    rot = geometry.rotation_angle(geometry.axis_angle_to_matrix(a[3:]).T @ geometry.axis_angle_to_matrix(action[3:]))
    cls = jnp.argmax(classes, -1)
    w_mean = jnp.stack([jnp.sum(jnp.where(on & (cls == c), w, 0.0)) / jnp.maximum(jnp.sum(on & (cls == c)), 1)
                        for c in range(3)])
    return dict(w_sum=total, top_share=jnp.max(share), entropy=entropy, eff_points=jnp.exp(entropy), n90=n90,
                set_size=jnp.sum(on), w_mean=w_mean, argmax_class=cls[i], argmax_is_pivot=i == 0,
                err_argmax=err[i], err_mean=jnp.sum(jnp.where(on, err, 0.0)) / jnp.maximum(jnp.sum(on), 1),
                err_min=jnp.min(jnp.where(on, err, jnp.inf)), trans_err=jnp.linalg.norm(a[:3] - action[:3]),
                rot_err=rot)

  stats = jax.jit(jax.vmap(one))(outputs, batch["points"], batch["classes"], batch["mask"], batch["action"],
                                 batch["pivot"])
  return {k: np.asarray(v) for k, v in stats.items()}


def summarize(stats: dict[str, np.ndarray]) -> dict:
  """Means (and medians of the weight figures) over the observations."""
  out = {}
  for k in ("w_sum", "top_share", "entropy", "eff_points", "n90", "set_size", "err_argmax", "err_mean", "err_min",
            "trans_err", "rot_err"):
    out[k] = float(np.mean(stats[k]))
    if k in ("w_sum", "top_share", "entropy", "n90"):
      out[k + "_median"] = float(np.median(stats[k]))
  out["w_mean"] = dict(zip(_CLASSES, map(float, np.mean(stats["w_mean"], 0))))
  out["argmax_class"] = {c: float(np.mean(stats["argmax_class"] == i)) for i, c in enumerate(_CLASSES)}
  out["argmax_is_pivot"] = float(np.mean(stats["argmax_is_pivot"]))
  return out


def measure(workdir: str, split: str, num_samples: int, epoch: int | None) -> dict:
  """The summary figures of one lwp_dense work directory (module docstring)."""
  policy = load_policy(workdir, epoch=epoch)
  head = policy.model.head
  if head.name != "lwp_dense":
    raise ValueError(f"{workdir}: head {head.name!r} is not lwp_dense")
  batch = observation_batch(policy, split, num_samples)
  summary = summarize(weight_stats(head, network_outputs(policy, batch), batch))
  return {"workdir": workdir, "epoch": policy.epoch, "seed": policy.seed, "split": split,
          "num_samples": int(batch["points"].shape[0]),
          "head": {"mode": head.mode, "weighting": head.weighting, "dense_points": head.dense_points}, **summary}


def render(rows: list[dict]) -> str:
  """A Markdown table of the summaries, one column per work directory."""
  cols = [f"{r['head']['weighting']}/{r['head']['mode']}/{r['head']['dense_points']} (epoch {r['epoch']})"
          for r in rows]
  lines = ["| figure | " + " | ".join(cols) + " |", "|---|" + "---|" * len(rows)]
  fmt = lambda v: f"{v:.4g}"
  keys = [("w_sum", "sum of weights (mean / median)"), ("top_share", "top point's share (mean / median)"),
          ("entropy", "entropy of shares, nats (mean / median)"), ("eff_points", "effective points exp(H)"),
          ("n90", "points carrying 90 % (mean / median)"), ("set_size", "points in the set")]
  for k, label in keys:
    cells = [fmt(r[k]) + (f" / {fmt(r[k + '_median'])}" if k + "_median" in r else "") for r in rows]
    lines.append(f"| {label} | " + " | ".join(cells) + " |")
  for c in _CLASSES:
    lines.append(f"| mean weight, {c} points | " + " | ".join(fmt(r["w_mean"][c]) for r in rows) + " |")
  for c in _CLASSES:
    lines.append(f"| arg-max point is {c} | " + " | ".join(fmt(r["argmax_class"][c]) for r in rows) + " |")
  lines.append("| arg-max point is point 0 | " + " | ".join(fmt(r["argmax_is_pivot"]) for r in rows) + " |")
  for k, label in (("err_argmax", "e_i at the arg-max (units)"), ("err_mean", "mean e_i over the set"),
                   ("err_min", "smallest e_i"), ("trans_err", "arg-max action: translation error [m]"),
                   ("rot_err", "arg-max action: rotation error [rad]")):
    lines.append(f"| {label} | " + " | ".join(fmt(r[k]) for r in rows) + " |")
  return "\n".join(lines)


def run(fl: dict) -> int:
  """The measurement the parsed flags ask for; exit status 1 with the reason on stderr."""
  return run_measure(fl, measure, render)


def main(argv: list[str] | None = None) -> int:
  """``python -m experiments.lwp_weights`` with the flags in ``argv`` (without the program name)."""
  return run_main(define_flags, "experiments.lwp_weights", run, argv)


if __name__ == "__main__":
  app_main(define_flags, run)
