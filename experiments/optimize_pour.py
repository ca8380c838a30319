r"""Trajectory optimisation of the pour on validation configurations: Adam on the action sequence from two
starts per configuration, by default along randomised smoothing of the real performance (forward rollouts
only), the direction that measured best; ``--direction=gradient`` takes the gradient of the smooth surrogate
through the simulator (`dense6d_jax.diff`) instead.

  python -m experiments.optimize_pour --num_configs=8                       # the quick preset's env (6-DoF)
  python -m experiments.optimize_pour --num_configs=2 --iterations=2 --preset=test --out=/tmp/op   # seconds

Directions (`DEFAULTS` holds the default settings; the run prints which direction runs and what it is good for):
"smoothed" with J = the real performance, 8 antithetic pairs, sigma 0.05 of the bound, 10 knots, lr 0.001 (the
settings of results/optimize_pour/gpu_demonstrator_smoothed: 0.880 -> 0.949 from the demonstrator's pours);
"gradient" (``--gradient=walls``: bounded but biased, it lowered the same pours; ``all``: exact over a few policy
steps, it overflows over 100); "random" (the same steps in random directions: the baseline).

Starts: "demonstrator" (the scripted demonstrator's actions on that configuration, replayed open loop: the same
pour, bit for bit) and "tilt" (a naive "tilt in place": rotate about +y at the demonstrator's tilt rate to its
final angle where the box starts, then hold; no translation). The configurations are the VALIDATION ones of the
preset's data (seeds `val_seed_start`, ...; never the held-out evaluation configurations). Prints per
configuration and start the real performance before and after (the last iterate, and the best iterate by real
performance) beside the demonstrator's two references (its closed-loop pour, and its actions replayed open loop in
this program: the pour amplifies round-off, so the two differ), iterations and time; writes `record.json` and
`record.md` (command, hardware, date, commit) and the actions of every iterate (`actions.npz`) into ``--out``.
"""

from __future__ import annotations

import datetime
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from dense6d_jax import diff, envs, hardware, overrides, train
from dense6d_jax.data import collect, dataset
from experiments import cli

STARTS = ("demonstrator", "tilt")
# The defaults: randomised smoothing of the real performance with the settings that measured best
# (results/optimize_pour/gpu_demonstrator_smoothed; BUILD_NOTES "Differentiable pouring").
DEFAULTS = diff.TrajectoryConfig(direction="smoothed", num_samples=8, sigma=0.05, knots=10,
                                 smoothed_objective="performance")


