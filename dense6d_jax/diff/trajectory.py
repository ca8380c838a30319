"""Trajectory optimisation of a pour: Adam on the surrogate, gradients through the simulator, actions in bounds.

The decision variable is the action sequence in units of the env's bound, ``x = actions / action_bound(env)``
(T, 6), kept in [-1, 1] by projection (clipping) after every Adam step, so every iterate is an action sequence the
env executes as it is (its own clip does nothing) and Adam's step size is a fraction of the bound on every
component. Components the env's DoF ignore stay 0. One update is single-environment and pure (`make_update`);
`optimize` vmaps it over configurations and loops over iterations in Python, recording the surrogate and the
real final metrics of every iterate (the forward pass of each gradient gives them for free).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dense6d_jax.diff import rollout as rollout_lib


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
  """iterations: Adam steps. learning_rate: Adam's step in units of the action bound. temperature (m) and
  spill_weight: the surrogate's (`surrogate.objective`). max_cotangent: `replay`'s clipping (0 = none).
  checkpoint: `replay`'s rematerialisation per policy step. direction: "gradient" (Adam on the surrogate's
  gradient), "random" (the same Adam steps on a standard normal direction instead, drawn from ``seed`` per
  iteration and sequence: the baseline that says how much of a change comes from the gradient, and how much from
  moving the actions at that step size and keeping the best iterate) or "smoothed" (randomised smoothing: Adam on
  the antithetic zeroth-order estimate of the gradient of E[J(x + sigma e)], e ~ N(0, I), from ``num_samples``
  pairs of forward rollouts; no backward pass, so no chaos in it, and J may be the real ``performance``).
  sigma: the smoothing's standard deviation (units of the bound). knots: "smoothed" draws e at this many knots
  evenly over the horizon and interpolates it linearly between them (0: independently at every policy step).
  smoothed_objective: J of "smoothed": "surrogate" (the objective the gradient sees) or "performance" (the real
  final performance, which reports use). replicas: > 0: every iterate's real performance is also measured as
  the mean over this many copies of the reset state whose water is moved by N(0, jitter^2) per coordinate
  (jitter in m; the same copies at every iterate and for every sequence of a configuration): the pour amplifies
  round-off, so a gain that only one initial condition shows is not a better pour. With "smoothed", each
  antithetic pair then also starts from its own freshly jittered copy, so the optimiser smooths over the
  initial state as the report does. schedule: the step size over the iterations, "constant" or "cosine"
  (lr (1 + cos(pi k / K)) / 2 at iteration k of K)."""
  iterations: int = 8
  learning_rate: float = 0.001  # the validation sweep's (results/optimize_pour/lr_sweep_*): 0.003 and up break pours
  temperature: float = 0.02
  spill_weight: float = 0.0
  max_cotangent: float = 0.0
  checkpoint: bool = True
  direction: str = "gradient"
  seed: int = 0
  num_samples: int = 8
  sigma: float = 0.05
  knots: int = 0
  smoothed_objective: str = "surrogate"
  replicas: int = 0
  jitter: float = 1e-4
  schedule: str = "constant"

  def validate(self) -> "TrajectoryConfig":
    checks = {"iterations": self.iterations >= 0, "learning_rate": self.learning_rate > 0,
              "temperature": self.temperature > 0, "spill_weight": self.spill_weight >= 0,
              "max_cotangent": self.max_cotangent >= 0, "direction": self.direction in DIRECTIONS,
              "num_samples": self.num_samples >= 1, "sigma": self.sigma > 0,
              "knots": self.knots == 0 or self.knots >= 2,
              "smoothed_objective": self.smoothed_objective in SMOOTHED_OBJECTIVES,
              "replicas": self.replicas >= 0, "jitter": self.jitter > 0, "schedule": self.schedule in SCHEDULES}
    for name, ok in checks.items():
      if not ok:
        raise ValueError(f"TrajectoryConfig.{name}={getattr(self, name)!r} is out of range")
    return self


DIRECTIONS = ("gradient", "random", "smoothed")
SMOOTHED_OBJECTIVES = ("surrogate", "performance")
SCHEDULES = ("constant", "cosine")
_REPLICA_STREAM = 0xFFFFFFFF  # the replicas' keys: fold_in(key(seed), this), then the configuration's id


def step_size_factor(schedule: str, k: int, iterations: int) -> float:
  """The factor of the step size at iteration k (0-based) of ``iterations`` under ``schedule`` (SCHEDULES)."""
  if schedule == "constant":
    return 1.0
  if schedule == "cosine":
    return 0.5 * (1.0 + float(np.cos(np.pi * k / max(iterations, 1))))
  raise ValueError(f"schedule={schedule!r}: not one of {SCHEDULES}")


def jitter_water(state, key: jax.Array, std: float):
  """``state`` with its valid particles moved by N(0, std^2) per coordinate (m), velocities kept: an initial
  condition the pour cannot tell apart at its scale (particles ~1.8 cm apart) whose round-off history differs."""
  f = state.fluid
  noise = jax.random.normal(key, f.pos.shape, f.pos.dtype) * jnp.asarray(std, f.pos.dtype)
  return state.replace(fluid=f.replace(pos=f.pos + jnp.where(f.valid[:, None], noise, 0.0)))


def replica_keys(seed: int, config_ids) -> jax.Array:
  """(B,) keys of the replicas of each sequence's configuration (``config_ids`` (B,) int): sequences of one
  configuration share them, whatever their start, step size or place in the batch."""
  base = jax.random.fold_in(jax.random.key(seed), _REPLICA_STREAM)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(config_ids, jnp.uint32))


def knot_basis(num_steps: int, knots: int) -> np.ndarray:
  """(T, K) float32 hat functions: row t interpolates linearly between K knots spaced evenly over steps 0..T-1
  (knot k at step k (T - 1) / (K - 1)); K = 0 (or K >= T) is the identity, one knot per step."""
  if knots == 0 or knots >= num_steps:
    return np.eye(num_steps, dtype=np.float32)
  if knots < 2:
    raise ValueError(f"knots={knots}: give 0 (every step) or at least 2")
  at = np.linspace(0.0, num_steps - 1.0, knots)
  t = np.arange(num_steps, dtype=np.float64)[:, None]
  return np.maximum(0.0, 1.0 - np.abs(t - at[None]) / (at[1] - at[0])).astype(np.float32)


def smoothed_gradient(f, x: jax.Array, noise: jax.Array, sigma: float):
  """Antithetic estimate of the gradient of E[f(x + sigma e)] from the directions ``noise`` (N, *x.shape):
  mean_i (f(x + sigma e_i) - f(x - sigma e_i)) / (2 sigma) e_i (exact for a quadratic f and directions spanning
  x's space). ``f`` maps a batch (2N, *x.shape) to (2N,) values. Returns (estimate, the 2N values)."""
  n = noise.shape[0]
  values = f(jnp.concatenate([x[None] + sigma * noise, x[None] - sigma * noise]))
  diffs = (values[:n] - values[n:]) / (2.0 * sigma)
  return jnp.tensordot(diffs, noise, axes=1) / n, values


def to_unit(env, actions: jax.Array) -> jax.Array:
  """Actions (..., 6) -> the optimiser's variable in [-1, 1] (what `env.step` would execute, over the bound)."""
  bound = jnp.asarray(rollout_lib.action_bound(env))
  return jnp.where(bound > 0, jnp.clip(actions / jnp.where(bound > 0, bound, 1.0), -1.0, 1.0), 0.0)


def from_unit(env, x: jax.Array) -> jax.Array:
  return x * jnp.asarray(rollout_lib.action_bound(env))


def make_update(env, config: TrajectoryConfig):
  """(tx, evaluate, update) for one environment. ``update(state0, x, opt_state, lr, key, rkey) -> (x',
  opt_state', info)``: one Adam step of size ``lr`` (() float, units of the bound; Adam is linear in it) on x
  (T, 6) from the reset state ``state0`` (``key`` draws the direction under ``direction="random"`` and the
  perturbations under "smoothed", else unused; ``rkey`` the configuration's replicas, `replica_keys`); ``info``
  holds the surrogate ("objective", "smooth_*"), the real final metrics of x (before the step), with
  ``config.replicas`` > 0 "performance_replicas" and "objective_replicas" (their means), and the gradient's norm.
  ``evaluate(state0, x, rkey) -> info`` without the gradient. Pure; vmap over (state0, x, opt_state, rkey)."""
  config.validate()
  rollout_lib.check_differentiable(env)
  tx = optax.adam(1.0)  # the step size is applied per sequence in `update`
  active = jnp.asarray(rollout_lib.action_bound(env) > 0)

  def value(x, state0):
    v, aux = rollout_lib.pour_objective(env, state0, from_unit(env, x), temperature=config.temperature,
                                        spill_weight=config.spill_weight, checkpoint=config.checkpoint,
                                        max_cotangent=config.max_cotangent)
    return v, aux

  def info_of(v, aux):
    out = {"objective": v, **{f"smooth_{k}": s for k, s in aux["smooth"].items()}}
    out.update({k: aux["final"][k] for k in ("performance", "spilled", "in_tool", "success", "rejected")})
    return out

  def smoothed_value(x, state0):  # the "smoothed" direction's J; the env clips to the bound (unit box) itself
    v, aux = value(jnp.clip(x, -1.0, 1.0), state0)
    return v if config.smoothed_objective == "surrogate" else aux["final"]["performance"].astype(v.dtype)

  def copies(state0, keys):  # one jittered copy of state0 per key, batched
    return jax.vmap(lambda k: jitter_water(state0, k, config.jitter))(keys)

  def with_replicas(out, state0, x, rkey):
    if config.replicas:
      states = copies(state0, jax.random.split(rkey, config.replicas))
      v, aux = jax.vmap(lambda s: value(x, s))(states)
      out["performance_replicas"] = jnp.mean(aux["final"]["performance"].astype(jnp.float32))
      out["objective_replicas"] = jnp.mean(v)
    return out

  def update(state0, x, opt_state, lr, key, rkey):
    if config.direction == "random":  # no backward pass
      v, aux = value(x, state0)
      g = jax.random.normal(key, x.shape, x.dtype) * active
    elif config.direction == "smoothed":  # forward rollouts only: 2 num_samples perturbed ones and the iterate
      basis = jnp.asarray(knot_basis(x.shape[0], config.knots))
      e = jax.random.normal(key, (config.num_samples, basis.shape[1], x.shape[1]), x.dtype)
      e = jnp.einsum("tk,nkd->ntd", basis, e) * active
      if config.replicas:  # each pair from its own jittered copy (a stream apart from e's: e is unchanged)
        skeys = jax.random.split(jax.random.fold_in(key, _REPLICA_STREAM), config.num_samples)
        states = copies(state0, skeys)
        states = jax.tree.map(lambda a: jnp.concatenate([a, a]), states)
        f = lambda xs: jax.vmap(smoothed_value)(xs, states)
      else:
        f = jax.vmap(lambda xi: smoothed_value(xi, state0))
      g, _ = smoothed_gradient(f, x, e, config.sigma)
      v, aux = value(x, state0)
    else:
      (v, aux), g = jax.value_and_grad(value, has_aux=True)(x, state0)
    g = jnp.where(jnp.isfinite(g), g, 0.0)  # an overflowed component (full gradient, long horizon) moves nothing
    upd, opt_state = tx.update(-g, opt_state, x)  # maximise
    x_new = jnp.where(active, jnp.clip(x + lr * upd, -1.0, 1.0), 0.0)
    info = with_replicas(info_of(v, aux), state0, x, rkey)
    return x_new, opt_state, dict(info, grad_norm=jnp.sqrt(jnp.sum(g * g)))

  def evaluate(state0, x, rkey):
    return with_replicas(info_of(*value(x, state0)), state0, x, rkey)

  return tx, evaluate, update


def optimize(env, state0, actions0: jax.Array, config: TrajectoryConfig = TrajectoryConfig(),
             log: Callable[[str], None] | None = print, max_seconds: float = 0.0, learning_rates=None,
             config_ids=None):
  """Optimise a batch of action sequences ``actions0`` (B, T, 6) from the batched reset states ``state0`` (leading
  dim B), with Adam steps of ``config.learning_rate`` or, if given, ``learning_rates`` (B,) per sequence, times
  ``config.schedule``'s factor. ``config_ids`` (B,) int: which sequences share a configuration (and so its
  replicas); default every sequence its own. Returns {"actions": (K+1, B, T, 6) every iterate (iterate 0 = the
  start), "history": {name: (K+1, B)}, "compile_s", "run_s", "iterations": K}. With ``max_seconds`` > 0 it stops
  before an iteration that would end past that many seconds of run time (measured per iteration), so K <=
  config.iterations."""
  tx, evaluate, update = make_update(env, config)
  x = jax.vmap(lambda a: to_unit(env, a))(actions0)
  opt_state = jax.vmap(tx.init)(x)
  lr = jnp.broadcast_to(jnp.asarray(config.learning_rate if learning_rates is None else learning_rates,
                                    jnp.float32), (x.shape[0],))
  rkeys = replica_keys(config.seed, np.arange(x.shape[0]) if config_ids is None else config_ids)
  t0 = time.perf_counter()
  keys = lambda k: jax.random.split(jax.random.fold_in(jax.random.key(config.seed), k), x.shape[0])
  step = jax.jit(jax.vmap(update)).lower(state0, x, opt_state, lr, keys(0), rkeys).compile()
  final = jax.jit(jax.vmap(evaluate)).lower(state0, x, rkeys).compile()
  compile_s = time.perf_counter() - t0
  xs, infos = [x], []
  t0 = time.perf_counter()
  per_iter = 0.0
  for k in range(config.iterations):
    if max_seconds and (time.perf_counter() - t0) + per_iter > max_seconds:
      break
    ti = time.perf_counter()
    x, opt_state, info = step(state0, x, opt_state, lr * step_size_factor(config.schedule, k, config.iterations),
                              keys(k), rkeys)
    info = jax.tree.map(np.asarray, jax.block_until_ready(info))
    per_iter = max(per_iter, time.perf_counter() - ti)
    xs.append(x)
    infos.append(info)
    if log:
      log(f"[optimize] iteration {k + 1}/{config.iterations} ({per_iter:.0f} s/it): iterate {k} surrogate "
          f"{info['objective'].mean():.4f}, performance {info['performance'].mean():.4f} (min "
          f"{info['performance'].min():.3f})"
          + (f", over replicas {info['performance_replicas'].mean():.4f}" if config.replicas else "")
          + f", grad norm {np.median(info['grad_norm']):.3g} (median)")
  infos.append(jax.tree.map(np.asarray, final(state0, x, rkeys)))
  run_s = time.perf_counter() - t0
  history = {k: np.stack([i[k] for i in infos]) for k in infos[-1]}
  history["grad_norm"] = np.stack([i["grad_norm"] for i in infos[:-1]] + [np.full(x.shape[0], np.nan)])
  return {"actions": np.stack([np.asarray(from_unit(env, v)) for v in xs]), "history": history,
          "compile_s": compile_s, "run_s": run_s, "iterations": len(xs) - 1}


def best_iterate(history: dict, key: str = "performance") -> np.ndarray:
  """(B,) index of the iterate with the highest ``history[key]`` per sequence (the first on ties)."""
  return np.argmax(np.asarray(history[key]), axis=0)

