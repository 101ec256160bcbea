"""Protocols: starts, drive schedules, frequency drive, spin-down bias."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax.stochastic import simulate_runs
from granjax.stochastic import product_form_stationary
from granjax.stochastic import (
    experiment,
    function_schedule,
    ramp_schedule,
    spin_down_schedule,
    start_counts,
)


def test_start_counts():
    assert start_counts("uniform", 3, 600).tolist() == [200, 200, 200]
    assert start_counts("uniform", 3, 601).tolist() == [201, 200, 200]
    assert start_counts("clustered", 3, 600).tolist() == [600, 0, 0]
    with pytest.raises(ValueError, match="unknown start 'peaked'"):
        start_counts("peaked", 3, 600)
    with pytest.raises(ValueError, match="needs P >= 1 beads, got P=0"):
        start_counts("uniform", 3, 0)
    with pytest.raises(ValueError, match="needs N >= 2 boxes"):
        start_counts("uniform", 1, 10)


def test_schedules():
    ts, B = ramp_schedule(0.5, 1.5, 10.0, 4)
    assert np.allclose(ts, [2.5, 5.0, 7.5, 10.0]) and np.allclose(B, [0.625, 0.875, 1.125, 1.375])
    ts, B = function_schedule(lambda t: 1.0 + t**2, 0.0, 2.0, 2)
    assert np.allclose(B, [1.25, 3.25])
    ts, B = spin_down_schedule(1.2, 10.0, 4.0, gamma=2.0, segments=16)
    assert np.isclose(ts[-1], 14.0) and np.all(np.diff(ts) > 0) and np.all(np.diff(B) > 0)
    # Geometric in (1 - s): B grows by the same factor on every segment but the frozen tail.
    ratios = np.asarray(B[1:-1] / B[:-2])
    assert np.allclose(ratios, ratios[0]) and B[-1] > 1e8 * 1.2
    with pytest.raises(ValueError, match="must be a finite time >= 0"):
        spin_down_schedule(1.2, 10.0, -1.0)


@pytest.mark.slow
def test_slow_ramp_mean_follows_ode_with_time_dependent_B():
    model, P = gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux()), 3000
    ts, B = ramp_schedule(0.3, 0.8, 4.0, 40)
    runs = simulate_runs(model, B, jnp.array([1500, 750, 750]), ts, key=jax.random.PRNGKey(0), runs=100)
    frac = np.asarray(runs.counts[:, -1]) / P
    sol = diffrax.diffeqsolve(diffrax.ODETerm(lambda t, n, a: model.vector_field(n, 0.3 + 0.125 * t)),
                              diffrax.Tsit5(), 0.0, 4.0, 0.01, jnp.array([0.5, 0.25, 0.25]),
                              stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12))
    se = frac.std(0) / np.sqrt(100)
    assert np.all(np.abs(frac.mean(0) - np.asarray(sol.ys[-1])) < 5 * se + 2.0 / P)


def test_frequency_drive_equals_B_drive():
    model = gj.GranularModel(gj.Topology.pair(), gj.EggersFlux())
    fmap = gj.FrequencyMap(kappa=400.0, gamma=2.0)
    key = jax.random.PRNGKey(2)
    a = experiment(model, 50, start="uniform", time=5.0, key=key, runs=20, frequency=20.0,
                   frequency_map=fmap, spin_down=2.0, segments=8)
    b = experiment(model, 50, start="uniform", time=5.0, key=key, runs=20, B=1.0, spin_down=2.0, segments=8)
    assert np.array_equal(a, b)
    batch = experiment(model, 50, start="uniform", time=5.0, key=key, runs=20, B=jnp.array([0.5, 1.0]))
    assert batch.shape == (2, 20, 2) and np.all(np.asarray(batch).sum(-1) == 50)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_spin_down_biases_counts_towards_one_zero():
    # N = 2, P = 200, B = 1.5 (beyond the pitchfork), A = 20/s. Counted while shaking, the
    # mean minority fraction matches the exact product-form law; counted after a 5 s
    # spin-down it is at most a quarter of that, and most runs read {1, 0} to within 2 beads
    # (a last bead alone leaves only at rate A/P = 0.1/s, so exactly {1, 0} needs longer).
    model = gj.GranularModel(gj.Topology.pair(), gj.EggersFlux(A=20.0))
    P, B = 200, 1.5
    states, pi = product_form_stationary(model, P, B)
    minority_exact = float(np.asarray(pi) @ states.min(1)) / P
    key = jax.random.PRNGKey(5)
    live = np.asarray(experiment(model, P, start="clustered", time=5.0, key=key, runs=600, B=B))
    rest = np.asarray(experiment(model, P, start="clustered", time=5.0, key=key, runs=600, B=B, spin_down=5.0))
    m_live, m_rest = live.min(1) / P, rest.min(1) / P
    assert abs(m_live.mean() - minority_exact) < 5 * m_live.std() / np.sqrt(600)
    assert m_rest.mean() < 0.25 * minority_exact
    assert (m_rest <= 2 / P).mean() > 0.5 and (m_live <= 2 / P).mean() < 0.05
    assert np.all(rest.sum(1) == P)


@pytest.mark.parametrize("kwargs, message", [
    (dict(B=0.9, time=-1.0), "must be a finite time >= 0"),
    (dict(B=-0.9, time=1.0), "needs B > 0"),
    (dict(time=1.0), "needs exactly one of B"),
    (dict(frequency=20.0, time=1.0), "needs frequency_map"),
    (dict(B=0.9, time=1.0, spin_down=-2.0), "must be a finite time >= 0"),
])
def test_bad_input_is_rejected(kwargs, message):
    model = gj.GranularModel(gj.Topology.pair(), gj.EggersFlux())
    with pytest.raises(ValueError, match=message):
        experiment(model, 10, start="uniform", key=jax.random.PRNGKey(0), runs=2, **kwargs)
    with pytest.raises(ValueError, match="unknown start"):
        experiment(model, 10, start="sideways", B=1.0, time=1.0, key=jax.random.PRNGKey(0), runs=2)
