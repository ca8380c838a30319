"""The validation split of configurations: its own seed range, saved with the dataset, rolled out by the
evaluations during training, with the held-out configurations rolled out only by the final evaluation.

Collection and the dataset format on the toy envs of test_collect / test_dataset; the Evaluator on
test_evaluate's toy env against direct `evaluate_rollouts` calls; one tiny training of the `test` preset on
the real env end to end (the trainer, `experiments.evaluate`, `compare_runs` and `trace_episode`; marked
slow: its compilations take minutes on a 2-core CPU).
"""

import dataclasses
import json
import shutil
import types

import jax
import numpy as np
import pytest

from dense6d_jax.data import collect, dataset
from dense6d_jax.train import config as config_lib, evaluate as eval_lib, evaluator, fingerprint, loop
from dense6d_jax.train._model import build_model
from test_collect import _Demo, _ToyEnv, _cfg
from test_dataset import _Env, _meta, _split
from test_train import N, quiet

quiet_collect = dict(env=_ToyEnv(), demonstrator=_Demo, log=lambda _: None)


def _configs(env, seeds):
  """Reference: the configurations of `seeds`, as an episode samples them."""
  return jax.vmap(lambda s: env.sample_params(jax.random.split(jax.random.key(s))[0]))(np.asarray(seeds))


# ------------------------------------------------------------------------------------------ collection

def test_default_seed_ranges_are_disjoint():
  cfg = collect.CollectConfig()
  cfg.validate()
  ranges = sorted((getattr(cfg, f), getattr(cfg, f) + cfg.seed_range) for f in collect.SEED_STARTS.values())
  assert len(ranges) == 4 and all(a[1] <= b[0] for a, b in zip(ranges, ranges[1:]))
  assert (cfg.num_val, cfg.val_seed_start) == (25, 3_000_000)


def test_validation_seeds_are_their_own_range_and_saved_with_the_dataset(tmp_path):
  cfg = _cfg(num_val=4, val_seed_start=3000, eval_demonstrator=False)
  ds = dataset.load(collect.collect(cfg, tmp_path / "ds", **quiet_collect))
  assert ds.meta["val_seeds"] == [3000, 3001, 3002, 3003]
  assert ds.meta["seed_ranges"] == {"train": [0, 1000], "test": [1000, 2000], "eval": [2000, 3000],
                                    "val": [3000, 4000]}
  val = set(ds.meta["val_seeds"])
  for split in ("train", "test", "eval"):
    assert not val & set(ds.meta["seeds"][split]), split
  assert "val" not in ds.meta["seeds"]  # hashed by the fingerprint; the validation seeds live apart
  env = _ToyEnv()
  back = dataset.unflatten_params(env, ds.val_params_arrays)
  ref = _configs(env, range(3000, 3004))
  np.testing.assert_array_equal(back.dim, ref.dim)
  np.testing.assert_array_equal(back.size, ref.size)


@pytest.mark.parametrize("kw,match", [
    (dict(val_seed_start=2500), "seed ranges overlap: eval_seed_start=2000 .* > val_seed_start=2500"),
    (dict(val_seed_start=500), "seed ranges overlap: train_seed_start=0 .* > val_seed_start=500"),
    (dict(val_seed_start=0, train_seed_start=900), "seed ranges overlap: val_seed_start=0 .* > train_seed_start=900"),
    (dict(num_val=0), "num_val must be >= 1"),
    (dict(num_val=1001), "num_val=1001 exceeds seed_range=1000"),
    (dict(val_seed_start=2**31 - 10), r"2\*\*31"),
])
def test_bad_validation_settings_are_named(tmp_path, kw, match):
  with pytest.raises(ValueError, match=match):
    collect.collect(_cfg(**kw), tmp_path / "x", **quiet_collect)


def test_validation_settings_change_no_other_array(tmp_path):
  """The demos and held-out configurations are the same bytes (and the same fingerprint) whatever the
  validation split, and as a dataset saved without one; only the val/ hashes differ."""
  a = dataset.load(collect.collect(_cfg(num_val=4, val_seed_start=3000), tmp_path / "a", **quiet_collect))
  b = dataset.load(collect.collect(_cfg(num_val=2, val_seed_start=7000), tmp_path / "b", **quiet_collect))
  for split in ("train", "test"):
    for k in getattr(a, split):
      np.testing.assert_array_equal(getattr(a, split)[k], getattr(b, split)[k], err_msg=f"{split}/{k}")
  for k in a.eval_params_arrays:
    np.testing.assert_array_equal(a.eval_params_arrays[k], b.eval_params_arrays[k], err_msg=k)
  meta = {k: v for k, v in a.meta.items() if k != "val_seeds"}
  none = dataset.load(dataset.save(tmp_path / "none", a.train, a.test, a.eval_params_arrays, meta))
  assert none.val_params_arrays is None
  assert fingerprint.dataset_fingerprint(a) == fingerprint.dataset_fingerprint(b) == fingerprint.dataset_fingerprint(none)
  ha, hb = fingerprint.dataset_array_hashes(a), fingerprint.dataset_array_hashes(b)
  assert sorted(k for k in ha if ha[k] != hb.get(k)) == ["val/.dim", "val/.size"]
  assert not any(k.startswith("val/") for k in fingerprint.dataset_array_hashes(none))


