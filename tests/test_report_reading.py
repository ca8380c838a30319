"""report.reading: a run's reading of the paper, "paper-literal" or ours with each difference named.

The reference is the paper's protocol as REFERENCE.md §2-3 states it, transcribed below field by field; the
presets are checked against it through the objects the trainer builds, so "paper-literal" is not the paper
preset compared with itself.
"""

import pytest

from dense6d_jax import heads
from dense6d_jax.report import reading
from dense6d_jax.train import config as config_lib, step as step_lib
from dense6d_jax.train._model import build_model

# The heads' rules as the paper states them: ToolFlowNet's consistency weight lambda = 0.1; SFP-Single trains
# and reads the fake point 0 (Eq. 1); RP-Dense, SFP-Dense and LWP-Dense supervise all N points (Eq. 2-3),
# RP-Dense reads a random one of them, SFP-Dense point 0, LWP-Dense the arg-max of its unnormalised weights.
PAPER_HEADS = {
    "flow": dict(consistency_weight=0.1),
    "sfp_single": dict(train_on="pivot", select="pivot"),
    "rp_dense": dict(train_on="dense", select="random", dense_points="all"),
    "sfp_dense": dict(train_on="dense", select="pivot", dense_points="all"),
    "lwp_dense": dict(mode="paper", weighting="literal", dense_points="all"),
}
# torch_geometric's fps(random_start=True), called in every forward pass: a random start, drawn every update.
PAPER_FPS = dict(fps_start="random", fps_redraw="step")
# PourWater6D with its tilted start; SoftGym's demonstrator, clean demos, seen through the depth camera; no
# parameter average.
PAPER_DATA = dict(demo_style="default", action_noise=0.0, rotation_noise=0.0, init_lift_max=0.0,
                  observation="camera")
PAPER_OVERRIDES = ([f"backbone_overrides.{k}={v}" for k, v in PAPER_FPS.items()]
                   + [f"data.{k}={v!r}" for k, v in PAPER_DATA.items()]
                   + ["data.env.dof=6", "data.env.initial_pose=auto", "ema_decay=0.0"])


def _reads_as_the_paper(cfg):
  """`cfg`'s reading fields, through what the trainer builds, against the transcription above."""
  head = heads.get(cfg.head, **dict(cfg.head_options))
  for name, want in PAPER_HEADS[cfg.head].items():
    assert getattr(head, name) == want, (cfg.head, name)
  bb = build_model(cfg).backbone_config
  assert {k: getattr(bb, k) for k in PAPER_FPS} == PAPER_FPS
  assert step_lib.redraws_fps(build_model(cfg))  # the trainer draws new starts in every update
  assert cfg.data.env.dof == 6 and cfg.data.env.start_tilted()
  assert {k: getattr(cfg.data, k) for k in PAPER_DATA} == PAPER_DATA
  assert cfg.ema_decay == 0.0


@pytest.mark.parametrize("preset", ["paper", "quick"])
def test_the_presets_read_the_paper_literally(preset):
  for head in PAPER_HEADS:
    cfg = config_lib.apply_overrides(config_lib.get_preset(preset), [f"head={head}"])
    _reads_as_the_paper(cfg)
    assert reading.reading(cfg) == "paper-literal", head


def test_the_paper_s_fields_set_on_the_test_preset_read_literally():
  # The test preset differs in three reading fields; set from the transcription, it reads as the paper.
  test = config_lib.get_preset("test")
  assert reading.reading(test) == "ours: fps_start=fixed, dof=3, observation=surface"
  for head in PAPER_HEADS:
    cfg = config_lib.apply_overrides(test, [f"head={head}", *PAPER_OVERRIDES])
    _reads_as_the_paper(cfg)
    assert reading.reading(cfg) == "paper-literal", head


@pytest.mark.parametrize("sets, want", [
    (["head=lwp_dense", "head_options.weighting=softmax"], ["weighting=softmax"]),
    (["head=rp_dense", "head_options.dense_points=tool"], ["dense_points=tool"]),
    (["backbone_overrides.fps_start=fixed"], ["fps_start=fixed"]),
    # Starts drawn once per stored sample are not torch_geometric's per-pass draw; with a fixed start there
    # is nothing to redraw, so only the start is named.
    (["backbone_overrides.fps_redraw=sample"], ["fps_redraw=sample"]),
    (["backbone_overrides.fps_start=fixed", "backbone_overrides.fps_redraw=sample"], ["fps_start=fixed"]),
    (["data.env.dof=3"], ["dof=3"]),
    (["data.env.initial_pose=upright"], ["initial_pose=upright"]),
    (["data.demo_style=rise_first", "data.action_noise=0.005"], ["demo_style=rise_first", "action_noise=0.005"]),
    (["ema_decay=0.998"], ["ema_decay=0.998"]),
    (["data.observation=surface"], ["observation=surface"]),
    # Scale is not a reading: the quick preset's sizes, lr and dropout name no difference.
    (["lr=3e-4", "backbone_overrides.dropout=0.5", "data.num_demos=8", "epochs=3"], []),
])
def test_each_difference_is_named(sets, want):
  cfg = config_lib.apply_overrides(config_lib.get_preset("paper"), sets)
  assert reading.differences(cfg) == want
  assert reading.reading(cfg) == ("ours: " + ", ".join(want) if want else "paper-literal")


def test_a_quick_run_with_starts_drawn_once_per_sample_is_not_literal():
  cfg = config_lib.apply_overrides(config_lib.get_preset("quick"), ["backbone_overrides.fps_redraw=sample"])
  assert not step_lib.redraws_fps(build_model(cfg))  # the trainer uses the stored samples' starts
  assert reading.reading(cfg) == "ours: fps_redraw=sample"
