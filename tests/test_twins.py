"""Readout twins (rp_dense <-> sfp_dense): the same training, evaluated with each head's readout.

`heads.readout_twins` pairs heads whose losses are the same function; the config's `eval_twins` rolls the
trained networks out with each twin at every evaluation; `experiments.table1 --assemble` takes a head with
no run of its own from its twin's runs.
"""

import dataclasses
import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import heads, report
from dense6d_jax.train import config as config_lib, evaluator, step as step_lib
from dense6d_jax.train._model import build_model
from test_evaluate import NUM_CONFIGS, NUM_STEPS, _ToyEnv
from test_train import N, _device_data, synthetic_config, synthetic_dataset


def _batch(key, b=3, n=32):
  k1, k2, k3 = jax.random.split(key, 3)
  points = jax.random.uniform(k1, (b, n, 3), minval=-0.1, maxval=0.1)
  classes = jax.nn.one_hot(jnp.where(jnp.arange(n) < n // 2, 0, 2), 3)[None].repeat(b, 0)
  mask = jnp.ones((b, n), bool).at[:, -3:].set(False)
  action = jax.random.normal(k2, (b, 6)) * jnp.array([0.01] * 3 + [0.05] * 3)
  return dict(points=points, classes=classes, mask=mask, action=action, pivot=points[:, 0]), k3


def _rodrigues64(r):
  th = np.linalg.norm(r)
  if th < 1e-15:
    return np.eye(3)
  k = np.asarray(r, np.float64) / th
  kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
  return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


TRANS, ROT = 0.02, 0.05  # metres and radians per network unit (the heads' defaults)


def _dense_loss64(outputs, batch):
  """Eq. 2 as the heads read it, in float64: per cloud the mean over valid points of ||z_i - T*_i / scale||
  with T*_i = (r, t + (R - I)(p_i - o)), then the mean over clouds; and its gradient in the outputs."""
  z = np.asarray(outputs, np.float64)
  loss, grad = 0.0, np.zeros_like(z)
  b = len(z)
  for j in range(b):
    pts, mask = np.asarray(batch["points"][j], np.float64), np.asarray(batch["mask"][j])
    a, o = np.asarray(batch["action"][j], np.float64), np.asarray(batch["pivot"][j], np.float64)
    r_mat = _rodrigues64(a[3:])
    labels = np.concatenate([np.broadcast_to(a[3:], pts.shape), a[:3] + (pts - o) @ (r_mat - np.eye(3)).T], 1)
    diff = z[j] - labels / np.array([ROT] * 3 + [TRANS] * 3)
    err = np.linalg.norm(diff, axis=1)
    loss += err[mask].mean() / b
    grad[j][mask] = diff[mask] / err[mask, None] / mask.sum() / b
  return loss, grad


def _action_at64(z, p_i, o):
  """The action about o implied by network output z (6,) at p_i: r = r_i, t = tau_i - (R - I)(p_i - o)."""
  r, tau = np.asarray(z[:3], np.float64) * ROT, np.asarray(z[3:], np.float64) * TRANS
  return np.concatenate([tau - (_rodrigues64(r) - np.eye(3)) @ (np.asarray(p_i, np.float64) - o), r])


def test_readout_twins_pair_rp_dense_and_sfp_dense_and_share_the_loss():
  assert {n: sorted(heads.readout_twins(n)) for n in heads.names()} == {
      "flow": [], "sfp_single": [], "rp_dense": ["sfp_dense"], "sfp_dense": ["rp_dense"], "lwp_dense": []}
  twin = heads.readout_twins("rp_dense", dense_points="all", trans_scale=0.01)["sfp_dense"]
  assert (twin.name, twin.select, twin.train_on, twin.dense_points, twin.trans_scale) == (
      "sfp_dense", "pivot", "dense", "all", 0.01)
  # Options one head does not take make no twin; differing training fields make none either.
  assert heads.readout_twins("flow", consistency_weight=0.2) == {}

  rp, sfp = heads.get("rp_dense"), heads.get("sfp_dense")
  assert (rp.trans_scale, rp.rot_scale) == (sfp.trans_scale, sfp.rot_scale) == (TRANS, ROT)
  batch, key = _batch(jax.random.PRNGKey(0))
  outputs = jax.random.normal(key, batch["points"].shape[:2] + (6,))
  loss_grad = lambda h: jax.jit(jax.value_and_grad(lambda o: h.loss(o, batch)[0]))(outputs)
  (l_rp, g_rp), (l_sfp, g_sfp) = loss_grad(rp), loss_grad(sfp)
  want_loss, want_grad = _dense_loss64(outputs, jax.device_get(batch))
  assert float(l_rp) == float(l_sfp)  # one function: bit for bit
  np.testing.assert_array_equal(np.asarray(g_rp), np.asarray(g_sfp))
  np.testing.assert_allclose(float(l_rp), want_loss, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(g_rp), want_grad, rtol=1e-4, atol=1e-7)  # zero at the masked points
  # ... and only the readout differs: SFP-Dense reads point 0 (the pivot), RP-Dense a uniformly random valid point.
  pts, mask = np.asarray(batch["points"][0], np.float64), np.asarray(batch["mask"][0])
  z = np.asarray(outputs[0], np.float64)
  at = np.stack([_action_at64(z[i], pts[i], pts[0]) for i in range(len(pts))])
  args = (outputs[0], batch["points"][0], batch["classes"][0], batch["mask"][0])
  sfp_act, rp_act = jax.jit(sfp.action), jax.jit(rp.action)
  np.testing.assert_allclose(np.asarray(sfp_act(*args, jax.random.PRNGKey(3)), np.float64), at[0], rtol=1e-5, atol=1e-7)
  chosen = []
  for k in range(24):
    a = np.asarray(rp_act(*args, jax.random.PRNGKey(k)), np.float64)
    match = np.flatnonzero(np.all(np.abs(at - a) <= 1e-5 * np.abs(at) + 1e-7, axis=1))
    assert len(match) == 1 and mask[match[0]], (k, match)
    chosen.append(int(match[0]))
  assert len(set(chosen)) > 12 and set(chosen) != {0}  # 24 draws of 29 points: many distinct points


@pytest.mark.slow
def test_twins_train_bit_identically(tmp_path):
  """Same seed, same data: an sfp_dense training is the rp_dense training, update for update (CPU)."""
  ds_path = synthetic_dataset(tmp_path / "ds")
  params, losses = {}, {}
  for head in ("rp_dense", "sfp_dense"):
    cfg = synthetic_config(ds_path, head=head)
    model, data = _device_data(cfg, ds_path)
    mesh = step_lib.make_mesh()
    state = jax.device_put(step_lib.init_state(model, step_lib.make_optimizer(cfg.lr), cfg.seeds, N),
                           step_lib.replicated(mesh))
    epoch = step_lib.jitted_train_epoch(model, cfg.lr, data["action"].shape[0], cfg.batch_size, mesh)
    for _ in range(2):
      state, m = epoch(state, data)
    params[head] = jax.tree.map(np.asarray, state.params)
    losses[head] = np.asarray(m["loss"])
  assert int(state.step[0]) > 0
  for a, b in zip(jax.tree.leaves(params["rp_dense"]), jax.tree.leaves(params["sfp_dense"])):
    np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(losses["rp_dense"], losses["sfp_dense"])


@pytest.mark.slow
def test_eval_twins_equal_the_twin_heads_own_evaluation():
  env = _ToyEnv()
  eval_params = jax.vmap(env.sample_params)(jax.random.split(jax.random.PRNGKey(5), NUM_CONFIGS))
  base = dataclasses.replace(config_lib.apply_overrides(config_lib.get_preset("test"), {"data.num_points": N, "data.num_steps": NUM_STEPS}), num_seeds=2)
  model = build_model(base)
  params = jax.jit(jax.vmap(lambda k: model.init(k, N)))(jax.random.split(jax.random.PRNGKey(0), 2))["params"]
  state = types.SimpleNamespace(params=params, model_state={})

  def run(head, twins):
    cfg = dataclasses.replace(base, head=head, eval_twins=twins)
    return evaluator.Evaluator(env, build_model(cfg), cfg, eval_params, {}, points_per_wall=16)(state)

  with_twin, sfp = run("rp_dense", True), run("sfp_dense", False)
  assert sorted(with_twin["twins"]) == ["sfp_dense"] and "twins" not in sfp
  assert list(with_twin["eval_parts_s"]) == ["heldout", "sfp_dense/heldout"]  # where eval_s goes
  for k in ("success", "performance", "per_config"):
    assert with_twin["twins"]["sfp_dense"][k] == sfp[k]  # the twin's == an sfp_dense evaluation
  assert np.asarray(sfp["per_config"]["performance"]).shape == (2, NUM_CONFIGS)
  assert with_twin["per_config"] != sfp["per_config"]    # the readouts do act differently here
  line = evaluator.eval_line(1, {**with_twin, "train_loss": [0.1, 0.1], "test_loss": [0.2, 0.2]})  # no splits here
  assert "sfp_dense (same networks): success" in line
  with pytest.raises(ValueError, match="eval_twins"):
    dataclasses.replace(base, eval_twins="yes")
  assert config_lib.get_preset("paper").eval_twins is True
  assert "eval_twins" in config_lib.RESUMABLE_FIELDS


def _record(root, tag, cfg, seeds, success, twin_success=None):
  d = root / tag
  d.mkdir(parents=True)
  (d / "config.json").write_text(json.dumps(cfg.to_dict()))
  n = len(seeds)
  per_config = lambda s: {"success": [[s] * 4] * n, "performance": [[0.5] * 4] * n}
  summ = {"head": cfg.head, "complete": True, "epoch": cfg.epochs, "seeds": seeds,
          "train_loss": [0.1] * n, "test_loss": [0.2] * n, "success": [success] * n,
          "performance": [0.5] * n, "per_config": per_config(success), "dataset_sha256": "abc",
          "hardware": {"devices": ["cpu"], "jax": "x", "backend": "cpu"},
          "validation": {"success": [success / 2] * n}}
  if twin_success is not None:
    summ["twins"] = {"sfp_dense": {"success": [twin_success] * n, "performance": [0.25] * n,
                                   "per_config": per_config(twin_success),
                                   "validation": {"success": [twin_success / 2 + 0.125] * n}}}
  (d / "summary.json").write_text(json.dumps(summ))


def test_assemble_takes_sfp_dense_from_the_rp_dense_runs(tmp_path):
  base = config_lib.get_preset("test")
  _record(tmp_path, "rp_dense", dataclasses.replace(base, head="rp_dense", num_seeds=2), [0, 1], 1.0, 0.0)
  summaries, pending, _ = report.assemble(tmp_path, ["rp_dense", "sfp_dense"], [0, 1], base)
  assert not pending
  sfp, rp = summaries["sfp_dense"], summaries["rp_dense"]
  assert sfp["readout_of"] == "rp_dense" and "readout_of" not in rp
  assert sfp["success"] == [0.0, 0.0] and rp["success"] == [1.0, 1.0] and sfp["performance"] == [0.25, 0.25]
  assert sfp["train_loss"] == rp["train_loss"] and sfp["per_config"]["success"] == [[0.0] * 4] * 2
  # Validation success from each readout's own record; the reading names the test preset's differences.
  assert rp["validation"]["success"] == [0.5, 0.5] and sfp["validation"]["success"] == [0.125, 0.125]
  assert rp["reading"] == sfp["reading"] == "ours: fps_start=fixed, dof=3, observation=surface"
  md = report.render_table(summaries, "cmd", {"devices": ["cpu"], "backend": "cpu", "num_devices": 1,
                                              "cpu": "x", "cpu_count": 2, "jax": "x"}, "cfg")
  assert "SFP-Dense was not trained apart: it is the RP-Dense networks" in md
  assert "| SFP-Dense | `0000` | -1.00 ± 0.00 |" in md  # paired against RP-Dense, configuration by configuration

  # An sfp_dense run of its own wins; a twin source without the readout is listed, not used.
  other = tmp_path / "b"
  _record(other, "rp_dense", dataclasses.replace(base, head="rp_dense"), [0], 1.0)  # eval_twins was off
  summaries, pending, _ = report.assemble(other, ["sfp_dense"], [0], base)
  assert summaries == {} and "has no sfp_dense readout" in pending[0] and "from the rp_dense runs" in pending[0]
  _record(other, "sfp_dense", dataclasses.replace(base, head="sfp_dense"), [0], 0.5)
  summaries, pending, _ = report.assemble(other, ["sfp_dense"], [0], base)
  assert not pending and summaries["sfp_dense"]["success"] == [0.5] and "readout_of" not in summaries["sfp_dense"]


def test_a_variant_is_tabulated_beside_the_table_labelled_and_paired(tmp_path, capsys):
  """`assemble_variant`: another config's runs as rows named by the fields they change, read out with their
  twin too, paired against the table's RP-Dense; `experiments.table1 --variant` refuses a bad spec and a
  variant without --assemble."""
  base = config_lib.get_preset("test")
  _record(tmp_path / "main", "rp_dense", dataclasses.replace(base, head="rp_dense", num_seeds=2), [0, 1], 1.0, 0.0)
  tool = config_lib.apply_overrides(base, ["head=rp_dense", "head_options.dense_points=tool", "num_seeds=2"])
  _record(tmp_path / "tool", "rp_dense", tool, [0, 1], 0.5, 0.25)
  assert report.variant_label(tool, base) == ["head_options.dense_points=tool"]
  with pytest.raises(ValueError, match="the table's own config"):
    report.variant_label(dataclasses.replace(base, head="flow"), base)
  rows, pending, _ = report.assemble_variant(tmp_path / "tool", ["rp_dense", "sfp_dense"], [0, 1], base)
  assert not pending and sorted(rows) == ["rp_dense [head_options.dense_points=tool]",
                                          "sfp_dense [head_options.dense_points=tool]"]
  rp_v = rows["rp_dense [head_options.dense_points=tool]"]
  assert rp_v["head"] == "rp_dense" and rp_v["success"] == [0.5, 0.5] and rp_v["reading"] == "ours: dense_points=tool, fps_start=fixed, dof=3, observation=surface"
  assert rows["sfp_dense [head_options.dense_points=tool]"]["success"] == [0.25, 0.25]
  summaries, _, _ = report.assemble(tmp_path / "main", ["rp_dense"], [0, 1], base)
  md = report.render_table({**summaries, **rows}, "cmd", {"devices": ["cpu"], "backend": "cpu", "num_devices": 1,
                                                          "cpu": "x", "cpu_count": 2, "jax": "x"}, "cfg")
  assert "| RP-Dense [head_options.dense_points=tool] | ours: dense_points=tool, fps_start=fixed, dof=3, observation=surface |" in md
  # Paired against the table's own RP-Dense (success 1 on every configuration): 0.5 - 1 and 0.25 - 1.
  assert "| RP-Dense [head_options.dense_points=tool] | `1111` | -0.50 ± 0.00 |" in md
  assert "| SFP-Dense [head_options.dense_points=tool] | `0000` | -0.75 ± 0.00 |" in md  # its twin readout
  assert md.count("was not trained apart") == 0  # the main table has no SFP-Dense row here

  from experiments import table1
  argv = ["--preset=test", "--seeds=2", f"--workdir={tmp_path}/main", f"--results={tmp_path}/res", "--heads=rp_dense"]
  assert table1.main(argv + [f"--variant={tmp_path}/tool:rp_dense"]) == 1
  assert "needs --assemble" in capsys.readouterr().err
  assert table1.main(argv + ["--assemble", f"--variant={tmp_path}/tool"]) == 1
  assert "want ROOT:HEAD" in capsys.readouterr().err
  assert table1.main(argv + ["--assemble", f"--variant={tmp_path}/tool:rp_dense,sfp_dense"]) == 0
  out = (tmp_path / "res" / "table1.md").read_text()
  assert "| SFP-Dense [head_options.dense_points=tool] |" in out and "labelled variant rows" in out
  assert (tmp_path / "res" / "fig4.png").read_bytes()[:4] == b"\x89PNG"
