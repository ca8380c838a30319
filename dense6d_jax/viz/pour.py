"""Record a pour-water episode and draw its frames headless (matplotlib's Agg canvas, no OpenGL).

``record_pour`` runs one jitted ``lax.scan`` episode (the scripted demonstrator unless another policy is
given) and returns host NumPy arrays: particle positions and regions, every wall as an oriented box, and
the metrics, for the reset state and after every policy step. ``draw_frame`` turns one of those frames
into an RGB image: a side view (x-z, the pouring plane) and a 3/4 3D view, walls drawn from
``env.walls(state)`` (oriented boxes), particles coloured by region. World frame, z up, metres.
"""

from __future__ import annotations

import os
import tempfile
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax.envs.pour_water import demonstrator

REGION_NAMES = ("in pouring box", "in target", "spilled")
_REGION_COLOURS = ("#1f5fbf", "#2ca02c", "#d62728")
_OWNER_COLOURS = {0: (0.8, 0.5, 0.3), 1: (0.3, 0.6, 0.8), 2: (0.6, 0.6, 0.6)}
_OWNER_GROUND = 2

# corner k of a box has signs ((k >> 2) & 1, (k >> 1) & 1, k & 1) -> (-1, +1) along its x, y, z axes
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


def record_pour(env, params, num_steps: int | None = None,
                policy: tuple[Callable, Callable] | None = None) -> dict:
  """One episode from ``env.reset_from_params(params)`` (unbatched TaskParams).

  Args:
    env: a ``PourWater`` env. params: one TaskParams. num_steps: policy steps (default: episode length).
    policy: ``(act, init)`` with ``act(env_state, policy_state) -> (action (6,), policy_state)`` and
      ``init(env_state) -> policy_state``; default the scripted demonstrator.

  Returns a dict of NumPy arrays, T = num_steps + 1 frames (frame 0 = the reset state):
    pos (T, P, 3) m; region (T, P) int8 (0 pouring box, 1 target, 2 spilled; see REGION_NAMES);
    valid (P,) bool; wall_center (T, W, 3); wall_rot (T, W, 3, 3); wall_half (W, 3); wall_owner (W,);
    wall_valid (W,); pivot (T, 3), tool_rot (T, 3, 3) the pouring box pose (``env.tool_pose``);
    performance, spilled, in_tool (T,) float32 fractions; step (T,) int32 policy steps.
  """
  act, init = policy if policy is not None else (demonstrator.act, demonstrator.init)
  steps = env.config.episode_length if num_steps is None else int(num_steps)
  if steps < 0:
    raise ValueError(f"record_pour: num_steps must be >= 0, got {num_steps}")

  snap = lambda state: frame_arrays(env, state)  # noqa: E731

  @jax.jit
  def episode(params):
    state = env.reset_from_params(params)
    first = snap(state)

    def body(carry, _):
      st, ps = carry
      action, ps = act(st, ps)
      st = env.step(st, action)
      return (st, ps), snap(st)

    _, traj = jax.lax.scan(body, (state, init(state)), None, length=steps)
    traj = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, traj)
    return traj, scene_arrays(env, state)

  traj, static = jax.device_get(episode(params))
  return {**{k: np.asarray(v) for k, v in traj.items()}, **{k: np.asarray(v) for k, v in static.items()}}


SCENE_FIELDS = ("valid", "wall_half", "wall_owner", "wall_valid")  # the same in every frame of an episode


def frame_arrays(env, state) -> dict:
  """What one frame of a recording holds of an env state (traceable): particle positions and regions, the
  walls' poses, the pouring box's pose, the metrics and the policy step (``record_pour``'s per-frame keys)."""
  in_target, in_tool = env.water_in_boxes(state)
  region = jnp.where(in_tool, 0, jnp.where(in_target, 1, 2)).astype(jnp.int8)
  walls = env.walls(state)
  pos, _ = env.water(state)
  m = state.metrics
  pivot, rot = env.tool_pose(state)
  return dict(pos=pos, region=region, wall_center=walls.center, wall_rot=walls.rot, pivot=pivot,
              tool_rot=rot, performance=m["performance"], spilled=m["spilled"], in_tool=m["in_tool"],
              step=state.step)


def scene_arrays(env, state) -> dict:
  """A recording's per-episode keys (``SCENE_FIELDS``) of an env state (traceable): the valid particle slots
  and the walls' sizes, owners and valid slots."""
  walls = env.walls(state)
  return dict(valid=state.fluid.valid, wall_half=walls.half_size, wall_owner=walls.owner, wall_valid=walls.valid)