def define_flags(fv: flags.FlagValues) -> dict:
  d = DEFAULTS
  return {
      "preset": flags.DEFINE_string("preset", "quick", "training preset whose data.env and validation seeds to use",
                                    flag_values=fv),
      "num_configs": flags.DEFINE_integer("num_configs", 8, "validation configurations", flag_values=fv),
      "starts": flags.DEFINE_list("starts", list(STARTS), f"starts, any of {STARTS}", flag_values=fv),
      "iterations": flags.DEFINE_integer("iterations", d.iterations, "Adam steps", flag_values=fv),
      "learning_rate": flags.DEFINE_list("learning_rate", [str(d.learning_rate)],
                                         "Adam step(s) (units of the action bound): every start runs with every "
                                         "value (a grid, in one batch)", flag_values=fv),
      "temperature": flags.DEFINE_float("temperature", d.temperature, "surrogate temperature (m)", flag_values=fv),
      "spill_weight": flags.DEFINE_float("spill_weight", d.spill_weight, "surrogate spill weight", flag_values=fv),
      "max_cotangent": flags.DEFINE_float("max_cotangent", d.max_cotangent, "cotangent clip per policy step (0: none)",
                                          flag_values=fv),
      "gradient": flags.DEFINE_enum("gradient", "walls", ["all", "walls"], "PBFParams.gradient of the optimised env "
                                    "(what --direction=gradient differentiates)", flag_values=fv),
      "direction": flags.DEFINE_enum("direction", d.direction, list(diff.DIRECTIONS),
                                     "smoothed: randomised smoothing (antithetic zeroth-order estimate from forward "
                                     "rollouts; the best measured); gradient: Adam on the surrogate's gradient "
                                     "through the simulator (--gradient); random: the same steps in random "
                                     "directions (the baseline)", flag_values=fv),
      "num_samples": flags.DEFINE_integer("num_samples", d.num_samples, "smoothed: antithetic pairs per iteration",
                                          flag_values=fv),
      "sigma": flags.DEFINE_float("sigma", d.sigma, "smoothed: perturbation std (units of the action bound)",
                                  flag_values=fv),
      "knots": flags.DEFINE_integer("knots", d.knots, "smoothed: perturbations drawn at this many knots over the "
                                    "horizon, linear between them (0: every policy step)", flag_values=fv),
      "smoothed_objective": flags.DEFINE_enum("smoothed_objective", d.smoothed_objective,
                                              list(diff.SMOOTHED_OBJECTIVES), "smoothed: the function smoothed",
                                              flag_values=fv),
      "replicas": flags.DEFINE_integer("replicas", d.replicas, "> 0: also measure every iterate's real performance "
                                       "as the mean over this many copies of the reset state with jittered water "
                                       "(the best iterate and \"above the demonstrator\" then use it); with "
                                       "smoothed, each antithetic pair starts from its own jittered copy",
                                       flag_values=fv),
      "jitter": flags.DEFINE_float("jitter", d.jitter, "replicas: std of the water's jitter (m)", flag_values=fv),
      "schedule": flags.DEFINE_enum("schedule", d.schedule, list(diff.SCHEDULES), "step size over the iterations",
                                    flag_values=fv),
      "seed": flags.DEFINE_integer("seed", d.seed, "seed of the random / smoothed directions", flag_values=fv),
      "max_seconds": flags.DEFINE_float("max_seconds", 0.0, "run-time budget of the optimisation (0: none)",
                                        flag_values=fv),
      "set": flags.DEFINE_multi_string("set", [], "env override FIELD=VALUE on top of the preset's env", flag_values=fv),
      "out": flags.DEFINE_string("out", "results/optimize_pour/quick", "output directory", flag_values=fv),
      "recheck": flags.DEFINE_string("recheck", None, "no optimisation: replay the start, last and best iterates "
                                     "of the record in this directory in this program (another batch, machine or "
                                     "backend) and write recheck_<backend>.md / .json beside it", flag_values=fv),
  }


