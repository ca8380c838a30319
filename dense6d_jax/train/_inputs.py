"""The training inputs: dataset checks against the config, PointNet++ index precomputation, device placement."""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax.data import collect as collect_lib
from dense6d_jax.models import pointnet2
from dense6d_jax.train._model import Model
from dense6d_jax.train.config import TrainConfig

# field -> (trailing shape, dtype kind) the heads need; N is the config's num_points.
SPLIT_FIELDS = {"points": (("N", 3), "f"), "classes": (("N", 3), "f"), "mask": (("N",), "b"),
                "action": ((6,), "f"), "pivot": ((3,), "f")}


class DataError(ValueError):
  """The dataset does not fit the config or lacks a field the trainer needs."""


def check_split(name: str, split: Mapping[str, Any], num_points: int) -> None:
  """Raises DataError naming the first missing or malformed field of `split` (dict of arrays)."""
  if not isinstance(split, Mapping):
    raise DataError(f"dataset split {name!r} is not a dict of arrays (got {type(split).__name__})")
  m = None
  for field, (trail, kind) in SPLIT_FIELDS.items():
    if field not in split:
      raise DataError(f"dataset split {name!r} lacks field {field!r}")
    a = np.asarray(split[field])
    want = tuple(num_points if d == "N" else d for d in trail)
    if a.ndim != 1 + len(want) or a.shape[1:] != want:
      raise DataError(f"dataset field '{name}.{field}' has shape {a.shape}, expected (M, "
                      f"{', '.join(map(str, want))})")
    if a.dtype.kind != kind and not (kind == "f" and a.dtype.kind in "fi"):
      raise DataError(f"dataset field '{name}.{field}' has dtype {a.dtype}, expected kind {kind!r}")
    if kind == "f" and not np.all(np.isfinite(a)):
      raise DataError(f"dataset field '{name}.{field}' holds non-finite values")
    if m is None:
      m = a.shape[0]
    elif a.shape[0] != m:
      raise DataError(f"dataset field '{name}.{field}' has {a.shape[0]} samples, '{name}.points' has {m}")
  if m == 0:
    raise DataError(f"dataset split {name!r} is empty")


def check_dataset(ds, config: TrainConfig) -> None:
  """Checks a loaded `dataset.Dataset` against `config`: the dataset's data revision, and every field that
  defines its data (`collect.data_description`: the collection settings, the env's name and full config),
  compared in both directions (a field only one side has is a mismatch too), then the arrays. DataError
  naming the field and both values otherwise."""
  meta = getattr(ds, "meta", {}) or {}
  where = f"dataset {getattr(ds, 'path', '')}"
  rev = meta.get("data_revision")
  if rev != collect_lib.DATA_REVISION:
    was = "no data revision (collected before revisions were recorded)" if rev is None else f"data revision {rev!r}"
    raise DataError(f"{where} holds {was}; this version of dense6d_jax collects data revision "
                    f"{collect_lib.DATA_REVISION} (the simulator or the demonstrator changed what a demo holds): "
                    f"collect it again (remove the directory, or leave `dataset` unset to collect into a new one)")
  want = collect_lib.data_description(config.data)
  for key in ("env_name", "data_config", "env_config_full"):
    if key not in meta:
      raise DataError(f"{where}: meta lacks field {key!r} (the config's is {want[key]!r})")
  for name, have_v, want_v in _differences(meta, want, ("env_name", "data_config", "env_config_full")):
    field = name.replace("data_config.", "data.").replace("env_config_full.", "data.env.")
    raise DataError(f"{where}: meta field {name!r} is {_show(have_v)}, the config has {field}={_show(want_v)}")
  for name in ("train", "test"):
    check_split(name, getattr(ds, name), config.data.num_points)
  if len(ds.train["action"]) < config.batch_size:
    raise DataError(f"dataset field 'train.action' has {len(ds.train['action'])} samples, fewer than "
                    f"batch_size={config.batch_size}")


_MISSING = object()


