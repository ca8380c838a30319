r"""Fine-tune a behaviour-cloned policy through the rollout (`diff.finetune`) and measure its validation success
before and after, paired, per seed.

  python -m experiments.finetune_pour --workdir=runs/table1_quick/rp_dense          # every seed of that run
  python -m experiments.finetune_pour --workdir=W --seeds=0 --iterations=2 --batch=2 --num_val=4 --out=/tmp/ft

For each seed of the run in ``--workdir`` (its checkpoint's evaluated parameters, `train.load_policy`): Adam on
the network's parameters ascending the surrogate of the pour, backpropagated through ``--batch`` closed-loop
rollouts per iteration on the run's TRAINING configurations (the seeds of its demos, taken in turn), the
observation held fixed (`diff.finetune`'s docstring); the simulator differentiates in ``--gradient`` mode. Then
the validation configurations of the run's dataset (never the held-out ones) are rolled out with the parameters
before and after, in one compiled program and with the same episode keys, so that the two differ only in the
parameters: success and performance per configuration, the paired counts (only before / only after) and the
mean difference. Writes `record.json` and `record.md` (command, commit, hardware, date) into ``--out``.
"""

from __future__ import annotations

import datetime
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from absl import flags

from dense6d_jax import diff, envs, hardware, train
from dense6d_jax.data import collect, dataset, observation
from dense6d_jax.train import evaluate
from experiments import cli


def define_flags(fv: flags.FlagValues) -> dict:
  d = diff.FinetuneConfig()
  return {
      "workdir": flags.DEFINE_string("workdir", None, "a finished training run's work directory", flag_values=fv),
      "seeds": flags.DEFINE_list("seeds", None, "seed indices of the run (default: all)", flag_values=fv),
      "iterations": flags.DEFINE_integer("iterations", d.iterations, "Adam steps", flag_values=fv),
      "batch": flags.DEFINE_integer("batch", d.batch, "training configurations per step", flag_values=fv),
      "learning_rate": flags.DEFINE_float("learning_rate", d.learning_rate, "Adam step", flag_values=fv),
      "max_cotangent": flags.DEFINE_float("max_cotangent", d.max_cotangent, "state cotangent clip per policy step "
                                          "(0: none)", flag_values=fv),
      "max_grad_norm": flags.DEFINE_float("max_grad_norm", d.max_grad_norm, "parameter gradient clip (0: none)",
                                          flag_values=fv),
      "temperature": flags.DEFINE_float("temperature", d.temperature, "surrogate temperature (m)", flag_values=fv),
      "gradient": flags.DEFINE_enum("gradient", "walls", ["all", "walls"], "PBFParams.gradient", flag_values=fv),
      "num_val": flags.DEFINE_integer("num_val", 0, "validation configurations (0: all of the dataset's)",
                                      flag_values=fv),
      "eval_seed": flags.DEFINE_integer("eval_seed", 0, "key of the validation episodes (before and after alike)",
                                        flag_values=fv),
      "out": flags.DEFINE_string("out", None, "output directory (default: <workdir>/finetune)", flag_values=fv),
  }


def _take(tree, n):
  return jax.tree.map(lambda x: x[:n], tree)


