"""Master equation: product form against the generator's null vector, uniformisation against
expm, switching statistics against Monte Carlo and brute force."""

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
from granjax.stochastic import experiment
from granjax._stochastic._switching import (
    apparent_transition,
    crossing,
    is_clustered,
    mean_first_passage_time,
    switched_fraction,
    switching_probability,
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
    (gj.Topology.pair(), 300, 0.9),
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


def test_switching_probability_matches_monte_carlo():
    # N = 3, P = 30, B = 0.95: from uniform, P(clustered at T) from the master equation
    # against 4,000 simulated experiments (4 standard errors).
    model = model_of(gj.Topology.cyclic(3))
    me = MasterEquation(model, 30)
    p_master = float(switching_probability(me, 0.95, 20.0, "uniform", first_passage=False))
    counts = experiment(model, 30, start="uniform", time=20.0, key=jax.random.PRNGKey(7), runs=4000, B=0.95)
    p_mc = float(switched_fraction(counts, "uniform"))
    se = math.sqrt(p_master * (1 - p_master) / 4000)
    assert 0.05 < p_master < 0.95
    assert abs(p_mc - p_master) < 4 * se
    # Having been clustered at some time before T is at least as likely as being clustered at T.
    assert float(switching_probability(me, 0.95, 20.0, "uniform")) >= p_master - 1e-12


@pytest.mark.slow
def test_mean_first_passage_time_equals_integrated_survival():
    # tau = int_0^inf S(t) dt, with S from uniformisation of the absorbed process.
    model = model_of(gj.Topology.pair())
    me = MasterEquation(model, 20)
    tau = float(mean_first_passage_time(me, 1.6, "uniform"))
    ts = np.linspace(0.0, 12 * tau, 241)
    S = 1.0 - np.asarray(switching_probability(me, 1.6, ts, "uniform"))
    integral = float(np.sum(0.5 * (S[1:] + S[:-1]) * np.diff(ts)))
    assert S[-1] < 1e-4
    assert abs(integral - tau) < 2e-3 * tau


def test_crossing_and_finite_repetition_transition_against_brute_force():
    B = np.linspace(0.6, 1.0, 21)
    p = 1 / (1 + np.exp(-(B - 0.83) / 0.03))
    assert abs(crossing(B, p) - 0.83) < 2e-3
    # Finite R: the experiment reports the first B where a majority of R runs switched.
    R = 5
    mean, sd, never = apparent_transition(B, p, R)
    rng = np.random.default_rng(0)
    wins = rng.binomial(R, p, size=(200_000, len(B))) > R / 2
    first = B[np.argmax(wins, axis=1)][wins.any(axis=1)]
    assert abs(mean - first.mean()) < 4 * first.std() / math.sqrt(len(first))
    assert abs(sd - first.std()) < 0.02 * first.std()
    assert never < 1e-6


def test_is_clustered_threshold():
    assert bool(is_clustered(jnp.array([500, 50, 50])))
    assert not bool(is_clustered(jnp.array([300, 300, 0])))
    assert not bool(is_clustered(jnp.array([200, 200, 200])))


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="needs P >= 1 beads, got P=0"):
        MasterEquation(model_of(gj.Topology.pair()), 0)
    with pytest.raises(ValueError, match="states, above the limit"):
        state_space(5, 2000)
    me = MasterEquation(model_of(gj.Topology.pair()), 4)
    with pytest.raises(ValueError, match=r"needs sorted finite times T >= 0"):
        evolve(me, jnp.ones(5) / 5, [-1.0], 1.0)


def test_switching_probability_under_jit_and_vmap_over_B():
    # The likelihood use: B traced, a fixed uniformisation bound `rate`.
    model = model_of(gj.Topology.pair())
    me = MasterEquation(model, 20)
    f = lambda B: switching_probability(me, B, 5.0, "uniform", rate=16.0)
    Bs = jnp.array([0.9, 1.2, 1.5])
    batched = jax.vmap(f)(Bs)
    looped = jnp.stack([jax.jit(f)(B) for B in Bs])
    assert np.allclose(batched, looped, atol=1e-13)
    # Batched forward-mode derivatives against central differences.
    eps = 1e-5
    fd = (jax.vmap(f)(Bs + eps) - jax.vmap(f)(Bs - eps)) / (2 * eps)
    assert np.allclose(jax.vmap(jax.jacfwd(f))(Bs), fd, rtol=1e-6, atol=1e-9)
