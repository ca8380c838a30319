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
  with pytest.raises(ValueError, match="--optimized and --run each choose the episode"):
    render.render(str(tmp_path / "x.gif"), optimized=str(tmp_path), run=str(tmp_path))
  with pytest.raises(ValueError, match="--demonstrator needs --run"):
    render.render(str(tmp_path / "x.gif"), demonstrator=True)
  with pytest.raises(Exception, match="holds no checkpoint"):
    render.render(str(tmp_path / "x.gif"), run=str(tmp_path / "none"))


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


# --- the observation figure (viz.observation): the figure's data against observe() and float64 references ---


def _open_box(size, wall):
  """(center (5, 3), half (5, 3)) of an open-top box's floor and four walls, its floor centre at the origin:
  the env's layout (``_geometry.box_layout``), float64."""
  import jax.numpy as jnp
  from dense6d_jax.envs.pour_water import _geometry
  return tuple(np.asarray(a, np.float64) for a in _geometry.box_layout(jnp.asarray(size, jnp.float32),
                                                                      jnp.float32(wall)))


def _recording(tilt=0.0, num_water=60, seed=0):
  """A one-frame recording in ``viz.record_pour``'s layout: ground, the target box at x = 0.45, the pouring
  box at the origin tilted by ``tilt`` about y with ``num_water`` particles inside it (two invalid slots)."""
  from dense6d_jax import sim
  rng = np.random.default_rng(seed)
  tc, th = _open_box([0.17, 0.17, 0.12], 0.02)
  gc, gh = _open_box([0.14, 0.14, 0.16], 0.009)
  c, s = np.cos(tilt), np.sin(tilt)
  r = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
  pivot = np.array([0.0, 0.0, 0.03])
  center = np.concatenate([[[0.75, 0.0, -0.1]], gc + [0.45, 0.0, 0.0045], tc @ r.T + pivot])
  rot = np.stack([np.eye(3)] * 6 + [r] * 5)
  half = np.concatenate([[[2.0, 1.2, 0.1]], gh, th])
  owner = np.array([sim.OWNER_GROUND] + [sim.OWNER_TARGET] * 5 + [sim.OWNER_TOOL] * 5, np.int32)
  local = rng.uniform([-0.06, -0.06, 0.025], [0.06, 0.06, 0.1], size=(num_water, 3))  # inside the pouring box
  valid = np.ones(num_water, bool)
  valid[-2:] = False
  f = lambda a: np.asarray(a, np.float32)[None]  # noqa: E731 (one frame)
  return dict(pos=f(local @ r.T + pivot), valid=valid, wall_center=f(center), wall_rot=f(rot), wall_half=f(half)[0],
              wall_owner=owner, wall_valid=np.ones(len(owner), bool), pivot=f(pivot), tool_rot=f(r),
              step=np.zeros(1, np.int32), performance=np.zeros(1, np.float32), in_tool=np.ones(1, np.float32),
              spilled=np.zeros(1, np.float32))


def _hidden_brute_force(points, origin, center, rot, half, samples=20_000):
  """float64: does the open segment from ``origin`` to each point pass through a box? Sampled densely
  (0.1 mm steps on these ~2 m segments; the walls are >= 9 mm thick)."""
  t = (np.arange(1, samples) / samples)[:, None, None]  # (S, 1, 1)
  out = []
  for p in np.asarray(points, np.float64):
    x = origin + t * (p - origin)  # (S, 1, 3)
    local = np.einsum("bji,sbj->sbi", rot, x - center)  # R^T (x - c), (S, B, 3)
    out.append(bool(np.any(np.all(np.abs(local) <= half, axis=-1))))
  return np.array(out)


@pytest.mark.parametrize("tilt", [0.0, 1.2])
def test_water_behind_walls_matches_a_sampled_segment_test(tilt):
  from dense6d_jax.data import camera as camera_lib
  from dense6d_jax.viz import observation as obs_viz
  rec = _recording(tilt, num_water=80)
  cam = camera_lib.Camera(width=16, height=16)
  walls = obs_viz.RecordedScene(rec).walls(0)
  pts = rec["pos"][0]
  got = obs_viz.water_behind_walls(pts, walls, cam)
  want = _hidden_brute_force(pts, cam.position(), rec["wall_center"][0].astype(np.float64),
                             rec["wall_rot"][0].astype(np.float64), rec["wall_half"].astype(np.float64))
  np.testing.assert_array_equal(got, want)
  assert 0 < want.sum() < len(want)  # both kinds occur: the test tells them apart


