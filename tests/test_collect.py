"""Demo collection: the machinery on a toy rigid env (fast), then the real pour-water env end to end."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from dense6d_jax import envs, geometry
from dense6d_jax.data import collect, dataset, observation
from dense6d_jax.sim import Walls
from experiments import collect_demos


# ----------------------------------------------------------------------------------------------------------
# A toy env: a rigid two-wall "tool", one target wall, the ground, and particles; success iff params.dim even.

@struct.dataclass
class _Params:
  dim: jax.Array
  size: jax.Array


@struct.dataclass
class _State:
  pivot: jax.Array
  rot: jax.Array
  params: _Params
  metrics: dict


_Walls = Walls  # the simulator's collider type, as the real env returns it


@dataclasses.dataclass(frozen=True)
class _ToyConfig:
  num_particles: int = 6


class _ToyEnv:
  config = _ToyConfig()

  def sample_params(self, key):
    k1, k2 = jax.random.split(key)
    return _Params(dim=jax.random.randint(k1, (), 0, 4), size=0.1 + 0.1 * jax.random.uniform(k2))

  def _metrics(self, p, rejected=False):
    return {"success": p.dim % 2 == 0, "performance": p.dim.astype(jnp.float32) / 4,
            "rejected": jnp.asarray(rejected)}

  def reset_from_params(self, p):
    return _State(pivot=jnp.array([0.0, 0.0, 0.1]), rot=jnp.eye(3), params=p, metrics=self._metrics(p))

  def step(self, s, a):
    r = geometry.axis_angle_to_matrix(a[3:])
    return s.replace(pivot=s.pivot + a[:3], rot=r @ s.rot, metrics=self._metrics(s.params))

  def tool_pose(self, s):
    return s.pivot, s.rot

  def walls(self, s):
    local_c = jnp.array([[0.0, 0, 0.01], [s.params.size, 0, 0.05]])
    tool_c = s.pivot + local_c @ s.rot.T
    center = jnp.concatenate([tool_c, jnp.array([[0.5, 0, 0.1], [0, 0, -0.01]])])
    rot = jnp.stack([s.rot, s.rot, jnp.eye(3), jnp.eye(3)])
    half = jnp.stack([jnp.array([s.params.size, 0.1, 0.01]), jnp.array([0.01, 0.1, 0.05]),
                      jnp.array([0.01, 0.1, 0.1]), jnp.array([1.0, 1.0, 0.01])])
    return _Walls(center, rot, half, jnp.array([0, 0, 1, 2]), jnp.ones(4, bool))

  def water(self, s):
    n = self.config.num_particles
    pos = jnp.linspace(0.0, 0.05, 3 * n).reshape(n, 3) + s.pivot
    return pos, jnp.arange(n) < s.params.dim + 2


class _Demo:
  ACTION = jnp.array([0.01, 0.0, 0.02, 0.0, 0.05, 0.0])

  @staticmethod
  def init(state):
    return jnp.zeros((), jnp.int32)

  @staticmethod
  def act(state, demo_state):
    return _Demo.ACTION * (1 + demo_state % 2), demo_state + 1


def _cfg(**kw):
  base = dict(num_demos=3, num_test_demos=2, num_eval=3, num_steps=4, num_points=16, points_per_wall=4,
              batch_size=2, train_seed_start=0, test_seed_start=1000, eval_seed_start=2000, seed_range=1000)
  base.update(kw)
  return collect.CollectConfig(**base)


def _successful_seeds(start, count):
  """Independent reference: the first `count` seeds >= start whose sampled params succeed."""
  out, s = [], start
  env = _ToyEnv()
  while len(out) < count:
    p = env.sample_params(jax.random.split(jax.random.key(s))[0])
    if int(p.dim) % 2 == 0:
      out.append(s)
    s += 1
  return out


def test_collect_toy(tmp_path):
  lines = []
  cfg = _cfg()
  path = collect.collect(cfg, tmp_path / "ds", env=_ToyEnv(), demonstrator=_Demo, log=lines.append)
  ds = dataset.load(path)
  assert any("episodes/s" in l and "ETA" in l for l in lines)
  assert any(l.startswith("compiled") for l in lines)
  # only successful episodes, in seed order, from disjoint ranges
  assert ds.meta["seeds"]["train"] == _successful_seeds(0, 3)
  assert ds.meta["seeds"]["test"] == _successful_seeds(1000, 2)
  assert ds.meta["seeds"]["eval"] == [2000, 2001, 2002]
  s_train, s_test, s_eval = (set(ds.meta["seeds"][k]) for k in ("train", "test", "eval"))
  assert not (s_train & s_test or s_train & s_eval or s_test & s_eval)
  assert ds.train["episode_success"].all() and ds.test["episode_success"].all()
  assert ds.train["points"].shape == (3 * 4, 16, 3) and ds.test["points"].shape == (2 * 4, 16, 3)
  # eval params == the env's params for the eval seeds (independent recomputation)
  env = _ToyEnv()
  ref = jax.vmap(lambda s: env.sample_params(jax.random.split(jax.random.key(s))[0]))(jnp.arange(2000, 2003))
  back = dataset.unflatten_params(env, ds.eval_params_arrays)
  np.testing.assert_array_equal(back.dim, ref.dim)
  np.testing.assert_array_equal(back.size, ref.size)
  assert ds.meta["stats"]["eval"]["demonstrator_success"] == pytest.approx(np.mean(np.asarray(ref.dim) % 2 == 0))

  # every recorded pair == a step-by-step replay with the documented keys (a Python loop reference)
  observe = jax.jit(lambda s, k: observation.observe(env, s, k, 16, 4))
  for e, seed in enumerate(ds.meta["seeds"]["train"]):
    k_params, k_obs = jax.random.split(jax.random.key(seed))
    state = env.reset_from_params(env.sample_params(k_params))
    demo_state = _Demo.init(state)
    for t in range(cfg.num_steps):
      i = e * cfg.num_steps + t
      assert ds.train["episode"][i] == e and ds.train["step"][i] == t
      obs = observe(state, jax.random.fold_in(k_obs, t))
      np.testing.assert_allclose(ds.train["points"][i], obs.points, atol=1e-6)
      np.testing.assert_array_equal(ds.train["classes"][i], obs.classes)
      np.testing.assert_array_equal(ds.train["mask"][i], obs.mask)
      np.testing.assert_allclose(ds.train["pivot"][i], state.pivot, atol=1e-6)
      action, demo_state = _Demo.act(state, demo_state)
      np.testing.assert_allclose(ds.train["action"][i], action)
      state = env.step(state, action)


class _OverflowingEnv(_ToyEnv):
  """The toy env whose simulator drops 3 neighbour candidates in every step of a dim-2 configuration."""

  def _metrics(self, p, rejected=False):
    return {**super()._metrics(p, rejected), "overflow": jnp.where(p.dim == 2, 3, 0).astype(jnp.int32)}


def test_the_stats_name_the_kept_episodes_that_overflowed(tmp_path):
  lines = []
  cfg = _cfg(num_demos=8, eval_demonstrator=False)
  ds = dataset.load(collect.collect(cfg, tmp_path / "ds", env=_OverflowingEnv(), demonstrator=_Demo,
                                    log=lines.append))
  env = _ToyEnv()
  dims = {s: int(env.sample_params(jax.random.split(jax.random.key(s))[0]).dim) for s in ds.meta["seeds"]["train"]}
  want = [s for s, d in dims.items() if d == 2]
  assert want and len(want) < len(dims)  # the seeds exercise both kinds
  got = ds.meta["stats"]["train"]["overflow"]
  assert got == {"episodes": len(want), "dropped": 3 * cfg.num_steps * len(want), "seeds": want}
  assert any(f"[train] {len(want)} kept episode(s) overflowed" in l for l in lines)
  assert "overflow" not in ds.train  # stats only: the stored arrays (and the fingerprint) are as before
  plain = dataset.load(collect.collect(cfg, tmp_path / "plain", env=_ToyEnv(), demonstrator=_Demo, log=lambda _: None))
  assert plain.meta["stats"]["train"]["overflow"] == {"episodes": 0, "dropped": 0, "seeds": []}


def test_camera_observation_is_what_the_demos_record(tmp_path):
  """`observation="camera"`: every recorded cloud is `observe(..., observation="camera")` with the config's
  camera size, and the dataset's meta names the mode (what the evaluation's policy reads)."""
  from dense6d_jax.data import camera as camera_lib
  cfg = _cfg(observation="camera", camera_width=24, camera_height=20, eval_demonstrator=False)
  ds = dataset.load(collect.collect(cfg, tmp_path / "ds", env=_ToyEnv(), demonstrator=_Demo, log=lambda _: None))
  assert (ds.meta["observation"], ds.meta["camera_width"], ds.meta["camera_height"]) == ("camera", 24, 20)
  kw = observation.observe_kwargs_from_meta(ds.meta)
  assert kw["observation"] == "camera" and (kw["camera"].width, kw["camera"].height) == (24, 20)
  env = _ToyEnv()
  cam = jax.jit(lambda s, k: observation.observe(env, s, k, 16, 4, observation="camera",
                                                 camera=camera_lib.Camera(width=24, height=20)))
  surf = jax.jit(lambda s, k: observation.observe(env, s, k, 16, 4))
  seed = ds.meta["seeds"]["train"][0]
  k_params, k_obs = jax.random.split(jax.random.key(seed))
  state = env.reset_from_params(env.sample_params(k_params))
  demo_state = _Demo.init(state)
  for t in range(cfg.num_steps):
    obs = cam(state, jax.random.fold_in(k_obs, t))
    np.testing.assert_allclose(ds.train["points"][t], obs.points, atol=1e-6)
    np.testing.assert_array_equal(ds.train["mask"][t], obs.mask)
    assert not np.allclose(obs.points, surf(state, jax.random.fold_in(k_obs, t)).points)
    action, demo_state = _Demo.act(state, demo_state)
    state = env.step(state, action)
  # a surface dataset's meta (and one written before the field existed) reads as "surface"
  assert observation.observe_kwargs_from_meta({})["observation"] == "surface"


def test_batch_size_does_not_change_the_data(tmp_path):
  a = collect.collect(_cfg(batch_size=2, eval_demonstrator=False), tmp_path / "a", env=_ToyEnv(),
                      demonstrator=_Demo, log=lambda _: None)
  b = collect.collect(_cfg(batch_size=5, eval_demonstrator=False), tmp_path / "b", env=_ToyEnv(),
                      demonstrator=_Demo, log=lambda _: None)
  da, db = dataset.load(a), dataset.load(b)
  for k in da.train:
    np.testing.assert_allclose(da.train[k], db.train[k], atol=1e-6)


def test_keep_failed_and_attempt_cap(tmp_path):
  path = collect.collect(_cfg(keep_failed=True, eval_demonstrator=False), tmp_path / "k", env=_ToyEnv(),
                         demonstrator=_Demo, log=lambda _: None)
  ds = dataset.load(path)
  assert ds.meta["seeds"]["train"] == [0, 1, 2] and ds.meta["keep_failed"] is True
  with pytest.raises(RuntimeError, match="only 0 of 3 episodes succeeded"):
    collect.collect(_cfg(max_attempts=2), tmp_path / "never", env=_NeverEnv(), demonstrator=_Demo,
                    log=lambda _: None)
  assert not (tmp_path / "never").exists()


class _NeverEnv(_ToyEnv):
  def _metrics(self, p, rejected=False):
    return {**super()._metrics(p, rejected), "success": jnp.asarray(False)}


class _SteerDemo:
  """Closed-loop toy demonstrator: half the way to a goal pivot each step, so a perturbed state gets a
  different (corrective) label."""
  GOAL = jnp.array([0.3, 0.0, 0.2])

  @staticmethod
  def init(state):
    return jnp.zeros((), jnp.int32)

  @staticmethod
  def act(state, demo_state):
    return jnp.concatenate([0.5 * (_SteerDemo.GOAL - state.pivot), jnp.array([0.0, 0.02, 0.0])]), demo_state + 1


class _PivotScoredEnv(_ToyEnv):
  """Performance = the pivot's x, so a noisy execution scores differently from the clean one."""

  def _metrics(self, p, rejected=False):
    return {**super()._metrics(p, rejected), "performance": jnp.float32(0.0)}

  def step(self, s, a):
    s = super().step(s, a)
    return s.replace(metrics={**s.metrics, "performance": s.pivot[0]})