def snapshot(env, state) -> dict:
  """``frame_arrays`` and ``scene_arrays`` of one env state: the ``record`` of an evaluation's rollouts
  (``train.evaluate.rollout``) whose episodes ``recording`` turns into ``record_pour``'s layout."""
  return {**frame_arrays(env, state), **scene_arrays(env, state)}


def recording(frames: dict) -> dict:
  """``record_pour``'s dict (NumPy) of one episode from its ``snapshot`` frames (each leaf with a leading frame
  axis T): the per-frame keys as they are, each of ``SCENE_FIELDS`` from frame 0."""
  return {k: np.asarray(v[0] if k in SCENE_FIELDS else v) for k, v in frames.items()}


def box_corners(center, rot, half) -> np.ndarray:
  """(8, 3) corners of an oriented box: centre (3,), rotation (3, 3) (columns = box axes), half (3,)."""
  return np.asarray(center) + (_SIGNS * np.asarray(half)) @ np.asarray(rot).T


def _hull_2d(points: np.ndarray) -> np.ndarray:
  """Convex hull (counter-clockwise) of (n, 2) points, Andrew's monotone chain."""
  pts = sorted(map(tuple, np.asarray(points, np.float64)))
  if len(pts) <= 2:
    return np.asarray(pts)

  def half(seq):
    out = []
    for p in seq:
      while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                               - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
        out.pop()
      out.append(p)
    return out

  lower, upper = half(pts), half(reversed(pts))
  return np.asarray(lower[:-1] + upper[:-1])


def frame_limits(rec: dict, margin: float = 0.12, particles: bool = False) -> tuple[np.ndarray, np.ndarray]:
  """Fixed (lo (3,), hi (3,)) view bounds over a whole recording: every non-ground wall corner at every
  frame (and every valid particle if ``particles``), plus ``margin`` metres; z from just below the
  ground. Particles outside are not drawn; the legend still counts them."""
  pts = [rec["pos"][:, rec["valid"]].reshape(-1, 3)] if particles else []
  for w in np.flatnonzero(rec["wall_valid"] & (rec["wall_owner"] != _OWNER_GROUND)):
    for t in range(rec["pos"].shape[0]):
      pts.append(box_corners(rec["wall_center"][t, w], rec["wall_rot"][t, w], rec["wall_half"][w]))
  pts = np.concatenate(pts)
  pts = pts[np.all(np.isfinite(pts), axis=1)]
  lo, hi = pts.min(0) - margin, pts.max(0) + margin
  lo[2] = max(lo[2], -0.03)
  return lo, hi


def _walls_at(rec: dict, t: int) -> dict:
  """{wall index: (8, 3) corners} of frame ``t``'s valid walls but the ground."""
  walls = [w for w in np.flatnonzero(rec["wall_valid"]) if rec["wall_owner"][w] != _OWNER_GROUND]
  return {w: box_corners(rec["wall_center"][t, w], rec["wall_rot"][t, w], rec["wall_half"][w]) for w in walls}


def _water_at(rec: dict, t: int, lo, hi):
  """(positions (n, 3), regions (n,), inside the view (n,) bool) of frame ``t``'s valid particles."""
  num_frames = rec["pos"].shape[0]
  if not 0 <= t < num_frames:
    raise ValueError(f"draw_frame: frame {t} out of range [0, {num_frames})")
  pos = rec["pos"][t][rec["valid"]]
  return pos, rec["region"][t][rec["valid"]], np.all((pos >= lo) & (pos <= hi), axis=1)