def run(fl) -> int:
  if fl["recheck"].value:
    replicas = fl["replicas"].value if fl["replicas"].present else None
    jitter = fl["jitter"].value if fl["jitter"].present else None
    return recheck(Path(fl["recheck"].value), replicas, jitter)
  for s in fl["starts"].value:
    if s not in STARTS:
      print(f"error: --starts: unknown start {s!r}; valid: {STARTS}", file=sys.stderr)
      return 1
  try:
    lrs = [float(v) for v in fl["learning_rate"].value]
  except ValueError as e:
    print(f"error: --learning_rate: {e}", file=sys.stderr)
    return 1
  if not lrs or min(lrs) <= 0:
    print(f"error: --learning_rate: give positive values, got {fl['learning_rate'].value}", file=sys.stderr)
    return 1
  try:
    tc = diff.TrajectoryConfig(iterations=fl["iterations"].value, learning_rate=lrs[0],
                               temperature=fl["temperature"].value, spill_weight=fl["spill_weight"].value,
                               max_cotangent=fl["max_cotangent"].value, direction=fl["direction"].value,
                               num_samples=fl["num_samples"].value, sigma=fl["sigma"].value, knots=fl["knots"].value,
                               smoothed_objective=fl["smoothed_objective"].value, seed=fl["seed"].value,
                               replicas=fl["replicas"].value, jitter=fl["jitter"].value,
                               schedule=fl["schedule"].value).validate()
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  commit = cli.git_commit()  # the code that runs, not HEAD when the record is written
  cfg = train.get_preset(fl["preset"].value)
  # unroll_walls=False: bit-identical results, about half the CPU compile (BUILD_NOTES "Simulator").
  env_cfg = cfg.data.env.replace(unroll_walls=False, **overrides.parse(list(fl["set"].value)))
  env = diff.with_gradient(envs.pour_water.PourWater(env_cfg), fl["gradient"].value)  # the XLA solver on a GPU
  env_cfg = env.config
  print(f"direction: {tc.direction}: {describe_direction(tc, fl['gradient'].value, fl['starts'].value)}", flush=True)
  steps = cfg.data.num_steps
  num = fl["num_configs"].value
  seeds = np.arange(cfg.data.val_seed_start, cfg.data.val_seed_start + num, dtype=np.int32)
  params = dataset.unflatten_params(env, collect.sample_configurations(env, seeds), "validation configurations")
  t0 = time.perf_counter()
  state0 = jax.block_until_ready(jax.jit(jax.vmap(env.reset_from_params))(params))
  demo_actions, demo_perf = jax.block_until_ready(diff.demonstrator_actions(env, state0, steps))
  print(f"reset and demonstrator on {num} validation configurations (seeds {seeds[0]}..{seeds[-1]}): "
        f"{time.perf_counter() - t0:.0f} s; demonstrator performance {np.round(np.asarray(demo_perf), 3).tolist()}",
        flush=True)
  starts = fl["starts"].value
  inits = {"demonstrator": np.asarray(demo_actions),
           "tilt": np.broadcast_to(diff.tilt_in_place(steps), (num, steps, 6))}
  groups = [(s, lr) for s in starts for lr in lrs]  # batch = groups x configurations
  actions0 = jnp.asarray(np.concatenate([inits[s] for s, _ in groups]))
  states = jax.tree.map(lambda x: jnp.concatenate([x] * len(groups)), state0)
  out = Path(fl["out"].value)
  out.mkdir(parents=True, exist_ok=True)
  res = diff.optimize(env, states, actions0, tc, log=lambda s: print(s, flush=True),
                      max_seconds=fl["max_seconds"].value,
                      learning_rates=np.repeat([lr for _, lr in groups], num),
                      config_ids=np.tile(np.arange(num), len(groups)))
  h = res["history"]
  robust = "performance_replicas" in h  # the replicas' mean: what "best" and "above the demonstrator" use
  best = diff.best_iterate(h, "performance_replicas" if robust else "performance")
  # The demonstrator's reference: its actions replayed in this very program (the demonstrator start's iterate 0)
  # where that start runs, else its closed-loop pour from the reset batch. The two differ by round-off amplified
  # over the pour (a batch of another size is another XLA program; BUILD_NOTES "Differentiable pouring").
  if "demonstrator" in starts:
    reference = h["performance"][0, starts.index("demonstrator") * len(lrs) * num:][:num]
  else:
    reference = np.asarray(demo_perf)
  if robust and "demonstrator" in starts:
    reference_r = h["performance_replicas"][0, starts.index("demonstrator") * len(lrs) * num:][:num]
  elif robust:  # the demonstrator's actions over the same replicas
    reference_r = _over_replicas(env, diff.make_update(env, tc)[1], state0, inits["demonstrator"], tc.seed)
  rows = []
  for j, (start, lr) in enumerate(groups):
    for i in range(num):
      b = j * num + i
      rows.append({"config": i, "seed": int(seeds[i]), "start": start, "learning_rate": lr,
                   "num_water": int(params.num_water[i]),
                   "demonstrator_closed_loop": float(demo_perf[i]), "demonstrator": float(reference[i]),
                   "before": float(h["performance"][0, b]),
                   "after": float(h["performance"][-1, b]), "best": float(h["performance"][best[b], b]),
                   "best_iteration": int(best[b]), "surrogate_before": float(h["objective"][0, b]),
                   "surrogate_after": float(h["objective"][-1, b]),
                   "success_after": bool(h["performance"][-1, b] > env_cfg.success_threshold),
                   "success_best": bool(h["performance"][best[b], b] > env_cfg.success_threshold)})
      if robust:
        pr = h["performance_replicas"]
        rows[-1].update({"demonstrator_replicas": float(reference_r[i]), "replicas_before": float(pr[0, b]),
                         "replicas_after": float(pr[-1, b]), "replicas_best": float(pr[best[b], b])})
  replayed = "demonstrator" in starts  # rows' "demonstrator": its replay here, else its closed loop
  for line in table_lines(rows, replayed):
    print(line)
  k = res["iterations"]
  summary = {}
  for start, lr in groups:
    rs = [r for r in rows if r["start"] == start and r["learning_rate"] == lr]
    name = f"{start}, lr {lr:g}"
    summary[name] = summarise(rs, env_cfg.success_threshold, robust)
    for line in summary_lines(name, summary[name], len(rs), replayed, tc.replicas if robust else 0):
      print(line)
  print(f"{k} iterations, compile {res['compile_s']:.0f} s, run {res['run_s']:.0f} s "
        f"({res['run_s'] / max(k, 1):.0f} s per iteration for {len(rows)} sequences)")
  record = {
      "command": cli.command_line("experiments.optimize_pour", fl, repeatable=("set",)),
      "date": datetime.date.today().isoformat(),
      "commit": commit, "hardware": hardware.describe(), "preset": fl["preset"].value,
      "env": env_cfg.overrides(), "trajectory_config": dict(tc.__dict__), "starts": starts,
      "learning_rates": lrs,
      "validation_seeds": seeds.tolist(), "iterations": k, "compile_s": round(res["compile_s"], 1),
      "run_s": round(res["run_s"], 1), "summary": summary, "rows": rows,
      "history": {name: np.round(v, 6).tolist() for name, v in h.items()},
  }
  (out / "record.json").write_text(json.dumps(record, indent=1, default=str) + "\n")
  np.savez_compressed(out / "actions.npz", actions=res["actions"], starts=np.array([s for s, _ in groups]),
                      learning_rates=np.array([lr for _, lr in groups]), seeds=seeds)
  (out / "record.md").write_text(_markdown(record))
  print(f"wrote {out}/record.json, record.md, actions.npz")
  return 0


