"""Gradients through the pour: differentiable rollouts of action sequences, a trajectory optimiser on the smooth
surrogate of `performance` (BUILD_NOTES "Differentiable pouring").

  >>> from dense6d_jax import diff, envs
  >>> env = diff.with_gradient(envs.make("pour_water", dof=3, water_dim_range=(3, 3), num_particles=108), "walls")
  >>> value, aux = diff.pour_objective(env, state, actions)          # actions (T, 6)
  >>> grad = jax.grad(lambda a: diff.pour_objective(env, state, a)[0])(actions)
"""

from dense6d_jax.diff.rollout import (action_bound, check_differentiable, clip_cotangent, pour_objective, replay,
                                      with_gradient)
from dense6d_jax.diff.finetune import FinetuneConfig, finetune, policy_objective
from dense6d_jax.diff.finetune import make_update as make_finetune_update
from dense6d_jax.diff.starts import demonstrator_actions, tilt_in_place
from dense6d_jax.diff.trajectory import (DIRECTIONS, SCHEDULES, SMOOTHED_OBJECTIVES, TrajectoryConfig, best_iterate,
                                         from_unit, jitter_water, knot_basis, make_update, optimize, replica_keys,
                                         smoothed_gradient, step_size_factor, to_unit)

__all__ = ["action_bound", "check_differentiable", "clip_cotangent", "pour_objective", "replay", "with_gradient",
           "DIRECTIONS", "SCHEDULES", "SMOOTHED_OBJECTIVES", "TrajectoryConfig", "knot_basis",
           "smoothed_gradient", "jitter_water", "replica_keys", "step_size_factor",
           "best_iterate", "from_unit", "make_update", "optimize", "to_unit", "demonstrator_actions", "tilt_in_place",
           "FinetuneConfig", "finetune", "make_finetune_update", "policy_objective"]
