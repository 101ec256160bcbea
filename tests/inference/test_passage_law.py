"""A clustered start's passage-time law (`granjax._inference._passage`): the inverse
Gaussian against scipy's, and the blend against the passage law of the line's own
diffusion, from its backward equation solved in time (Crank-Nicolson)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import diags, identity
from scipy.sparse.linalg import splu
from scipy.stats import invgauss, weibull_min

from granjax._inference import _likelihood as L
from granjax._inference import _passage as Q

from lines import make_line  # noqa: E402  (tests/inference is on sys.path)


LINE3 = make_line(3)
P = 600.0


def exact_passage_cdf(line, B, P, x_from, x_to, times, points=801, steps=4000):
    """P(T <= t) of the first passage from x_from (reflecting) to x_to (absorbing) of
    dx = h dt + sqrt(2D/P) dW: the survival u(t, x) solves du/dt = (D/P) u'' + h u' with
    u(0) = 1, u(x_to) = 0, u'(x_from) = 0 (central differences, Crank-Nicolson after four
    damping backward-Euler steps)."""
    x = np.linspace(x_from, x_to, points)
    dx = x[1] - x[0]
    h = np.asarray(jax.vmap(lambda v: line.h(v, B))(jnp.asarray(x)))
    a = np.asarray(jax.vmap(lambda v: L.diffusivity(line, v, B))(jnp.asarray(x))) / P
    n = points - 1
    up = np.zeros(n - 1)
    up[0] = 2 * a[0] / dx**2
    up[1:] = a[1:n - 1] / dx**2 + h[1:n - 1] / (2 * dx)
    lo = a[1:n] / dx**2 - h[1:n] / (2 * dx)
    M = diags([lo, -2 * a[:n] / dx**2, up], [-1, 0, 1], format="csc")
    identity_n = identity(n, format="csc")
    dt = times[-1] / steps
    damp = splu((identity_n - dt / 4 * M).tocsc())
    implicit = splu((identity_n - dt / 2 * M).tocsc())
    explicit = (identity_n + dt / 2 * M).tocsc()
    u, survival = np.ones(n), [1.0]
    for i in range(steps):
        if i < 4:
            for _ in range(4):
                u = damp.solve(u)
        else:
            u = implicit.solve(explicit @ u)
        survival.append(u[0])
    grid = np.linspace(0.0, times[-1], steps + 1)
    return 1.0 - np.interp(times, grid, np.asarray(survival)), np.trapezoid(survival, grid)


@jax.jit
def _clustered_moments(B):
    delta = 0.5 / jnp.sqrt(P)
    roots = L._line_roots(LINE3, B)
    x_to = jnp.where(roots.bottleneck, L.escape_point(LINE3, roots, B, delta), 1 / 3 - delta)
    return x_to, *L.passage_time_moments(LINE3, B, P, 0.5 / P, x_to)


def clustered_passage(B):
    """(x_from, x_to, log T1, log T2) of a clustered start's passage to its escape point."""
    x_to, log_T1, log_T2 = (float(v) for v in _clustered_moments(B))
    return 0.5 / P, x_to, log_T1, log_T2


@pytest.mark.parametrize("mean, cv", [(50.0, 0.1), (120.0, 0.4), (5.0, 0.8), (3.0, 0.03)])
def test_inverse_gaussian_matches_scipy_in_both_tails(mean, cv):
    lam = mean / cv**2
    log_T2 = np.log(mean**2 * (1 + cv**2))
    for r in (0.2, 0.5, 0.9, 1.0, 1.5, 3.0, 10.0):
        t = r * mean
        log_G, log_S = (float(v) for v in jax.jit(Q.inverse_gaussian_log_cdf_and_survival)(t, np.log(mean), log_T2))
        ref_G = invgauss.logcdf(t, mean / lam, scale=lam)
        ref_S = invgauss.logsf(t, mean / lam, scale=lam)
        # Each tail where it is small (scipy's log of a probability near 1 loses digits:
        # there ours must complement the other tail, G + S = 1).
        for ours, ref in ((log_G, ref_G), (log_S, ref_S)):
            if -1e4 < ref < np.log(0.5):  # (both are floored at log 1e-4343)
                assert ours == pytest.approx(ref, rel=1e-7)
        assert np.exp(log_G) + np.exp(log_S) == pytest.approx(1.0, abs=1e-12)


def test_inverse_gaussian_far_above_overflow_keeps_its_shape():
    # Over a high barrier the mean overflows (e^{P ΔΦ}): the law of t/T1 must not change.
    cv = 0.7
    for r in (0.2, 1.0, 3.0):
        big = jax.jit(Q.inverse_gaussian_log_cdf_and_survival)(r * 1e300, np.log(1e300), 2 * np.log(1e300)
                                                              + np.log1p(cv**2))
        ref = invgauss.logcdf(r, cv**2, scale=1 / cv**2), invgauss.logsf(r, cv**2, scale=1 / cv**2)
        np.testing.assert_allclose(np.asarray(big), ref, rtol=1e-9)