def describe_direction(tc: diff.TrajectoryConfig, gradient: str, starts) -> str:
  """What the direction ``tc.direction`` is and what it is good for, by the records of results/optimize_pour/
  (``gradient``: the env's PBFParams.gradient; ``starts``: the starts that run)."""
  if tc.direction == "smoothed":
    j = "the real performance" if tc.smoothed_objective == "performance" else "the surrogate"
    knots = f"{tc.knots} knots" if tc.knots else "drawn at every step"
    text = (f"randomised smoothing of {j}, {tc.num_samples} antithetic pairs of forward rollouts per iteration "
            f"(sigma {tc.sigma:g} of the bound, {knots}); no backward pass. The best "
            "measured: from the demonstrator's actions 0.880 -> 0.949 (over 4 jittered replicas in another program "
            "0.893 -> 0.946, the demonstrator 0.901; results/optimize_pour/gpu_demonstrator_smoothed)")
    if tc.smoothed_objective == "performance" and "tilt" in starts:
      text += ("; the real performance is flat where no water reaches the target, as from the tilt start: there "
               "--smoothed_objective=surrogate --sigma=0.1 --learning_rate=0.03 --schedule=cosine --replicas=4 "
               "--num_samples=4 --iterations=14 raised it 0 -> 0.515 "
               "(results/optimize_pour/cpu_tilt_smoothed_replicas)")
    return text
  if tc.direction == "random":
    return ("the same Adam steps along random normal directions: the baseline of what a direction contributes "
            "(from the demonstrator's actions 0.897 -> 0.880; results/optimize_pour/demonstrator_random)")
  if gradient == "walls":
    return ("Adam on the surrogate's gradient through the simulator, the solver's corrections held fixed "
            "(--gradient=walls): bounded but biased, with the wrong sign on some components; it lowered the "
            "demonstrator's pours 0.909 -> 0.848 (results/optimize_pour/demonstrator). --direction=smoothed "
            "raised them")
  return ("Adam on the exact gradient of the surrogate through the simulator (--gradient=all): right over a few "
          "policy steps, it explodes beyond ~25 and overflows over 100, where its non-finite components move "
          "nothing (results/optimize_pour/lr_sweep_all)")