def test_action_noise_executes_noise_and_records_the_clean_label(tmp_path):
  """DART demos: the env executes label + noise from the documented key stream; every recorded label is the
  demonstrator's action at the (perturbed) state it saw; params and observation keys are untouched."""
  env = _PivotScoredEnv()
  cfg = _cfg(num_steps=6, action_noise=0.01, rotation_noise=0.05)
  path = collect.collect(cfg, tmp_path / "noisy", env=env, demonstrator=_SteerDemo, log=lambda _: None)
  clean_path = collect.collect(dataclasses.replace(cfg, action_noise=0.0, rotation_noise=0.0),
                               tmp_path / "clean", env=env, demonstrator=_SteerDemo, log=lambda _: None)
  ds, dc = dataset.load(path), dataset.load(clean_path)
  assert ds.meta["seeds"] == dc.meta["seeds"]  # success depends on params only: the same seeds kept
  assert ds.meta["collect_config"]["action_noise"] == 0.01
  np.testing.assert_array_equal(ds.train["points"][ds.train["step"] == 0], dc.train["points"][dc.train["step"] == 0])
  assert not np.allclose(ds.train["action"], dc.train["action"])  # later states, hence labels, differ
  # the eval-config demonstrator score is the clean demonstrator's
  assert ds.meta["stats"]["eval"] == dc.meta["stats"]["eval"]

  # Python-loop reference with the documented keys
  observe = jax.jit(lambda s, k: observation.observe(env, s, k, 16, 4))
  std = np.array([0.01] * 3 + [0.05] * 3, np.float32)
  noise_seen = []
  for e, seed in enumerate(ds.meta["seeds"]["train"]):
    k_params, k_obs = jax.random.split(jax.random.key(seed))
    k_noise = jax.random.fold_in(jax.random.key(seed), collect.NOISE_STREAM)
    state = env.reset_from_params(env.sample_params(k_params))
    for t in range(cfg.num_steps):
      i = e * cfg.num_steps + t
      obs = observe(state, jax.random.fold_in(k_obs, t))
      np.testing.assert_allclose(ds.train["points"][i], obs.points, atol=1e-5)
      action, _ = _SteerDemo.act(state, jnp.int32(t))
      np.testing.assert_allclose(ds.train["action"][i], action, atol=1e-6)
      noise = std * np.asarray(jax.random.normal(jax.random.fold_in(k_noise, t), (6,)))
      noise_seen.append(noise / std)
      state = env.step(state, action + noise)
  z = np.concatenate(noise_seen)
  assert z.size == 3 * 6 * 6 and 0.5 < z.std() < 1.5 and abs(z.mean()) < 0.5  # standard normal draws