def test_figure_counts_are_the_cameras_pixels_and_the_particles():
  # N above the candidates: every box pixel and valid particle is in the cloud, the rest masked
  import jax
  from dense6d_jax.data import camera as camera_lib
  from dense6d_jax.data import observation as obs_lib
  from dense6d_jax.viz import observation as obs_viz
  rec = _recording(0.3)
  cam = camera_lib.Camera(width=64, height=64)
  obs = obs_viz.observe_frame(rec, 0, jax.random.key(7), num_points=3000, observation="camera",
                              camera=cam)
  images = viz.camera_images(rec, cam)
  summary, hidden = obs_viz.frame_summary(rec, 0, obs, images)
  seg = images["segmentation"][0]
  n_tool, n_target = int(np.sum(seg == camera_lib.PIXEL_TOOL)), int(np.sum(seg == camera_lib.PIXEL_TARGET))
  assert n_tool > 50 and n_target > 20
  assert (summary["tool"], summary["target"], summary["water"]) == (n_tool, n_target, 58)
  assert (summary["tool_pixels"], summary["target_pixels"], summary["particles"]) == (n_tool, n_target, 58)
  assert summary["masked"] == 2999 - n_tool - n_target - 58 and summary["pivot"] == 1
  # the cloud's water is every valid particle; its tool points are the back-projected tool pixels
  water = obs["points"][1:][obs["mask"][1:] & (obs["classes"][1:, obs_lib.WATER] > 0.5)]
  np.testing.assert_allclose(np.sort(water, axis=0), np.sort(rec["pos"][0][rec["valid"]], axis=0), atol=0)
  tool = obs["points"][1:][obs["mask"][1:] & (obs["classes"][1:, obs_lib.TOOL] > 0.5)]
  pix = np.asarray(camera_lib.backproject(cam, images["depth"][0]))[seg == camera_lib.PIXEL_TOOL]
  np.testing.assert_allclose(np.sort(tool, axis=0), np.sort(pix, axis=0), atol=1e-6)
  np.testing.assert_array_equal(obs["points"][0], rec["pivot"][0])
  every = _hidden_brute_force(rec["pos"][0][rec["valid"]], cam.position(), rec["wall_center"][0].astype(np.float64),
                              rec["wall_rot"][0].astype(np.float64), rec["wall_half"].astype(np.float64))
  assert summary["particles_hidden"] == every.sum() and summary["water_hidden"] == hidden.sum() == every.sum()


def test_the_cloud_panel_plots_the_observations_points_by_class():
  import jax
  from matplotlib.figure import Figure
  from dense6d_jax.data import camera as camera_lib
  from dense6d_jax.data import observation as obs_lib
  from dense6d_jax.viz import observation as obs_viz
  rec = _recording(0.0)
  cam = camera_lib.Camera(width=64, height=64)
  obs = obs_viz.observe_frame(rec, 0, jax.random.key(3), num_points=150, observation="camera",
                              camera=cam)  # fewer slots than candidates: a subsample
  summary, hidden = obs_viz.frame_summary(rec, 0, obs, viz.camera_images(rec, cam))
  assert summary["masked"] == 0 and 0 < summary["water_hidden"] < summary["water"]
  ax = Figure().add_subplot(projection="3d")
  lo, hi = obs_viz.cloud_limits([obs])
  obs_viz._cloud_panel(ax, obs, hidden, lo, hi, summary, 2.0)
  plotted = {c.get_label().split(" (")[0]: np.stack(c._offsets3d, axis=-1) for c in ax.collections}
  pts, cls, mask = obs["points"], obs["classes"], obs["mask"]
  is_water = mask & (cls[:, obs_lib.WATER] > 0.5)
  is_water[0] = False
  behind = np.zeros_like(is_water)
  behind[np.flatnonzero(is_water)] = hidden
  want = {"tool": mask & (cls[:, obs_lib.TOOL] > 0.5), "target": mask & (cls[:, obs_lib.TARGET] > 0.5),
          "water, in the camera's view": is_water & ~behind, "water, behind a box wall": behind}
  want["tool"][0] = False  # the pivot is drawn apart
  for name, sel in want.items():
    np.testing.assert_array_equal(plotted[name], pts[sel], err_msg=name)
  np.testing.assert_array_equal(plotted["pivot"].reshape(3), pts[0])
  assert sum(len(v) for v in plotted.values()) == 150
  # the hidden flags are the brute force's of the plotted water points
  want_hidden = _hidden_brute_force(pts[is_water], cam.position(), rec["wall_center"][0].astype(np.float64),
                                    rec["wall_rot"][0].astype(np.float64), rec["wall_half"].astype(np.float64))
  np.testing.assert_array_equal(hidden, want_hidden)