# ---------------------------------------------------------------------------------------------- format

def _saved(tmp_path, val_seeds=(300, 301, 302), num_val=3, name="ds"):
  """(path, train, test, held-out params, validation params, meta) of test_dataset's small dataset."""
  env = _Env()
  held = dataset.flatten_params(jax.vmap(env.sample_params)(jax.random.split(jax.random.key(0), 4)))
  val = dataset.flatten_params(jax.vmap(env.sample_params)(jax.random.split(jax.random.key(1), num_val)))
  train, test = _split(2, 1), _split(1, 2)
  meta = {**_meta(), "val_seeds": list(val_seeds)}
  return tmp_path / name, train, test, held, val, meta


def test_dataset_round_trips_the_validation_configurations(tmp_path):
  path, train, test, held, val, meta = _saved(tmp_path)
  ds = dataset.load(dataset.save(path, train, test, held, meta, val_params=val))
  assert ds.meta["schema_version"] == dataset.SCHEMA_VERSION == 2 and ds.meta["val_seeds"] == [300, 301, 302]
  assert sorted(ds.val_params_arrays) == sorted(val)
  for k in val:
    np.testing.assert_array_equal(ds.val_params_arrays[k], val[k])
    np.testing.assert_array_equal(ds.eval_params_arrays[k], held[k])
  with pytest.raises(ValueError, match="unknown configuration split 'test'"):
    ds.config_params("test")


def test_a_dataset_without_validation_configurations_loads_and_says_so(tmp_path):
  """Schema version 1 (no val_params.npz): the demos and held-out configurations load; asking for the
  validation configurations names the reason and the remedy."""
  path, train, test, held, _, meta = _saved(tmp_path)
  del meta["val_seeds"]
  dataset.save(path, train, test, held, meta)
  m = json.loads((path / "meta.json").read_text())
  (path / "meta.json").write_text(json.dumps({**m, "schema_version": 1}))
  ds = dataset.load(path)
  assert ds.val_params_arrays is None and ds.meta["schema_version"] == 1
  with pytest.raises(dataset.DatasetError, match=r"holds no validation configurations \(val_params.npz is "
                     r"absent; schema version 1\); collect it again"):
    ds.val_params
  with pytest.raises(dataset.DatasetError, match="no validation configurations"):
    ds.config_params("validation")


def test_bad_validation_files_are_named(tmp_path):
  path, train, test, held, val, meta = _saved(tmp_path, val_seeds=(200, 301, 302))  # 200 is an eval seed
  with pytest.raises(dataset.DatasetError, match=r"'val_seeds' shares seeds with seeds.eval: \[200\]"):
    dataset.save(path, train, test, held, meta, val_params=val)
  path, train, test, held, val, meta = _saved(tmp_path, val_seeds=(300, 301))  # 3 configurations, 2 seeds
  with pytest.raises(dataset.DatasetError, match=r"val_params.npz: field .* expected leading dim 2 \(the number "
                     r"of validation seeds"):
    dataset.save(path, train, test, held, meta, val_params=val)
  with pytest.raises(dataset.DatasetError, match="'val_seeds' and the val_params argument go together"):
    dataset.save(path, train, test, held, {k: v for k, v in meta.items() if k != "val_seeds"}, val_params=val)
  path, train, test, held, val, meta = _saved(tmp_path)
  dataset.save(path, train, test, held, meta, val_params=val)
  (path / "val_params.npz").write_bytes((path / "val_params.npz").read_bytes()[:50])
  with pytest.raises(dataset.DatasetError, match=r"val_params.npz: cannot be read \(truncated"):
    dataset.load(path)
  (path / "val_params.npz").unlink()
  with pytest.raises(dataset.DatasetError, match="val_params.npz: missing file"):
    dataset.load(path)


# -------------------------------------------------------------------------------------------- Evaluator