def test_noise_phases_gate_the_noise():
  """Noise only at steps whose demonstrator phase (before acting) is listed; a state without `phase` -> error."""
  class PhaseDemo(_SteerDemo):
    @staticmethod
    def init(state):
      return _PhaseState(phase=jnp.int32(0))

    @staticmethod
    def act(state, demo_state):
      a, _ = _SteerDemo.act(state, jnp.int32(0))
      return a, _PhaseState(phase=demo_state.phase + 1)

  cfg = _cfg(num_steps=5, action_noise=0.02, noise_phases=(1, 3))
  rec = jax.jit(jax.vmap(collect._episode_fn(_ToyEnv(), PhaseDemo, cfg)))(jnp.arange(2))
  noisy = np.any(np.asarray(rec["executed"] != rec["action"]), -1)
  np.testing.assert_array_equal(noisy, [[False, True, False, True, False]] * 2)
  with pytest.raises(ValueError, match="needs a demonstrator state with a `phase` field"):
    collect._episode_fn(_ToyEnv(), _SteerDemo, cfg)(jnp.int32(0))


@struct.dataclass
class _PhaseState:
  phase: jax.Array


@struct.dataclass
class _LiftParams:
  dim: jax.Array
  size: jax.Array
  init_pos: jax.Array


class _LiftEnv(_ToyEnv):
  """Params with a start pivot (`init_pos`); performance = the pivot's height."""

  def sample_params(self, key):
    p = super().sample_params(key)
    return _LiftParams(dim=p.dim, size=p.size, init_pos=jnp.array([0.0, 0.0, 0.1]))

  def reset_from_params(self, p):
    return super().reset_from_params(p).replace(pivot=p.init_pos)

  def step(self, s, a):
    s = super().step(s, a)
    return s.replace(metrics={**s.metrics, "performance": s.pivot[2]})