def table_lines(rows: list[dict], replayed: bool) -> list[str]:
  """The console's table of ``rows`` (`run`'s), its columns explained first. ``replayed``: the rows'
  "demonstrator" is its actions replayed in this program (else its closed loop: the demonstrator start did not
  run)."""
  lines = ["columns: before / after / best = real final performance of iterate 0 (the start), of the last iterate "
           "and of the best iterate (found at iteration @it); surr0 / surrK = the surrogate objective "
           "of iterate 0 and of the last iterate K; demo_cl = the demonstrator's closed-loop pour; "
           + ("demo_rp = its actions replayed open loop in this program (the demonstrator start's iterate 0)"
              if replayed else "demo_rp = its closed loop again (no replay: the demonstrator start did not run)"),
           f"{'cfg':>3} {'seed':>8} {'start':>12} {'lr':>6} {'demo_cl':>7} {'demo_rp':>7} {'before':>7} {'after':>7} "
           f"{'best':>7} {'@it':>4} {'surr0':>7} {'surrK':>7}"]
  for r in rows:
    lines.append(f"{r['config']:3d} {r['seed']:8d} {r['start']:>12} {r['learning_rate']:6g} "
                 f"{r['demonstrator_closed_loop']:7.3f} {r['demonstrator']:7.3f} {r['before']:7.3f} "
                 f"{r['after']:7.3f} {r['best']:7.3f} {r['best_iteration']:4d} {r['surrogate_before']:7.3f} "
                 f"{r['surrogate_after']:7.3f}")
  return lines


def summarise(rs: list[dict], success_threshold: float, robust: bool) -> dict:
  """The summary of one group's rows (one start and step size): means, and counts above each of the
  demonstrator's references (its replay in this program, its closed-loop pour, and over the replicas)."""
  mean = lambda key: float(np.mean([r[key] for r in rs]))
  above = lambda key, ref: int(sum(r[key] > r[ref] for r in rs))
  s = {"start": rs[0]["start"], "learning_rate": rs[0]["learning_rate"],
       "mean_before": mean("before"), "mean_after": mean("after"), "mean_best": mean("best"),
       "mean_demonstrator": mean("demonstrator"), "mean_demonstrator_closed_loop": mean("demonstrator_closed_loop"),
       "above_demonstrator_after": above("after", "demonstrator"),
       "above_demonstrator_best": above("best", "demonstrator"),
       "above_demonstrator_closed_loop_after": above("after", "demonstrator_closed_loop"),
       "above_demonstrator_closed_loop_best": above("best", "demonstrator_closed_loop"),
       "success_before": int(sum(r["before"] > success_threshold for r in rs)),
       "success_after": int(sum(r["success_after"] for r in rs)),
       "success_best": int(sum(r["success_best"] for r in rs))}
  if robust:
    s.update({f"mean_replicas_{k}": mean(f"replicas_{k}") for k in ("before", "after", "best")})
    s.update({f"above_demonstrator_replicas_{k}": above(f"replicas_{k}", "demonstrator_replicas")
              for k in ("after", "best")})
    s["mean_demonstrator_replicas"] = mean("demonstrator_replicas")
  return s


def summary_lines(name: str, s: dict, num: int, replayed: bool, replicas: int) -> list[str]:
  """The console's lines of one group's summary ``s`` (`summarise`'s) over ``num`` configurations."""
  if replayed:
    against = (f"the demonstrator's actions replayed here (mean {s['mean_demonstrator']:.3f}): above on "
               f"{s['above_demonstrator_after']}/{num} (best: {s['above_demonstrator_best']}/{num}); ")
  else:
    against = ""
  against += (f"its closed-loop pour (mean {s['mean_demonstrator_closed_loop']:.3f}): above on "
              f"{s['above_demonstrator_closed_loop_after']}/{num} (best: {s['above_demonstrator_closed_loop_best']}"
              f"/{num})")
  lines = [f"[{name}] mean performance {s['mean_before']:.3f} -> {s['mean_after']:.3f} (best iterate "
           f"{s['mean_best']:.3f}); against {against}; success {s['success_before']} -> {s['success_after']} "
           f"(best: {s['success_best']})"]
  if replicas:
    lines.append(f"[{name}] over {replicas} replicas: mean {s['mean_replicas_before']:.3f} -> "
                 f"{s['mean_replicas_after']:.3f} (best {s['mean_replicas_best']:.3f}); against the demonstrator's "
                 f"actions over the same replicas (mean {s['mean_demonstrator_replicas']:.3f}): above on "
                 f"{s['above_demonstrator_replicas_after']}/{num} (best: "
                 f"{s['above_demonstrator_replicas_best']}/{num})")
  return lines