@pytest.mark.slow
def test_evaluator_rolls_out_each_set_on_its_own_configurations():
  from test_evaluate import NUM_CONFIGS, NUM_STEPS, _ToyEnv as _EvalEnv
  env = _EvalEnv()
  held = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(5), NUM_CONFIGS))
  val = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(6), NUM_CONFIGS + 1))
  cfg = dataclasses.replace(config_lib.apply_overrides(config_lib.get_preset("test"), {
      "data.num_points": N, "data.num_steps": NUM_STEPS}), num_seeds=2)
  model = build_model(cfg)
  params = jax.jit(jax.vmap(lambda k: model.init(k, N)))(jax.random.split(jax.random.PRNGKey(0), 2))["params"]
  state = types.SimpleNamespace(params=params, model_state={})
  ev = evaluator.Evaluator(env, model, cfg, held, {}, points_per_wall=16, val_params=val)
  full, periodic = ev(state), ev(state, evaluator.PERIODIC_SETS)
  policy_fn = eval_lib.make_policy_fn(env, model, N, 16)
  run = jax.jit(lambda v, p, k: eval_lib.evaluate_rollouts(env, policy_fn, v, p, k, NUM_STEPS, stacked_seeds=True))
  for name, configs in (("validation", val), ("heldout", held)):  # reference: the set's params and key
    final = jax.device_get(run({"params": params}, configs, evaluator.evaluation_key(cfg, name))[0])
    assert full[name]["per_config"] == eval_lib.per_config_metrics(final), name
  assert np.shape(full["validation"]["per_config"]["performance"]) == (2, NUM_CONFIGS + 1)
  assert full["validation"]["per_config"] != full["heldout"]["per_config"]
  for k in ("success", "performance", "per_config"):  # the top-level keys: the held-out configurations'
    assert full[k] == full["heldout"][k]
  assert periodic["validation"] == full["validation"]
  assert not {"heldout", "success", "per_config"} & set(periodic)
  assert (periodic["rollout_sets"], full["rollout_sets"], ev.rollout_sets) == (1, 2, 2)
  assert list(full["eval_parts_s"]) == ["validation", "heldout"] and list(periodic["eval_parts_s"]) == ["validation"]
  assert sum(full["eval_parts_s"].values()) <= full["eval_s"]
  line = evaluator.eval_line(1, {**full, "train_loss": [0.1, 0.1], "test_loss": [0.2, 0.2]})
  assert "validation: success" in line and "held-out (report): success" in line
  assert evaluator.evaluation_key(cfg, "heldout").tolist() == jax.random.fold_in(
      jax.random.PRNGKey(cfg.seed), 0xE7A1).tolist()  # the held-out key of every run's records
  with pytest.raises(ValueError, match="unknown configuration set 'test'"):
    evaluator.evaluation_key(cfg, "test")
  with pytest.raises(ValueError, match=r"unknown configuration sets \['test'\]"):
    ev(state, ("test",))


# --------------------------------------------------------------------------- the trainer, end to end

class _Spy:
  """The env, recording (host callback) `field(params)` (default: the target_x) of every configuration an
  episode starts from."""

  def __init__(self, env, seen: list, field=lambda params: params.target_x):
    self._env, self._seen, self._field = env, seen, field

  def __getattr__(self, name):
    return getattr(self._env, name)

  def reset_from_params(self, params):
    jax.debug.callback(lambda x: self._seen.extend(np.asarray(x).ravel().tolist()), self._field(params))
    return self._env.reset_from_params(params)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
  """A 2-epoch `test`-preset training on the real env with an evaluation every epoch, on 2 held-out and 2
  validation configurations, its env recording which configurations the rollouts started from."""
  from dense6d_jax import envs
  root = tmp_path_factory.mktemp("valsplit")
  cfg = config_lib.apply_overrides(config_lib.get_preset("test"), [
      f"dataset={root / 'ds'}", "data.num_eval=2", "data.num_val=2", "eval_every=1", "epochs=2"])
  ds = loop.get_dataset(cfg, log=quiet)  # collected before the spy: the demos' episodes are not recorded
  seen: list[float] = []
  make = envs.make
  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(envs, "make", lambda *a, **k: _Spy(make(*a, **k), seen))
    summary = loop.train_and_evaluate(cfg, root / "run", log=quiet)
  return cfg, root, ds, summary, seen


@pytest.mark.slow
def test_training_evaluates_validation_and_reads_held_out_out_at_the_end(tiny_run):
  cfg, root, ds, summary, seen = tiny_run
  val_x = sorted(np.asarray(ds.val_params_arrays[".target_x"]).tolist())
  held_x = sorted(np.asarray(ds.eval_params_arrays[".target_x"]).tolist())
  assert len(set(val_x + held_x)) == 4
  # epoch 1: the validation configurations; epoch 2 (the final evaluation): validation, then held-out
  assert [sorted(seen[i:i + 2]) for i in (0, 2, 4)] == [val_x, val_x, held_x] and len(seen) == 6
  evals = [r for r in loop.MetricsLog(root / "run").read() if r["kind"] == "eval"]
  assert [r["epoch"] for r in evals] == [1, 2]
  first, final = evals
  assert np.shape(first["validation"]["per_config"]["success"]) == (1, 2)
  assert not {"heldout", "success", "per_config"} & set(first)  # no held-out rollout before the end
  for k in ("validation", "heldout"):
    assert summary[k] == final[k] and np.shape(summary[k]["per_config"]["success"]) == (1, 2)
  for k in ("success", "performance", "per_config"):  # the top-level keys: the held-out readout
    assert summary[k] == summary["heldout"][k]
  record = json.loads((root / "run" / "dataset.json").read_text())
  assert sorted(k for k in record["arrays"] if k.startswith("val/")) == sorted(
      f"val/{k}" for k in ds.val_params_arrays)


