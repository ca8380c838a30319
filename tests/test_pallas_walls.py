"""The Pallas wall pass (dense6d_jax.sim._pallas_walls), run by the Pallas interpreter on the CPU:
collide_pallas == walls.collide on random particles against moving, rotated walls (inactive particles,
an invalid wall, P not a multiple of the block), vmap == per environment, substeps with
pallas_walls=True == False, the Pallas -> Triton lowering of the vmapped pass for CUDA.

Tolerances (measured on the CPU, jax 0.10.2). The kernel evaluates walls._collide_one's float32
expressions operation for operation, but XLA's CPU backend contracts a * b + c into an FMA inside a
fusion, and the interpreter's loop body fuses differently from collide's loop: with 11 walls, 25-33 of
3000 coordinates differ (4 seeds), by at most 7.5e-9 m (1 ulp at 0.1 m); collide itself, jitted vs op by
op, differs by 1.5e-8 m. The kernel's unrolled and looped forms are bitwise equal. Asserted: <= 1e-7 m,
>= 98% of coordinates bitwise equal, untouched particles exactly equal. Three substeps of a block in a
moving, tilting box with pallas_walls=True vs False: measured bitwise equal; asserted 1e-6 m / 1e-4 m/s
(as kernels="interpret" vs "xla" in tests/test_pbf_pallas.py).

No bf16 option: the kernel computes in the particles' dtype (float32 in the simulator), as walls.collide does, so
there is no bf16 case to compare. Every test here runs in the default test run.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import envs, sim
from dense6d_jax.sim import _pallas_walls
from test_pbf import _random_walls
from test_pbf_pallas import _block, _box_walls

MARGIN = 0.003
ATOL = 1e-7  # m


def _f32(walls):
  return jax.tree.map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, walls)


def _case(seed, num=1000, num_walls=11):
  """Random particles (x in a 30 cm cube, p = x + 3 cm noise, 1 in 10 inactive) against ``num_walls``
  moving, rotated walls of tests/test_pbf.py (wall 1 invalid), float32."""
  rng = np.random.default_rng(seed)
  w0, w1 = (_f32(w) for w in _random_walls(rng, num_walls))
  x = jnp.asarray(rng.uniform(-0.15, 0.15, (num, 3)), jnp.float32)
  p = x + jnp.asarray(rng.normal(0.0, 0.03, (num, 3)), jnp.float32)
  active = jnp.asarray(rng.uniform(size=num) < 0.9)
  return x, p, w0, w1, active


_xla = jax.jit(sim.collide, static_argnums=(4, 6))  # unrolled or looped: bitwise equal (tests/test_pbf.py)


def _kernel(unroll=False, block=_pallas_walls.BLOCK):
  """jit(collide_pallas), interpreted; the looped form by default (shorter compiles)."""
  return jax.jit(lambda x, p, w0, w1, m, a: _pallas_walls.collide_pallas(
      x, p, w0, w1, m, a, unroll, block=block, interpret=True), static_argnums=(4,))


def _assert_close(got, want, p, what):
  got, want, p = np.asarray(got), np.asarray(want), np.asarray(p)
  err = np.max(np.abs(got - want))
  same = np.mean(got == want)
  assert err <= ATOL and same >= 0.98, f"{what}: max |a - b| = {err:.3g} m, {100 * same:.2f}% bitwise equal"
  untouched = np.all(want == p, axis=1)
  np.testing.assert_array_equal(got[untouched], p[untouched], err_msg=f"{what}: untouched particles")


@pytest.mark.parametrize("unroll,block", [(True, 128), (False, 32)])
def test_collide_pallas_equals_collide(unroll, block):
  x, p, w0, w1, active = _case(0)  # 1000 particles: not a whole number of blocks
  want = _xla(x, p, w0, w1, MARGIN, active, False)
  got = _kernel(unroll, block)(x, p, w0, w1, MARGIN, active)
  assert got.shape == p.shape and got.dtype == p.dtype
  assert float(jnp.mean(jnp.any(want != p, axis=1))) > 0.05  # the walls do act on a good share
  _assert_close(got, want, p, f"unroll {unroll}, block {block}")
  np.testing.assert_array_equal(np.asarray(got)[~np.asarray(active)], np.asarray(p)[~np.asarray(active)])


def test_collide_pallas_equals_collide_with_offsets():
  """Per-particle offsets of the collision radius (sim.pbf's wall inset), up to 5 mm here."""
  x, p, w0, w1, active = _case(7)
  off = jnp.asarray(np.random.default_rng(7).uniform(0.0, 0.005, p.shape[0]), jnp.float32)
  want = jax.jit(sim.collide, static_argnums=(4, 6))(x, p, w0, w1, MARGIN, active, False, off)
  got = jax.jit(lambda x, p, w0, w1, a, o: _pallas_walls.collide_pallas(
      x, p, w0, w1, MARGIN, a, False, o, interpret=True))(x, p, w0, w1, active, off)
  _assert_close(got, want, p, "offsets")
  plain = _xla(x, p, w0, w1, MARGIN, active, False)
  assert float(jnp.mean(jnp.any(plain != want, axis=1))) > 0.01  # the offsets do act


def test_invalid_wall_is_ignored():
  x, p, w0, w1, active = _case(1)
  only = lambda w: jax.tree.map(lambda a: a[1:2], w)  # wall 1 alone: invalid
  np.testing.assert_array_equal(np.asarray(_kernel()(x, p, only(w0), only(w1), MARGIN, active)),
                                np.asarray(p))
  valid = lambda w: dataclasses.replace(only(w), valid=jnp.ones(1, bool))
  moved = _kernel()(x, p, valid(w0), valid(w1), MARGIN, active)
  assert np.any(np.asarray(moved) != np.asarray(p))  # ... and would act if it were valid


def test_vmap_equals_per_env():
  """Measured bitwise equal (the interpreter runs the batched grid program by program)."""
  cases = [_case(seed, num=300) for seed in (2, 3)]
  batched = jax.jit(jax.vmap(lambda x, p, w0, w1, a: _pallas_walls.collide_pallas(
      x, p, w0, w1, MARGIN, a, False, interpret=True)))(*jax.tree.map(lambda *a: jnp.stack(a), *cases))
  for b, case in enumerate(cases):
    one = _kernel()(*case[:4], MARGIN, case[4])
    np.testing.assert_array_equal(np.asarray(batched[b]), np.asarray(one))
    _assert_close(batched[b], _xla(*case[:4], MARGIN, case[4], False), case[1], f"env {b}")


def _moving_box():
  """The open box of tests/test_pbf_pallas.py moving +2 mm in x and tilting 0.02 rad about y per substep."""
  walls0 = _box_walls()
  th = 0.02
  rot = jnp.asarray([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]], jnp.float32)
  walls1 = dataclasses.replace(walls0, center=walls0.center @ rot.T + jnp.asarray([0.002, 0.0, 0.0]),
                               rot=jnp.einsum("ij,wjk->wik", rot, walls0.rot))
  return walls0, walls1