def _side_view(ax, rec: dict, t: int, lo, hi, point_size: float, title: str | None = None,
               legend: bool = True) -> None:
  """Frame ``t`` on ``ax`` in x-z, the pouring plane: walls cut by y = 0 filled, the others outlined, the
  pouring box's up axis as an arrow from its floor centre, particles by region."""
  from matplotlib.patches import Polygon
  pos, region, shown = _water_at(rec, t, lo, hi)
  corners = _walls_at(rec, t)
  ax.axhspan(lo[2], 0.0, color=_OWNER_COLOURS[_OWNER_GROUND], alpha=0.5, lw=0)
  for w, c in corners.items():  # walls cut by the plane y = 0 filled (a section), the others (front/back) outlined
    poly = _hull_2d(c[:, [0, 2]])
    colour = _OWNER_COLOURS[int(rec["wall_owner"][w])]
    cut = c[:, 1].min() <= 0.0 <= c[:, 1].max()
    ax.add_patch(Polygon(poly, closed=True, facecolor=colour if cut else "none",
                         edgecolor="k" if cut else colour, lw=0.5 if cut else 0.8, alpha=0.8 if cut else 0.6,
                         zorder=1))
  up = rec["tool_rot"][t][:, 2] * 0.08  # the pouring box's up axis from its floor centre
  ax.annotate("", xy=(rec["pivot"][t][0] + up[0], rec["pivot"][t][2] + up[2]),
              xytext=(rec["pivot"][t][0], rec["pivot"][t][2]),
              arrowprops=dict(arrowstyle="->", color="k", lw=1.0), zorder=3)
  for r, (name, colour) in enumerate(zip(REGION_NAMES, _REGION_COLOURS)):
    sel = region == r
    ax.scatter(pos[sel & shown, 0], pos[sel & shown, 2], s=point_size, c=colour, lw=0,
               label=f"{name} ({sel.sum()})", zorder=2)
  ax.set_xlim(lo[0], hi[0])
  ax.set_ylim(lo[2], hi[2])
  ax.set_aspect("equal")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("z (m)")
  ax.set_title("side view (x-z; section at y = 0; arrow: pouring box up)" if title is None else title, fontsize=9)
  if legend:
    ax.legend(loc="upper left", fontsize=7, markerscale=3, frameon=False)


def _view_3d(ax3, rec: dict, t: int, lo, hi, point_size: float) -> None:
  """Frame ``t`` on the 3D axes ``ax3`` from 3/4 above: walls as translucent boxes, particles by region."""
  from mpl_toolkits.mplot3d.art3d import Poly3DCollection
  pos, region, shown = _water_at(rec, t, lo, hi)
  faces, colours = [], []
  for w, c in _walls_at(rec, t).items():
    for f in _FACES:
      faces.append(c[list(f)])
      colours.append(_OWNER_COLOURS[int(rec["wall_owner"][w])] + (0.25,))
  if faces:
    boxes = Poly3DCollection(faces, facecolors=colours, edgecolors=(0, 0, 0, 0.3), lw=0.3)
    boxes.set_zorder(1)
    ax3.add_collection3d(boxes)
  ax3.scatter(pos[shown, 0], pos[shown, 1], pos[shown, 2], s=point_size * 0.7, lw=0,
              c=[_REGION_COLOURS[int(r)] for r in region[shown]], depthshade=False, zorder=2)
  ax3.set_xlim(lo[0], hi[0])
  ax3.set_ylim(lo[1], hi[1])
  ax3.set_zlim(lo[2], hi[2])
  ax3.set_box_aspect(tuple(np.maximum(hi - lo, 1e-3)))
  ax3.view_init(elev=22, azim=-58)
  ax3.set_xlabel("x")
  ax3.set_ylabel("y")
  ax3.set_zlabel("z")
  ax3.tick_params(labelsize=6)


def _frame_line(rec: dict, t: int) -> str:
  return (f"step {int(rec['step'][t])}   performance {rec['performance'][t]:.2f}   "
          f"spilled {rec['spilled'][t]:.2f}   in pouring box {rec['in_tool'][t]:.2f}")


