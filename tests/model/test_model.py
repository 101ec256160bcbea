import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import granjax as gj
from helpers import eggers_np


def test_seed_equation_5_three_cyclic_boxes():
    model = gj.GranularModel(gj.Topology.cyclic(3))
    n = np.array([0.5, 0.3, 0.2])
    F = eggers_np(n, 0.8, 3)
    expected = np.array([-2 * F[0] + F[1] + F[2], -2 * F[1] + F[0] + F[2], -2 * F[2] + F[0] + F[1]])
    np.testing.assert_allclose(model.vector_field(jnp.asarray(n), 0.8), expected, rtol=1e-14)


def test_seed_equation_3_pair():
    model = gj.GranularModel(gj.Topology.pair())
    n = np.array([0.7, 0.3])
    F = eggers_np(n, 1.3, 2)
    np.testing.assert_allclose(model.vector_field(jnp.asarray(n), 1.3), [F[1] - F[0], F[0] - F[1]], rtol=1e-14)


def test_row_and_unequal_walls_by_hand():
    # Row of 3: the end boxes have one wall each. Second wall twice as high (factor 2 on B).
    topo = gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 2.0])
    model = gj.GranularModel(topo)
    n = np.array([0.2, 0.5, 0.3])
    F1 = eggers_np(n, 0.9, 3)
    F2 = eggers_np(n, 1.8, 3)
    expected = [F1[1] - F1[0], F1[0] - F1[1] + F2[2] - F2[1], F2[1] - F2[2]]
    np.testing.assert_allclose(model.vector_field(jnp.asarray(n), 0.9), expected, rtol=1e-14)


def test_very_high_wall_switches_a_wall_off():
    ring = gj.GranularModel(gj.Topology.from_walls(3, [(0, 1), (1, 2), (2, 0)], [1.0, 1.0, 1e6]))
    row = gj.GranularModel(gj.Topology.row(3))
    n = jnp.asarray([0.2, 0.5, 0.3])
    np.testing.assert_allclose(ring.vector_field(n, 0.9), row.vector_field(n, 0.9), atol=1e-300, rtol=1e-13)


topologies = st.sampled_from(["cyclic", "row"])


@settings(max_examples=60, deadline=None)
@given(N=st.integers(2, 8), name=topologies, B=st.floats(0.05, 5.0), seed=st.integers(0, 2**31))
def test_conservation_of_mass_in_the_rates(N, name, B, seed):
    rng = np.random.default_rng(seed)
    model = gj.GranularModel(gj.Topology.from_name(name, N))
    n = jnp.asarray(rng.dirichlet(np.ones(N)))
    f = model.vector_field(n, B)
    assert abs(float(jnp.sum(f))) < 1e-15
    # Positivity: an empty box can only gain.
    n_empty = n.at[0].set(0.0)
    n_empty = n_empty / jnp.sum(n_empty)
    assert float(model.vector_field(n_empty, B)[0]) >= 0.0


@pytest.mark.slow
@settings(max_examples=8, deadline=None)
@given(N=st.integers(2, 5), name=topologies, B=st.floats(0.2, 3.0), seed=st.integers(0, 2**31))
def test_trajectories_conserve_mass_and_stay_non_negative(N, name, B, seed):
    rng = np.random.default_rng(seed)
    model = gj.GranularModel(gj.Topology.from_name(name, N))
    n0 = jnp.asarray(rng.dirichlet(np.ones(N) * 0.5))
    ys, ok = gj.trajectory(model, B, n0, jnp.linspace(0.0, 200.0, 9))
    assert bool(ok)
    np.testing.assert_allclose(jnp.sum(ys, axis=1), 1.0, atol=1e-13)
    assert float(jnp.min(ys)) > -1e-12


def test_topology_errors_name_the_value():
    with pytest.raises(ValueError, match="needs N >= 2 boxes, got N=1"):
        gj.Topology.row(1)
    with pytest.raises(ValueError, match=r"Topology.cyclic\(N=...\)` needs N >= 3, got N=2"):
        gj.Topology.cyclic(2)
    with pytest.raises(ValueError, match=r"unknown topology 'star'"):
        gj.Topology.from_name("star", 4)
    with pytest.raises(ValueError, match=r"connected wall graph; boxes split into \[\[1, 2\], \[3, 4\]\]"):
        gj.Topology.from_walls(4, [(0, 1), (2, 3)])
    with pytest.raises(ValueError, match=r"wall \(0, 5\) names a box outside"):
        gj.Topology.from_walls(3, [(0, 1), (0, 5)])
    with pytest.raises(ValueError, match="one factor per wall"):
        gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0])
    with pytest.raises(ValueError, match="wall factors must be > 0"):
        gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 0.0])
    with pytest.raises(TypeError, match="integer number of boxes"):
        gj.Topology.row(2.5)


def test_vector_field_jit_vmap_grad():
    model = gj.GranularModel(gj.Topology.cyclic(4), gj.PowerFlux(alpha=1.8, beta=2.2))
    rng = np.random.default_rng(0)
    states = jnp.asarray(rng.dirichlet(np.ones(4), size=5))
    Bs = jnp.linspace(0.5, 1.5, 5)
    batched = jax.vmap(model.vector_field)(states, Bs)
    looped = np.stack([model.vector_field(s, b) for s, b in zip(states, Bs)])
    np.testing.assert_allclose(batched, looped, rtol=1e-15, atol=1e-18)
    jitted = jax.jit(lambda m, n, b: m.vector_field(n, b))
    np.testing.assert_allclose(jitted(model, states[0], Bs[0]), looped[0], rtol=1e-15)
    g = jax.grad(lambda b: model.vector_field(states[0], b)[0])(0.9)
    h = 1e-6
    fd = (model.vector_field(states[0], 0.9 + h)[0] - model.vector_field(states[0], 0.9 - h)[0]) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-7)
