"""Which reading of the paper a run is: "paper-literal", or ours with every difference named.

The reading is what the paper fixes beyond scale: the head's rule (its options against the registered
defaults, which are the paper's readings), the FPS start and when it is drawn, the task variant and its start
pose, the demonstrator and the perturbations of its demos, the observation (ToolFlowNet's depth camera), and
the optimiser's parameter average. Scale (demos, N, epochs, backbone sizes, learning rate, dropout) is the
table's config line, not a reading: a quick-scale row can be paper-literal in its reading while its scale is
not the paper's.
"""

from __future__ import annotations

import dataclasses

from dense6d_jax import heads
from dense6d_jax.train import config as config_lib
from dense6d_jax.train._model import build_model

# CollectConfig fields that change what the demos show (the paper: SoftGym's scripted demonstrator, clean, seen
# through the depth camera).
_DEMO_FIELDS = ("demo_style", "action_noise", "rotation_noise", "noise_phases", "init_lift_max", "observation")
# Env fields that change the task variant.
_TASK_FIELDS = ("dof", "initial_pose")


def differences(config: config_lib.TrainConfig) -> list[str]:
  """The reading's differences from the paper preset, one short `name=value` string each ([] = literal)."""
  paper = config_lib.get_preset("paper")
  out = []
  head, ref = heads.get(config.head, **dict(config.head_options)), heads.get(config.head)
  for f in dataclasses.fields(head):
    if getattr(head, f.name) != getattr(ref, f.name):
      out.append(f"{f.name}={getattr(head, f.name)}")
  # torch_geometric's random start is drawn in every forward pass: with a random start, training on starts
  # drawn once per stored sample (fps_redraw "sample") is another reading; a fixed start has nothing to redraw.
  bb, ref_bb = build_model(config).backbone_config, build_model(paper).backbone_config
  if bb.fps_start != ref_bb.fps_start:
    out.append(f"fps_start={bb.fps_start}")
  elif bb.fps_start == "random" and bb.fps_redraw != ref_bb.fps_redraw:
    out.append(f"fps_redraw={bb.fps_redraw}")
  for name in _TASK_FIELDS:
    if getattr(config.data.env, name) != getattr(paper.data.env, name):
      out.append(f"{name}={getattr(config.data.env, name)}")
  for name in _DEMO_FIELDS:
    if getattr(config.data, name) != getattr(paper.data, name):
      out.append(f"{name}={getattr(config.data, name)}")
  if config.ema_decay != paper.ema_decay:
    out.append(f"ema_decay={config.ema_decay:g}")
  return out


def reading(config: config_lib.TrainConfig) -> str:
  """ "paper-literal" or "ours: a=x, b=y" (the differences named)."""
  diffs = differences(config)
  return "ours: " + ", ".join(diffs) if diffs else "paper-literal"
