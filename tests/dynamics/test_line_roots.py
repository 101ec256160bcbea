"""`line_roots`: the equilibria on a symmetry line against 50-digit roots (mpmath)."""

import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np
import pytest

import granjax as gj


def _rate(N, B, x):
    # F(high) - F(x) for the Eggers flux F = n^2 exp(-N^2 B n^2) on the line of one box.
    F = lambda n: n**2 * jnp.exp(-(N**2) * B * n**2)  # noqa: E731
    return F(1 - (N - 1) * x) - F(x)


def _mp_root(N, B, guess):
    mp.mp.dps = 50
    F = lambda n: n**2 * mp.e ** (-(N**2) * mp.mpf(B) * n**2)  # noqa: E731
    return mp.findroot(lambda x: F(1 - (N - 1) * x) - F(x), mp.mpf(guess))


def _roots(N, B):
    B = jnp.asarray(B)
    stable = B < 1.0  # the Eggers flux's B_bif is 1 for every N
    return gj.dynamics.line_roots(lambda x: _rate(N, B, x), N, stable)


@pytest.mark.parametrize("N, B", [(3, 0.8), (3, 0.95), (3, 1.3), (3, 4.0), (4, 0.7), (4, 1.5), (2, 1.4)])
def test_roots_are_the_high_precision_roots(N, B):
    r = jax.jit(_roots, static_argnums=0)(N, B)
    assert bool(r.exists)
    x_c = float(r.cluster)
    ref = _mp_root(N, B, x_c)
    assert abs(x_c - float(ref)) <= 1e-13 * float(ref)
    if B < 1:  # the saddle between the cluster and the uniform state
        ref_s = _mp_root(N, B, float(r.saddle_below))
        assert float(r.cluster) < float(ref_s) < 1 / N
        assert abs(float(r.saddle_below) - float(ref_s)) < 1e-13
        assert float(r.saddle) == pytest.approx(float(r.saddle_below), abs=1e-13)
    else:
        assert float(r.saddle_below) == 1 / N
        if N >= 3:  # the saddle has crossed onto the two-high side
            ref_s = _mp_root(N, B, float(r.saddle))
            assert 1 / N < float(ref_s) < 1 / (N - 1)
            assert abs(float(r.saddle) - float(ref_s)) < 1e-13


def test_below_the_fold_there_is_no_cluster_but_its_ghost():
    # Below B_sn = 0.7281 (N = 3) the rate has no root on (0, 1/3); `cluster` is then the
    # bottleneck where the rate is least: its slope vanishes there.
    r = _roots(3, 0.7)
    assert not bool(r.exists)
    slope = jax.grad(lambda x: _rate(3, 0.7, x))(r.cluster)
    assert abs(float(slope)) < 1e-12
    assert float(r.saddle_below) == 1 / 3


def test_saddle_is_continuous_through_the_transcritical_point():
    # Near B_bif = 1 the saddle comes from the normal form: it must meet 1/3 there and
    # agree with the high-precision root on either side, with no jump.
    for B in (0.9995, 1.0005):
        r = _roots(3, B)
        ref = _mp_root(3, B, float(r.saddle))
        assert abs(float(r.saddle) - float(ref)) < 1e-11
        assert abs(float(r.saddle) - 1 / 3) < 1e-3
    assert abs(float(_roots(3, 1.0).saddle) - 1 / 3) < 1e-12


