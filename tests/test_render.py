"""Pour pictures: geometry helpers against brute-force properties; a tiny end-to-end render."""

import imageio.v2 as imageio
import numpy as np
import pytest

from dense6d_jax import viz
from dense6d_jax.viz import pour
from experiments import render

# 32-particle config, no settling, 2 policy steps of 2 simulator steps: seconds of simulation.
_TINY = dict(water_dim_range=(2, 2), num_particles=32, settle_steps=0, action_repeat=2)


def _rotation(rng):
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  return q * np.linalg.det(q)


def test_box_corners_are_the_signed_half_extents_in_the_box_frame():
  rng = np.random.default_rng(0)
  for _ in range(5):
    c, rot, half = rng.normal(size=3), _rotation(rng), rng.uniform(0.01, 0.3, size=3)
    local = (pour.box_corners(c, rot, half) - c) @ rot  # R^T (corner - c), row-wise
    expect = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    np.testing.assert_allclose(local, expect, atol=1e-12)


def test_face_indices_are_the_six_faces():
  # each face: 4 corners sharing one sign along exactly one axis
  for face in pour._FACES:
    signs = pour._SIGNS[list(face)]
    fixed = [a for a in range(3) if len(set(signs[:, a])) == 1]
    assert len(fixed) == 1
  sides = set()
  for face in pour._FACES:
    signs = pour._SIGNS[list(face)]
    sides |= {(a, float(signs[0, a])) for a in range(3) if len(set(signs[:, a])) == 1}
  assert len(sides) == 6


def test_hull_contains_every_point_and_its_vertices_are_input_points():
  rng = np.random.default_rng(1)
  pts = rng.normal(size=(40, 2))
  hull = pour._hull_2d(pts)
  for i in range(len(hull)):  # counter-clockwise: every point on the left of (or on) every edge
    a, b = hull[i], hull[(i + 1) % len(hull)]
    cross = (b[0] - a[0]) * (pts[:, 1] - a[1]) - (b[1] - a[1]) * (pts[:, 0] - a[0])
    assert np.all(cross >= -1e-9)
  assert all(np.min(np.linalg.norm(pts - v, axis=1)) < 1e-8 for v in hull)
  # brute force: a point is a hull vertex iff it is outside the hull of the others (check the extremes)
  for d in rng.normal(size=(8, 2)):
    extreme = pts[np.argmax(pts @ d)]
    assert np.min(np.linalg.norm(hull - extreme, axis=1)) < 1e-8


@pytest.fixture(scope="module")
def tiny_render(tmp_path_factory):
  out = tmp_path_factory.mktemp("render")
  summary = render.render(str(out / "pour.gif"), particles="small", seed=3, steps=2, stride=1,
                          still=str(out / "still.png"), still_step=1, frames_dir=str(out / "frames"),
                          env_overrides=_TINY, log=lambda *_: None)
  return out, summary


@pytest.mark.slow
def test_tiny_render_writes_a_valid_gif_and_png(tiny_render):
  out, summary = tiny_render
  frames = imageio.mimread(str(out / "pour.gif"))
  assert len(frames) == summary["frames"] == 3  # reset state + 2 policy steps
  assert len({f.shape[:2] for f in frames}) == 1
  still = imageio.imread(str(out / "still.png"))
  assert still.ndim == 3 and still.shape[2] in (3, 4) and still.dtype == np.uint8
  assert len(list((out / "frames").glob("frame_*.png"))) == 3
  assert not list(out.glob(".tmp_*"))  # atomic writes leave no temporaries
  # the particles are drawn: the pouring-box colour is in the picture (all water starts in the box)
  blue = np.array([0x1F, 0x5F, 0xBF])
  assert np.any(np.all(np.abs(still[..., :3].astype(int) - blue) <= 8, axis=-1))


@pytest.mark.slow
def test_recorded_regions_agree_with_the_env_metrics(tiny_render):
  rec = tiny_render[1]["recording"]
  n = rec["valid"].sum()
  assert rec["pos"].shape == (3, 32, 3) and rec["wall_center"].shape[:2] == (3, 11)
  for t in range(3):
    region = rec["region"][t][rec["valid"]]
    np.testing.assert_allclose(np.sum(region == 1) / n, rec["performance"][t], atol=1e-6)
    np.testing.assert_allclose(np.sum(region == 2) / n, rec["spilled"][t], atol=1e-6)
    np.testing.assert_allclose(np.sum(region == 0) / n, rec["in_tool"][t], atol=1e-6)
  np.testing.assert_array_equal(rec["step"], [0, 1, 2])
  with pytest.raises(ValueError, match="frame 3 out of range"):
    viz.draw_frame(rec, 3)


