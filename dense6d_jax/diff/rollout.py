"""Open-loop rollouts of an action sequence that reverse mode can go through, with bounded memory.

`replay` runs PourWater's `step` over the actions (T, 6) under `lax.scan`, each policy step wrapped in
`jax.checkpoint`: the backward pass stores only the env state between policy steps (O(T) states) and recomputes a
step's 8 simulator steps x 2 substeps x 4 iterations while it differentiates that step, so the memory of a
gradient grows with T by one state per step instead of every substep's intermediates. `pour_objective` is the
surrogate (`envs.pour_water.surrogate`) of the final state of such a rollout, with the real final metrics as aux.

What carries a gradient inside a step (BUILD_NOTES "Differentiable pouring"): the action clip (zero beyond the
bound), the pose update and MJX kinematics; the move rejection is a hard test (a refused increment passes no
gradient to its action); neighbour lists and the grid sort are integer indices (no gradient; the pair terms
differentiate through the positions they gather); the wall projection is piecewise smooth; with the env's
`PBFParams.gradient = "walls"` the density corrections and XSPH are held fixed as well.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax import sim
from dense6d_jax.envs.pour_water import surrogate


@jax.custom_vjp
def clip_cotangent(x, max_norm):
  """Identity on the pytree ``x`` whose cotangent is rescaled to global norm <= ``max_norm`` (() float) in reverse
  mode (DaXBench's gradient clipping, applied to the state between policy steps)."""
  return x


def _clip_fwd(x, max_norm):
  return x, max_norm


def _clip_bwd(max_norm, g):
  leaves = [l for l in jax.tree.leaves(g) if jnp.issubdtype(jnp.result_type(l), jnp.floating)]
  norm = jnp.sqrt(sum(jnp.sum(jnp.square(l)) for l in leaves))
  scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-30))
  scaled = jax.tree.map(lambda l: l * scale.astype(l.dtype)
                        if jnp.issubdtype(jnp.result_type(l), jnp.floating) else l, g)
  return scaled, jnp.zeros_like(max_norm)


clip_cotangent.defvjp(_clip_fwd, _clip_bwd)


def with_gradient(env, gradient: str):
  """The same env with ``PBFParams.gradient = gradient`` (sim.GRADIENTS), and the XLA solver where the env's
  kernels resolve to the Pallas ones (a GPU's default): the Pallas kernels have no reverse mode. Forward results
  identical on the CPU; on a GPU the XLA solver's (within 1e-6 m of the kernels' over 5 substeps)."""
  pbf = env.config.pbf
  changes = {}
  if pbf.gradient != gradient:
    changes["gradient"] = gradient
  if _uses_pallas(pbf):
    changes.update(kernels="xla", pallas_walls=False)
  return type(env)(env.config.replace(**changes)) if changes else env


def _uses_pallas(pbf) -> bool:
  """Whether the PBF settings run any Pallas kernel here (the neighbour passes or the wall pass)."""
  return sim.resolve_kernels(pbf.kernels) != "xla" or pbf.pallas_walls


def check_differentiable(env) -> None:
  """Raise a ValueError naming the fix if reverse mode cannot go through ``env``'s solver (Pallas kernels)."""
  pbf = env.config.pbf
  kernels = sim.resolve_kernels(pbf.kernels)
  if _uses_pallas(pbf):
    raise ValueError(f"reverse mode through the pour needs the XLA solver, but this env's PBF kernels resolve to "
                     f"{kernels!r} (pallas_walls={pbf.pallas_walls}): the Pallas kernels have no VJP; use "
                     f"diff.with_gradient(env, {pbf.gradient!r}) or kernels='xla'")


def action_bound(env) -> np.ndarray:
  """(6,) float32 the largest |action| per component `env.step` executes (its clip), 0 on the components the env's
  DoF ignore (3-DoF: t_y, r_x, r_z)."""
  c = env.config
  bound = np.array([c.translation_bound] * 3 + [c.rotation_bound] * 3, np.float32) * c.action_repeat
  mask = np.ones(6, np.float32) if c.dof == 6 else np.array([1, 0, 1, 0, 1, 0], np.float32)
  return bound * mask


def clipped_step(env, max_cotangent: float):
  """``env.step`` with the cotangent of the state entering it clipped to global norm ``max_cotangent``
  (`clip_cotangent`; 0 = ``env.step`` itself): the per-policy-step remedy of `replay` and `diff.finetune`."""
  if not max_cotangent:
    return env.step
  return lambda st, a: env.step(clip_cotangent(st, jnp.float32(max_cotangent)), a)


def replay(env, state, actions: jax.Array, *, checkpoint: bool = True, max_cotangent: float = 0.0,
           num_active: Any = None):
  """Run ``actions`` (T, 6) from ``state``: (final_state, metrics dict of (T,) arrays).

  checkpoint: rematerialise each policy step in reverse mode (`jax.checkpoint`): memory O(T) env states.
  max_cotangent: > 0: the cotangent of the state entering each policy step is clipped to this global norm
    (`clip_cotangent`), bounding the growth of the backward pass; 0: exact gradient.
  num_active: None, or a () int (traced is fine): only the first ``num_active`` steps run, the rest keep the
    state (one compiled program for every horizon <= T).
  """
  step = clipped_step(env, max_cotangent)
  if checkpoint:
    step = jax.checkpoint(step)
  if num_active is not None:
    full = step
    step = (lambda st, a, t: jax.lax.cond(t < num_active, full, lambda s, _: s.replace(metrics=full_metrics(s)),
                                          st, a))
  else:
    step = (lambda f: lambda st, a, t: f(st, a))(step)

  def full_metrics(s):  # a skipped step reports the metrics of the state it keeps
    return jax.tree.map(lambda m, ref: m.astype(ref.dtype), s.metrics, metrics_like)

  metrics_like = jax.eval_shape(env.step, state, actions[0]).metrics

  def body(st, xs):
    a, t = xs
    st = step(st, a, t)
    return st, st.metrics

  steps = jnp.arange(actions.shape[0], dtype=jnp.int32)
  return jax.lax.scan(body, state, (actions, steps))


def pour_objective(env, state, actions: jax.Array, *, temperature: float = surrogate.DEFAULT_TEMPERATURE,
                   spill_weight: float = 0.0, checkpoint: bool = True, max_cotangent: float = 0.0,
                   num_active: Any = None):
  """(surrogate objective of the final state (), aux) of `replay(env, state, actions, ...)`; aux: {"final":
  the env's real final metrics, "smooth": `surrogate.smooth_metrics` of the final state}. Differentiate with
  ``jax.value_and_grad(..., argnums=2, has_aux=True)``."""
  final, _ = replay(env, state, actions, checkpoint=checkpoint, max_cotangent=max_cotangent, num_active=num_active)
  smooth = surrogate.smooth_metrics(env, final, temperature)
  value = smooth["performance"] - spill_weight * smooth["spilled"]
  return value, {"final": final.metrics, "smooth": smooth}
