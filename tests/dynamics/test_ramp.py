"""Quasi-static ramps: the hysteresis loop, its switching values, and the imperfection."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax.dynamics import default_direction


RING = gj.GranularModel(gj.Topology.cyclic(3))
_ramp_jit = eqx.filter_jit(lambda model, rate, sigma: gj.ramp(model, 0.5, 1.5, rate, perturbation=sigma,
                                                           points=2001))


def ramp_jit(model, rate, sigma):
    # Arrays, not Python floats, so filter_jit traces them (one compilation for all rates).
    return _ramp_jit(model, jnp.asarray(rate), jnp.asarray(sigma))


@pytest.fixture(scope="module")
def B_sn():
    # Independent of the ramp: the fold of seed eq. (6) by Newton in (n, B).
    return float(gj.phase_plane.symmetry_line_fold(RING)[1])


RATES = (1e-3, 1e-4, 1e-5)


@pytest.fixture(scope="module")
def ramps():
    return jax.vmap(lambda r: ramp_jit(RING, r, 1e-10))(jnp.asarray(RATES))


@pytest.fixture(scope="module")
def slowest():
    return ramp_jit(RING, RATES[-1], 1e-10)


def test_switching_values_converge_to_bifurcation_and_fold(B_sn, ramps, slowest):
    out = ramps
    assert bool(jnp.all(out.ok))
    up, down = np.asarray(out.up_switch_B), np.asarray(out.down_switch_B)
    # The switches lag the static values (slow passage) and close in on them as the rate drops.
    assert np.all(up > 1.0) and np.all(down < B_sn)
    assert np.all(np.diff(up - 1.0) < 0) and np.all(np.diff(B_sn - down) < 0)
    assert up[-1] - 1.0 < 0.03 and B_sn - down[-1] < 0.005
    # vmap over rates == a single call (to the ODE tolerance: batched arithmetic differs in the last bits)
    np.testing.assert_allclose(float(slowest.up_switch_B), up[-1], rtol=1e-7)
    np.testing.assert_allclose(float(slowest.down_switch_B), down[-1], rtol=1e-7)


def test_slow_ramp_tracks_the_equilibria(slowest):
    # At a slow rate the state on each leg must sit on the stable equilibrium the root
    # finder gives at that B: uniform on the way up, the peak on the way down.
    out = slowest
    B = 0.9
    i_up = int(np.argmin(np.abs(np.asarray(out.B_up) - B)))
    i_down = int(np.argmin(np.abs(np.asarray(out.B_down) - B)))
    np.testing.assert_allclose(out.n_up[i_up], np.full(3, 1 / 3), atol=1e-8)
    peak_box = int(np.argmax(out.n_down[i_down]))
    guess = np.full(3, 0.05)
    guess[peak_box] = 0.9
    eq = gj.equilibrium(RING, out.B_down[i_down], jnp.asarray(guess))
    assert bool(eq.converged) and bool(gj.stability(RING, out.B_down[i_down], eq.n).stable)
    np.testing.assert_allclose(out.n_down[i_down], eq.n, atol=2e-4)
    # Mass is conserved along the whole loop.
    assert np.max(np.abs(np.sum(out.n_up, -1) - 1)) < 1e-9


def test_without_perturbation_uniform_is_never_left():
    out = ramp_jit(RING, 1e-3, 0.0)
    assert bool(out.ok) and np.isnan(float(out.up_switch_B))
    np.testing.assert_allclose(out.n_up[-1], np.full(3, 1 / 3), atol=1e-14)


def test_first_crossing_linear():
    B = jnp.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(gj.dynamics.first_crossing(B, 2 * B, 0.73, upward=True), 0.365, rtol=1e-12)
    np.testing.assert_allclose(gj.dynamics.first_crossing(B, 1 - B, 0.25, upward=False), 0.75, rtol=1e-12)
    assert np.isnan(float(gj.dynamics.first_crossing(B, B, 2.0, upward=True)))


def test_ramp_errors():
    with pytest.raises(ValueError, match="needs B_high > B_low, got B_low=1.5, B_high=0.5"):
        gj.ramp(RING, 1.5, 0.5, 1e-3)
    with pytest.raises(ValueError, match="needs rate > 0, got rate=0.0"):
        gj.ramp(RING, 0.5, 1.5, 0.0)
    with pytest.raises(ValueError, match="needs B > 0, got B=-0.5"):
        gj.ramp(RING, -0.5, 1.5, 1e-3)
    with pytest.raises(ValueError, match="perturbation >= 0, got perturbation=-1e-09"):
        gj.ramp(RING, 0.5, 1.5, 1e-3, perturbation=-1e-9)
    with pytest.raises(ValueError, match="direction=...\\)` must sum to 0"):
        gj.ramp(RING, 0.5, 1.5, 1e-3, direction=jnp.array([1.0, 0.0, 0.0]))


def test_default_direction_is_generic_and_zero_sum():
    for N in (2, 3, 4, 6):
        v = default_direction(N)
        assert abs(v.sum()) < 1e-14 and abs(np.linalg.norm(v) - 1) < 1e-14
    v = default_direction(3)
    assert min(abs(v[i] - v[j]) for i in range(3) for j in range(i)) > 0.1  # on no symmetry line



def test_first_crossing_jit_vmap():
    B = jnp.linspace(0.0, 1.0, 11)
    thresholds = jnp.array([0.15, 0.55, 0.95])
    f = jax.jit(jax.vmap(lambda th: gj.dynamics.first_crossing(B, B, th, upward=True)))
    np.testing.assert_allclose(f(thresholds), thresholds, rtol=1e-12)