@pytest.mark.slow
def test_evaluate_trace_episode_and_compare_runs_take_the_split(tiny_run, capsys):
  from experiments import compare_runs, evaluate as evaluate_cli, trace_episode
  cfg, root, ds, summary, _ = tiny_run
  run = root / "run"
  for split in ("validation", "heldout"):
    assert evaluate_cli.main([f"--workdir={run}", f"--split={split}"]) == 0
    out = json.loads((run / f"eval_2_{split}.json").read_text())
    assert out[split]["per_config"] == summary[split]["per_config"]
    assert ("heldout" if split == "validation" else "validation") not in out
  assert "validation: success rate" in capsys.readouterr().out
  assert evaluate_cli.main([f"--workdir={run}", "--split=test"]) == 1
  assert "--split" in capsys.readouterr().err
  # trace_episode replays configuration i of the split: its TaskParams are the split's i-th
  for split, arrays in (("validation", ds.val_params_arrays), ("heldout", ds.eval_params_arrays)):
    tr = trace_episode.trace(str(run), 1, 0, split=split)
    assert tr["split"] == split
    near = arrays[".target_x"][1] - arrays[".target_size"][1][0] / 2 - arrays[".target_wall"][1]
    assert tr["target_near_wall_x"] == pytest.approx(float(near), rel=1e-6)
    assert tr["recorded_success"] == summary[split]["per_config"]["success"][0][1]
  with pytest.raises(ValueError, match=r"2 is not a held-out configuration index \(0..1\)"):
    trace_episode.trace(str(run), 2, 0, split="heldout")
  assert trace_episode.main([f"--workdir={run}", "--configs=0"]) == 0
  assert capsys.readouterr().out.startswith("validation configuration 0 (seed index 0, epoch 2)")
  # compare_runs pairs the run with itself on either split (each split's configuration hashes are checked)
  for split in ("validation", "heldout"):
    summ, lines = compare_runs.compare([((run, None), (run, None))], split=split)
    assert summ["episodes"] == 2 and summ["only_a"] == summ["only_b"] == 0 and "not checked" not in lines[0]


@pytest.mark.slow
def test_render_run_pours_the_evaluated_episode(tiny_run, tmp_path):
  # experiments.render --run draws validation configuration i from the run's batched evaluation, rolled out again:
  # the recorded final performance of that episode (its 6 decimals); --single_replay replays the episode alone,
  # to the round-off a single rollout differs from the vmapped one by.
  from experiments import render
  _, root, _, summary, _ = tiny_run
  for config in (0, 1):
    res = render.render(str(tmp_path / f"p{config}.gif"), run=str(root / "run"), config=config,
                        log=lambda s: None)
    want = summary["validation"]["per_config"]["performance"][0][config]
    assert round(float(res["recording"]["performance"][-1]), 6) == want
  one = render.render(str(tmp_path / "one.gif"), run=str(root / "run"), config=1, single_replay=True,
                      log=lambda s: None)
  np.testing.assert_allclose(one["recording"]["performance"][-1], want, rtol=1e-5, atol=1e-6)
  demo = render.render(str(tmp_path / "d.gif"), run=str(root / "run"), config=1, demonstrator=True,
                       log=lambda s: None)
  assert demo["recording"]["pos"].shape == res["recording"]["pos"].shape  # same env, same configuration
  np.testing.assert_array_equal(demo["recording"]["pos"][0], res["recording"]["pos"][0])
  with pytest.raises(ValueError, match=r"--config: 2 is not a validation configuration index"):
    render.render(str(tmp_path / "x.gif"), run=str(root / "run"), config=2)


@pytest.mark.slow
def test_training_on_a_dataset_without_validation_configurations_names_it(tiny_run, tmp_path):
  cfg, root, _, _, _ = tiny_run
  old = tmp_path / "old"
  shutil.copytree(root / "ds", old)
  (old / "val_params.npz").unlink()
  m = json.loads((old / "meta.json").read_text())
  del m["val_seeds"]
  (old / "meta.json").write_text(json.dumps({**m, "schema_version": 1}))
  with pytest.raises(dataset.DatasetError, match="holds no validation configurations"):
    loop.train_and_evaluate(dataclasses.replace(cfg, dataset=str(old), collect=False), tmp_path / "run", log=quiet)
