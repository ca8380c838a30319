r"""One evaluation episode of a saved policy, step by step: where the box went and what refused it.

  python -m experiments.trace_episode --workdir=runs/quick_rp_dense_s0 --configs=11,18 [--seed_index=0]
  python -m experiments.trace_episode --workdir=runs/quick_rp_dense_s0 --configs=3 --split=heldout

For each configuration index (into the dataset's validation configurations, or with `--split=heldout` its
held-out ones, which are for reports only: nothing is chosen on them) this replays the episode the
Evaluator runs (same TaskParams, same per-episode key: `evaluator.evaluation_key` split by `evaluate.episode_keys`),
single, not vmapped, in an env with `rejection_rules=True` (the same simulation), and prints per policy step
the pivot (the pouring box's floor centre) x and z, the box's tilt about y, the water fractions in the box
and the target, and which rule refused the step's move, then a summary: the first refused step, its rule,
the box's top and the target's rim heights there. Heights are metres above the ground. A single rollout
equals the vmapped one to float32 round-off (tests/test_evaluate.py), which a long episode can amplify: the
summary prints the recorded final success beside the replay's when the work directory has one.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from absl import flags

from experiments.cli import app_main, run_main

SPLITS = ("validation", "heldout")
_LABEL = {"validation": "validation", "heldout": "held-out"}


def configurations(ds, config, split: str):
  """The batched TaskParams of `split`: the dataset's validation configurations, or the first
  `config.data.num_eval` held-out ones (those the trainer rolls out)."""
  from dense6d_jax.train import _inputs
  if split not in SPLITS:
    raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
  if split == "validation":
    return ds.val_params
  return _inputs.check_eval_params(ds.eval_params, config.data.num_eval)


def recorded_outcome(summary: dict, split: str) -> dict:
  """The `per_config` outcomes of `split` in a summary.json (its top-level ones are the held-out ones), or {}."""
  block = summary.get(split)
  if isinstance(block, dict) and "per_config" in block:
    return block["per_config"] or {}
  return (summary.get("per_config") or {}) if split == "heldout" else {}


def evaluated_episode(workdir: str, config_index: int, seed_index: int = 0, split: str = "validation",
                      **env_kwargs):
  """What the run's Evaluator rolls out as episode (`seed_index`, `config_index`) of `split`: a dict of the run's
  `config`, its checkpoint's `epoch`, `env` (the run's, with `env_kwargs` such as `rejection_rules=True`, which
  change no simulation), `policy_fn(variables, state, key)`, the seed's `variables` (what the run evaluates, its
  EMA if kept), the configuration's TaskParams `params` and the episode's `key` (split per step as
  `evaluate.rollout` splits it)."""
  import jax
  import jax.numpy as jnp
  from dense6d_jax import envs
  from dense6d_jax.data import observation
  from dense6d_jax.train import checkpoint as ckpt_lib, demos, evaluate as eval_lib, evaluator

  if split not in SPLITS:
    raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
  config, model, state, epoch = ckpt_lib.load_state(workdir, None)
  ds = demos.get_dataset(config, lambda _: None)
  eval_params = configurations(ds, config, split)
  num_configs = jax.tree.leaves(eval_params)[0].shape[0]
  if not 0 <= config_index < num_configs:
    raise ValueError(f"--configs: {config_index} is not a {_LABEL[split]} configuration index "
                     f"(0..{num_configs - 1})")
  if not 0 <= seed_index < config.num_seeds:
    raise ValueError(f"--seed_index: {seed_index} out of range: the run trained {config.num_seeds} seed(s)")
  env = envs.make(config.data.env_name, config.data.env, **env_kwargs)
  policy_fn = eval_lib.make_policy_fn(env, model, config.data.num_points, ds.meta.get("points_per_wall"),
                                      observation.observe_kwargs_from_meta(ds.meta))
  one = jax.tree.map(lambda x: jnp.asarray(x[seed_index]), state)
  keys = eval_lib.episode_keys(evaluator.evaluation_key(config, split), config.num_seeds, num_configs)
  return {"config": config, "epoch": epoch, "env": env, "policy_fn": policy_fn,
          "variables": {"params": one.eval_params(), **one.model_state},
          "params": jax.tree.map(lambda x: x[config_index], eval_params), "key": keys[seed_index, config_index]}


def recorded_success(workdir: str, split: str, num_seeds: int, seed_index: int, config_index: int):
  """The run's recorded final success of that episode (its summary.json), or None."""
  import numpy as np
  summary = Path(workdir) / "summary.json"
  if not summary.exists():
    return None
  pc = recorded_outcome(json.loads(summary.read_text()), split)
  if "success" not in pc:
    return None
  return float(np.asarray(pc["success"], np.float64).reshape(num_seeds, -1)[seed_index, config_index])