@pytest.mark.parametrize("B, left", [(0.70, 0.6), (0.725, 0.35)])
def test_blend_is_the_exact_passage_law_through_the_ghost_where_the_weibull_is_not(B, left):
    # Below the fold (CV 0.2-0.5 at P = 600) the Weibull of the same two moments is
    # skewed the wrong way: P(T <= t) off by 0.07-0.08 near the mean (its error must stay
    # above 0.05 here for the test to mean anything); the blend, all inverse Gaussian
    # here, is within 0.025.
    x_from, x_to, log_T1, log_T2 = clustered_passage(B)
    T1 = np.exp(log_T1)
    times = T1 * np.array([left, 0.8, 1.0, 1.2, 1.5, 2.0, 3.0])
    exact, mean = exact_passage_cdf(LINE3, B, P, x_from, x_to, times)
    assert mean == pytest.approx(T1, rel=0.03)  # the time solve and the moments agree
    assert float(Q.inverse_gaussian_weight(log_T1, log_T2)) == 1.0
    shape, log_scale = (float(v) for v in L.passage_time_law(log_T1, log_T2))
    law = (shape, log_scale, log_T1, log_T2, 1.0, 0.0, 0.0)
    blend = 1 - np.asarray(jax.vmap(lambda t: Q.blended_survival(t, *law))(jnp.asarray(times)))
    weibull = weibull_min.cdf(times, shape, scale=np.exp(log_scale))
    assert np.max(np.abs(blend - exact)) < 0.025
    assert np.max(np.abs(weibull - exact)) > 0.05
    # Left tail, where the exact probability is ~1e-3: the blend 3.7-7.2 times too high,
    # the Weibull 20-26 times.
    assert 1e-4 < exact[0] < 1e-2
    assert blend[0] / exact[0] < 8.0 and weibull[0] / exact[0] > 15.0


@pytest.mark.parametrize("B", [0.733, 0.735])
def test_blend_in_logs_keeps_the_short_time_tail_where_the_weights_are_mixed(B):
    # Between the two laws (CV 0.85 and 0.91: weights 0.51 and 0.10) their left tails
    # differ a hundredfold at 0.1 T1, and a mixture of their probabilities is the
    # Weibull's tail: 36 and 3.6 times the exact P(T <= 0.1 T1), 1.33 and 1.24 times at
    # 0.2 T1 (measured 2026-12-25). The blend of their log cumulative hazards is 7.7 and
    # 2.7 times, 1.05 and 1.18.
    x_from, x_to, log_T1, log_T2 = clustered_passage(B)
    w = float(Q.inverse_gaussian_weight(log_T1, log_T2))
    assert 0.05 < w < 0.6  # the test is about the mixed weights
    T1 = np.exp(log_T1)
    times = T1 * np.array([0.1, 0.2, 1.0, 6.0])  # (the last one for the solve's mean)
    exact, mean = exact_passage_cdf(LINE3, B, P, x_from, x_to, times, points=1201, steps=8000)
    assert mean == pytest.approx(T1, rel=0.03)
    shape, log_scale = (float(v) for v in L.passage_time_law(log_T1, log_T2))
    law = (shape, log_scale, log_T1, log_T2, w, 0.0, 0.0)
    blend = 1 - np.asarray(jax.vmap(lambda t: Q.blended_survival(t, *law))(jnp.asarray(times)))
    ig = np.exp([float(Q.inverse_gaussian_log_cdf_and_survival(t, log_T1, log_T2)[0]) for t in times])
    mixture = w * ig + (1 - w) * weibull_min.cdf(times, shape, scale=np.exp(log_scale))
    ratio, mixture_ratio = blend / exact, mixture / exact
    assert 1e-4 < exact[0] and 1.0 < ratio[0] < 10.0 and ratio[0] < 0.8 * mixture_ratio[0]
    assert abs(ratio[1] - 1) < 0.2 and abs(ratio[1] - 1) < abs(mixture_ratio[1] - 1)
    assert abs(ratio[2] - 1) < 0.03


def test_blend_keeps_the_mean_and_spread_between_the_two_laws():
    # Both laws have the moments T1, T2; their blend in logs keeps them only at weights 0
    # and 1: between, its mean must stay within 0.5% of T1 and its CV within 3%.
    T1 = 100.0
    t = jnp.linspace(1e-6, 30 * T1, 300_001)
    for cv in (0.8, 0.85, 0.9):
        log_T1, log_T2 = np.log(T1), np.log(T1**2 * (1 + cv**2))
        w = float(Q.inverse_gaussian_weight(log_T1, log_T2))
        assert 0.1 < w < 0.9
        shape, log_scale = (float(v) for v in L.passage_time_law(log_T1, log_T2))
        S = jax.vmap(lambda x: Q.blended_survival(x, shape, log_scale, log_T1, log_T2, w, 0.0, 0.0))(t)
        m1, m2 = float(jnp.trapezoid(S, t)), float(jnp.trapezoid(2 * t * S, t))
        assert m1 == pytest.approx(T1, rel=5e-3)
        assert np.sqrt(m2 / m1**2 - 1) == pytest.approx(cv, rel=0.03)


