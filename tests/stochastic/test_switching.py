"""Switching statistics from the master equation: probabilities against Monte Carlo, first
passage against survival, the finite-repetition transition against brute force."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax.stochastic import MasterEquation, experiment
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
