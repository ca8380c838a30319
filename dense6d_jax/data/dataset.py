"""The demo dataset: on-disk format, atomic writer and validating loader.

A dataset is a directory readable with NumPy alone::

  DIR/meta.json         schema_version, format, generating config, seeds, versions, created date, stats
  DIR/train.npz         training pairs (obs_t, action_t)
  DIR/test.npz          held-out demos on other seeds (the paper's "testing loss")
  DIR/eval_params.npz   the held-out evaluation configurations: one array per TaskParams leaf, leading dim E
  DIR/val_params.npz    the validation configurations, same layout (leading dim V; schema version 2)

The two sets of configurations have different uses: the validation configurations are for choosing anything
(settings, checkpoints, demonstrator styles) and for the evaluations during training; the held-out ones are
rolled out only for a finished run's final readout and the reported tables. Their seeds come from disjoint
ranges (``collect.CollectConfig``), listed in ``meta["seeds"]["eval"]`` and ``meta["val_seeds"]``
(``meta["seeds"]`` holds the training, test and held-out seeds only, so that the dataset fingerprint of
``train.loop``, which hashes it, is the same with and without a validation split).

Each split file holds, for ``M`` pairs from ``E`` episodes of ``T`` policy steps and ``N`` points:

=====================  ==============  =========  ===============================================
field                  shape           dtype      meaning
=====================  ==============  =========  ===============================================
points                 (M, N, 3)       float32    observation, world frame, metres; points[:, 0] is the pivot
class_id               (M, N)          uint8      0 tool, 1 target, 2 water, 255 padding (masked slot)
action                 (M, 6)          float32    (t, r): world-frame translation (m) + axis-angle (rad) about the pivot
pivot                  (M, 3)          float32    pouring box floor centre o (== points[:, 0])
episode                (M,)            int32      index into the episode_* arrays
step                   (M,)            int32      policy step t in [0, T)
rejected               (M,)            bool       the simulator rejected (part of) this action
episode_seed           (E,)            int64      seed that generated the episode
episode_success        (E,)            bool       final success of the episode
episode_performance    (E,)            float32    final fraction of water in the target box
=====================  ==============  =========  ===============================================

``load`` returns the same arrays plus ``classes (M, N, 3) float32`` one-hot and ``mask (M, N) bool``
expanded from ``class_id`` (storing the ids saves 11 of every 13 bytes the classes and mask would take).

Versions: 2 adds ``val_params.npz`` and ``meta["val_seeds"]``. ``load`` reads version 1 too (and a version-2
dataset saved without validation configurations); such a dataset has ``val_params_arrays = None``, and
``Dataset.val_params`` raises ``DatasetError`` saying so, so everything that needs only the demos or the
held-out configurations (training without rollouts, a held-out readout of a finished run) still works.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shutil
import uuid
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)  # version 1: no validation configurations
FORMAT = "dense6d_jax.demos"
SPLITS = ("train", "test")
# The configuration sets rolled out by evaluations: "validation" (for choosing anything, and the evaluations
# during training) and "heldout" (a finished run's final readout and the reported tables only).
CONFIG_SPLITS = ("validation", "heldout")
PAD_CLASS = 255
_META, _EVAL, _VAL = "meta.json", "eval_params.npz", "val_params.npz"

# field -> (dtype, trailing shape; None = from meta["num_points"])
_PAIR_FIELDS = {
    "points": (np.float32, ("N", 3)),
    "class_id": (np.uint8, ("N",)),
    "action": (np.float32, (6,)),
    "pivot": (np.float32, (3,)),
    "episode": (np.int32, ()),
    "step": (np.int32, ()),
    "rejected": (np.bool_, ()),
}
_EPISODE_FIELDS = {
    "episode_seed": (np.int64, ()),
    "episode_success": (np.bool_, ()),
    "episode_performance": (np.float32, ()),
}
_META_KEYS = ("schema_version", "format", "num_points", "num_steps", "env_name", "env_config", "seeds",
              "package_version", "created")


class DatasetError(ValueError):
  """A dataset file is missing, truncated, of another schema version, or has a bad field."""


@dataclasses.dataclass(frozen=True)
class Dataset:
  """A loaded demo dataset.

  Attributes:
    train, test: dict of arrays (the split fields above, plus ``classes`` and ``mask``).
    eval_params_arrays: dict ``leaf path -> array`` with leading dim E (NumPy only): the held-out
      configurations.
    meta: the parsed ``meta.json``.
    path: where it was loaded from.
    val_params_arrays: the validation configurations, as ``eval_params_arrays`` (leading dim V), or None
      for a dataset without them (schema version 1).
  """

  train: dict[str, np.ndarray]
  test: dict[str, np.ndarray]
  eval_params_arrays: dict[str, np.ndarray]
  meta: dict[str, Any]
  path: Path
  val_params_arrays: dict[str, np.ndarray] | None = None

  @property
  def eval_params(self):
    """The evaluation configurations as a batched ``TaskParams`` (leading dim E), for
    ``jax.vmap(env.reset_from_params)``. Builds the env from ``meta`` to get the pytree structure, so this
    (unlike the rest of the dataset) needs the simulator."""
    return unflatten_params(self._env(), self.eval_params_arrays)

  @property
  def val_params(self):
    """The validation configurations as a batched ``TaskParams`` (leading dim V), as ``eval_params``.

    Raises:
      DatasetError: the dataset holds none (schema version 1, or saved without them).
    """
    if self.val_params_arrays is None:
      raise DatasetError(
          f"{self.path}: the dataset holds no validation configurations ({_VAL} is absent; schema version "
          f"{self.meta.get('schema_version')}); collect it again with this version of dense6d_jax (remove the "
          "directory, or point the config's `dataset` elsewhere) to get them")
    return unflatten_params(self._env(), self.val_params_arrays, _VAL)

  def config_params(self, split: str):
    """``val_params`` for ``split="validation"``, ``eval_params`` for ``"heldout"``."""
    if split not in CONFIG_SPLITS:
      raise ValueError(f"unknown configuration split {split!r}; valid: {', '.join(CONFIG_SPLITS)}")
    return self.val_params if split == "validation" else self.eval_params

  def _env(self):
    from dense6d_jax import envs  # pylint: disable=g-import-not-at-top
    return envs.make(self.meta["env_name"], **self.meta["env_config"])



def replace_dir(tmp: Path, path: Path) -> None:
  """Puts the finished folder `tmp` at `path` by renames (same filesystem): an existing `path` is moved
  aside first and removed only after `tmp` is in place, so `path` is never half-written."""
  tmp, path = Path(tmp), Path(path)
  if path.exists():
    old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
    os.rename(path, old)
    os.rename(tmp, path)
    shutil.rmtree(old)
  else:
    os.rename(tmp, path)

def flatten_params(params) -> dict[str, np.ndarray]:
  """A (batched) TaskParams pytree as ``{leaf path: np.ndarray}`` (paths from ``jax.tree_util.keystr``)."""
  import jax  # pylint: disable=g-import-not-at-top
  leaves, _ = jax.tree_util.tree_flatten_with_path(params)
  return {jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def unflatten_params(env, arrays: Mapping[str, np.ndarray], where: str = _EVAL):
  """Inverse of ``flatten_params``, using ``env.sample_params`` for the structure; checks names/dtypes
  (errors name ``where``, the file the arrays came from)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  template = env.sample_params(jax.random.key(0))
  paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
  names = [jax.tree_util.keystr(p) for p, _ in paths_leaves]
  if set(names) != set(arrays):
    raise DatasetError(f"{where}: leaves {sorted(arrays)} do not match this simulator's TaskParams "
                       f"{sorted(names)}")
  out = []
  for name, (_, leaf) in zip(names, paths_leaves):
    a = arrays[name]
    if a.shape[1:] != np.shape(leaf):
      raise DatasetError(f"{where}: field {name!r} has per-config shape {a.shape[1:]}, "
                         f"the simulator expects {np.shape(leaf)}")
    out.append(jnp.asarray(a, dtype=jnp.asarray(leaf).dtype))
  return jax.tree_util.tree_unflatten(treedef, out)