def _differences(have: Mapping, want: Mapping, keys, prefix: str = ""):
  """(dotted name, have's value, want's value) of every leaf under `keys` that differs or that only one side
  has (then its value there is `_MISSING`), in sorted order; JSON values compared (tuples as lists)."""
  for k in sorted(keys, key=str):
    a, b = have.get(k, _MISSING), want.get(k, _MISSING)
    if isinstance(a, Mapping) and isinstance(b, Mapping):
      yield from _differences(a, b, set(a) | set(b), f"{prefix}{k}.")
    elif _json(a) != _json(b):
      yield f"{prefix}{k}", a, b


def _json(v):
  return v if v is _MISSING else json.loads(json.dumps(v, default=str))


def _show(v) -> str:
  return "absent" if v is _MISSING else repr(v)


def check_eval_params(eval_params, num_eval: int):
  """The first `num_eval` held-out configurations (leading dim), or DataError if there are fewer."""
  leaves = jax.tree.leaves(eval_params)
  if not leaves:
    raise DataError("dataset field 'eval_params' is empty")
  have = leaves[0].shape[0] if np.ndim(leaves[0]) else 0
  if have < num_eval:
    raise DataError(f"dataset field 'eval_params' holds {have} configurations, the config asks for "
                    f"num_eval={num_eval}")
  return jax.tree.map(lambda x: x[:num_eval], eval_params)


# Seed of the key from which a stored sample's FPS starts are drawn (backbone `fps_start="random"`), when the
# caller gives none: sample i of a split draws from `fold_in(PRNGKey(INDEX_KEY_SEED), i)`.
INDEX_KEY_SEED = 0


def precompute_indices(model: Model, points: np.ndarray, mask: np.ndarray, chunk: int = 256,
                       key: jax.Array | None = None):
  """PointNet++ sampling/grouping indices for every cloud `points (M,N,3)`, `mask (M,N)`.

  Computed once (the clouds do not change during training: no augmentation), under `vmap` in chunks of
  `chunk` clouds (the last chunk padded, so one compilation). Returns a pytree of NumPy arrays with
  leading dim M. With the backbone's `fps_start="random"`, cloud i's FPS starts are drawn from
  `pointnet2.cloud_keys(key, ...)[i]` (`key` None: `PRNGKey(INDEX_KEY_SEED)`), the same whatever `chunk`;
  with "fixed" no key is used and the indices are those of a start at index 0.
  """
  m = points.shape[0]
  fn = _jitted_precompute(model)
  random = getattr(model.backbone_config, "fps_start", "fixed") == "random"
  if random and key is None:
    key = jax.random.PRNGKey(INDEX_KEY_SEED)
  outs = []
  for start in range(0, m, chunk):
    p, k = points[start:start + chunk], mask[start:start + chunk]
    n = p.shape[0]
    if n < chunk and m > chunk:
      p = np.concatenate([p, np.repeat(p[:1], chunk - n, 0)])
      k = np.concatenate([k, np.repeat(k[:1], chunk - n, 0)])
    args = (jnp.asarray(p), jnp.asarray(k))
    if random:
      args += (pointnet2.cloud_keys(key, p.shape[0], start),)
    outs.append(jax.tree.map(lambda x: np.asarray(x)[:n], fn(*args)))
  return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


@functools.lru_cache(maxsize=16)
def _jitted_precompute(model: Model):
  return jax.jit(jax.vmap(model.precompute_indices))


def device_split(model: Model, split: Mapping[str, Any], sharding=None, with_indices: bool = True,
                 key: jax.Array | None = None) -> dict:
  """The head fields of a split (+ precomputed indices) as device arrays (replicated over `sharding`).
  `key`: the stored samples' FPS-start key with the backbone's `fps_start="random"` (see `precompute_indices`)."""
  data = {k: np.asarray(split[k], np.float32 if SPLIT_FIELDS[k][1] == "f" else bool) for k in SPLIT_FIELDS}
  if with_indices:
    data["indices"] = precompute_indices(model, data["points"], data["mask"], key=key)
  if sharding is None:
    return jax.tree.map(jnp.asarray, data)
  return jax.device_put(data, sharding)
