"""A dataset knows what it holds: the trainer refuses one whose data revision, collection settings or env differ
from its config's, in either direction, naming the field and both values (`train._inputs.check_dataset`); the
dataset's cache key carries the data revision; the collection preset "paper" is the paper's data."""

from __future__ import annotations

import dataclasses
import json

import pytest

from dense6d_jax.data import collect, dataset
from dense6d_jax.train import _inputs, config as config_lib
from test_train import synthetic_config, synthetic_dataset


@pytest.fixture(scope="module")
def ds_and_config(tmp_path_factory):
  path = tmp_path_factory.mktemp("check") / "ds"
  synthetic_dataset(path)
  return dataset.load(path), synthetic_config(path)


def _rewrite_meta(tmp_path, ds, edit):
  """A copy of `ds` whose meta.json is `edit(meta)`; loaded."""
  path = tmp_path / "edited"
  train, test = ds.train, ds.test
  meta = {k: v for k, v in ds.meta.items() if k not in ("schema_version", "format", "package_version", "created")}
  edit(meta)
  return dataset.load(dataset.save(path, train, test, ds.eval_params_arrays, meta))


def test_the_config_that_describes_the_dataset_accepts_it(ds_and_config):
  ds, cfg = ds_and_config
  _inputs.check_dataset(ds, cfg)


# A field of every kind that shapes the data: the observation and camera, the demonstrator's style, the episode
# length, the task variant and a nested solver setting of the env, a seed range, the demo noise.
@pytest.mark.parametrize("override, name, have, want", [
    ("data.observation=camera", "data_config.observation", "'surface'", "'camera'"),
    ("data.camera_width=64", "data_config.camera_width", "128", "64"),
    ("data.demo_style=rise_first", "data_config.demo_style", "'default'", "'rise_first'"),
    ("data.num_steps=7", "data_config.num_steps", None, "7"),
    ("data.env.dof=6", "env_config_full.dof", "3", "6"),
    ("data.env.pbf.cohesion=0.25", "env_config_full.pbf.cohesion", None, "0.25"),
    ("data.eval_seed_start=4100000", "data_config.eval_seed_start", "4000000", "4100000"),
    ("data.action_noise=0.01", "data_config.action_noise", "0.0", "0.01"),
])
def test_a_dataset_of_other_data_is_refused_naming_the_field_and_both_values(ds_and_config, override, name,
                                                                            have, want):
  ds, cfg = ds_and_config
  config = config_lib.apply_overrides(cfg, [override])
  field = name.replace("data_config.", "data.").replace("env_config_full.", "data.env.")
  with pytest.raises(_inputs.DataError) as e:
    _inputs.check_dataset(ds, config)
  msg = str(e.value)
  assert f"meta field '{name}' is " in msg and f"the config has {field}={want}" in msg, msg
  if have is not None:
    assert f"is {have}," in msg, msg


def test_fields_that_only_say_how_it_was_collected_do_not_matter(ds_and_config):
  ds, cfg = ds_and_config
  for override in ("data.batch_size=3", "data.max_attempts=9", "data.eval_demonstrator=False", "data.num_val=1"):
    _inputs.check_dataset(ds, config_lib.apply_overrides(cfg, [override]))


def test_a_field_only_the_dataset_has_is_a_mismatch(tmp_path, ds_and_config):
  """The other direction: the dataset's meta names a setting the config does not have (a dataset of another
  version of the code, or of a config with more fields): refused, naming it as absent in the config."""
  ds, cfg = ds_and_config

  def edit(meta):
    meta["data_config"]["water_colour"] = "blue"
    meta["env_config_full"]["pbf"]["vorticity"] = 0.1
  with pytest.raises(_inputs.DataError, match=r"'data_config.water_colour' is 'blue', the config has "
                                              r"data.water_colour=absent"):
    _inputs.check_dataset(_rewrite_meta(tmp_path, ds, edit), cfg)


def test_a_field_only_the_config_has_is_a_mismatch(tmp_path, ds_and_config):
  ds, cfg = ds_and_config

  def edit(meta):
    del meta["data_config"]["observation"]
  with pytest.raises(_inputs.DataError, match=r"'data_config.observation' is absent, the config has "
                                              r"data.observation='surface'"):
    _inputs.check_dataset(_rewrite_meta(tmp_path, ds, edit), cfg)


@pytest.mark.parametrize("revision, says", [(None, "no data revision"), (0, "data revision 0")])
def test_a_dataset_of_another_data_revision_is_refused(tmp_path, ds_and_config, revision, says):
  ds, cfg = ds_and_config

  def edit(meta):
    if revision is None:
      del meta["data_revision"]
    else:
      meta["data_revision"] = revision
  with pytest.raises(_inputs.DataError, match=f"{says}.*collects data revision {collect.DATA_REVISION}.*collect "
                                              "it again"):
    _inputs.check_dataset(_rewrite_meta(tmp_path, ds, edit), cfg)


def test_the_cache_key_holds_the_data_revision(monkeypatch):
  cfg = config_lib.get_preset("quick")
  before = cfg.dataset_path()
  monkeypatch.setattr(collect, "DATA_REVISION", collect.DATA_REVISION + 1)
  assert cfg.dataset_path() != before
  monkeypatch.undo()
  assert cfg.dataset_path() == before


def test_the_collected_meta_describes_the_data_as_the_check_reads_it():
  """`collect` writes `data_description` into the meta: the same JSON the check compares with."""
  cfg = collect.PRESETS["tiny"]
  d = collect.data_description(cfg)
  assert d["data_revision"] == collect.DATA_REVISION and d["env_name"] == "pour_water"
  assert set(d["data_config"]) == {f.name for f in dataclasses.fields(cfg)} - {"env"} - set(collect.NOT_DATA_FIELDS)
  assert d["env_config_full"] == json.loads(json.dumps(dataclasses.asdict(cfg.env), default=str))


def test_one_name_one_meaning_the_paper_presets_share_their_data():
  """The collection presets "paper" and "quick" are the data of the training presets of those names; the paper's
  is PourWater6D seen through the depth camera, 100 demos of 100 steps at N = 2000 (REFERENCE.md §2-3)."""
  for name in ("paper", "quick"):
    assert collect.PRESETS[name] == config_lib.get_preset(name).data
  paper = collect.PRESETS["paper"]
  assert (paper.observation, paper.env.dof, paper.num_demos, paper.num_steps, paper.num_points, paper.num_eval) == (
      "camera", 6, 100, 100, 2000, 25)
  assert paper.demo_style == "default"


def test_held_out_and_validation_ranges():
  """The held-out configurations come from [4e6, 5e6), apart from every other split and from the retired
  [2e6, 3e6); the validation ones stay at [3e6, 4e6)."""
  c = collect.CollectConfig()
  ranges = {s: (getattr(c, f), getattr(c, f) + c.seed_range) for s, f in collect.SEED_STARTS.items()}
  assert ranges == {"train": (0, 1_000_000), "test": (1_000_000, 2_000_000), "eval": (4_000_000, 5_000_000),
                    "val": (3_000_000, 4_000_000)}
  for name in config_lib.PRESETS:
    d = config_lib.get_preset(name).data
    assert (d.eval_seed_start, d.val_seed_start) == (4_000_000, 3_000_000), name
