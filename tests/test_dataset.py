"""Dataset format: round trip, atomic write, and clear errors for bad files."""

import json
import os

import jax
import numpy as np
import pytest
from flax import struct

from dense6d_jax.data import dataset

N, T = 7, 3


def _split(num_episodes, seed):
  rng = np.random.default_rng(seed)
  m = num_episodes * T
  class_id = rng.choice(np.array([0, 1, 2, 255], np.uint8), (m, N))
  class_id[:, 0] = 0
  points = rng.normal(size=(m, N, 3)).astype(np.float32)
  return {
      "points": points,
      "class_id": class_id,
      "action": rng.normal(size=(m, 6)).astype(np.float32),
      "pivot": points[:, 0].copy(),
      "episode": np.repeat(np.arange(num_episodes, dtype=np.int32), T),
      "step": np.tile(np.arange(T, dtype=np.int32), num_episodes),
      "rejected": rng.random(m) < 0.2,
      "episode_seed": np.arange(num_episodes, dtype=np.int64) + 100 * seed,
      "episode_success": np.ones(num_episodes, bool),
      "episode_performance": rng.random(num_episodes).astype(np.float32),
  }


@struct.dataclass
class _Params:
  dim: jax.Array
  height: jax.Array


class _Env:
  def sample_params(self, key):
    return _Params(dim=jax.random.randint(key, (3,), 4, 10), height=jax.random.uniform(key))


def _meta():
  return {"num_points": N, "num_steps": T, "env_name": "pour_water", "env_config": {"dim_x": 4},
          "seeds": {"train": [0, 1], "test": [100], "eval": [200, 201, 202, 203]}}


def _write(tmp_path, name="ds"):
  eval_params = jax.vmap(_Env().sample_params)(jax.random.split(jax.random.key(0), 4))
  train, test = _split(2, 1), _split(1, 2)
  path = dataset.save(tmp_path / name, train, test, dataset.flatten_params(eval_params), _meta())
  return path, train, test, eval_params


def test_round_trip(tmp_path):
  path, train, test, eval_params = _write(tmp_path)
  assert sorted(os.listdir(tmp_path)) == ["ds"]  # no temporary left behind
  ds = dataset.load(path)
  for split, ref in ((ds.train, train), (ds.test, test)):
    for k, v in ref.items():
      np.testing.assert_array_equal(split[k], v)
      assert split[k].dtype == v.dtype
    # expanded classes: one-hot of the id, zero (and masked) on padding; brute force reference
    for i in range(len(ref["class_id"])):
      for j in range(N):
        c = ref["class_id"][i, j]
        assert split["mask"][i, j] == (c != 255)
        np.testing.assert_array_equal(split["classes"][i, j], np.eye(3)[c] if c != 255 else np.zeros(3))
    assert split["classes"].dtype == np.float32
  assert ds.meta["schema_version"] == dataset.SCHEMA_VERSION
  assert ds.meta["env_config"] == {"dim_x": 4} and ds.meta["seeds"]["eval"] == [200, 201, 202, 203]
  assert "created" in ds.meta and "package_version" in ds.meta
  back = dataset.unflatten_params(_Env(), ds.eval_params_arrays)
  for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(eval_params)):
    np.testing.assert_array_equal(a, b)
    assert a.dtype == b.dtype


def test_compact_classes_inverts_expand():
  ids = np.array([[0, 1, 2, 255, 1]], np.uint8)
  np.testing.assert_array_equal(dataset.compact_classes(*dataset.expand_classes(ids)), ids)


def test_overwrite(tmp_path):
  path, *_ = _write(tmp_path)
  with pytest.raises(FileExistsError):
    _write(tmp_path)
  eval_params = jax.vmap(_Env().sample_params)(jax.random.split(jax.random.key(1), 4))
  dataset.save(path, _split(3, 5), _split(1, 6), dataset.flatten_params(eval_params), _meta(),
               overwrite=True)
  assert len(dataset.load(path).train["action"]) == 3 * T
  assert sorted(os.listdir(tmp_path)) == ["ds"]


def test_truncated_file(tmp_path):
  path, *_ = _write(tmp_path)
  f = path / "train.npz"
  data = f.read_bytes()
  f.write_bytes(data[: len(data) // 2])
  with pytest.raises(dataset.DatasetError, match=r"train\.npz.*truncated"):
    dataset.load(path)


def test_truncated_meta(tmp_path):
  path, *_ = _write(tmp_path)
  f = path / "meta.json"
  f.write_text(f.read_text()[:20])
  with pytest.raises(dataset.DatasetError, match=r"meta\.json"):
    dataset.load(path)


def test_wrong_version(tmp_path):
  path, *_ = _write(tmp_path)
  meta = json.loads((path / "meta.json").read_text())
  meta["schema_version"] = 999
  (path / "meta.json").write_text(json.dumps(meta))
  with pytest.raises(dataset.DatasetError, match="schema_version.*999"):
    dataset.load(path)


def test_missing_field(tmp_path):
  path, *_ = _write(tmp_path)
  with np.load(path / "test.npz") as z:
    arrays = {k: z[k] for k in z.files if k != "pivot"}
  np.savez(path / "test.npz", **arrays)
  with pytest.raises(dataset.DatasetError, match=r"test\.npz: missing field 'pivot'"):
    dataset.load(path)


def test_missing_file(tmp_path):
  path, *_ = _write(tmp_path)
  os.remove(path / "eval_params.npz")
  with pytest.raises(dataset.DatasetError, match=r"eval_params\.npz: missing file"):
    dataset.load(path)


@pytest.mark.parametrize("field,bad,match", [
    ("points", lambda a: a[:, :-1], r"'points' has shape"),
    ("action", lambda a: a.astype(np.float64), r"'action' has dtype float64"),
    ("class_id", lambda a: np.where(a == 1, np.uint8(7), a), r"'class_id' holds values"),
    ("step", lambda a: a + T, r"'step' out of range"),
    ("points", lambda a: np.where(np.isfinite(a), np.nan, a), r"'pivot' differs|non-finite"),
])
def test_bad_field_named(tmp_path, field, bad, match):
  train = _split(2, 1)
  train[field] = bad(train[field])
  eval_params = jax.vmap(_Env().sample_params)(jax.random.split(jax.random.key(0), 4))
  with pytest.raises(dataset.DatasetError, match=match):  # refused at write time ...
    dataset.save(tmp_path / "x", train, _split(1, 2), dataset.flatten_params(eval_params), _meta())
  assert not os.listdir(tmp_path)
  path, *_ = _write(tmp_path)  # ... and at load time
  np.savez(path / "train.npz", **train)
  with pytest.raises(dataset.DatasetError, match=match):
    dataset.load(path)


def test_eval_params_mismatch(tmp_path):
  path, *_ = _write(tmp_path)
  ds = dataset.load(path)
  bad = dict(ds.eval_params_arrays)
  bad["extra"] = bad.pop(".height")
  with pytest.raises(dataset.DatasetError, match="do not match"):
    dataset.unflatten_params(_Env(), bad)
  with pytest.raises(dataset.DatasetError, match="leading dim 4"):
    dataset.save(tmp_path / "y", _split(2, 1), _split(1, 2), {".dim": np.zeros((3, 3))}, _meta())
