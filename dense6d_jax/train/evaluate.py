"""Batched evaluation: policy-in-the-loop rollouts on held-out configurations, and split losses.

A policy is `policy_fn(variables, env_state, key) -> action (6,)` (BUILD_NOTES "Action": world-frame delta
about the pouring box's floor centre). `rollout` runs one episode as a `lax.scan`; `evaluate_rollouts`
vmaps it over the held-out configurations (and, with stacked variables, over seeds) so the whole
evaluation is one jitted call. `make_readout_policy_fn` reads the same networks out by any of several heads
(a head and its `heads.readout_twins`) chosen by an argument, so one compiled rollout serves every readout.
Their `record` argument also returns what each step's env state looks like (for pictures of the evaluated
episodes); the evaluation itself passes none.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax.train._model import Model

PolicyFn = Callable[[Any, Any, jax.Array], jax.Array]


def rollout(env, policy_fn: PolicyFn, variables, task_params, key: jax.Array, num_steps: int,
            record: Callable[[Any], Any] | None = None):
  """One episode from `env.reset_from_params(task_params)` with the policy in the loop.

  Returns `(final_metrics, performance)`: the env's metrics dict after the last step and the
  per-step performance `(num_steps,)` (fraction of water in the target box). With `record(env_state) ->
  pytree` (what a picture needs, e.g. `viz.pour.snapshot`), also its value at the reset state and after every
  step, each leaf with a leading axis `num_steps + 1`: `(final_metrics, performance, frames)`. The episode's
  computation is the same with or without it; None (the evaluation's) traces the program it always did.
  """
  state = env.reset_from_params(task_params)

  def body(state, k):
    action = policy_fn(variables, state, k)
    state = env.step(state, action)
    out = state.metrics["performance"]
    return state, out if record is None else (out, record(state))

  final, per_step = jax.lax.scan(body, state, jax.random.split(key, num_steps))
  if record is None:
    return final.metrics, per_step
  performance, frames = per_step
  frames = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), record(state), frames)
  return final.metrics, performance, frames


def evaluate_rollouts(env, policy_fn: PolicyFn, variables, eval_params, key: jax.Array, num_steps: int,
                      *, stacked_seeds: bool = False, record: Callable[[Any], Any] | None = None):
  """Rolls out every configuration of `eval_params` (leading dim C) in one vmapped call.

  With `stacked_seeds`, `variables` has a leading seed axis S and the result has leading dims (S, C),
  else (C,). Each (seed, configuration) pair gets its own key. Wrap in `jax.jit` (as `make_evaluator`).
  Returns `(final_metrics, performance)` as `rollout`, batched; with `record`, `rollout`'s frames too, leading
  dims (S, C, num_steps + 1) (or (C, num_steps + 1)).
  """
  num_configs = jax.tree.leaves(eval_params)[0].shape[0]
  over_configs = jax.vmap(
      lambda v, p, k: rollout(env, policy_fn, v, p, k, num_steps, record), in_axes=(None, 0, 0))
  if not stacked_seeds:
    return over_configs(variables, eval_params, jax.random.split(key, num_configs))
  num_seeds = jax.tree.leaves(variables)[0].shape[0]
  keys = episode_keys(key, num_seeds, num_configs)
  return jax.vmap(over_configs, in_axes=(0, None, 0))(variables, eval_params, keys)


def episode_keys(key: jax.Array, num_seeds: int, num_configs: int) -> jax.Array:
  """(num_seeds, num_configs) keys: episode (seed s, configuration c) of a stacked-seed evaluation."""
  return jax.random.split(key, (num_seeds, num_configs))


@dataclasses.dataclass(frozen=True)
class _ReadoutSwitch:
  """The action of `heads[index]`, a head in `Model.act`'s place. `index` a traced int32 scalar outside
  any vmap: a conditional, only the chosen head's action runs."""
  heads: tuple
  index: jax.Array

  def action(self, outputs, points, classes, mask, key=None):
    return jax.lax.switch(self.index, [h.action for h in self.heads], outputs, points, classes, mask, key)


def make_readout_policy_fn(env, model: Model, heads: Sequence, num_points: int,
                           points_per_wall: int | None = None, observe_kwargs: dict | None = None):
  """`policy_fn(variables, env_state, key, readout) -> action (6,)`: `make_policy_fn`'s policy read out by
  `heads[readout]` (heads with the same network outputs as `model.head`, e.g. its `heads.readout_twins`).
  `readout`: an int32 scalar, traced (an argument of the jitted rollout, not vmapped with the episodes) so
  one program serves every head; its action is the one `make_policy_fn` gives with `model.head` replaced by
  that head (same key, same observation, the network's part of the program unchanged)."""
  heads = tuple(heads)
  if not heads:
    raise ValueError("make_readout_policy_fn needs at least one head")
  if any(h.out_dim != model.head.out_dim for h in heads):
    raise ValueError(f"readout heads must share the network's output size {model.head.out_dim}, got "
                     f"{[h.out_dim for h in heads]}")
  policies = lambda r: make_policy_fn(env, dataclasses.replace(model, head=_ReadoutSwitch(heads, r)),
                                      num_points, points_per_wall, observe_kwargs)
  return lambda variables, env_state, key, readout: policies(readout)(variables, env_state, key)


def make_policy_fn(env, model: Model, num_points: int, points_per_wall: int | None = None,
                   observe_kwargs: dict | None = None) -> PolicyFn:
  """observation -> network -> head.action, for one env state (the policy of the paper's evaluation).

  `num_points`, `points_per_wall` and `observe_kwargs` (the observation mode and camera,
  `observation.observe_kwargs_from_meta`; None = surface points) must be the dataset's (its meta), so the
  policy sees clouds like those it was trained on. The step's key gives the observation noise and `model.act`'s key (the head's
  test-time draw and, with the backbone's `fps_start="random"`, the FPS starts of this step's cloud).
  """
  from dense6d_jax.data import observation
  ppw = observation.DEFAULT_POINTS_PER_WALL if points_per_wall is None else points_per_wall
  observe_kw = dict(observe_kwargs or {})

  def policy_fn(variables, env_state, key):
    k_obs, k_act = jax.random.split(key)
    obs = observation.observe(env, env_state, k_obs, num_points=num_points, points_per_wall=ppw, **observe_kw)
    return model.act(variables, obs.points, obs.classes, obs.mask, k_act)

  return policy_fn


def summarize_rollouts(final_metrics: dict) -> dict:
  """Success rate and mean final performance over the last axis (configurations), as float arrays."""
  success = np.asarray(final_metrics["success"], np.float64)
  performance = np.asarray(final_metrics["performance"], np.float64)
  return {"success": success.mean(-1), "performance": performance.mean(-1)}


def per_config_metrics(final_metrics: dict) -> dict[str, list]:
  """Every final env metric per configuration (success, performance, spilled, in_tool, rejected, ...),
  leading dims as given ((S, C) stacked over seeds, or (C,)), as nested lists of floats rounded to 6
  decimals: what a paired comparison of two heads on the same configurations needs."""
  return {k: np.round(np.asarray(v, np.float64), 6).tolist() for k, v in final_metrics.items()}


def make_split_loss(model: Model, chunk: int) -> Callable:
  """`split_loss(variables, data) -> (mean loss, mean metrics)` over a whole split, eval mode (no dropout).

  The loss is `head.loss` of each sample alone (a batch of one), averaged over samples; the split is
  scanned in chunks of `chunk` samples, the last chunk padded and its padding given weight 0.
  `variables` may be stacked over seeds (vmap at the caller).
  """

  def per_sample(variables, sample):
    batch = jax.tree.map(lambda x: x[None], sample)
    out, _ = model.apply(variables, batch, train=False)
    return model.head.loss(out, batch)

  def split_loss(variables, data):
    m = jax.tree.leaves(data)[0].shape[0]
    num_chunks = -(-m // chunk)
    pad = num_chunks * chunk - m
    padded = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, 0)]) if pad else x, data)
    weight = (jnp.arange(num_chunks * chunk) < m).astype(jnp.float32).reshape(num_chunks, chunk)
    chunks = jax.tree.map(lambda x: x.reshape(num_chunks, chunk, *x.shape[1:]), padded)

    def body(total, xs):
      c, w = xs
      loss, metrics = jax.vmap(per_sample, in_axes=(None, 0))(variables, c)
      vals = dict(metrics, loss=loss)
      return jax.tree.map(lambda t, v: t + jnp.sum(w * v), total, vals), None

    zeros = jax.tree.map(lambda x: jnp.zeros((), jnp.float32),
                         jax.eval_shape(lambda c: jax.vmap(per_sample, in_axes=(None, 0))(variables, c),
                                        jax.tree.map(lambda x: x[0], chunks)))
    zeros = dict(zeros[1], loss=zeros[0])
    total, _ = jax.lax.scan(body, zeros, (chunks, weight))
    return jax.tree.map(lambda t: t / m, total)

  return split_loss
