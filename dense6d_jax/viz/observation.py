"""The policy's input, drawn: the segmented point cloud of ``data.observation.observe`` beside the camera's images.

``observe_frame(rec, t, key, ...)`` computes the observation of frame ``t`` of a ``record_pour`` recording
with ``observe`` itself, through ``RecordedScene`` (the recording's walls, water and pouring-box pose behind the
three env methods ``observe`` reads), so the cloud is the one the env state of that frame gives.
``water_behind_walls`` says which water points a camera could not see (the line of sight from the camera
centre crosses a box); the observation keeps them, as the water is taken from the particles, not the image.
``observation_counts`` counts an observation's points per class; ``draw_observation_figure`` draws one row per
frame: the cloud in 3D coloured by class (pivot marked, water behind the walls apart), the depth image and
the segmentation image (``viz.camera.draw_camera_panels``).
"""

from __future__ import annotations

import numpy as np

from dense6d_jax import sim
from dense6d_jax.data import camera as camera_lib
from dense6d_jax.data import observation as obs_lib
from dense6d_jax.viz import camera as camera_viz

CLASS_NAMES = ("tool", "target", "water")
# tool and target as in the segmentation image; water dark blue, the water a camera would not see magenta
_CLASS_COLOURS = ((0.8, 0.5, 0.3), (0.3, 0.6, 0.8), "#1f3f9f")
_HIDDEN_COLOUR = "#d62790"


class RecordedScene:
  """``env.walls``, ``env.water`` and ``env.tool_pose`` of a ``record_pour`` recording: the "state" is a frame
  index ``t``. What ``data.observation.observe`` needs of an env (its docstring names these three)."""

  def __init__(self, rec: dict):
    self.rec = rec

  def walls(self, t: int) -> sim.Walls:
    r = self.rec
    return sim.Walls(center=r["wall_center"][t], rot=r["wall_rot"][t], half_size=r["wall_half"],
                     owner=r["wall_owner"], valid=r["wall_valid"])

  def water(self, t: int):
    return self.rec["pos"][t], self.rec["valid"]

  def tool_pose(self, t: int):
    return self.rec["pivot"][t], self.rec["tool_rot"][t]


def observe_frame(rec: dict, t: int, key, **observe_kwargs) -> dict:
  """``observe`` of frame ``t`` of a recording: ``{"points": (N, 3), "classes": (N, 3), "mask": (N,)}`` NumPy.

  ``observe_kwargs``: ``observe``'s ``num_points``, ``observation``, ``camera``, ``points_per_wall``."""
  if not 0 <= t < rec["pos"].shape[0]:
    raise ValueError(f"observe_frame: frame {t} out of range [0, {rec['pos'].shape[0]})")
  o = obs_lib.observe(RecordedScene(rec), t, key, **observe_kwargs)
  return {"points": np.asarray(o.points), "classes": np.asarray(o.classes), "mask": np.asarray(o.mask)}


def observation_counts(obs: dict) -> dict:
  """Points per class of an observation, the pivot (point 0, class tool) apart:
  ``{"pivot": 1, "tool": ..., "target": ..., "water": ..., "masked": ...}`` (they sum to N)."""
  cls, mask = np.asarray(obs["classes"])[1:], np.asarray(obs["mask"])[1:]
  out = {"pivot": 1}
  for k, name in enumerate(CLASS_NAMES):
    out[name] = int(np.sum(mask & (cls[:, k] > 0.5)))
  out["masked"] = int(np.sum(~mask))
  return out


def water_behind_walls(points: np.ndarray, walls: sim.Walls, camera: camera_lib.Camera) -> np.ndarray:
  """``(n,) bool``: the segment from the camera centre to each point crosses a valid box (tool, target or
  ground: what the depth image shows in front of it), so a camera would not see the point."""
  import jax.numpy as jnp
  origin = np.asarray(camera.position(), np.float32)
  dirs = np.asarray(points, np.float32) - origin  # a box entered at t < 1 lies in front of the point
  if dirs.shape[0] == 0:
    return np.zeros((0,), bool)
  t = np.asarray(camera_lib.ray_box_distance(jnp.asarray(origin), jnp.asarray(dirs), jnp.asarray(walls.center),
                                             jnp.asarray(walls.rot), jnp.asarray(walls.half_size)))  # (n, B)
  in_front = (t < 1.0 - 1e-6) & np.asarray(walls.valid, bool)[None, :]
  return in_front.any(axis=1)


def _water_slots(obs: dict) -> np.ndarray:
  """``(N - 1,) bool``: the real water points among slots 1..N-1."""
  return obs["mask"][1:] & (obs["classes"][1:, obs_lib.WATER] > 0.5)


def frame_summary(rec: dict, t: int, obs: dict, images: dict) -> tuple[dict, np.ndarray]:
  """What row ``t`` of the figure states: ``observation_counts`` of frame ``t``'s observation; the candidates
  it drew from (``tool_pixels``, ``target_pixels``: the segmentation's box pixels in ``images``, i.e.
  ``viz.camera_images(rec, camera)``; ``particles``: the valid particles); ``water_hidden``: how many of its
  water points a camera would not see (``water_behind_walls``), ``particles_hidden`` the same of every
  particle; and the frame's step and metrics. Also that per-point ``(water points,) bool``, in slot order."""
  cam = images["camera"]
  walls = RecordedScene(rec).walls(t)
  seg = np.asarray(images["segmentation"][t])
  hidden = water_behind_walls(obs["points"][1:][_water_slots(obs)], walls, cam)
  every = water_behind_walls(rec["pos"][t][rec["valid"]], walls, cam)
  return {**observation_counts(obs), "water_hidden": int(hidden.sum()),
          "tool_pixels": int(np.sum(seg == camera_lib.PIXEL_TOOL)),
          "target_pixels": int(np.sum(seg == camera_lib.PIXEL_TARGET)),
          "particles": int(rec["valid"].sum()), "particles_hidden": int(every.sum()),
          "step": int(rec["step"][t]), "performance": float(rec["performance"][t]),
          "in_tool": float(rec["in_tool"][t])}, hidden