def package_version() -> str:
  """Installed version of dense6d_jax, or ``"unknown"`` when run from a checkout that is not installed."""
  import importlib.metadata  # pylint: disable=g-import-not-at-top
  try:
    return importlib.metadata.version("dense6d_jax")
  except importlib.metadata.PackageNotFoundError:
    return "unknown"


def expand_classes(class_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """``class_id (..., N) uint8`` -> ``classes (..., N, 3) float32`` one-hot and ``mask (..., N) bool``."""
  mask = class_id != PAD_CLASS
  classes = (class_id[..., None] == np.arange(3, dtype=np.uint8)).astype(np.float32)
  return classes, mask


def compact_classes(classes: np.ndarray, mask: np.ndarray) -> np.ndarray:
  """Inverse of ``expand_classes``: one-hot ``(..., N, 3)`` + mask -> ``(..., N) uint8`` ids."""
  ids = np.argmax(np.asarray(classes), axis=-1).astype(np.uint8)
  return np.where(np.asarray(mask, bool), ids, np.uint8(PAD_CLASS))


def _check_split(name: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
  """Raise ``DatasetError`` naming the first bad field of a split."""
  where = f"{name}.npz"
  n, t = int(meta["num_points"]), int(meta["num_steps"])
  for fields in (_PAIR_FIELDS, _EPISODE_FIELDS):
    for field in fields:
      if field not in arrays:
        raise DatasetError(f"{where}: missing field {field!r}")
  m = arrays["action"].shape[0] if arrays["action"].ndim else -1
  e = arrays["episode_seed"].shape[0] if arrays["episode_seed"].ndim else -1
  for fields, lead in ((_PAIR_FIELDS, m), (_EPISODE_FIELDS, e)):
    for field, (dtype, trail) in fields.items():
      a = arrays[field]
      want = (lead,) + tuple(n if d == "N" else d for d in trail)
      if a.dtype != dtype:
        raise DatasetError(f"{where}: field {field!r} has dtype {a.dtype}, expected {np.dtype(dtype)}")
      if a.shape != want:
        raise DatasetError(f"{where}: field {field!r} has shape {a.shape}, expected {want}")
  if m != e * t:
    raise DatasetError(f"{where}: field 'action' has {m} pairs, expected episodes x steps = {e} x {t}")
  ids = arrays["class_id"]
  bad = ~np.isin(ids, np.array([0, 1, 2, PAD_CLASS], np.uint8))
  if bad.any():
    raise DatasetError(f"{where}: field 'class_id' holds values outside {{0, 1, 2, {PAD_CLASS}}}: "
                       f"{np.unique(ids[bad])[:5]}")
  if m and not np.all(ids[:, 0] == 0):
    raise DatasetError(f"{where}: field 'class_id': point 0 (the pivot) must be class tool (0)")
  if m and not np.array_equal(arrays["points"][:, 0], arrays["pivot"]):
    raise DatasetError(f"{where}: field 'pivot' differs from points[:, 0]")
  ep, st = arrays["episode"], arrays["step"]
  if m and (ep.min() < 0 or ep.max() >= e):
    raise DatasetError(f"{where}: field 'episode' out of range [0, {e})")
  if m and (st.min() < 0 or st.max() >= t):
    raise DatasetError(f"{where}: field 'step' out of range [0, {t})")
  for field in ("points", "action", "pivot", "episode_performance"):
    if not np.all(np.isfinite(arrays[field])):
      raise DatasetError(f"{where}: field {field!r} holds non-finite values")


def _check_meta(meta: Any) -> None:
  if not isinstance(meta, dict):
    raise DatasetError(f"{_META}: expected a JSON object, got {type(meta).__name__}")
  if "schema_version" not in meta:
    raise DatasetError(f"{_META}: missing field 'schema_version'")
  if meta["schema_version"] not in READABLE_VERSIONS:
    raise DatasetError(f"{_META}: field 'schema_version' is {meta['schema_version']!r}; this loader reads "
                       f"versions {', '.join(map(str, READABLE_VERSIONS))}")
  for key in _META_KEYS:
    if key not in meta:
      raise DatasetError(f"{_META}: missing field {key!r}")
  if meta["format"] != FORMAT:
    raise DatasetError(f"{_META}: field 'format' is {meta['format']!r}, expected {FORMAT!r}")


def _check_eval(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], where: str = _EVAL) -> None:
  """The configurations of ``where`` (eval or val params): one leading dim, that of their seed list."""
  num = len(meta["seeds"].get("eval", []) if where == _EVAL else meta.get("val_seeds", []))
  seeds = "eval seeds (meta seeds.eval)" if where == _EVAL else "validation seeds (meta val_seeds)"
  if not arrays:
    raise DatasetError(f"{where}: holds no arrays")
  for k, a in arrays.items():
    if a.ndim == 0 or a.shape[0] != num:
      raise DatasetError(f"{where}: field {k!r} has shape {a.shape}, expected leading dim {num} "
                         f"(the number of {seeds})")


def _check_val_seeds(meta: Mapping[str, Any]) -> None:
  """The validation seeds are disjoint from the training, test and held-out seeds."""
  val = set(meta.get("val_seeds", []))
  for split, seeds in meta["seeds"].items():
    both = sorted(val & set(seeds))
    if both:
      raise DatasetError(f"{_META}: field 'val_seeds' shares seeds with seeds.{split}: {both[:5]}")


def save(path: str | os.PathLike, train: Mapping[str, np.ndarray], test: Mapping[str, np.ndarray],
         eval_params: Mapping[str, np.ndarray], meta: Mapping[str, Any], overwrite: bool = False,
         val_params: Mapping[str, np.ndarray] | None = None) -> Path:
  """Validate and write a dataset atomically (a temporary directory beside ``path``, then a rename).

  Args:
    path: target directory.
    train, test: split arrays (the stored fields; ``classes``/``mask`` are ignored if present).
    eval_params: ``flatten_params(batched TaskParams)``: the held-out configurations.
    meta: must hold ``num_points, num_steps, env_name, env_config, seeds`` (``seeds["eval"]`` lists the
      eval seeds) and, with ``val_params``, ``val_seeds``; ``schema_version``, ``format``,
      ``package_version`` and ``created`` are filled in.
    overwrite: replace an existing dataset at ``path``.
    val_params: the validation configurations, as ``eval_params``; None writes none (the dataset then
      serves training without rollouts and held-out readouts only).

  Returns:
    The path written.
  """
  path = Path(path)
  if path.exists() and not overwrite:
    raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
  meta = {"schema_version": SCHEMA_VERSION, "format": FORMAT, "package_version": package_version(),
          "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
          **dict(meta)}
  _check_meta(meta)
  stored = {s: {k: np.asarray(v[k]) for k in (*_PAIR_FIELDS, *_EPISODE_FIELDS) if k in v}
            for s, v in (("train", train), ("test", test))}
  for s in SPLITS:
    _check_split(s, stored[s], meta)
  eval_params = {k: np.asarray(v) for k, v in eval_params.items()}
  _check_eval(eval_params, meta)
  if (val_params is None) != ("val_seeds" not in meta):
    raise DatasetError(f"{_META}: field 'val_seeds' and the val_params argument go together (got "
                       f"{'val_params without val_seeds' if val_params is not None else 'val_seeds without val_params'})")
  if val_params is not None:
    val_params = {k: np.asarray(v) for k, v in val_params.items()}
    _check_eval(val_params, meta, _VAL)
    _check_val_seeds(meta)
  text = json.dumps(meta, indent=2, sort_keys=True)  # fails here, not half-way, if meta is not JSON

  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
  tmp.mkdir()
  try:
    for s in SPLITS:
      np.savez(tmp / f"{s}.npz", **stored[s])
    np.savez(tmp / _EVAL, **eval_params)
    if val_params is not None:
      np.savez(tmp / _VAL, **val_params)
    (tmp / _META).write_text(text + "\n")
    replace_dir(tmp, path)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return path


def _read_npz(file: Path) -> dict[str, np.ndarray]:
  if not file.is_file():
    raise DatasetError(f"{file.name}: missing file in {file.parent}")
  try:
    with np.load(file, allow_pickle=False) as z:
      return {k: z[k] for k in z.files}
  except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
    raise DatasetError(f"{file.name}: cannot be read (truncated or not an .npz file): {e}") from e


def load(path: str | os.PathLike) -> Dataset:
  """Load and validate a dataset written by ``save``.

  Raises:
    DatasetError: naming the file and field that is missing, truncated, of the wrong schema version, dtype
      or shape.
  """
  path = Path(path)
  if not path.is_dir():
    raise DatasetError(f"{path}: not a dataset directory")
  meta_file = path / _META
  if not meta_file.is_file():
    raise DatasetError(f"{_META}: missing file in {path}")
  try:
    meta = json.loads(meta_file.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise DatasetError(f"{_META}: cannot be parsed (truncated?): {e}") from e
  _check_meta(meta)
  splits = {}
  for s in SPLITS:
    arrays = _read_npz(path / f"{s}.npz")
    _check_split(s, arrays, meta)
    arrays["classes"], arrays["mask"] = expand_classes(arrays["class_id"])
    splits[s] = arrays
  eval_arrays = _read_npz(path / _EVAL)
  _check_eval(eval_arrays, meta)
  val_arrays = None
  if "val_seeds" in meta:  # a dataset with a validation split: the file must be there and whole
    val_arrays = _read_npz(path / _VAL)
    _check_eval(val_arrays, meta, _VAL)
    _check_val_seeds(meta)
  elif (path / _VAL).exists():
    raise DatasetError(f"{_META}: missing field 'val_seeds' (the seeds of {_VAL})")
  return Dataset(train=splits["train"], test=splits["test"], eval_params_arrays=eval_arrays, meta=meta,
                 path=path, val_params_arrays=val_arrays)
