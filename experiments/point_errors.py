r"""Where a trained dense head is accurate: its per-point errors at the pivot (point 0) against the rest of the cloud.

  python -m experiments.point_errors --workdirs=runs/table1_quick/rp_dense,runs/table1_quick_fps_fixed/rp_dense \
      [--split=test] [--num_samples=256] [--epoch=N] [--out=errors.json]

For each work directory (an RP-Dense, SFP-Dense or SFP-Single run: heads with one 6D transform per point),
rebuilds the network from its stored config (`load_policy`), runs it in eval mode on `num_samples`
observations of a dataset split (a fixed random subset; the PointNet++ indices precomputed as for the split
losses: with the backbone's random FPS start, drawn from a fixed key) and reports, as means over the observations and over the seeds of a vmapped run:

  e_pivot     the per-point error e_i (network units, the loss's) at point 0, the pivot
  e_mean      the mean e_i over the head's point set (`dense_points`)
  percentile  the share of the set's points whose e_i is below the pivot's (0: the pivot is the most accurate)
  sfp action  translation [m] / rotation [rad] error of the action read out at point 0 (SFP-Dense's rule)
  rp action   the same, averaged over the set's points (RP-Dense's rule: the expectation over its random point)
  mean action the error of the mean of the set's implied actions (`select="mean"`), and of the tool points'
              (`"tool_mean"`): averaging readouts of ours; below the rp figure where the points' errors
              scatter around the label, equal to it where they share one bias

So two runs that differ in one setting (e.g. `backbone_overrides.fps_start`) say whether it makes the pivot a
better or worse point to read the action at, which is what separates SFP-Dense from RP-Dense. Exit status 1
with the reason on stderr for a run of another head or without a checkpoint.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from dense6d_jax.data import dataset as dataset_lib
from dense6d_jax.heads import _common
from dense6d_jax.heads import dense as dense_heads
from dense6d_jax.train import _inputs, load_policy
from experiments.cli import app_main, run_main

HEADS = ("rp_dense", "sfp_dense", "sfp_single")


def observation_flags(flag_values, runs: str, split: str) -> dict:
  """The flags of a measurement over trained runs' network outputs (this one's and `lwp_weights`'): --workdirs
  (of ``runs``), --split (default ``split``), --num_samples, --epoch, --out; defined on ``flag_values`` (None:
  absl's global FLAGS)."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  out = {
      "workdirs": flags.DEFINE_list("workdirs", None, f"Comma-separated work directories of {runs} runs.", **fv),
      "split": flags.DEFINE_enum("split", split, ["train", "test"], "Dataset split of the observations.", **fv),
      "num_samples": flags.DEFINE_integer("num_samples", 256, "Observations measured (a fixed random subset).",
                                          lower_bound=1, **fv),
      "epoch": flags.DEFINE_integer("epoch", None, "Checkpoint epoch (default: the latest).", **fv),
      "out": flags.DEFINE_string("out", None, "Write the figures to this JSON file.", **fv),
  }
  flags.mark_flag_as_required("workdirs", **fv)
  return out


