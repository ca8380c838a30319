"""PBF core: neighbour grid vs brute force, rest density, swept wall projection, a water drop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dense6d_jax import sim

PP = sim.PBFParams()


def _brute_neighbours(pos, valid, h):
  d = np.linalg.norm(pos[:, None].astype(np.float64) - pos[None].astype(np.float64), axis=-1)
  ok = (d < h) & valid[:, None] & valid[None] & ~np.eye(len(pos), dtype=bool)
  return [set(np.nonzero(r)[0]) for r in ok]


def test_neighbours_match_brute_force():
  rng = np.random.default_rng(0)
  pos = rng.uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.15], (300, 3)).astype(np.float32)
  valid = rng.uniform(size=300) < 0.9
  nbr, mask, lost = sim.find_neighbours(jnp.asarray(pos), jnp.asarray(valid), h=PP.h,
                                        domain_lo=PP.domain_lo, shape=PP.grid,
                                        row_capacity=PP.row_capacity, max_neighbours=PP.max_neighbours)
  assert int(lost) == 0
  got = [set(np.asarray(n)[np.asarray(m)].tolist()) if v else set()
         for n, m, v in zip(nbr, mask, valid)]
  want = _brute_neighbours(pos, valid, PP.h)
  assert got == want


def test_neighbour_overflow_is_counted():
  # 60 particles within one cell: every row read is capped at 8 slots, lists at 10.
  rng = np.random.default_rng(1)
  pos = jnp.asarray(rng.uniform(0.0, 0.2 * PP.h, (60, 3)).astype(np.float32))
  valid = jnp.ones(60, bool)
  _, mask, lost = sim.find_neighbours(pos, valid, h=PP.h, domain_lo=PP.domain_lo, shape=PP.grid,
                                      row_capacity=8, max_neighbours=10)
  found = int(jnp.sum(mask))
  # each particle's own stencil row holds all 60: 52 are beyond the 8 row slots, none beyond K = 10
  assert int(lost) == 60 * (60 - 8)
  # with self among the 8 slots or not, found + lost accounts for all 59 true neighbours
  assert found + int(lost) >= 60 * 59
  assert found <= 60 * 8


def test_rest_density_of_lattice_is_one_inside():
  s = PP.rest_distance
  g = np.stack(np.meshgrid(*[np.arange(9)] * 3, indexing="ij"), -1).reshape(-1, 3) * s
  rho = np.asarray(sim.density(jnp.asarray(g, jnp.float32), jnp.ones(len(g), bool), PP))
  centre = np.all(np.abs(g - 4 * s) < 1.5 * s, axis=1)
  np.testing.assert_allclose(rho[centre], 1.0, rtol=1e-4)
  assert np.all(rho <= 1.0 + 1e-4)


def _one_wall(center, half, rot=None):
  rot = np.eye(3) if rot is None else rot
  return sim.Walls(center=jnp.asarray([center], jnp.float32), rot=jnp.asarray([rot], jnp.float32),
                   half_size=jnp.asarray([half], jnp.float32), owner=jnp.zeros(1, jnp.int32),
                   valid=jnp.ones(1, bool))


def test_fast_particle_does_not_tunnel_through_thin_wall():
  w = _one_wall([0.0, 0.0, 0.0], [0.002, 0.1, 0.1])  # 4 mm wall
  x = jnp.array([[-0.05, 0.0, 0.0], [0.05, 0.01, 0.02]], jnp.float32)
  p = jnp.array([[0.05, 0.0, 0.0], [-0.05, 0.01, 0.02]], jnp.float32)  # 10 cm through it
  q = np.asarray(sim.collide(x, p, w, w, 0.001, jnp.ones(2, bool)))
  np.testing.assert_allclose(q[0], [-0.003, 0.0, 0.0], atol=1e-5)
  np.testing.assert_allclose(q[1], [0.003, 0.01, 0.02], atol=1e-5)


def test_moving_wall_pushes_particle():
  w0 = _one_wall([0.0, 0.0, 0.0], [0.01, 0.1, 0.1])
  w1 = _one_wall([0.03, 0.0, 0.0], [0.01, 0.1, 0.1])  # moves +3 cm past a particle at x = 0.02
  x = jnp.array([[0.02, 0.0, 0.0]], jnp.float32)
  q = np.asarray(sim.collide(x, x, w0, w1, 0.0, jnp.ones(1, bool)))
  assert q[0, 0] >= 0.04 - 1e-6  # ends on the wall's leading face, in front of it


def test_resting_particle_stays_on_rotated_face():
  # a particle on the face of a tilted box, nudged by round-off, stays on that face
  th = 1.0
  rot = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
  w = _one_wall([0.3, 0.0, 0.3], [0.02, 0.1, 0.05], rot)
  e = np.array([0.02, 0.1, 0.05]) + 0.009
  loc = np.array([-(e[0] + 1e-6), 0.02, 0.01])
  x = (rot @ loc + [0.3, 0.0, 0.3]).astype(np.float32)
  p = x + rot @ np.array([2e-4, 0.0, -8e-5])  # pushed slightly into the face
  q = np.asarray(sim.collide(jnp.asarray([x]), jnp.asarray([p], jnp.float32), w, w, 0.009, jnp.ones(1, bool)))
  q_loc = rot.T @ (q[0] - [0.3, 0.0, 0.3])
  np.testing.assert_allclose(q_loc, [-e[0], 0.02, 0.01 - 8e-5], atol=2e-6)


def test_drop_into_box_stays_and_keeps_energy_bound():
  s = PP.rest_distance
  length, height, b = 0.14, 0.1, 0.009
  c = [[0, 0, -0.1], [0, 0, b / 2], [-(length + b) / 2, 0, (height + b) / 2], [(length + b) / 2, 0, (height + b) / 2],
       [0, -(length + b) / 2, (height + b) / 2], [0, (length + b) / 2, (height + b) / 2]]
  hs = [[2, 2, 0.1], [length / 2 + b, length / 2 + b, b / 2], [b / 2, length / 2 + b, (height + b) / 2],
        [b / 2, length / 2 + b, (height + b) / 2], [length / 2, b / 2, (height + b) / 2],
        [length / 2, b / 2, (height + b) / 2]]
  walls = sim.Walls(center=jnp.array(c, jnp.float32), rot=jnp.tile(jnp.eye(3), (6, 1, 1)),
                    half_size=jnp.array(hs, jnp.float32), owner=jnp.zeros(6, jnp.int32), valid=jnp.ones(6, bool))
  g = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(6), indexing="ij"), -1).reshape(-1, 3) * s
  pos = g + np.array([-0.02, -0.02, 0.25])
  n = len(pos)
  fluid = sim.Fluid(pos=jnp.asarray(pos, jnp.float32), vel=jnp.zeros((n, 3)), valid=jnp.ones(n, bool),
                    overflow=jnp.int32(0))

  @jax.jit
  def run(fluid):
    def body(f, _):
      f = sim.substep(f, walls, walls, 0.005, PP)
      return f, jnp.max(jnp.linalg.norm(f.vel, axis=1))
    return jax.lax.scan(body, fluid, None, length=240)

  out, speed = run(fluid)
  p = np.asarray(out.pos)
  assert np.all(np.isfinite(p))
  inside = (np.abs(p[:, 0]) < length / 2) & (np.abs(p[:, 1]) < length / 2) & (p[:, 2] > b)
  assert inside.all()
  # free fall from <= 0.35 m gives <= 2.6 m/s; the solver must not add energy on impact
  assert float(np.max(speed)) < 1.2 * np.sqrt(2 * 9.8 * 0.35)
