"""report.reading: a run's reading of the paper, "paper-literal" or ours with each difference named."""

import pytest

from dense6d_jax.report import reading
from dense6d_jax.train import config as config_lib


@pytest.mark.parametrize("preset", ["paper", "quick"])
def test_the_presets_read_the_paper_literally(preset):
  for head in ("flow", "sfp_single", "rp_dense", "sfp_dense", "lwp_dense"):
    cfg = config_lib.apply_overrides(config_lib.get_preset(preset), [f"head={head}"])
    assert reading.reading(cfg) == "paper-literal", head


@pytest.mark.parametrize("sets, want", [
    (["head=lwp_dense", "head_options.weighting=softmax"], ["weighting=softmax"]),
    (["head=rp_dense", "head_options.dense_points=tool"], ["dense_points=tool"]),
    (["backbone_overrides.fps_start=fixed"], ["fps_start=fixed"]),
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
