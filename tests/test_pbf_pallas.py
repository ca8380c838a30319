"""Pallas kernels of the PBF substep (dense6d_jax.sim._pallas), run by the Pallas interpreter on the CPU:
the neighbour search == _grid.find_neighbours bit for bit (overflows included), each pair pass == the XLA
formula, substeps with kernels="interpret" == kernels="xla", vmap == per environment, the Pallas ->
Triton lowering of the whole vmapped substep for CUDA, and the refusal of unknown settings.

Tolerances (measured on the CPU, jax 0.10.2). The kernels evaluate the XLA path's float32 expressions
term by term; only the sums over the K neighbour slots run in another order, so results differ by a few
ulps of the largest term: lambda 5e-11 of 1e-4 (5e-7 relative), delta p 3e-9 of 6e-3 (5e-7), XSPH 4.5e-8
of 0.28 (1.6e-7). We assert 1e-5 relative to the largest value. Five substeps of a compressed block
falling into a box: positions 4e-8 m apart (velocities 3e-6 m/s, of ~1 m/s): asserted 1e-6 m / 1e-4 m/s.

No bf16 option: the kernels compute in float32 only (the simulator's positions and the pair terms), as the XLA
path does, so there is no bf16 case to compare. Every kernel (search, density, correction, XSPH) and both kernel
configurations run in the default test run.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import envs, sim
from dense6d_jax.sim import _pallas, pbf

PP = dataclasses.replace(sim.PBFParams(), unroll_walls=False)  # walls in a fori_loop: shorter compiles
RTOL = 1e-5


def _search(pos, valid, impl, config=_pallas.KernelConfig(), **caps):
  kw = dict(h=PP.h, domain_lo=PP.domain_lo, shape=PP.grid, row_capacity=PP.row_capacity,
            max_neighbours=PP.max_neighbours)
  kw.update(caps)
  if impl == "xla":
    return jax.jit(lambda p, v: sim.find_neighbours(p, v, **kw))(pos, valid)
  return jax.jit(lambda p, v: _pallas.find_neighbours(p, v, config=config, interpret=True, **kw))(pos, valid)


def _assert_same_lists(pos, valid, config=_pallas.KernelConfig(), **caps):
  want = _search(pos, valid, "xla", **caps)
  got = _search(pos, valid, "interpret", config, **caps)
  for name, a, b in zip(("nbr", "mask", "overflow"), got, want):
    assert a.shape == b.shape and a.dtype == b.dtype, name
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
  return want


@pytest.mark.parametrize("config", [_pallas.KernelConfig(),
                                    _pallas.KernelConfig(block=16, search_block=64, chunk=8)])
def test_search_equals_grid_bitwise(config):
  # 230 particles (not a whole number of blocks), a tenth invalid, a few outside the domain (clamped cells)
  rng = np.random.default_rng(0)
  pos = rng.uniform([-0.08, -0.08, 0.0], [0.08, 0.08, 0.1], (230, 3))
  pos[:4] = [[-1.2, 0.0, 0.05], [0.0, 1.3, 0.0], [0.0, 0.0, -0.2], [3.0, -2.0, 2.5]]
  valid = rng.uniform(size=230) < 0.9
  nbr, mask, lost = _assert_same_lists(jnp.asarray(pos, jnp.float32), jnp.asarray(valid), config)
  assert int(lost) == 0 and int(jnp.sum(mask)) > 230 * 5
  assert not np.asarray(mask)[~valid].any()


@pytest.mark.parametrize("caps", [dict(row_capacity=8), dict(max_neighbours=10)], ids=["rows", "slots"])
def test_search_overflow_equals_grid_bitwise(caps):
  # a dense clump (60 particles in a cube of h / 2) in a sparse cloud: rows beyond 8 candidates, or
  # lists beyond 10 slots
  rng = np.random.default_rng(1)
  pos = np.concatenate([rng.uniform(0.0, 0.5 * PP.h, (60, 3)), rng.uniform(-0.1, 0.1, (90, 3))])
  valid = np.arange(150) % 11 != 5
  _, mask, lost = _assert_same_lists(jnp.asarray(pos, jnp.float32), jnp.asarray(valid), **caps)
  assert int(lost) > 100
  if "max_neighbours" in caps:
    assert int(jnp.max(jnp.sum(mask, 1))) == 10


def _block(noise=1e-3, seed=0):
  """A 6 x 5 x 6 block at 0.9 x the rest spacing (compressed: lambda != 0), 1 in 7 particles invalid."""
  s = PP.rest_distance
  g = np.stack(np.meshgrid(np.arange(6), np.arange(5), np.arange(6), indexing="ij"), -1).reshape(-1, 3)
  rng = np.random.default_rng(seed)
  pos = g * 0.9 * s + np.array([-0.04, -0.03, 0.02]) + rng.normal(0.0, noise, g.shape)
  vel = rng.normal(0.0, 0.1, g.shape)
  valid = np.arange(len(g)) % 7 != 3
  return jnp.asarray(pos, jnp.float32), jnp.asarray(vel, jnp.float32), jnp.asarray(valid)


def _close(a, b, what):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  err, scale = np.max(np.abs(a - b)), np.max(np.abs(b))
  assert scale > 0 and err <= RTOL * scale, f"{what}: max |a - b| = {err:.3g}, max |b| = {scale:.3g}"


@pytest.mark.parametrize("config", [_pallas.KernelConfig(), _pallas.KernelConfig(block=16, pair_chunk=16)],
                         ids=["tile", "chunked"])
def test_pair_passes_equal_xla_formulas(config):
  pos, vel, valid = _block()
  co = pbf.coefficients(PP)
  kw = dict(h=PP.h, domain_lo=PP.domain_lo, shape=PP.grid, row_capacity=PP.row_capacity,
            max_neighbours=PP.max_neighbours)
  num = pos.shape[0]
  pp = _pallas.padded_size(num, config)

  @jax.jit
  def both(pos, vel, valid):
    nbr, mask, _ = sim.find_neighbours(pos, valid, **kw)
    take = lambda a: a[nbr]
    lam, dp = pbf._xla_correction(pos, take, mask, valid, co)
    dv = pbf._xla_viscosity(pos, vel, take, mask, co)
    lists = _pallas.neighbour_lists(pos, valid, config=config, interpret=True, **kw)
    cols = _pallas.columns(pos, pp)
    lam_k = _pallas.density_lambda(*cols, jnp.pad(valid, (0, pp - num)), lists, co, config, True)
    # the correction pass gets the XLA lambda, so that it is checked on its own
    dp_k = _pallas.position_delta(*cols, jnp.pad(lam, (0, pp - num)), lists, co, config, True)
    dv_k = _pallas.xsph_delta(*cols, *_pallas.columns(vel, pp), lists, co, config, True)
    return (lam, dp, dv), (lam_k[:num], jnp.stack(dp_k, -1)[:num], jnp.stack(dv_k, -1)[:num]), lam_k[num:]

  want, got, lam_pad = both(pos, vel, valid)
  for name, a, b in zip(("lambda", "delta p", "xsph"), got, want):
    _close(a, b, name)
  assert np.all(np.asarray(want[0])[~np.asarray(valid)] == 0) and np.all(np.asarray(lam_pad) == 0)
  assert float(jnp.min(want[0])) < -1e-5  # compressed: the constraint is active


def _box_walls():
  """An open 14 x 14 cm box (floor + 4 walls) on a ground slab, axis-aligned (as tests/test_pbf.py)."""
  length, height, b = 0.14, 0.1, 0.009
  side, up = (length + b) / 2, (height + b) / 2  # wall centre offset; wall centre z = half height
  c = [[0, 0, -0.1], [0, 0, b / 2], [-side, 0, up], [side, 0, up], [0, -side, up], [0, side, up]]
  hs = [[2, 2, 0.1], [length / 2 + b, length / 2 + b, b / 2], [b / 2, length / 2 + b, up],
        [b / 2, length / 2 + b, up], [length / 2, b / 2, up], [length / 2, b / 2, up]]
  return sim.Walls(center=jnp.array(c, jnp.float32), rot=jnp.tile(jnp.eye(3), (6, 1, 1)),
                   half_size=jnp.array(hs, jnp.float32), owner=jnp.zeros(6, jnp.int32),
                   valid=jnp.ones(6, bool))


_substep = jax.jit(sim.substep, static_argnums=(3, 4))  # compiled once per setting, shared by the tests
INTERPRET = dataclasses.replace(PP, kernels="interpret")


def _run(fluid, params, n):
  walls = _box_walls()
  for _ in range(n):
    fluid = _substep(fluid, walls, walls, 0.005, params)
  return fluid


def test_substeps_interpret_equal_xla():
  pos, vel, valid = _block()
  fluid = sim.Fluid(pos=pos, vel=vel, valid=valid, overflow=jnp.int32(0))
  a, b = _run(fluid, PP, 5), _run(fluid, INTERPRET, 5)
  assert int(a.overflow) == int(b.overflow) == 0
  np.testing.assert_allclose(np.asarray(b.pos), np.asarray(a.pos), rtol=0, atol=1e-6)
  np.testing.assert_allclose(np.asarray(b.vel), np.asarray(a.vel), rtol=0, atol=1e-4)
  assert float(jnp.max(jnp.abs(a.pos - pos))) > 0.02  # it did move
  np.testing.assert_array_equal(np.asarray(b.pos)[~np.asarray(valid)], np.asarray(pos)[~np.asarray(valid)])


def test_substep_overflow_counted_like_xla():
  # the block at half the rest spacing: ~150 particles within h (K = 48), ~110 per stencil row (R = 36)
  pos, vel, valid = _block()
  pos = 0.5 * (pos - pos[0]) + pos[0]
  fluid = sim.Fluid(pos=pos, vel=vel, valid=valid, overflow=jnp.int32(3))
  a, b = _run(fluid, PP, 1), _run(fluid, INTERPRET, 1)
  assert int(a.overflow) > 1000 and int(b.overflow) == int(a.overflow)
  np.testing.assert_allclose(np.asarray(b.pos), np.asarray(a.pos), rtol=0, atol=1e-6)


def test_vmap_equals_per_env():
  """Measured bitwise equal (the interpreter runs the batched grid program by program)."""
  walls = _box_walls()
  fluids = [sim.Fluid(pos=p, vel=v, valid=m, overflow=jnp.int32(0)) for p, v, m in map(_block, (1e-3,) * 2,
                                                                                         (1, 2))]
  batched = jax.jit(jax.vmap(lambda f: sim.substep(f, walls, walls, 0.005, INTERPRET)))(
      jax.tree.map(lambda *a: jnp.stack(a), *fluids))
  for b, f in enumerate(fluids):
    one = _substep(f, walls, walls, 0.005, INTERPRET)
    np.testing.assert_array_equal(np.asarray(batched.pos[b]), np.asarray(one.pos))
    np.testing.assert_array_equal(np.asarray(batched.vel[b]), np.asarray(one.vel))
    assert int(batched.overflow[b]) == int(one.overflow)


def test_vmapped_substep_lowers_for_cuda(lower_for_cuda_or_skip):
  """The Pallas -> Triton lowering (not PTX compilation) of jit(vmap(substep)) at P = 864, B = 2."""
  params = dataclasses.replace(sim.PBFParams(), kernels="pallas")
  walls = jax.tree.map(lambda a: jnp.stack([a, a]), _box_walls())
  pos = jnp.asarray(np.random.default_rng(0).uniform([-0.06, -0.06, 0.01], [0.06, 0.06, 0.1], (2, 864, 3)),
                    jnp.float32)
  fluid = sim.Fluid(pos=pos, vel=jnp.zeros_like(pos), valid=jnp.ones((2, 864), bool),
                    overflow=jnp.zeros(2, jnp.int32))
  step = jax.vmap(lambda f, w: sim.substep(f, w, w, 0.005, params))
  text = lower_for_cuda_or_skip(step, fluid, walls).mlir_module()
  # search + XSPH + (density, correction) once in the iteration loop's body; the custom call is
  # __gpu$xla.gpu.triton up to jaxlib 0.10.2, triton_kernel_call_ffi after
  assert text.count("__gpu$xla.gpu.triton") + text.count("triton_kernel_call_ffi") == 4
  for name in ("pbf_neighbours", "pbf_density", "pbf_delta", "pbf_xsph"):
    assert name in text


def test_bad_settings_are_refused():
  with pytest.raises(ValueError, match=r"kernels='cuda'.*valid: \('auto', 'xla', 'pallas', 'interpret'\)"):
    dataclasses.replace(PP, kernels="cuda").validate()
  pos, vel, valid = _block()
  fluid = sim.Fluid(pos=pos, vel=vel, valid=valid, overflow=jnp.int32(0))
  with pytest.raises(ValueError, match="kernels='triton'.*valid"):
    sim.substep(fluid, _box_walls(), _box_walls(), 0.005, dataclasses.replace(PP, kernels="triton"))
  with pytest.raises(ValueError, match="kernels='gpu'"):
    envs.make("pour_water", kernels="gpu")
  assert envs.make("pour_water", kernels="interpret").config.pbf_params().kernels == "interpret"
  assert sim.KERNEL_IMPLS == ("auto", "xla", "pallas", "interpret")
  # the default: Pallas on a GPU backend, XLA elsewhere (this CPU)
  assert sim.PBFParams().kernels == "auto" and envs.make("pour_water").config.pbf.kernels == "auto"
  expect = "pallas" if jax.default_backend() == "gpu" else "xla"
  assert sim.resolve_kernels("auto") == expect
  assert [sim.resolve_kernels(k) for k in ("xla", "pallas", "interpret")] == ["xla", "pallas", "interpret"]
  with pytest.raises(ValueError, match="kernels='gpu'.*valid"):
    sim.resolve_kernels("gpu")
  with pytest.raises(ValueError, match="power of two"):
    _pallas.KernelConfig(block=48)