def test_blend_is_the_weibull_over_a_barrier():
    # Above the fold (B = 0.76) the passage is Kramers' escape: CV ~ 1, the blend's weight
    # 0, and the Weibull (k ~ 1) is the exact law to 1%.
    x_from, x_to, log_T1, log_T2 = clustered_passage(0.76)
    assert float(Q.inverse_gaussian_weight(log_T1, log_T2)) == 0.0
    shape, log_scale = (float(v) for v in L.passage_time_law(log_T1, log_T2))
    times = np.exp(log_T1) * np.array([0.1, 0.5, 1.0, 2.0])
    exact, _ = exact_passage_cdf(LINE3, 0.76, P, x_from, x_to, times, steps=2000)
    np.testing.assert_allclose(weibull_min.cdf(times, shape, scale=np.exp(log_scale)), exact, rtol=0.01)


def test_blended_hazard_is_the_weibulls_at_zero_weight_and_has_langers_scaling():
    k, log_lam0, log_T1, log_T2 = 2.5, np.log(90.0), np.log(80.0), np.log(80.0**2 * 1.2)
    f = jax.jit(Q.blended_log_cumulative_hazard)
    for t in (5.0, 80.0, 400.0):
        assert float(f(t, k, log_lam0, log_T1, log_T2, 0.0, 0.3, -0.2)) == pytest.approx(
            k * (np.log(t) + 0.3 - log_lam0) - 0.2, rel=1e-12)
        # S(t) = S0(t R)^c: time rate R and hazard factor c as for the Weibull's scale.
        base = float(f(t * np.exp(0.3), k, log_lam0, log_T1, log_T2, 0.6, 0.0, 0.0))
        assert float(f(t, k, log_lam0, log_T1, log_T2, 0.6, 0.3, -0.2)) == pytest.approx(base - 0.2, rel=1e-12)


def test_blended_hazard_gradients_match_finite_differences_and_vmap():
    args = np.array([60.0, 3.0, np.log(70.0), np.log(65.0), np.log(65.0**2 * 1.15), 0.7, 0.1, 0.2])

    @jax.jit
    def f(v):
        return Q.blended_log_cumulative_hazard(*v)

    gradient = jax.jit(jax.grad(f))
    grad = np.asarray(gradient(jnp.asarray(args)))
    for i in range(len(args)):
        e = np.zeros_like(args)
        e[i] = 1e-6 * max(1.0, abs(args[i]))
        fd = (float(f(jnp.asarray(args + e))) - float(f(jnp.asarray(args - e)))) / (2 * e[i])
        assert grad[i] == pytest.approx(fd, rel=1e-5, abs=1e-8)
    batch = jnp.stack([jnp.asarray(args)] * 3).at[:, 0].set(jnp.array([10.0, 60.0, 300.0]))
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(batch)), [float(f(b)) for b in batch], rtol=1e-14)
    # Finite gradients where the law's pieces under- or overflow: a high barrier's mean.
    far = args.copy()
    far[2:5] = [800.0, 800.0, 1600.0 + np.log1p(0.5)]
    assert np.all(np.isfinite(np.asarray(gradient(jnp.asarray(far)))))


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_a_clustered_start_keeps_its_cluster_with_the_blends_probability():
    # In the likelihood: the channel law of a clustered start below the fold carries the
    # blend (weight 1), a uniform start's the Weibull alone, whose hazard is unchanged.
    B, S = 0.70, 60.0
    law = jax.jit(lambda b, start: L._channel_law(LINE3, P, b, start, True))
    clustered, uniform = law(B, jnp.asarray(True)), law(1.05, jnp.asarray(False))
    assert float(clustered.ig_weight) == 1.0 and float(uniform.ig_weight) == 0.0
    assert float(uniform.log_cumulative_hazard(S)) == float(uniform.shape * (np.log(S) - uniform.log_scale))
    mu, lam = np.exp(float(clustered.log_T1)), np.exp(3 * float(clustered.log_T1)) / (
        np.exp(float(clustered.log_T2)) - np.exp(2 * float(clustered.log_T1)))
    # (Langer's factors vanish below the fold, where there is no barrier: weight 0.)
    assert float(clustered.barrier_weight) == pytest.approx(0.0, abs=1e-12)
    p_kept = np.exp(-np.exp(float(clustered.log_cumulative_hazard(S))))
    assert p_kept == pytest.approx(invgauss.sf(S, mu / lam, scale=lam), rel=1e-9)