@pytest.mark.parametrize("fraction", [0.0, 0.5, 1.0])
def test_init_lift_raises_the_demo_starts_only(tmp_path, fraction):
  """A fraction of the demo episodes start higher by U(0, max) from the documented key; the eval
  configurations and the demonstrator's score on them are the unlifted ones."""
  env = _LiftEnv()
  cfg = _cfg(num_demos=6, num_steps=3, init_lift_max=0.2, init_lift_fraction=fraction)
  ds = dataset.load(collect.collect(cfg, tmp_path / "lift", env=env, demonstrator=_SteerDemo, log=lambda _: None))
  dc = dataset.load(collect.collect(dataclasses.replace(cfg, init_lift_max=0.0), tmp_path / "flat", env=env,
                                    demonstrator=_SteerDemo, log=lambda _: None))
  start = ds.train["pivot"][ds.train["step"] == 0, 2]
  want = []
  for seed in ds.meta["seeds"]["train"]:
    ku, kh = jax.random.split(jax.random.fold_in(jax.random.key(seed), collect.LIFT_STREAM))
    lifted = float(jax.random.uniform(ku)) < fraction
    want.append(0.1 + (float(jax.random.uniform(kh, (), jnp.float32, 0.0, 0.2)) if lifted else 0.0))
  np.testing.assert_allclose(start, want, atol=1e-6)
  assert np.all((start >= 0.1) & (start <= 0.3))
  assert (np.sum(start > 0.1) == 0) if fraction == 0.0 else (np.sum(start > 0.1) > 0)
  if fraction == 1.0:
    assert np.all(start > 0.1)
  np.testing.assert_array_equal(ds.eval_params_arrays[".init_pos"], dc.eval_params_arrays[".init_pos"])
  assert ds.meta["stats"]["eval"] == dc.meta["stats"]["eval"]
  with pytest.raises(ValueError, match="needs env params with an `init_pos` field"):
    collect._episode_fn(_ToyEnv(), _SteerDemo, cfg)(jnp.int32(0))