def test_still_is_the_first_frame_with_less_than_70_percent_left():
  rec = {"in_tool": np.array([1.0, 0.9, 0.65, 0.2, 0.0]), "pos": np.zeros((5, 1, 3))}
  assert render.choose_still(rec) == 2
  rec["in_tool"] = np.ones(5)
  assert render.choose_still(rec) == 4  # never poured: the last frame


def test_bad_paths_and_presets_are_named(tmp_path):
  with pytest.raises(ValueError, match="must end in .gif or .mp4"):
    render.render(str(tmp_path / "x.avi"))
  with pytest.raises(ValueError, match="unknown particle preset 'huge'"):
    render.render(str(tmp_path / "x.gif"), particles="huge")
  with pytest.raises(ValueError, match="--still must end in .png"):
    render.render(str(tmp_path / "x.gif"), still=str(tmp_path / "s.jpg"))
  with pytest.raises(ValueError, match="no frames"):
    viz.write_gif(str(tmp_path / "x.gif"), [])
  with pytest.raises(ValueError, match="not of the form key=value"):
    render.overrides_lib.parse("settle_steps")


def _fake_optimizer_record(d, actions):
  """A directory as experiments.optimize_pour writes it: record.json (env overrides, validation seeds) and
  actions.npz (every iterate's actions, (K + 1, B, T, 6))."""
  import json
  d.mkdir(parents=True, exist_ok=True)
  env = {**_TINY, "water_dim_range": list(_TINY["water_dim_range"])}
  (d / "record.json").write_text(json.dumps({"env": env, "validation_seeds": [3000000 + i
                                                                              for i in range(actions.shape[1])]}))
  np.savez_compressed(d / "actions.npz", actions=actions)
  return d


@pytest.mark.slow
def test_optimized_iterate_is_replayed_open_loop(tmp_path):
  import jax
  from dense6d_jax.data import collect, dataset
  acts = np.zeros((2, 1, 2, 6), np.float32)
  acts[1, 0, :, 0] = [0.01, -0.004]   # iterate 1: +x then -x (m per policy step), small enough to be accepted
  acts[1, 0, :, 2] = [0.006, 0.006]
  d = _fake_optimizer_record(tmp_path / "opt", acts)
  env, params, policy, title, steps = render.optimized_episode(str(d), config=0, iterate=-1)
  assert steps == 2 and "iterate 1/1" in title and "3000000" in title
  rec = viz.record_pour(env, params, steps, policy=policy)
  # The same actions stepped one by one on the configuration sampled from the record's validation seed.
  flat = collect.sample_configurations(env, np.asarray([3000000], np.int32))
  p = jax.tree.map(lambda x: x[0], dataset.unflatten_params(env, flat, "test"))
  state = env.reset_from_params(p)
  pivots = [np.asarray(env.tool_pose(state)[0])]
  for t in range(2):
    state = env.step(state, acts[1, 0, t])
    pivots.append(np.asarray(env.tool_pose(state)[0]))
  np.testing.assert_allclose(rec["pivot"], np.stack(pivots), atol=1e-6)
  assert abs(rec["pivot"][1, 0] - rec["pivot"][0, 0] - 0.01) < 1e-5  # the move was taken, not refused


def test_a_bad_optimized_record_or_index_is_named(tmp_path):
  d = _fake_optimizer_record(tmp_path / "opt", np.zeros((2, 1, 2, 6), np.float32))
  with pytest.raises(ValueError, match="--config"):
    render.optimized_episode(str(d), config=1, iterate=0)
  with pytest.raises(ValueError, match="--iterate"):
    render.optimized_episode(str(d), config=0, iterate=2)
  with pytest.raises(ValueError, match="no record.json"):
    render.optimized_episode(str(tmp_path / "absent"), config=0, iterate=0)
  two = _fake_optimizer_record(tmp_path / "two", np.zeros((2, 3, 2, 6), np.float32))
  (two / "record.json").write_text('{"env": {}, "validation_seeds": [1, 2]}')
  with pytest.raises(ValueError, match="several starts"):
    render.optimized_episode(str(two), config=0, iterate=0)
  # With the record's rows (one per sequence), --config picks a sequence and its configuration's seed.
  (two / "record.json").write_text('{"env": {}, "validation_seeds": [1, 2], "rows": [{"seed": 1}, {"seed": 2}, '
                                   '{"seed": 1}]}')
  assert "validation seed 2" in render.optimized_episode(str(two), config=1, iterate=0)[3]
  with pytest.raises(ValueError, match="--config"):
    render.optimized_episode(str(two), config=3, iterate=0)