def run(fl) -> int:
  commit = cli.git_commit()  # the code that runs
  wd = fl["workdir"].value
  if not wd or not (Path(wd) / "config.json").is_file():
    print(f"error: --workdir: {wd!r} is no training run's work directory (no config.json)", file=sys.stderr)
    return 1
  ft = diff.FinetuneConfig(iterations=fl["iterations"].value, batch=fl["batch"].value,
                           learning_rate=fl["learning_rate"].value, temperature=fl["temperature"].value,
                           max_cotangent=fl["max_cotangent"].value, max_grad_norm=fl["max_grad_norm"].value)
  try:
    ft.validate()
    first = train.load_policy(wd, 0)
  except (ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  cfg = first.config
  seeds = list(range(cfg.num_seeds)) if fl["seeds"].value is None else [int(s) for s in fl["seeds"].value]
  bad = [s for s in seeds if not 0 <= s < cfg.num_seeds]
  if bad:
    print(f"error: --seeds: {bad} out of range: the run trained {cfg.num_seeds} seed(s)", file=sys.stderr)
    return 1
  record_ds = json.loads((Path(wd) / "dataset.json").read_text())
  ds = dataset.load(record_ds["path"])
  env = diff.with_gradient(envs.make(cfg.data.env_name, cfg.data.env), fl["gradient"].value)
  meta = ds.meta
  policy_fn = evaluate.make_policy_fn(env, first.model, meta["num_points"], meta.get("points_per_wall"),
                                      observation.observe_kwargs_from_meta(meta))
  steps = int(meta["num_steps"])
  val = ds.val_params
  num_val = fl["num_val"].value or jax.tree.leaves(val)[0].shape[0]
  val = _take(val, num_val)
  train_seeds = np.asarray(meta["seeds"]["train"], np.int32)
  train_params = dataset.unflatten_params(env, collect.sample_configurations(env, train_seeds), "training configs")
  reset = jax.jit(jax.vmap(env.reset_from_params))
  train_states = reset(train_params)
  eval_fn = jax.jit(lambda v, k: evaluate.evaluate_rollouts(env, policy_fn, v, val, k, steps)[0])
  key = jax.random.key(fl["eval_seed"].value)
  out = Path(fl["out"].value or Path(wd) / "finetune")
  out.mkdir(parents=True, exist_ok=True)
  per_seed = []
  compiled = None  # one compile for every seed: the same program, other parameters
  t_all = time.perf_counter()
  for s in seeds:
    pol = first if s == 0 else train.load_policy(wd, s)
    t0 = time.perf_counter()
    before = jax.device_get(eval_fn(pol.variables, key))
    t_eval = time.perf_counter() - t0
    print(f"[seed {pol.seed}] validation before: success {np.mean(before['success']):.2f}, performance "
          f"{np.mean(before['performance']):.3f} ({num_val} configurations, {t_eval:.0f} s incl. compile)", flush=True)
    res = diff.finetune(env, policy_fn, pol.variables, train_states, steps, ft, jax.random.fold_in(key, 1 + s),
                        log=lambda m: print(m, flush=True), compiled=compiled)
    compiled = res["compiled"]
    after = jax.device_get(eval_fn(res["variables"], key))
    b, a = np.asarray(before["success"], bool), np.asarray(after["success"], bool)
    row = {"seed_index": s, "seed": pol.seed, "epoch": pol.epoch,
           "success_before": b.astype(int).tolist(), "success_after": a.astype(int).tolist(),
           "performance_before": np.round(np.asarray(before["performance"], np.float64), 6).tolist(),
           "performance_after": np.round(np.asarray(after["performance"], np.float64), 6).tolist(),
           "only_before": int((b & ~a).sum()), "only_after": int((a & ~b).sum()),
           "history": {k: np.asarray(v).tolist() for k, v in res["history"].items()},
           "compile_s": round(res["compile_s"], 1), "finetune_s": round(res["run_s"], 1)}
    d = np.asarray(row["performance_after"]) - np.asarray(row["performance_before"])
    row["performance_difference"] = float(d.mean())
    per_seed.append(row)
    print(f"[seed {pol.seed}] validation after: success {a.mean():.2f} (before {b.mean():.2f}; only before "
          f"{row['only_before']}, only after {row['only_after']}), performance {np.mean(row['performance_after']):.3f} "
          f"(paired difference {d.mean():+.4f} +- {d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0:.4f})",
          flush=True)
  sb = np.array([np.mean(r["success_before"]) for r in per_seed])
  sa = np.array([np.mean(r["success_after"]) for r in per_seed])
  record = {
      "command": cli.command_line("experiments.finetune_pour", fl), "date": datetime.date.today().isoformat(),
      "commit": commit, "hardware": hardware.describe(), "workdir": str(wd), "head": cfg.head,
      "preset": cfg.preset, "dataset": record_ds["path"], "finetune_config": dict(ft.__dict__),
      "gradient": fl["gradient"].value, "num_val": num_val, "training_configurations": train_seeds.tolist(),
      "success_before_mean": float(sb.mean()), "success_after_mean": float(sa.mean()),
      "seconds": round(time.perf_counter() - t_all, 1), "seeds": per_seed,
  }
  (out / "record.json").write_text(json.dumps(record, indent=1, default=str) + "\n")
  (out / "record.md").write_text(_markdown(record))
  print(f"validation success over {len(seeds)} seed(s): before {sb.mean():.3f}, after {sa.mean():.3f}; wrote "
        f"{out}/record.json, record.md")
  return 0


def _markdown(rec: dict) -> str:
  lines = [f"# Policy fine-tuning through the rollout: {rec['head']} ({rec['workdir']})", "",
           f"`{rec['command']}`", "", f"{rec['hardware']}; commit {rec['commit']}; {rec['date']}; "
           f"{rec['seconds']} s", "", f"Fine-tuning: {rec['finetune_config']}, gradient `{rec['gradient']}`, "
           f"on the training configurations (seeds {rec['training_configurations']}); validation: "
           f"{rec['num_val']} configurations, the same episode keys before and after.", "",
           "| seed | success before | success after | only before | only after | performance before | "
           "performance after | paired difference |", "|---|---|---|---|---|---|---|---|"]
  for r in rec["seeds"]:
    lines.append(f"| {r['seed']} | {np.mean(r['success_before']):.2f} | {np.mean(r['success_after']):.2f} | "
                 f"{r['only_before']} | {r['only_after']} | {np.mean(r['performance_before']):.3f} | "
                 f"{np.mean(r['performance_after']):.3f} | {r['performance_difference']:+.4f} |")
  return "\n".join(lines) + "\n"


def main(argv=None) -> int:
  return cli.run_main(define_flags, "finetune_pour", run, argv)


if __name__ == "__main__":
  sys.exit(main())