def _cloud_panel(ax, obs: dict, hidden: np.ndarray, lo: np.ndarray, hi: np.ndarray, summary: dict,
                 point_size: float) -> None:
  """The cloud in 3D on ``ax``: one colour per class, the water a camera would not see apart, the pivot as a
  black star; equal axes over ``lo``..``hi``."""
  pts, cls, mask = obs["points"][1:], obs["classes"][1:], obs["mask"][1:]
  for k, name in enumerate(CLASS_NAMES):
    sel = mask & (cls[:, k] > 0.5)
    if k == obs_lib.WATER:  # hidden: one entry per water slot, in slot order
      seen = sel.copy()
      seen[sel] = ~hidden
      behind = sel & ~seen
      for part, colour, label in ((seen, _CLASS_COLOURS[k], "water, in the camera's view"),
                                  (behind, _HIDDEN_COLOUR, "water, behind a box wall")):
        ax.scatter(*pts[part].T, s=point_size, lw=0, c=colour, depthshade=False, label=f"{label} ({int(part.sum())})")
    else:
      ax.scatter(*pts[sel].T, s=point_size, lw=0, c=[_CLASS_COLOURS[k]], depthshade=False,
                 label=f"{name} ({int(sel.sum())})")
  ax.scatter(*obs["points"][0], s=80, marker="*", c="k", depthshade=False, label="pivot (point 0)")
  ax.set_xlim(lo[0], hi[0])
  ax.set_ylim(lo[1], hi[1])
  ax.set_zlim(lo[2], hi[2])
  ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-3)), zoom=1.25)
  ax.view_init(elev=24, azim=-62)
  for label, axis in (("x (m)", ax.xaxis), ("y (m)", ax.yaxis), ("z (m)", ax.zaxis)):
    axis.set_label_text(label, fontsize=7)
  ax.tick_params(labelsize=6, pad=0)

  def pct(k, n):
    return f"{summary[k]} of {summary[n]} ({100 * summary[k] / max(summary[n], 1):.0f}%)"

  ax.set_title(f"step {summary['step']}: performance {summary['performance']:.2f}, in pouring box "
               f"{summary['in_tool']:.2f}\nobservation, N = {len(obs['mask'])}: pivot + tool {summary['tool']} "
               f"(of {summary['tool_pixels']} px), target {summary['target']} (of {summary['target_pixels']} px), "
               f"water {summary['water']} (of {summary['particles']})"
               + (f", {summary['masked']} masked" if summary["masked"] else "")
               + f"\nwater behind a box (unseen by the camera, kept): {pct('water_hidden', 'water')}; "
               f"of all particles {pct('particles_hidden', 'particles')}", fontsize=8.5)
  legend = ax.legend(loc="upper left", fontsize=7, frameon=False, bbox_to_anchor=(0.0, 0.97))
  *points, pivot = legend.legend_handles
  for handle in points:
    handle.set_sizes([14])
  pivot.set_sizes([60])


def cloud_limits(observations: list[dict], margin: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
  """(lo (3,), hi (3,)) over every real point of the observations, plus ``margin`` (m)."""
  pts = np.concatenate([o["points"][o["mask"]] for o in observations])
  return pts.min(0) - margin, pts.max(0) + margin


def draw_observation_figure(rec: dict, frames: list[int], observations: list[dict], images: dict, *,
                            title: str = "", dpi: int = 100, size=(16.0, 5.5), point_size: float = 2.5):
  """RGB image (H, W, 3) uint8: one row per frame of ``frames`` (frame indices of ``rec``), each the 3D cloud
  of its observation (``observe_frame``), the depth and the segmentation image of that frame (``images``:
  ``viz.camera_images(rec, camera)``, the observation's camera). ``size`` is one row's (width, height) in
  inches, so the image is ``(round(len(frames) * size[1] * dpi), round(size[0] * dpi))`` pixels.

  Returns ``(image, summaries)``: ``summaries[i]`` = ``frame_summary(...)[0]`` of ``frames[i]``, the counts the
  row's titles print."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  if len(frames) != len(observations) or not frames:
    raise ValueError(f"draw_observation_figure: {len(frames)} frames for {len(observations)} observations")
  rows = len(frames)
  fig = Figure(figsize=(size[0], size[1] * rows), dpi=dpi)
  FigureCanvasAgg(fig)
  # the suptitle's lines and the first row's three-line titles above its axes, in inches
  head = ((0.2 * (title.count("\n") + 1) if title else 0.0) + 0.7) / (size[1] * rows)
  if title:
    fig.suptitle(title, fontsize=10, y=1.0 - 0.05 / (size[1] * rows), va="top")
  grid = fig.add_gridspec(rows, 3, width_ratios=(1.8, 1.0, 1.0), left=0.01, right=0.985, bottom=0.02,
                          top=1.0 - head, wspace=0.2, hspace=0.25)
  lo, hi = cloud_limits(observations)
  summaries = []
  for r, (t, obs) in enumerate(zip(frames, observations)):
    s, hidden = frame_summary(rec, t, obs, images)
    summaries.append(s)
    _cloud_panel(fig.add_subplot(grid[r, 0], projection="3d"), obs, hidden, lo, hi, s, point_size)
    camera_viz.draw_camera_panels(fig.add_subplot(grid[r, 1]), fig.add_subplot(grid[r, 2]), images, t)
  fig.canvas.draw()
  return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy(), summaries