@pytest.mark.slow  # 11 s; the default suite differentiates line_roots through the likelihood's gradients
def test_roots_differentiate_by_the_implicit_function_theorem():
    # dx/dB = -h_B / h_x at the root, from mpmath derivatives; forward and reverse mode.
    B = 0.85
    x_c = lambda b: _roots(3, b).cluster  # noqa: E731
    x_s = lambda b: _roots(3, b).saddle  # noqa: E731
    mp.mp.dps = 50
    F = lambda n, b: n**2 * mp.e ** (-9 * b * n**2)  # noqa: E731
    h = lambda x, b: F(1 - 2 * x, b) - F(x, b)  # noqa: E731
    # Both roots in reverse mode, the saddle in forward mode too (each derivative is a
    # trace of the whole search: kept few for the default suite's time).
    for f, modes in ((x_c, (jax.grad,)), (x_s, (jax.grad, jax.jacfwd))):
        x = _mp_root(3, B, float(f(B)))
        exact = -mp.diff(lambda b: h(x, b), mp.mpf(B)) / mp.diff(lambda t: h(t, mp.mpf(B)), x)
        for mode in modes:
            assert float(mode(f)(B)) == pytest.approx(float(exact), rel=1e-9)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_vmap_over_B_equals_one_at_a_time():
    Bs = jnp.array([0.7, 0.8, 1.2, 2.0])
    batched = jax.jit(jax.vmap(lambda b: _roots(3, b)))(Bs)
    for i, B in enumerate(np.asarray(Bs)):
        one = _roots(3, B)
        for name in ("cluster", "saddle_below", "saddle", "exists"):
            np.testing.assert_allclose(np.asarray(getattr(batched, name))[i], np.asarray(getattr(one, name)),
                                       rtol=1e-14)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_far_below_the_fold_there_is_no_bottleneck():
    # At B = 0.5 (N = 3) the rate rises from x = 0 and falls to the uniform state: no
    # interior minimum, so no ghost; for the pair below B_bif the rate falls all the way.
    # `cluster` is then the end where the rate is least, inside the interval (a Newton
    # step on the slope from there used to leave it, to x = -2.5 or 1e11).
    for N, B in ((3, 0.5), (3, 0.6), (2, 0.8)):
        r = _roots(N, B)
        assert not bool(r.exists) and not bool(r.bottleneck), (N, B)
        assert 0.0 < float(r.cluster) <= 1 / N
    near = _roots(3, 0.72)  # just below B_sn = 0.7281: the ghost is an interior minimum
    assert not bool(near.exists) and bool(near.bottleneck)
    assert 0.05 < float(near.cluster) < 0.2


def test_cluster_is_found_where_the_rate_near_zero_is_rounding_noise():
    # A projected rate (unequal walls) is a difference of fluxes of order 1e-5; below the
    # fraction floor (1e-12) its true value is under their rounding, and its computed sign
    # there can come out negative. The cluster's bracket must not trust that sign: with
    # -1e-22 as the rate below the floor, the cluster is still the 50-digit root (it went
    # to x ~ -1e6 before).
    N, B = 3, 1.3

    def noisy(x):
        return jnp.where(x < 1e-12, -1e-22, _rate(N, B, x))

    r = gj.dynamics.line_roots(noisy, N, jnp.asarray(B) < 1.0)
    assert bool(r.exists)
    ref = _mp_root(N, B, float(r.cluster))
    assert abs(float(r.cluster) - float(ref)) <= 1e-13 * float(ref)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_a_rate_that_vanishes_at_zero_with_noisy_sign_has_no_false_cluster():
    # A projected rate vanishes with the low boxes' mobility as x -> 0 (~x^2 here), so
    # below the fold it is least there, at the level of rounding: a negative rounding
    # error must not make a cluster (it made one at x ~ 1e-10, at random B). Above the
    # fold the cluster is still the 50-digit root of the rate.
    N = 3

    def vanishing(B):
        return lambda x: jnp.where(x < 1e-9, -1e-22, x**2 * _rate(N, B, x))

    for B in (0.5, 0.6, 0.7):  # B_sn = 0.7281
        assert not bool(gj.dynamics.line_roots(vanishing(B), N, True).exists), B
    r = gj.dynamics.line_roots(vanishing(0.8), N, True)
    assert bool(r.exists)
    ref = _mp_root(N, 0.8, float(r.cluster))
    assert abs(float(r.cluster) - float(ref)) <= 1e-13 * float(ref)