def recheck(folder: Path, replicas: int | None = None, jitter: float | None = None) -> int:
  """Replays a record's start, last and best iterates in this program: the pour amplifies round-off, so a gain
  that holds only in the program that found it is noise. Also the demonstrator's closed loop here. ``replicas``
  / ``jitter`` (None: the record's) measure each of them, and the demonstrator's actions, over that many
  jittered copies of the reset state as well."""
  try:
    rec = json.loads((folder / "record.json").read_text())
    actions = np.load(folder / "actions.npz")["actions"]  # (K+1, B, T, 6)
  except (OSError, ValueError, KeyError) as e:
    print(f"error: --recheck={folder}: no readable record.json / actions.npz ({e})", file=sys.stderr)
    return 1
  fields = {k: tuple(v) if isinstance(v, list) else v for k, v in rec["env"].items()}
  env = diff.with_gradient(envs.pour_water.PourWater(envs.pour_water.Config().replace(**fields)),
                           fields.get("gradient", "all"))
  seeds = np.asarray(rec["validation_seeds"], np.int32)
  num, rows = len(seeds), rec["rows"]
  if actions.shape[1] != len(rows) or len(rows) % num:
    print(f"error: --recheck={folder}: actions {actions.shape} do not match {len(rows)} rows", file=sys.stderr)
    return 1
  params = dataset.unflatten_params(env, collect.sample_configurations(env, seeds), "validation configurations")
  state0 = jax.jit(jax.vmap(env.reset_from_params))(params)
  demo_actions, demo_perf = diff.demonstrator_actions(env, state0, actions.shape[2])
  demo_perf = np.asarray(demo_perf)
  picks = {"before": 0, "after": actions.shape[0] - 1}
  batch = [actions[picks["before"]], actions[picks["after"]],
           np.stack([actions[r["best_iteration"], b] for b, r in enumerate(rows)])]
  groups = len(rows) // num
  states = jax.tree.map(lambda x: jnp.concatenate([x] * (3 * groups)), state0)
  tc = rec["trajectory_config"]  # the record's surrogate and replicas
  reps = dict(replicas=tc.get("replicas", 0) if replicas is None else replicas,
              jitter=tc.get("jitter", diff.TrajectoryConfig.jitter) if jitter is None else jitter)
  if reps["replicas"] < 0 or reps["jitter"] <= 0:
    print(f"error: --replicas={reps['replicas']} / --jitter={reps['jitter']}: give replicas >= 0, jitter > 0",
          file=sys.stderr)
    return 1
  _, evaluate, _ = diff.make_update(env, diff.TrajectoryConfig(temperature=tc["temperature"],
                                                               spill_weight=tc["spill_weight"], **reps))
  x = jax.vmap(lambda a: diff.to_unit(env, a))(jnp.asarray(np.concatenate(batch)))  # evaluate takes units of the bound
  ids = [r["config"] for r in rows] * 3
  info = jax.jit(jax.vmap(evaluate))(states, x, diff.replica_keys(tc.get("seed", 0), ids))
  perf, surr = (np.asarray(info[k]).reshape(3, len(rows)) for k in ("performance", "objective"))
  if reps["replicas"]:  # the replicas here, and the demonstrator's actions over them
    perf_r = np.asarray(info["performance_replicas"]).reshape(3, len(rows))
    demo_r = _over_replicas(env, evaluate, state0, demo_actions, tc.get("seed", 0))
  out = {"record": str(folder), "date": datetime.date.today().isoformat(), "commit": cli.git_commit(), **reps,
         "hardware": hardware.describe(), "demonstrator_closed_loop": demo_perf.tolist(), "rows": []}
  for b, r in enumerate(rows):
    out["rows"].append({**{k: r[k] for k in ("config", "seed", "start", "learning_rate", "before", "after", "best")},
                        "here_before": float(perf[0, b]), "here_after": float(perf[1, b]),
                        "here_best": float(perf[2, b]), "here_demonstrator": float(demo_perf[r["config"]]),
                        "surrogate_before": r["surrogate_before"], "surrogate_after": r["surrogate_after"],
                        "here_surrogate_before": float(surr[0, b]), "here_surrogate_after": float(surr[1, b])})
    if reps["replicas"]:
      out["rows"][-1].update({"here_replicas_before": float(perf_r[0, b]), "here_replicas_after": float(perf_r[1, b]),
                              "here_replicas_best": float(perf_r[2, b]),
                              "here_demonstrator_replicas": float(demo_r[r["config"]])})
  hw = out["hardware"]
  flags_given = (f" --replicas={replicas}" if replicas is not None else "") + (
      f" --jitter={jitter:g}" if jitter is not None else "")
  lines = [f"# Recheck of `{folder}` ({rec['hardware']['backend']}, commit {rec['commit']}) in another program", "",
           f"Command: `python -m experiments.optimize_pour --recheck={folder}{flags_given}`  ",
           f"Date {out['date']}, commit {out['commit']}, {hw['cpu']} ({hw['backend']}, jax {hw['jax']}); the "
           f"{len(rows)} sequences' start, last and best iterates in one batch of {3 * len(rows)}, and the "
           "demonstrator's closed loop on the same configurations."
           + (f" Replicas: each also poured from {reps['replicas']} copies of the reset state with the water jittered"
              f" by {reps['jitter']:g} m (std per coordinate), the demonstrator's actions too." if reps["replicas"]
              else ""), "",
           "| config | start | lr | record: before / after / best | here: before / after / best | demonstrator here |"
           + (" here over the replicas: before / after / best | demonstrator over the replicas |" if reps["replicas"]
              else ""),
           "|---|---|---|---|---|---|" + ("---|---|" if reps["replicas"] else "")]
  for r in out["rows"]:
    lines.append(f"| {r['config']} | {r['start']} | {r['learning_rate']:g} | {r['before']:.3f} / {r['after']:.3f} / "
                 f"{r['best']:.3f} | {r['here_before']:.3f} / {r['here_after']:.3f} / {r['here_best']:.3f} | "
                 f"{r['here_demonstrator']:.3f} |"
                 + (f" {r['here_replicas_before']:.3f} / {r['here_replicas_after']:.3f} / {r['here_replicas_best']:.3f}"
                    f" | {r['here_demonstrator_replicas']:.3f} |" if reps["replicas"] else ""))
  lines.append("")
  for j in range(groups):
    rs = out["rows"][j * num:(j + 1) * num]
    m = lambda k: np.mean([r[k] for r in rs])
    above = lambda k: sum(r[k] > r["here_demonstrator"] for r in rs)
    summary = (f"{rs[0]['start']}, lr {rs[0]['learning_rate']:g}: record {m('before'):.3f} -> {m('after'):.3f} "
               f"(best {m('best'):.3f}); here {m('here_before'):.3f} -> {m('here_after'):.3f} (best "
               f"{m('here_best'):.3f}), the demonstrator's closed loop {m('here_demonstrator'):.3f}; above it here: "
               f"last {above('here_after')}/{num}, best {above('here_best')}/{num}")
    if reps["replicas"]:
      above_r = lambda k: sum(r[k] > r["here_demonstrator_replicas"] for r in rs)
      summary += (f"; over {reps['replicas']} replicas here {m('here_replicas_before'):.3f} -> "
                  f"{m('here_replicas_after'):.3f} (best {m('here_replicas_best'):.3f}), demonstrator "
                  f"{m('here_demonstrator_replicas'):.3f}; above it: last {above_r('here_replicas_after')}/{num}, "
                  f"best {above_r('here_replicas_best')}/{num}")
    print(summary)
    lines.append(f"- {summary}")
  name = f"recheck_{hw['backend']}" + (f"_replicas{reps['replicas']}" if replicas is not None else "")
  (folder / f"{name}.json").write_text(json.dumps(out, indent=1) + "\n")
  (folder / f"{name}.md").write_text("\n".join(lines) + "\n")
  print(f"wrote {folder}/{name}.md, {name}.json")
  return 0