def test_observation_figure_takes_validation_configurations_only(tmp_path):
  from dense6d_jax import envs
  from dense6d_jax.data import collect
  env = envs.make("pour_water", collect.PRESETS["paper"].env, **_TINY)
  with pytest.raises(ValueError, match=r"validation configuration in \[0, 25\)"):
    render.validation_episode(env, 25)  # past the validation split's 25 (the held-out ones are elsewhere)
  with pytest.raises(ValueError, match="must end in .png"):
    render.observation_figure(str(tmp_path / "o.jpg"))
  with pytest.raises(ValueError, match="--step must be >= 1"):
    render.observation_figure(str(tmp_path / "o.png"), step=0)
  with pytest.raises(ValueError, match="unknown particle preset"):
    render.observation_figure(str(tmp_path / "o.png"), particles="huge")


@pytest.mark.slow
def test_observation_figure_shows_observe_of_the_validation_episode(tmp_path):
  # the figure's clouds are observe() of the env states a demo of validation seed 3e6 passes through, with
  # the demo's observation keys (data.collect: k_params, k_obs = split(key(seed)), step t: fold_in(k_obs, t))
  import jax
  from dense6d_jax import envs
  from dense6d_jax.data import camera as camera_lib
  from dense6d_jax.data import collect, dataset
  from dense6d_jax.data import observation as obs_lib
  from dense6d_jax.envs.pour_water import demonstrator
  from dense6d_jax.viz import observation as obs_viz
  out = render.observation_figure(str(tmp_path / "obs.png"), particles="small", config=0, step=1,
                                  env_overrides=_TINY, dpi=30, log=lambda *_: None)
  assert out["seed"] == 3_000_000 and out["frames"] == [0, 1]
  image = imageio.imread(str(tmp_path / "obs.png"))
  assert image.shape[:2] == out["image_shape"][:2] == (330, 480)
  paper = collect.PRESETS["paper"]
  env = envs.make("pour_water", paper.env, **{**render.PARTICLES["small"], **_TINY})
  assert env.config.dof == 6
  flat = collect.sample_configurations(env, np.asarray([3_000_000], np.int32))
  # jitted as record_pour's scan is (op-by-op, the unsettled tiny water's first step differs by centimetres)
  state = jax.jit(env.reset_from_params)(jax.tree.map(lambda x: x[0], dataset.unflatten_params(env, flat, "test")))
  k_obs = jax.random.split(jax.random.key(3_000_000))[1]
  states = [state, jax.jit(lambda s: env.step(s, demonstrator.act(s, demonstrator.init(s))[0]))(state)]
  for t, (st, got) in enumerate(zip(states, out["observations"])):
    want = obs_lib.observe(env, st, jax.random.fold_in(k_obs, t), 2000, observation="camera",
                           camera=camera_lib.Camera())
    np.testing.assert_array_equal(got["mask"], want.mask)
    np.testing.assert_array_equal(got["classes"], want.classes)
    np.testing.assert_allclose(got["points"], want.points, rtol=0, atol=1e-6)
    counts = out["counts"][t]
    assert {k: counts[k] for k in ("pivot", "tool", "target", "water", "masked")} == obs_viz.observation_counts(got)
    assert counts["particles"] == int(np.asarray(env.water(st)[1]).sum()) and counts["step"] == t
