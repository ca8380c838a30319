"""experiments.point_errors: the pivot's error against the rest of the cloud, against hand-computed values."""

import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import geometry, heads
from experiments import point_errors
from test_lwp_weights import N, _batch


@pytest.mark.parametrize("dense_points", ["all", "tool"])
def test_point_stats_match_hand_computed_values(dense_points):
  head = heads.get("rp_dense", dense_points=dense_points)
  batch = _batch()  # points 0-3 tool, 4-5 target, 6-7 water; point 7 invalid
  labels = head.normalizer.encode_dense(geometry.dense_labels(batch["action"][0], batch["points"][0],
                                                              batch["pivot"][0]))
  err = np.array([0.3, 0.5, 0.0, 0.0, 2.0, 0.0, 0.0, 9.0])  # translation x off by e_i network units at point i
  off = np.zeros((N, 6))
  off[:, 3] = err
  s = point_errors.point_stats(head, (labels + jnp.asarray(off, jnp.float32))[None], batch)
  on = np.arange(N) < (7 if dense_points == "all" else 4)
  np.testing.assert_allclose(s["e_pivot"][0], 0.3, rtol=1e-5)
  np.testing.assert_allclose(s["e_mean"][0], err[on].mean(), rtol=1e-5)
  np.testing.assert_allclose(s["percentile"][0], np.mean(err[on] < 0.3), rtol=1e-6)  # 4/7 or 2/4
  np.testing.assert_allclose(s["sfp_trans"][0], 0.3 * head.trans_scale, rtol=1e-4)
  np.testing.assert_allclose(s["rp_trans"][0], err[on].mean() * head.trans_scale, rtol=1e-4)
  np.testing.assert_allclose([s["sfp_rot"][0], s["rp_rot"][0]], 0.0, atol=1e-5)
  # the errors all lie along +x, so the mean action's error is the mean error (set) or the tool points' mean
  np.testing.assert_allclose(s["mean_trans"][0], err[on].mean() * head.trans_scale, rtol=1e-4)
  np.testing.assert_allclose(s["tool_mean_trans"][0], err[:4].mean() * head.trans_scale, rtol=1e-4)
  np.testing.assert_allclose([s["mean_rot"][0], s["tool_mean_rot"][0]], 0.0, atol=1e-5)
  # errors of both signs: the mean action cancels them, the random point's expectation does not
  off[:, 3] = np.where(np.arange(N) % 2, -1.0, 1.0) * (np.arange(N) < 4)
  s = point_errors.point_stats(head, (labels + jnp.asarray(off, jnp.float32))[None], batch)
  np.testing.assert_allclose(s["tool_mean_trans"][0], 0.0, atol=1e-6)
  np.testing.assert_allclose(s["rp_trans"][0], on[:4].sum() / on.sum() * head.trans_scale, rtol=1e-4)


def test_bad_workdir_names_the_problem(tmp_path, capsys):
  assert point_errors.main([f"--workdirs={tmp_path / 'none'}"]) == 1
  assert "error:" in capsys.readouterr().err