def trace(workdir: str, config_index: int, seed_index: int = 0, split: str = "validation") -> dict:
  """{"steps": [per-step dict], "target_rim": m, "recorded_success": float | None, ...} for one episode of
  the `split` configurations ("validation" or "heldout")."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from dense6d_jax.envs.pour_water import REJECTION_RULES

  ep = evaluated_episode(workdir, config_index, seed_index, split, rejection_rules=True)
  config, epoch, env, policy_fn = ep["config"], ep["epoch"], ep["env"], ep["policy_fn"]
  variables, params, ep_key = ep["variables"], ep["params"], ep["key"]

  @jax.jit
  def run(variables, params, k):
    st = env.reset_from_params(params)

    def body(st, k):
      st = env.step(st, policy_fn(variables, st, k))
      pivot, rot = env.tool_pose(st)
      tilt = jnp.arctan2(rot[0, 2], rot[2, 2])  # rotation about y (the pouring axis), rad
      return st, dict(st.metrics, pivot=pivot, tilt=tilt)

    return jax.lax.scan(body, st, jax.random.split(k, config.data.num_steps))[1]

  per = jax.device_get(run(variables, params, ep_key))
  p = jax.device_get(params)
  steps = []
  for t in range(config.data.num_steps):
    rules = [r for r in REJECTION_RULES if per[f"rejected_{r}"][t] > 0.5]
    steps.append({"step": t + 1, "x": float(per["pivot"][t, 0]), "z": float(per["pivot"][t, 2]),
                  "tilt_deg": float(np.degrees(per["tilt"][t])), "in_tool": float(per["in_tool"][t]),
                  "performance": float(per["performance"][t]), "refused_by": rules})
  recorded = recorded_success(workdir, split, config.num_seeds, seed_index, config_index)
  return {"config": config_index, "split": split, "seed_index": seed_index, "epoch": epoch, "steps": steps,
          "box_height": float(p.box_size[2] + p.box_wall),
          "target_rim": float(p.target_size[2] + p.target_wall),
          "target_near_wall_x": float(p.target_x - p.target_size[0] / 2 - p.target_wall),
          "success": float(per["success"][-1]), "recorded_success": recorded}


def format_trace(tr: dict) -> list[str]:
  which = f"{_LABEL[tr['split']]} configuration" if "split" in tr else "configuration"
  lines = [f"{which} {tr['config']} (seed index {tr['seed_index']}, epoch {tr['epoch']}): box "
           f"{tr['box_height']:.3f} m tall, target rim {tr['target_rim']:.3f} m, target's near wall at x = "
           f"{tr['target_near_wall_x']:.3f} m",
           "| step | pivot x | pivot z | tilt (deg) | in box | in target | refused by |", "|---|---|---|---|---|---|---|"]
  for s in tr["steps"]:
    lines.append(f"| {s['step']} | {s['x']:.3f} | {s['z']:.3f} | {s['tilt_deg']:.1f} | {s['in_tool']:.2f} | "
                 f"{s['performance']:.2f} | {', '.join(s['refused_by']) or '-'} |")
  refused = [s for s in tr["steps"] if s["refused_by"]]
  if refused:
    f = refused[0]
    lines.append(f"first refused: step {f['step']} by {', '.join(f['refused_by'])}, pivot z {f['z']:.3f} m "
                 f"(box top ~{f['z'] + tr['box_height']:.3f} m untilted) against the target rim "
                 f"{tr['target_rim']:.3f} m; {len(refused)} of {len(tr['steps'])} steps refused")
  else:
    lines.append("no step refused")
  rec = "" if tr["recorded_success"] is None else f" (recorded in the run's summary: {tr['recorded_success']:.0f})"
  lines.append(f"success {tr['success']:.0f}{rec}")
  return lines


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  out = {
      "workdir": flags.DEFINE_string("workdir", None, "Work directory of a training run.", **fv),
      "configs": flags.DEFINE_string("configs", None, "Comma-separated configuration indices (into --split's "
                                     "configurations).", **fv),
      "seed_index": flags.DEFINE_integer("seed_index", 0, "Which trained seed of the run.", **fv),
      "split": flags.DEFINE_enum("split", "validation", list(SPLITS),
                                 "Configurations the indices refer to: validation (for choosing anything) or "
                                 "heldout (for reports only; never choose on it).", **fv),
  }
  for name in ("workdir", "configs"):
    flags.mark_flag_as_required(name, **fv)
  return out


def run(fl: dict) -> int:
  """The traces the parsed flags ask for; exit status 1 with the reason on stderr."""
  from dense6d_jax.data.dataset import DatasetError
  from dense6d_jax.train.checkpoint import WorkdirError
  text = fl["configs"].value
  try:
    configs = [int(c) for c in text.split(",") if c.strip()]
  except ValueError:
    print(f"error: --configs must be comma-separated integers, got {text!r}", file=sys.stderr)
    return 1
  try:
    for c in configs:
      print("\n".join(format_trace(trace(fl["workdir"].value, c, fl["seed_index"].value, fl["split"].value)))
            + "\n")
  except (ValueError, DatasetError, WorkdirError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return 0


def main(argv: list[str] | None = None) -> int:
  """``python -m experiments.trace_episode`` with the flags in ``argv`` (without the program name; default
  ``sys.argv[1:]``), parsed into fresh absl FlagValues; exit status 1 with the reason on stderr."""
  return run_main(define_flags, "experiments.trace_episode", run, argv)


if __name__ == "__main__":
  app_main(define_flags, run)