def test_no_noise_executes_the_label():
  env = _ToyEnv()
  for cfg, perturbed in ((_cfg(num_steps=5), True), (_cfg(num_steps=5, action_noise=0.02), False)):
    rec = jax.jit(jax.vmap(collect._episode_fn(env, _SteerDemo, cfg, perturbed=perturbed)))(jnp.arange(3))
    np.testing.assert_array_equal(rec["executed"], rec["action"])
  rec = jax.jit(jax.vmap(collect._episode_fn(env, _SteerDemo, _cfg(num_steps=5, action_noise=0.02))))(
      jnp.arange(3))
  d = np.asarray(rec["executed"] - rec["action"])
  assert np.all(d[..., :3] != 0) and np.all(d[..., 3:] == 0)  # rotation_noise = 0: rotation untouched


@pytest.mark.parametrize("kw,match", [
    (dict(action_noise=-0.01), r"action_noise must be a finite float >= 0, got -0.01"),
    (dict(rotation_noise=float("nan")), r"rotation_noise must be a finite float >= 0, got nan"),
    (dict(init_lift_max=-1.0), r"init_lift_max must be a finite float >= 0, got -1.0"),
    (dict(init_lift_fraction=1.5), r"init_lift_fraction must be <= 1, got 1.5"),
    (dict(noise_phases=(0.5,)), r"noise_phases must be a tuple of ints, got \(0.5,\)"),
    (dict(test_seed_start=500), "seed ranges overlap"),
    (dict(num_demos=0), "num_demos"),
    (dict(eval_seed_start=2**31), r"2\*\*31"),
    (dict(observation="depth"), r"observation='depth' is not one of \('surface', 'camera'\)"),
    (dict(camera_width=0), "camera_width"),
    (dict(demo_style="lift"), r"demo_style='lift' is not one of \('default', 'rise_first', 'rise_high'\)"),
])
def test_bad_config(tmp_path, kw, match):
  with pytest.raises(ValueError, match=match):
    collect.collect(_cfg(**kw), tmp_path / "x", env=_ToyEnv(), demonstrator=_Demo)