def run_measure(fl: dict, measure, render, header: str = "") -> int:
  """`measure(workdir, split, num_samples, epoch)` for every --workdirs entry, `render(rows)` printed (after
  ``header``), the rows to --out as JSON; exit status 1 with the reason on stderr for a run it cannot read."""
  from dense6d_jax.train.checkpoint import WorkdirError  # pylint: disable=g-import-not-at-top
  try:
    rows = [measure(w, fl["split"].value, fl["num_samples"].value, fl["epoch"].value) for w in fl["workdirs"].value]
  except (ValueError, dataset_lib.DatasetError, WorkdirError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if header:
    print(header)
  print(render(rows))
  if fl["out"].value:
    with open(fl["out"].value, "w") as f:
      json.dump(rows, f, indent=1)
  return 0


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  return observation_flags(flag_values, "dense-head", "test")


def observation_batch(policy, split: str, num_samples: int) -> dict:
  """A fixed random subset of ``num_samples`` observations of ``policy``'s dataset split, as the network's batch,
  with the PointNet++ indices from `_inputs.precompute_indices` (the same for every seed of a run)."""
  ds = dataset_lib.load(policy.config.dataset_path())
  data = ds.train if split == "train" else ds.test
  m = len(data["points"])
  idx = np.sort(np.random.default_rng(0).choice(m, size=min(num_samples, m), replace=False))
  batch = {k: jnp.asarray(np.asarray(data[k])[idx], jnp.float32 if k != "mask" else bool)
           for k in ("points", "classes", "mask", "action", "pivot")}
  batch["indices"] = jax.tree.map(jnp.asarray, _inputs.precompute_indices(
      policy.model, np.asarray(batch["points"]), np.asarray(batch["mask"])))
  return batch


def network_outputs(policy, batch: dict) -> jax.Array:
  """(B, N, C) outputs of ``policy``'s network in eval mode on ``batch`` (`observation_batch`)."""
  return policy.model.apply(policy.variables, batch, train=False)[0]


def point_stats(head, outputs, batch) -> dict[str, np.ndarray]:
  """Per-observation figures (module docstring) of (B, N, 6) ``outputs`` on ``batch``, NumPy, leading dim B."""

  def one(out, points, classes, mask, action, pivot):
    on = dense_heads.point_set(head.dense_points, classes, mask)
    err = dense_heads._errors(head, out, points, action, pivot)  # pylint: disable=protected-access
    mean = _common.masked_mean(err, on)
    below = _common.masked_mean((err < err[0]).astype(jnp.float32), on)
    t0, r0 = _common.action_errors(dense_heads._actions_at(head, out[0], points[0], pivot), action)  # pylint: disable=protected-access
    acts = dense_heads._actions_at(head, out, points, pivot)  # pylint: disable=protected-access
    t, r = _common.action_errors(acts, action[None])
    means = {s: _common.action_errors(dense_heads.mean_action(acts, pts), action)
             for s, pts in (("mean", on), ("tool_mean", _common.tool_mask(classes, mask)))}
    return dict(e_pivot=err[0], e_mean=mean, percentile=below, sfp_trans=t0, sfp_rot=r0,
                rp_trans=_common.masked_mean(t, on), rp_rot=_common.masked_mean(r, on),
                mean_trans=means["mean"][0], mean_rot=means["mean"][1],
                tool_mean_trans=means["tool_mean"][0], tool_mean_rot=means["tool_mean"][1])

  stats = jax.jit(jax.vmap(one))(outputs, batch["points"], batch["classes"], batch["mask"], batch["action"],
                                 batch["pivot"])
  return {k: np.asarray(v) for k, v in stats.items()}


def measure(workdir: str, split: str, num_samples: int, epoch: int | None) -> dict:
  """The figures of one work directory, per seed and as the mean over its seeds."""
  policy = load_policy(workdir, epoch=epoch)
  if policy.config.head not in HEADS:
    raise ValueError(f"{workdir}: head {policy.config.head!r} is not one of {HEADS}")
  batch = observation_batch(policy, split, num_samples)  # the seeds share the data and the indices
  seeds = []
  for i, seed in enumerate(policy.config.seeds):
    p = load_policy(workdir, seed_index=i, epoch=policy.epoch) if i else policy
    stats = point_stats(p.model.head, network_outputs(p, batch), batch)
    seeds.append({"seed": seed, **{k: float(np.mean(v)) for k, v in stats.items()}})
  mean = {k: float(np.mean([s[k] for s in seeds])) for k in seeds[0] if k != "seed"}
  return {"workdir": workdir, "epoch": policy.epoch, "split": split, "num_samples": num_samples,
          "config": {"head": policy.config.head, "dense_points": policy.model.head.dense_points,
                     "fps_start": dict(policy.config.backbone_overrides).get("fps_start", "fixed")},
          "seeds": seeds, **mean}


def render(rows: list[dict]) -> str:
  """A Markdown table, one column per work directory (means over its seeds)."""
  cols = [f"{r['workdir']} ({r['config']['head']}, fps_start={r['config']['fps_start']}, epoch {r['epoch']})"
          for r in rows]
  lines = ["| figure | " + " | ".join(cols) + " |", "|---|" + "---|" * len(rows)]
  for k, label in (("e_pivot", "e_i at point 0 (units)"), ("e_mean", "mean e_i over the set"),
                   ("percentile", "share of the set more accurate than point 0"),
                   ("sfp_trans", "point-0 action: translation error [m]"), ("sfp_rot", "point-0 action: rotation error [rad]"),
                   ("rp_trans", "random-point action: translation error [m]"),
                   ("rp_rot", "random-point action: rotation error [rad]"),
                   ("mean_trans", "mean action over the set: translation error [m]"),
                   ("mean_rot", "mean action over the set: rotation error [rad]"),
                   ("tool_mean_trans", "mean action over the tool points: translation error [m]"),
                   ("tool_mean_rot", "mean action over the tool points: rotation error [rad]")):
    lines.append(f"| {label} | " + " | ".join(f"{r[k]:.4g}" for r in rows) + " |")
  return "\n".join(lines)


def run(fl: dict) -> int:
  """The measurement the parsed flags ask for; exit status 1 with the reason on stderr."""
  return run_measure(fl, measure, render, f"# per-point errors on {fl['num_samples'].value} {fl['split'].value} "
                     "observations, eval mode")


def main(argv: list[str] | None = None) -> int:
  """``python -m experiments.point_errors`` with the flags in ``argv`` (without the program name)."""
  return run_main(define_flags, "experiments.point_errors", run, argv)


if __name__ == "__main__":
  app_main(define_flags, run)