def test_substeps_pallas_walls_equal_xla_walls():
  pos, vel, valid = _block()
  fluid0 = sim.Fluid(pos=pos, vel=vel, valid=valid, overflow=jnp.int32(0))
  walls0, walls1 = _moving_box()
  base = dataclasses.replace(sim.PBFParams(), kernels="interpret", unroll_walls=False)
  step = jax.jit(sim.substep, static_argnums=(3, 4))
  out = []
  for params in (base, dataclasses.replace(base, pallas_walls=True)):
    fluid = fluid0
    for _ in range(3):
      fluid = step(fluid, walls0, walls1, 0.005, params)
    out.append(fluid)
  a, b = out
  np.testing.assert_allclose(np.asarray(b.pos), np.asarray(a.pos), rtol=0, atol=1e-6)
  np.testing.assert_allclose(np.asarray(b.vel), np.asarray(a.vel), rtol=0, atol=1e-4)
  np.testing.assert_array_equal(np.asarray(b.pos)[~np.asarray(valid)], np.asarray(pos)[~np.asarray(valid)])
  assert int(a.overflow) == int(b.overflow) == 0
  # the walls did act: without them (all invalid; same compiled step) the block ends elsewhere
  off = lambda w: dataclasses.replace(w, valid=jnp.zeros_like(w.valid))
  fluid = fluid0
  for _ in range(3):
    fluid = step(fluid, off(walls0), off(walls1), 0.005, base)
  assert float(jnp.max(jnp.abs(fluid.pos - a.pos))) > 1e-3


@pytest.mark.parametrize("unroll", [True, False])
def test_vmapped_collide_pallas_lowers_for_cuda(unroll, lower_for_cuda_or_skip):
  """The Pallas -> Triton lowering (not PTX compilation) of jit(vmap(collide_pallas)) at P = 864, B = 2,
  11 walls."""
  x, p, w0, w1, active = jax.tree.map(lambda *a: jnp.stack(a), _case(4, num=864), _case(5, num=864))
  fn = jax.vmap(lambda x, p, w0, w1, a: _pallas_walls.collide_pallas(x, p, w0, w1, MARGIN, a, unroll))
  text = lower_for_cuda_or_skip(fn, x, p, w0, w1, active).mlir_module()
  assert text.count("__gpu$xla.gpu.triton") + text.count("triton_kernel_call_ffi") == 1
  assert "pbf_walls" in text


def test_flag_defaults_off_and_bad_block_is_refused():
  assert sim.PBFParams().pallas_walls is False and envs.make("pour_water").config.pbf.pallas_walls is False
  assert envs.make("pour_water", pallas_walls=True, kernels="interpret").config.pbf_params().pallas_walls
  x, p, w0, w1, active = _case(6, num=10)
  with pytest.raises(ValueError, match="power of two"):
    _pallas_walls.collide_pallas(x, p, w0, w1, MARGIN, active, block=48, interpret=True)