def _image(fig) -> np.ndarray:
  fig.canvas.draw()
  return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def draw_frame(rec: dict, t: int, limits=None, *, title: str = "", dpi: int = 80,
               size=(11.0, 5.0), point_size: float = 3.0, camera: dict | None = None) -> np.ndarray:
  """RGB image (H, W, 3) uint8 of frame ``t`` of a ``record_pour`` recording: side view x-z (left) and a
  3/4 3D view (right). ``limits`` = (lo, hi) from ``frame_limits`` keeps the camera fixed over frames.
  ``camera``: ``viz.camera.camera_images(rec)``; its depth and segmentation images of frame ``t`` are drawn
  beside the 3D view (what the "camera" observation sees), in a figure 1.8 x as wide."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  num_frames = rec["pos"].shape[0]
  if not 0 <= t < num_frames:
    raise ValueError(f"draw_frame: frame {t} out of range [0, {num_frames})")
  lo, hi = frame_limits(rec) if limits is None else limits
  cols = 2 if camera is None else 4
  fig = Figure(figsize=size if camera is None else (size[0] * 1.8, size[1]), dpi=dpi)
  FigureCanvasAgg(fig)
  head = _frame_line(rec, t)
  fig.suptitle(f"{title}   {head}" if title else head, fontsize=10)
  _side_view(fig.add_subplot(1, cols, 1), rec, t, lo, hi, point_size)
  # particles drawn over walls
  _view_3d(fig.add_subplot(1, cols, 2, projection="3d", computed_zorder=False), rec, t, lo, hi, point_size)
  if camera is not None:
    from dense6d_jax.viz import camera as camera_viz  # imports data.camera (jax) only when asked for
    camera_viz.draw_camera_panels(fig.add_subplot(1, cols, 3), fig.add_subplot(1, cols, 4), camera, t)
  fig.subplots_adjust(left=0.06 if camera is None else 0.035, right=0.99, bottom=0.1, top=0.86,
                      wspace=0.02 if camera is None else 0.12)
  return _image(fig)


def draw_comparison(recs: list[dict], titles: list[str], frames: list[list[int]], *, dpi: int = 80,
                    column_size=(4.9, 3.3), point_size: float = 2.5) -> np.ndarray:
  """RGB image (H, W, 3) uint8 of several recordings side by side, one column each (titled ``titles[i]``),
  one row per frame of ``frames[i]`` (e.g. mid-pour and the last), each a side view (x-z) drawn as
  ``draw_frame`` draws it, in view bounds shared by every column (``frame_limits`` of them all)."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  if not recs or len(titles) != len(recs) or len(frames) != len(recs):
    raise ValueError(f"draw_comparison: {len(recs)} recordings, {len(titles)} titles, {len(frames)} frame lists")
  rows = len(frames[0])
  if any(len(f) != rows for f in frames):
    raise ValueError(f"draw_comparison: every recording needs as many frames, got {[len(f) for f in frames]}")
  bounds = [frame_limits(r) for r in recs]
  lo, hi = np.min([b[0] for b in bounds], 0), np.max([b[1] for b in bounds], 0)
  fig = Figure(figsize=(column_size[0] * len(recs), column_size[1] * rows + 0.5), dpi=dpi)
  FigureCanvasAgg(fig)
  for i, (rec, title) in enumerate(zip(recs, titles)):
    for j, t in enumerate(frames[i]):
      ax = fig.add_subplot(rows, len(recs), j * len(recs) + i + 1)
      line = _frame_line(rec, t).replace("   ", ", ").replace("performance", "in target")
      _side_view(ax, rec, t, lo, hi, point_size, title=line, legend=i == 0)
      if j == 0:
        ax.text(0.5, 1.12, title, transform=ax.transAxes, ha="center", va="bottom", fontsize=10, fontweight="bold")
  fig.subplots_adjust(left=0.05, right=0.99, bottom=0.08, top=0.84, wspace=0.18, hspace=0.3)
  return _image(fig)


def _atomic(path: str, write: Callable[[str], None]) -> None:
  """Call ``write(tmp)`` on a temporary path beside ``path`` (same extension), then rename."""
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  ext = os.path.splitext(path)[1]
  fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=ext)
  os.close(fd)
  try:
    write(tmp)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; these are pictures to share
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def write_png(path: str, image: np.ndarray) -> None:
  """Write an (H, W, 3) uint8 image as PNG, atomically."""
  import imageio.v2 as imageio
  if not path.lower().endswith(".png"):
    raise ValueError(f"write_png: path must end in .png, got {path!r}")
  _atomic(path, lambda tmp: imageio.imwrite(tmp, image, format="PNG"))


def write_npz(path: str, rec: dict) -> None:
  """Save a ``record_pour`` recording (dict of arrays) as .npz, atomically."""
  if not path.lower().endswith(".npz"):
    raise ValueError(f"write_npz: path must end in .npz, got {path!r}")
  _atomic(path, lambda tmp: np.savez_compressed(tmp, **rec))


def write_gif(path: str, images: list[np.ndarray], fps: float = 10.0) -> None:
  """Write frames (each (H, W, 3) uint8, same shape) as a looping GIF (or .mp4 if imageio-ffmpeg is
  installed), atomically."""
  import imageio.v2 as imageio
  if not images:
    raise ValueError("write_gif: no frames")
  low = path.lower()
  if low.endswith(".gif"):
    _atomic(path, lambda tmp: imageio.mimsave(tmp, images, format="GIF", duration=1000.0 / fps, loop=0))
  elif low.endswith(".mp4"):
    try:
      import imageio_ffmpeg  # noqa: F401
    except ImportError as err:
      raise ValueError(f"writing {path!r} needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                       "or use a .gif path") from err
    _atomic(path, lambda tmp: imageio.mimsave(tmp, images, fps=fps))
  else:
    raise ValueError(f"write_gif: path must end in .gif or .mp4, got {path!r}")