def test_cli_config():
  cfg = collect_demos.build_config("paper", 7, "batch_size=5,keep_failed=True,env.pbf.cohesion=0.5",
                                   "water_dim_range=(4, 6),num_particles=2000,unroll_walls=False")
  assert (cfg.num_demos, cfg.batch_size, cfg.keep_failed) == (7, 5, True)
  assert cfg.observation == "camera"  # the collection preset "paper" is the paper's data: PourWater6D, camera
  assert cfg.env == envs.pour_water.Config(dof=6, water_dim_range=(4, 6), num_particles=2000).replace(
      cohesion=0.5, unroll_walls=False)  # --set reaches the nested configs, --env merges over them
  assert cfg.env.overrides() == {"dof": 6, "num_particles": 2000, "water_dim_range": [4, 6], "cohesion": 0.5,
                                 "unroll_walls": False}
  with pytest.raises(ValueError, match="unknown config field 'bogus'"):
    collect_demos.build_config("paper", None, "bogus=1", "")
  with pytest.raises(ValueError, match="unknown config field.*'dim_x'"):
    collect_demos.build_config("paper", None, "", "dim_x=4")
  with pytest.raises(ValueError, match="'batch_size' expects an integer"):
    collect_demos.build_config("paper", None, "batch_size=2.5", "")
  with pytest.raises(ValueError, match="key=value"):
    collect_demos.build_config("paper", None, "batch_size", "")


# ----------------------------------------------------------------------------------------------------------
# The real pour-water env, end to end through the CLI's config path.

@pytest.mark.slow
def test_collect_real_env_end_to_end(tmp_path):
  """2 demos on the smallest water block, through the CLI's config parsing. The demonstrator needs the full
  100-step episode to pour, which costs minutes on a 2-core CPU, so this smoke test keeps failed episodes
  (keep_failed=True) and runs 10 policy steps; success filtering is tested on the toy env above."""
  cfg = collect_demos.build_config(
      "paper", 2, "num_test_demos=1,num_eval=2,num_steps=10,batch_size=2,num_points=128,points_per_wall=16,"
      "keep_failed=True,eval_demonstrator=False",
      "water_dim_range=(4,4),num_particles=256,settle_steps=0")
  lines = []
  path = collect.collect(cfg, tmp_path / "demos", log=lines.append)
  ds = dataset.load(path)
  assert ds.train["points"].shape == (20, 128, 3) and ds.test["points"].shape == (10, 128, 3)
  assert ds.meta["env_config"] == {"water_dim_range": [4, 4], "num_particles": 256, "settle_steps": 0}
  assert json.loads((path / "meta.json").read_text())["env_config_full"]["num_particles"] == 256
  counts = ds.train["classes"][ds.train["mask"]].sum(0)
  assert np.all(counts > 0)  # tool, target and water all observed
  np.testing.assert_array_equal(ds.train["points"][:, 0], ds.train["pivot"])
  # actions within the env's per-policy-step bounds and 3-DoF (t_x, t_z, r_y), so recorded == applied
  c = ds.meta["env_config_full"]
  bound = np.array([c["translation_bound"]] * 3 + [c["rotation_bound"]] * 3) * c["action_repeat"]
  assert np.all(np.abs(ds.train["action"]) <= bound + 1e-7)
  np.testing.assert_array_equal(ds.train["action"][:, [1, 3, 5]], 0.0)
  # the pivot moves by the action's translation whenever the move was not rejected
  a, piv, rej = ds.train["action"], ds.train["pivot"], ds.train["rejected"]
  for i in range(len(a) - 1):
    if ds.train["episode"][i] == ds.train["episode"][i + 1] and not rej[i]:
      np.testing.assert_allclose(piv[i + 1] - piv[i], a[i, :3], atol=2e-6)
  eval_params = ds.eval_params
  assert np.shape(eval_params.box_size) == (2, 3)
  states = jax.jit(jax.vmap(ds_env_reset(ds)))(eval_params)
  assert np.shape(states.step) == (2,)
  assert any("episodes/s" in l for l in lines)


def ds_env_reset(ds):
  from dense6d_jax import envs
  return envs.make(ds.meta["env_name"], **ds.meta["env_config"]).reset_from_params