def _over_replicas(env, evaluate, state0, actions, seed: int) -> np.ndarray:
  """(C,) the mean performance over the replicas of the action sequences ``actions`` (C, T, 6), sequence i on
  configuration i (``state0`` batched over C), with ``evaluate`` of `diff.make_update` (replicas > 0)."""
  x = jax.vmap(lambda a: diff.to_unit(env, a))(jnp.asarray(actions))
  keys = diff.replica_keys(seed, np.arange(x.shape[0]))
  return np.asarray(jax.jit(jax.vmap(evaluate))(state0, x, keys)["performance_replicas"])


def _markdown(rec: dict) -> str:
  lines = [f"# Trajectory optimisation of the pour ({rec['preset']} env, validation configurations)", "",
           f"Command: `{rec['command']}`  ", f"Date {rec['date']}, commit {rec['commit']}, "
           f"{rec['hardware']['cpu']} ({rec['hardware']['backend']}, jax {rec['hardware']['jax']}); "
           f"{rec['iterations']} iterations, compile {rec['compile_s']} s, run {rec['run_s']} s.", "",
           "Demonstrator: its closed-loop pour, and its actions replayed in the optimiser's batch (the reference of"
           " \"above the demonstrator\"); they differ by round-off amplified over the pour.", "",
           "| config | seed | start | lr | demonstrator (closed loop) | demonstrator (replayed) | before | after |"
           " best (iteration) |", "|---|---|---|---|---|---|---|---|---|"]
  robust = "replicas_before" in rec["rows"][0]
  if robust:
    tc = rec["trajectory_config"]
    lines[-4] += (f" Replicas: each iterate also poured from {tc['replicas']} copies of the reset state with the water"
                  f" jittered by {tc['jitter']:g} m (std per coordinate), the same copies at every iterate; the "
                  "best iterate and \"above the demonstrator\" use their mean (\"replicas\" columns).")
    lines[-2] += " demonstrator (replicas) | before / after / best (replicas) |"
    lines[-1] += "---|---|"
  for r in rec["rows"]:
    lines.append(f"| {r['config']} | {r['seed']} | {r['start']} | {r['learning_rate']:g} | "
                 f"{r['demonstrator_closed_loop']:.3f} | {r['demonstrator']:.3f} | {r['before']:.3f} | "
                 f"{r['after']:.3f} | {r['best']:.3f} ({r['best_iteration']}) |"
                 + (f" {r['demonstrator_replicas']:.3f} | {r['replicas_before']:.3f} / {r['replicas_after']:.3f} / "
                    f"{r['replicas_best']:.3f} |" if robust else ""))
  lines.append("")
  for start, s in rec["summary"].items():
    closed = (f"; above its closed loop on {s['above_demonstrator_closed_loop_after']} (best "
              f"{s['above_demonstrator_closed_loop_best']})" if "above_demonstrator_closed_loop_after" in s else "")
    lines.append(f"- {start}: mean performance {s['mean_before']:.3f} -> {s['mean_after']:.3f} (best iterate "
                 f"{s['mean_best']:.3f}); above the demonstrator on {s['above_demonstrator_after']} (best "
                 f"{s['above_demonstrator_best']}){closed}; success {s['success_before']} -> {s['success_after']} "
                 f"(best {s['success_best']})")
    if robust:
      lines.append(f"- {start}, over the replicas: mean {s['mean_replicas_before']:.3f} -> {s['mean_replicas_after']:.3f} "
                   f"(best iterate {s['mean_replicas_best']:.3f}; demonstrator {s['mean_demonstrator_replicas']:.3f});"
                   f" above the demonstrator on {s['above_demonstrator_replicas_after']} (best "
                   f"{s['above_demonstrator_replicas_best']})")
  return "\n".join(lines) + "\n"


def main(argv=None) -> int:
  return cli.run_main(define_flags, "optimize_pour", run, argv)


if __name__ == "__main__":
  sys.exit(main())
