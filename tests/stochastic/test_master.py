"""Master equation: product form against the generator's null vector, uniformisation against
expm, derivatives in B."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import granjax as gj
from granjax.stochastic import (
    MasterEquation,
    evolve,
    master_stationary,
    product_form_stationary,
    state_space,
)


def model_of(topology):
    return gj.GranularModel(topology, gj.EggersFlux())


@pytest.mark.parametrize("N, P", [(2, 2000), (3, 150), (3, 7), (4, 5)])
def test_state_space_size(N, P):
    states = state_space(N, P)
    assert states.shape == (math.comb(P + N - 1, N - 1), N)
    assert np.all(states.sum(1) == P) and np.all(states >= 0)
    assert len({tuple(s) for s in states[:5000]}) == min(len(states), 5000)


@pytest.mark.parametrize("topology, P, B", [
    (gj.Topology.cyclic(3), 30, 0.8),
    pytest.param(gj.Topology.row(3), 30, 0.8, marks=pytest.mark.slow),
    pytest.param(gj.Topology.pair(), 300, 0.9, marks=pytest.mark.slow),
])
def test_product_form_is_the_generator_null_vector(topology, P, B):
    model = model_of(topology)
    me = MasterEquation(model, P)
    states, pi = product_form_stationary(model, P, B)
    assert np.array_equal(states, me.states)
    apply, exit_total = me.operator(B)
    # Q^T pi = 0 relative to the size of the individual flows.
    assert float(jnp.max(jnp.abs(apply(pi)))) < 1e-12 * float(jnp.max(exit_total * pi))
    # The dense solve is conditioned like the metastability, hence 1e-9.
    assert np.allclose(pi, master_stationary(me, B), atol=1e-9, rtol=0)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_unequal_walls_have_no_product_form_but_the_master_equation_works():
    model = model_of(gj.Topology.from_walls(3, [(0, 1), (1, 2), (2, 0)], [1.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="needs equal walls"):
        product_form_stationary(model, 20, 0.8)
    me = MasterEquation(model, 20)
    p_stat = master_stationary(me, 0.5)
    apply, _ = me.operator(0.5)
    assert float(jnp.max(jnp.abs(apply(p_stat)))) < 1e-12
    assert float(jnp.min(p_stat)) > 0 and abs(float(p_stat.sum()) - 1) < 1e-12
    # The equal-wall formula (c = 1 everywhere) is genuinely wrong here.
    _, pi_wrong = product_form_stationary(model_of(gj.Topology.cyclic(3)), 20, 0.5)
    assert 0.5 * float(jnp.abs(p_stat - pi_wrong).sum()) > 0.01


@pytest.mark.slow
def test_unequal_walls_long_time_limit_is_the_null_vector():
    model = model_of(gj.Topology.from_walls(3, [(0, 1), (1, 2), (2, 0)], [1.0, 1.0, 2.0]))
    me = MasterEquation(model, 20)
    p_stat = master_stationary(me, 0.5)
    # Long-time uniformisation converges to the dense null vector.
    p0 = jnp.zeros(me.n_states).at[me.index([20, 0, 0])].set(1.0)
    p_long = evolve(me, p0, [600.0], 0.5)[0]  # spectral gap ~0.047: e^{-28} left
    assert float(jnp.max(jnp.abs(p_long - p_stat))) < 1e-9


def test_uniformisation_matches_dense_expm():
    model = model_of(gj.Topology.cyclic(3))
    me = MasterEquation(model, 8)
    Qt = np.asarray(me.dense_generator(1.1))
    p0 = np.zeros(me.n_states)
    p0[me.index([8, 0, 0])] = 1.0
    ts = [0.3, 7.5]
    got = np.asarray(evolve(me, jnp.asarray(p0), ts, 1.1))
    for t, row in zip(ts, got):
        assert np.allclose(row, scipy.linalg.expm(Qt * t) @ p0, atol=1e-12)
        assert abs(row.sum() - 1) < 1e-12 and row.min() > -1e-15


@pytest.mark.slow
def test_evolve_is_differentiable_in_B_forward_and_reverse():
    model = model_of(gj.Topology.pair())
    me = MasterEquation(model, 30)
    p0 = jnp.zeros(me.n_states).at[me.index([15, 15])].set(1.0)
    rate = 40.0  # a bound on the exit rates for B in [0.8, 1.2]
    f = lambda B: evolve(me, p0, [3.0], B, rate=rate)[0] @ jnp.asarray(me.states[:, 0] ** 2, dtype=jnp.float64)
    eps = 1e-5
    fd = (f(1.0 + eps) - f(1.0 - eps)) / (2 * eps)
    assert abs(float(jax.jacfwd(f)(1.0)) - float(fd)) < 1e-6 * abs(float(fd))
    assert abs(float(jax.grad(f)(1.0)) - float(fd)) < 1e-6 * abs(float(fd))


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="needs P >= 1 beads, got P=0"):
        MasterEquation(model_of(gj.Topology.pair()), 0)
    with pytest.raises(ValueError, match="states, above the limit"):
        state_space(5, 2000)
    me = MasterEquation(model_of(gj.Topology.pair()), 4)
    with pytest.raises(ValueError, match=r"needs sorted finite times T >= 0"):
        evolve(me, jnp.ones(5) / 5, [-1.0], 1.0)
