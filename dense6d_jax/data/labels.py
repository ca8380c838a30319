"""Per-point training labels of an (observation, action) pair.

Thin wrappers over ``dense6d_jax.geometry`` (the same functions the heads use for their losses and
predictions, so labels and predictions cannot drift apart) that zero the labels of non-tool and masked
points. Single-instance; ``jax.vmap`` for a batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dense6d_jax import geometry
from dense6d_jax.data.observation import TOOL


def tool_mask(classes: jax.Array, mask: jax.Array) -> jax.Array:
  """``(N,) bool``: real points of class tool (``classes (N, 3)`` one-hot, ``mask (N,)``)."""
  return mask & (classes[:, TOOL] > 0.5)


def flow_labels(action: jax.Array, points: jax.Array, classes: jax.Array, mask: jax.Array,
                pivot: jax.Array) -> jax.Array:
  """ToolFlowNet's flow label: ``(N, 3)`` world-frame displacement (m) of each tool point under ``action``
  (``(6,)`` = (t, axis-angle) about ``pivot (3,)``), zero elsewhere."""
  flow = geometry.transform_to_flow(action, points, pivot)
  return jnp.where(tool_mask(classes, mask)[:, None], flow, 0.0)


def dense_labels(action: jax.Array, points: jax.Array, classes: jax.Array, mask: jax.Array,
                 pivot: jax.Array) -> jax.Array:
  """The seed paper's dense 6D label ``(N, 6)``: ``[:, :3]`` axis-angle (rad), ``[:, 3:]`` translation (m)
  of the tool's motion expressed at each tool point; zero elsewhere."""
  dense = geometry.dense_labels(action, points, pivot)
  return jnp.where(tool_mask(classes, mask)[:, None], dense, 0.0)
