"""The finite-time switching likelihood's pieces, each against an independent method:
first-passage moments against a finite-difference solve of the backward equations, the
spin-down flow against scipy's Radau, the switching-time mixture against sampling, the
exit point against direct root finding, and smoothness through B_bif."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_banded
from scipy.special import gamma as gamma_function

import granjax as gj
from granjax._inference import _likelihood as L
from granjax.inference import Channels

from lines import make_line, run_ll  # noqa: E402  (tests/inference is on sys.path)


LINE3 = make_line(3)


def backward_equation_moments(line, B, P, x_from, x_to, points=4001):
    """T1, T2 at x_from from (D/P) T'' + h T' = -n T_{n-1} by central differences on a
    uniform grid, reflecting (T' = 0) at x_from and absorbing (T = 0) at x_to (a
    tridiagonal solve)."""
    x = np.linspace(x_from, x_to, points)
    dx = x[1] - x[0]
    h = np.asarray(jax.vmap(lambda v: line.h(v, B))(jnp.asarray(x)))
    a = np.asarray(jax.vmap(lambda v: L.diffusivity(line, v, B))(jnp.asarray(x))) / P
    n = points - 1  # unknowns T_0 .. T_{n-1}; T_n = 0
    bands = np.zeros((3, n))  # solve_banded's (upper, diagonal, lower)
    bands[1] = -2 * a[:n] / dx**2
    bands[0, 1] = 2 * a[0] / dx**2  # ghost point T_{-1} = T_1 (and the drift term vanishes)
    bands[0, 2:] = a[1:n - 1] / dx**2 + h[1:n - 1] / (2 * dx)
    bands[2, :n - 1] = a[1:n] / dx**2 - h[1:n] / (2 * dx)
    T1 = solve_banded((1, 1), bands, -np.ones(n))
    T2 = solve_banded((1, 1), bands, -2 * T1)
    return T1[0], T2[0]


# (0.88: a 10 s compile, in the slow suite to keep the default one under 5 minutes.)
@pytest.mark.parametrize("B, start, P", [pytest.param(0.88, "uniform", 300.0, marks=pytest.mark.slow),
                                         (1.1, "uniform", 300.0),
                                         (0.8, "clustered", 60.0), (0.72, "clustered", 300.0)])
def test_passage_moments_match_backward_equation(B, start, P):
    # Uniform starts below B_bif escape over a barrier; above it, they leave an unstable
    # state. Clustered starts leave a cluster well (B = 0.8) or pass the fold's ghost
    # (B = 0.72 < B_sn): four different regimes of the same formula. (The dense
    # difference solve loses digits once T ~ e^{P barrier} passes ~1e10, hence P = 60 for
    # the deep cluster well.)
    x_c, x_s, exists = (float(v) for v in jax.jit(L.line_equilibria)(LINE3, B))
    delta = 0.5 / np.sqrt(P)
    if start == "uniform":
        x_from, x_to = 1 / 3, min(x_s, 1 / 3) - delta
    else:
        x_from, x_to = 0.5 / P, min((x_s if exists else x_c) + delta, 1 / 3)
    log_T1, log_T2 = jax.jit(L.passage_time_moments, static_argnames="nodes")(
        LINE3, B, P, x_from, x_to, nodes=400)
    T1, T2 = backward_equation_moments(LINE3, B, P, x_from, x_to)
    assert float(np.exp(log_T1)) == pytest.approx(T1, rel=2e-3)
    assert float(np.exp(log_T2)) == pytest.approx(T2, rel=4e-3)
    # The default node count is what the likelihood uses: within 2% of the converged value.
    log_T1_default, _ = jax.jit(L.passage_time_moments)(LINE3, B, P, x_from, x_to)
    assert float(np.exp(log_T1_default)) == pytest.approx(T1, rel=2e-2)


@pytest.mark.parametrize("B", [0.66, 0.679, pytest.param(0.70, marks=pytest.mark.slow)])
def test_passage_moments_of_a_nearly_deterministic_drain_at_600_beads(B):
    # A clustered start below the fold with P = 600 drains through the ghost: P Phi falls
    # by several units per quadrature cell. The trapezoid rule (before 2026-12-23) put T1
    # 14-47% late and the coefficient of variation 13-34% low here, with the default 96
    # nodes; its second moment, as T1^2 plus a small variance, hid the error in the CV.
    P = 600.0
    delta = 0.5 / np.sqrt(P)
    roots = jax.jit(L._line_roots)(LINE3, B)
    x_to = float(L.escape_point(LINE3, roots, B, delta)) if bool(roots.bottleneck) else 1 / 3 - delta
    T1, T2 = backward_equation_moments(LINE3, B, P, 0.5 / P, x_to, points=16001)
    log_T1, log_T2 = jax.jit(L.passage_time_moments)(LINE3, B, P, 0.5 / P, x_to)
    assert float(np.exp(log_T1)) == pytest.approx(T1, rel=1e-2)
    cv = np.sqrt(T2 / T1**2 - 1)
    assert 0.1 < cv < 0.25  # nearly deterministic: the regime this test is about
    assert float(np.sqrt(np.expm1(log_T2 - 2 * log_T1))) == pytest.approx(cv, rel=1e-2)


def test_passage_is_exponential_over_a_barrier_and_sharp_without_one():
    P = 600.0
    law = jax.jit(lambda B, a, b: L.passage_time_law(*L.passage_time_moments(LINE3, B, P, a, b)))
    x_s = float(jax.jit(L.line_equilibria)(LINE3, 0.8)[1])
    shape_barrier, _ = law(0.8, 1 / 3, x_s - 0.02)  # P * barrier ~ 6
    # Below B_sn a clustered start drains through the fold's ghost: no barrier, a long
    # deterministic passage.
    x_ghost = float(jax.jit(L.line_equilibria)(LINE3, 0.7)[0])
    shape_ghost, _ = law(0.7, 0.5 / P, x_ghost + 0.02)
    assert float(shape_barrier) == pytest.approx(1.0, abs=0.1)
    assert float(shape_ghost) > 5.0


@pytest.mark.parametrize("k", [0.5, 1.0, 2.0, 5.0, 20.0, 80.0])
def test_weibull_shape_reproduces_the_coefficient_of_variation(k):
    # Exact Weibull moments from the gamma function; Justus' inversion to 2%.
    m1 = gamma_function(1 + 1 / k)
    m2 = gamma_function(1 + 2 / k)
    shape, log_scale = L.passage_time_law(jnp.log(3.0 * m1), jnp.log(9.0 * m2))
    assert float(shape) == pytest.approx(k, rel=0.02)
    assert float(jnp.exp(log_scale)) == pytest.approx(3.0, rel=0.02)


@pytest.mark.parametrize("B0, x0, A_t_off", [(0.74, 0.09, 0.5), (1.4, 0.012, 0.5), (0.9, 0.03, 2.0),
                                             (0.8, 0.2, 5.0)])
def test_spin_down_matches_radau(B0, x0, A_t_off):
    # The flow under B(t) = B0 (1 - t/t_off)^-2 in real time, by an implicit solver.
    hh = jax.jit(lambda x, B: LINE3.h(x, B))
    ref = solve_ivp(lambda t, x: [float(hh(x[0], B0 * (1 - t / A_t_off) ** -2))],
                    (0, A_t_off * (1 - 1e-6)), [x0], rtol=1e-12, atol=1e-15, method="Radau").y[0, -1]
    ours = float(jax.jit(L.spin_down)(LINE3, x0, B0, A_t_off, 2.0))
    assert ref < x0  # beads do leave the low boxes
    assert abs(ours - ref) < 2e-5


LINE2 = make_line(2)


@pytest.mark.parametrize("line, B0, A_t_off", [(LINE2, 0.9, 0.5), pytest.param(LINE2, 0.8, 4.0, marks=pytest.mark.slow),
                                               (LINE2, 1.2, 1.0), (LINE3, 0.95, 2.0),
                                               pytest.param(LINE3, 0.5, 8.0, marks=pytest.mark.slow)])
def test_uniform_spin_down_variance_matches_radau(line, B0, A_t_off):
    # dV/dt = 2 N F(1/N) (1 - G''(1/N) V) in real time under B(t) = B0 (1 - t/t_off)^-2,
    # by an implicit solver, from the floored stationary spread 1/G''.
    N = line.N
    F = jax.jit(lambda B: line.F(jnp.asarray(1.0 / N), B))
    g = jax.jit(lambda B: L.curvature(line, jnp.asarray(1.0 / N), B))
    V0 = 1.0 / float(L.soft_floor_curvature(g(B0)))
    rhs = lambda t, V: [2 * N * float(F(B0 * (1 - t / A_t_off) ** -2)) * (1 - float(g(B0 * (1 - t / A_t_off) ** -2)) * V[0])]
    ref = solve_ivp(rhs, (0, A_t_off * (1 - 1e-6)), [V0], rtol=1e-11, atol=1e-14, method="Radau").y[0, -1]
    ours = float(jax.jit(L.uniform_spin_down_variance)(line, V0, B0, A_t_off, 2.0))
    assert ref > V0  # the spread grows during the stop
    assert ours == pytest.approx(ref, rel=2e-3)


@pytest.mark.parametrize("B, P", [(0.7, 600), (0.95, 600), (1.0, 600), (1.05, 600), (1.0, 150)])
def test_pair_uniform_spread_matches_the_exact_product_form(B, P):
    # The zero-range stationary law of the pair, summed exactly over the P + 1 states:
    # pi(m) ~ prod_{i<=m} 1/F(i/P) prod_{i<=P-m} 1/F(i/P). Its variance of m_1 is P V0 / 2.
    i = np.arange(1, P + 1) / P
    log_F = 2 * np.log(i) - 4 * B * i**2  # Eggers with N = 2
    cum = np.concatenate([[0.0], np.cumsum(log_F)])
    m = np.arange(P + 1)
    log_p = -(cum[m] + cum[P - m])
    p = np.exp(log_p - log_p.max())
    p /= p.sum()
    exact = np.sum(p * (m - P / 2) ** 2)
    ours = P * float(jax.jit(L.pair_uniform_spread, static_argnums=())(LINE2, B, float(P))) / 2
    assert ours == pytest.approx(exact, rel=1e-2)
    if B < 1:  # and the Gaussian limit away from the pitchfork
        g = float(L.curvature(LINE2, jnp.asarray(0.5), B))
        assert ours == pytest.approx(P / (2 * g), rel=0.3 if B > 0.9 else 0.02)


@pytest.mark.slow  # compile-bound (10 s): keeps the default suite under 5 minutes
@pytest.mark.parametrize("B", [1.03, 1.085, 1.3])
def test_pair_run_likelihood_at_equilibrium_is_the_exact_law(B):
    # A pair shaken long from uniform (A T = 3000 flux times), counted without spin-down:
    # the run likelihood over all m_1 = 0..P must be the zero-range stationary law,
    # summed exactly over the P + 1 states (near the pitchfork the two wells join and a
    # Gaussian around the clustered state is far off).
    P = 600
    i = np.arange(1, P + 1) / P
    cum = np.concatenate([[0.0], np.cumsum(2 * np.log(i) - 4 * B * i**2)])
    m = np.arange(P + 1)
    log_p = -(cum[m] + cum[P - m])
    exact = np.exp(log_p - log_p.max())
    exact /= exact.sum()
    counts = jnp.stack([jnp.asarray(m), P - jnp.asarray(m)], axis=1)
    ll = jax.jit(jax.vmap(lambda c: run_ll(LINE2, c, B, False, 3000.0, 0.0, 2.0,
                                                         use_spin_down=False)))(counts)
    model = np.exp(np.asarray(ll))
    assert model.sum() == pytest.approx(1.0, abs=0.01)
    assert 0.5 * np.abs(model - exact).sum() < 0.01  # total variation distance (measured 0.0014-0.0023)


@pytest.mark.slow
def test_pair_run_likelihood_is_continuous_through_the_pitchfork():
    # At B_bif the pair's uniform and clustered readings are one state: no jump in the
    # run likelihood (a jump would pin a fitted kappa to kappa = B_bif f^2 at a data
    # frequency f). Central differences across B_bif stay bounded, like those beside it.
    f = jax.jit(jax.vmap(lambda B, m: run_ll(LINE2, jnp.stack([m, 600.0 - m]), B, False,
                                                           120.0, 0.5, 2.0), in_axes=(0, None)))
    for m in (250.0, 300.0, 180.0):
        at = np.asarray(f(jnp.array([1 - 1e-6, 1 + 1e-6, 1 - 2e-3, 1 - 1e-3, 1 + 1e-3, 1 + 2e-3]), m))
        assert np.all(np.isfinite(at))
        across = abs(at[1] - at[0]) / 2e-6
        beside = max(abs(at[3] - at[2]), abs(at[5] - at[4])) / 1e-3
        assert across < 3 * beside + 1.0, (m, at)


@pytest.mark.slow
def test_uniform_spin_down_variance_matches_the_jump_process():
    # Exact P = 600 jump process, N = 2 from uniform at B0 = 0.8 (stationary after 30 flux
    # times), then a 4-flux-time stop: the count variance grows by the predicted factor
    # (the Gaussian's own variance is off by ~4% at this B, so compare ratios).

    model = gj.GranularModel(gj.Topology.row(2), gj.EggersFlux())
    B0, t_off, runs = 0.8, 4.0, 2000
    kw = dict(start="uniform", time=30.0, runs=runs, B=B0)
    before = np.asarray(gj.stochastic.experiment(model, 600, key=jax.random.PRNGKey(2), **kw))[:, 0]
    after = np.asarray(gj.stochastic.experiment(model, 600, key=jax.random.PRNGKey(1), spin_down=t_off, **kw))[:, 0]
    V0 = 1.0 / float(L.curvature(LINE2, jnp.asarray(0.5), B0))
    predicted = float(L.uniform_spin_down_variance(LINE2, V0, B0, t_off, 2.0)) / V0
    measured = after.var() / before.var()
    se = measured * np.sqrt(4.0 / runs)  # two variances, each with relative s.e. sqrt(2/runs)
    assert predicted > 2.0
    assert abs(measured - predicted) < 3 * se


def test_switch_time_mixture_matches_sampling():
    # Escape times from the Weibull law, truncated at S, then a drain for S - s along the
    # flow (scipy, dense output): the end fractions' distribution against the node weights.
    B, S, shape, scale = 0.9, 120.0, 1.0, 60.0
    x_c, x_s, _ = (float(v) for v in jax.jit(L.line_equilibria)(LINE3, B))
    x_start = x_s - 0.02
    hh = jax.jit(lambda x: LINE3.h(x, B))
    sol = solve_ivp(lambda t, x: [float(hh(x[0]))], (0, S), [x_start], rtol=1e-10, atol=1e-13,
                    dense_output=True, method="DOP853")
    x_end = float(sol.y[0, -1])
    x_nodes, log_w = jax.jit(L.switch_time_nodes)(LINE3, B, x_start, x_end, x_c, shape, np.log(scale), S)
    x_nodes, w = np.asarray(x_nodes), np.exp(np.asarray(log_w))
    assert w.sum() == pytest.approx(1.0, abs=1e-9)
    rng = np.random.default_rng(1)
    s = scale * rng.weibull(shape, 400_000)
    s = s[s <= S][:100_000]
    ends = sol.sol(S - s)[0]
    # What the likelihood takes from the mixture: expectations of smooth functions of the
    # end fraction, here the fraction itself and bumps as wide as the count noise (~0.01).
    tests = [lambda x: x] + [lambda x, c=c: np.exp(-0.5 * ((x - c) / 0.01) ** 2) for c in (0.04, 0.08, 0.15)]
    for phi in tests:
        sampled = phi(ends)
        model = np.sum(w * phi(x_nodes))
        assert abs(model - sampled.mean()) < 4 * sampled.std() / np.sqrt(len(sampled)) + 0.01 * sampled.std()


def _exit_point(line, B, drop, P=600.0):
    roots = L._line_roots(line, B)
    return L.uniform_exit(line, roots.saddle, 0.5 / jnp.sqrt(P), B, P, jnp.where(roots.exists, roots.cluster, 0.0),
                          drop)


def _ridge(top, delta, N=3):
    # The barrier's top the exit is measured from: the softplus-smooth min of the saddle
    # and 1/N (`uniform_exit`), restated here.
    w = delta / 2
    return 1 / N - w * np.logaddexp(0.0, (1 / N - top) / w)


@pytest.mark.slow  # 12-18 s each: keeps the default suite near 5 minutes
@pytest.mark.parametrize("drop", [None, 2.0])
def test_uniform_exit_is_smooth_through_B_bif_and_vmaps(drop):
    delta = 0.5 / np.sqrt(600.0)

    def exit_and_saddle(B):
        return _exit_point(LINE3, B, drop), L._line_roots(LINE3, B).saddle

    # One program for every point: a fine grid through B_bif, two points far from it, and
    # three with their central-difference neighbours; value and slope in B at each.
    grid = np.linspace(0.995, 1.005, 2001)
    far = np.asarray([0.9, 1.2])
    step = 1e-6
    probes = np.asarray([0.9, 1.0, 1.1])
    B = jnp.asarray(np.concatenate([grid, far, probes, probes + step, probes - step]))
    (x, saddle), (slope, _) = jax.jit(jax.vmap(lambda b: jax.jvp(exit_and_saddle, (b,), (1.0,))))(B)
    x, saddle, slope = np.asarray(x), np.asarray(saddle), np.asarray(slope)
    k = grid.size
    single = float(jax.jit(lambda b: exit_and_saddle(b)[0])(grid[1000]))
    assert single == pytest.approx(x[1000], abs=1e-13)
    # Smooth: no jumps between neighbouring B values (5e-6 apart) beyond the slope's.
    steps = np.abs(np.diff(x[:k]))
    assert steps.max() < 3 * np.median(steps) + 1e-12
    # Differentiable: the slope against central differences.
    p = probes.size
    fd = (x[k + 2 + p:k + 2 + 2 * p] - x[k + 2 + 2 * p:]) / (2 * step)
    np.testing.assert_allclose(slope[k + 2:k + 2 + p], fd, rtol=1e-4, atol=1e-6)
    below, above = x[k], x[k + 1]
    x_s = float(jax.jit(L.line_equilibria)(LINE3, 0.9)[1])
    assert abs(float(LINE3.h(x_s, 0.9))) < 1e-14
    if drop is None:
        # Far from B_bif: delta past the saddle (a root of h, found here by bisection), and
        # delta past the uniform state, up to the softplus tail (w log(1 + e^{-y/w}), 1%
        # of delta here).
        assert below == pytest.approx(x_s - delta, abs=0.02 * delta)
        assert above == pytest.approx(1 / 3 - delta, abs=0.02 * delta)
        return
    # Where P Phi has dropped by `drop` below the barrier's top r (the smooth min of the
    # saddle and 1/N): the integral of the force (h/D = -Phi') by adaptive quadrature,
    # from the exit's distance sqrt(d^2 - delta^2).
    from scipy.integrate import quad

    force = jax.jit(lambda v, b: LINE3.force(v, b))
    for b, x_e, top in ((0.9, below, x_s), (1.2, above, saddle[k + 1])):
        ridge = _ridge(top, delta)
        length = np.sqrt((ridge - x_e) ** 2 - delta**2)
        drop_seen = -600.0 * quad(lambda v: float(force(v, b)), ridge - length, ridge, epsabs=1e-13)[0]
        assert drop_seen == pytest.approx(drop, rel=1e-6)
        assert ridge - x_e > 1.5 * delta  # farther than the fixed distance here


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_uniform_exit_is_continuously_differentiable_where_the_well_is_shallow():
    # Just above the fold the cluster's well is shallower than EXIT_DROP below the ridge.
    # The exit there drops by a share of the well's depth d (`uniform_exit`); it used to
    # jump from delta past the ridge to about the well where P d crossed the drop (0.046
    # in x on the ring of 3 at P = 600, a 0.015 jump in a run's log-likelihood).
    from scipy.integrate import quad
    from scipy.optimize import brentq

    P, delta, drop = 600.0, 0.5 / np.sqrt(600.0), 2.0
    h = jax.jit(lambda v, b: LINE3.h(v, b))
    force = jax.jit(lambda v, b: LINE3.force(v, b))
    saddle_of = jax.jit(lambda b: L._line_roots(LINE3, b).saddle)

    def depth(b):
        # P [Phi(ridge) - Phi(x_c)] by adaptive quadrature of the force, x_c a root of h.
        ridge = _ridge(float(saddle_of(b)), delta)
        x_c = brentq(lambda v: float(h(v, b)), 0.02, ridge - 0.01, xtol=1e-15)  # h's one root below the saddle
        return -P * quad(lambda v: float(force(v, b)), x_c, ridge, epsabs=1e-13)[0], ridge

    # The B where the old exit jumped (P d = drop), and where the new one joins the fixed
    # drop ((1 + EXIT_SMOOTHING) drop / EXIT_DEPTH_SHARE), by bisection on the quadrature.
    B_jump = brentq(lambda b: depth(b)[0] - drop, 0.735, 0.8, xtol=1e-12)
    B_join = brentq(lambda b: depth(b)[0] - (1 + L.EXIT_SMOOTHING) * drop / L.EXIT_DEPTH_SHARE, 0.735, 0.8,
                    xtol=1e-12)
    exit_at = jax.jit(jax.vmap(lambda b: jax.jvp(lambda v: _exit_point(LINE3, v, drop), (b,), (1.0,))))
    grid = np.linspace(B_jump - 2e-3, B_join + 2e-3, 1201)
    step = 1e-6
    probes = np.asarray([B_jump, B_join, 0.5 * (B_jump + B_join)])
    x, slope = map(np.asarray, exit_at(jnp.asarray(np.concatenate([grid, probes, probes + step, probes - step]))))
    k, p = grid.size, probes.size
    steps = np.abs(np.diff(x[:k]))
    assert steps.max() < 3 * np.median(steps)  # no jump (the old exit's 0.046 was thousands of steps)
    fd = (x[k + p:k + 2 * p] - x[k + 2 * p:]) / (2 * step)
    # (1e-3: at the join the second derivative jumps, which central differences feel.)
    np.testing.assert_allclose(slope[k:k + p], fd, rtol=1e-3)
    # The drop the exit has below the ridge, by quadrature: a share of the depth on the
    # shallow side (B_jump), the C1 join's formula between, the full drop at the join (B_join).
    for b, x_e in zip(probes, x[k:k + p]):
        d, ridge = depth(b)
        u = L.EXIT_DEPTH_SHARE * d / drop
        eps = L.EXIT_SMOOTHING
        want = drop * (u if u <= 1 - eps else 1.0 if u >= 1 + eps else u - (u - 1 + eps) ** 2 / (4 * eps))
        length = np.sqrt((ridge - x_e) ** 2 - delta**2)
        seen = -P * quad(lambda v: float(force(v, b)), ridge - length, ridge, epsabs=1e-13)[0]
        assert seen == pytest.approx(want, rel=1e-6)
        assert want < d  # short of the well


@pytest.mark.slow(seconds=85)  # compiles the line roots of a row's two projected lines
def test_uniform_exit_with_unequal_walls_drops_by_the_force_integral():
    # With unequal walls Phi on the line is the force's line integral (Gauss-Legendre in
    # `uniform_exit`): checked by adaptive quadrature on the row of 3 with its right wall
    # 20% higher, on both channels.
    from scipy.integrate import quad

    topology = gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row")
    model = gj.GranularModel(topology, gj.PowerFlux(A=1.0, alpha=jnp.asarray(2.0), beta=jnp.asarray(2.0)))
    channels = Channels.of(topology)
    delta = 0.5 / np.sqrt(600.0)
    B = jnp.asarray([0.8, 0.9])
    for i in range(len(channels.reps)):
        line = channels.line(model, i)
        both = jax.jit(jax.vmap(lambda v: (_exit_point(line, v, 2.0), L._line_roots(line, v))))(B)
        force = jax.jit(lambda v, b, line=line: line.force(v, b))
        for k, b in enumerate(np.asarray(B)):
            if not bool(both[1].exists[k]):
                continue
            x_e = float(both[0][k])
            ridge = _ridge(float(both[1].saddle[k]), delta)
            length = np.sqrt((ridge - x_e) ** 2 - delta**2)
            drop_seen = -600.0 * quad(lambda x: float(force(x, b)), ridge - length, ridge, epsabs=1e-13)[0]
            assert drop_seen == pytest.approx(2.0, rel=1e-5)


@pytest.mark.slow
def test_run_likelihood_gradient_through_B_bif():
    # The shipped data has runs at exactly B = 1 for kappa = 625 (25 Hz): forward-mode
    # derivatives there against central differences, for uniform and clustered starts.
    counts = jnp.asarray([23.0, 564.0, 13.0])

    def ll(B, clustered):
        return run_ll(LINE3, counts, B, clustered, 120.0, 0.5, 2.0)

    f = jax.jit(ll)
    d = jax.jit(lambda B, c: jax.jvp(lambda b: ll(b, c), (B,), (1.0,))[1])
    for B in (0.98, 1.0, 1.0 + 3e-7, 1.02):
        for clustered in (False, True):
            h = 1e-6
            fd = (f(B + h, clustered) - f(B - h, clustered)) / (2 * h)
            assert float(d(B, clustered)) == pytest.approx(float(fd), rel=1e-4, abs=1e-4)


def _ring3_fold_mpmath():
    """(B_sn, x_fold, h) of the ring of 3 with Eggers' law: the fold, where h = F(1-2x) - F(x)
    and dh/dx vanish together, F(n) = n^2 exp(-9 B n^2), to 40 digits independently of
    granjax, and h itself (mpmath)."""
    import mpmath as mp

    mp.mp.dps = 40
    F = lambda n, B: n**2 * mp.exp(-9 * B * n**2)  # noqa: E731
    h = lambda x, B: F(1 - 2 * x, B) - F(x, B)  # noqa: E731
    B_sn, x_fold = mp.findroot([lambda B, x: h(x, B), lambda B, x: mp.diff(lambda y: h(y, B), x)], (0.73, 0.125))
    return float(B_sn), float(x_fold), h


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_escape_point_is_smooth_through_the_fold():
    # A clustered start's escape point was x_s + delta, whose slope in B diverges at the
    # fold (x_s - x_fold ~ sqrt(B - B_sn)); `escape_point` continues it with a C^1 blend.
    import mpmath as mp

    B_sn, x_fold, h = _ring3_fold_mpmath()
    delta = 0.5 / np.sqrt(600.0)

    def escape(B):
        roots = L._line_roots(LINE3, B)
        return L.escape_point(LINE3, roots, B, delta), roots.least

    # One compiled program for every point: the fold's neighbourhood, the same shifted by
    # +-step for central differences, and two points far from the fold.
    grid = B_sn + np.linspace(-2e-3, 2e-3, 81)
    step = 1e-8
    B = jnp.asarray(np.concatenate([grid, grid + step, grid - step, [0.8, 0.7, B_sn + 1e-9]]))
    (x, least), (slope, _) = jax.jit(jax.vmap(lambda b: jax.jvp(escape, (b,), (1.0,))))(B)
    x, least, slope = np.asarray(x), np.asarray(least), np.asarray(slope)
    k = grid.size
    # Away from the fold it is what it was: delta past the saddle (B = 0.8), and past the
    # ghost's bottleneck, the least rate, below the fold (B = 0.7); roots by mpmath.
    x_s = float(mp.findroot(lambda y: h(y, 0.8), (0.15, 0.32), solver="illinois"))
    assert x[3 * k] == pytest.approx(x_s + delta, abs=1e-12)
    ghost = float(mp.findroot(lambda y: mp.diff(lambda z: h(z, 0.7), y), 0.125))
    assert x[3 * k + 1] == pytest.approx(ghost + delta, abs=1e-12)
    # The fold granjax sees is mpmath's.
    assert abs(least[3 * k + 2] - x_fold) < 1e-6
    # Through the fold: the slope from autodiff matches central differences everywhere,
    # and stays bounded and continuous; the saddle's own slope is 30 times steeper a
    # step above the fold (and unbounded at it).
    fd = (x[k:2 * k] - x[2 * k:3 * k]) / (2 * step)
    np.testing.assert_allclose(slope[:k], fd, rtol=1e-4, atol=1e-3)
    assert np.all(np.isfinite(slope[:k])) and np.max(np.abs(np.diff(slope[:k]))) < 0.2 * np.max(np.abs(slope[:k]))
    saddle_slope = float(jax.jit(jax.grad(lambda b: L._line_roots(LINE3, b).saddle_below))(B_sn + 1e-7))
    assert abs(saddle_slope) > 30 * np.max(np.abs(slope[:k]))


@pytest.mark.slow  # 34 s (the run law's compile with the barrier's nodes)
def test_clustered_run_likelihood_gradient_through_the_fold():
    # What the sampler feels: a clustered run's log-likelihood as B crosses B_sn, its
    # forward-mode derivative against central differences on both sides and at the fold.
    B_sn, _, _ = _ring3_fold_mpmath()
    counts = jnp.asarray([500.0, 52.0, 48.0])
    points = B_sn + np.asarray([-3e-4, -1e-6, 1e-6, 3e-4])
    step = 1e-7
    B = jnp.asarray(np.concatenate([points, points + step, points - step]))
    ll = lambda b: run_ll(LINE3, counts, b, True, 120.0, 0.5, 2.0)  # noqa: E731
    value, slope = (np.asarray(v) for v in jax.jit(jax.vmap(lambda b: jax.jvp(ll, (b,), (1.0,))))(B))
    k = points.size
    fd = (value[k:2 * k] - value[2 * k:]) / (2 * step)
    np.testing.assert_allclose(slope[:k], fd, rtol=1e-3, atol=1e-2)
    # Continuous through the fold: the slopes either side of it agree.
    assert abs(slope[1] - slope[2]) < 0.05 * max(abs(slope[1]), 1.0)


@pytest.mark.parametrize("tau_det", [40.0, 75.0, 140.0])
def test_kept_lag_weights_are_the_time_shift_law_sampled(tau_det):
    # Kept runs (tau > S) at t_eff = S + tau_det - tau on a drain whose nodes are reached
    # at `clock`: the weights against a histogram of sampled Weibull passage times.
    S, shape, scale = 60.0, 6.0, 75.0
    clock = np.concatenate([[0.0], np.sort(np.random.default_rng(1).uniform(0, S, 30)), [S]])
    log_w = np.asarray(jax.jit(L.kept_lag_log_weights)(jnp.asarray(clock), tau_det, shape, np.log(scale), S))
    tau = scale * np.random.default_rng(2).weibull(shape, 2_000_000)
    t_eff = S + tau_det - tau[tau > S]
    mids = 0.5 * (clock[1:] + clock[:-1])
    cell = np.searchsorted(mids, t_eff)  # node i holds t_eff in [mids[i-1], mids[i])
    sampled = np.bincount(cell, minlength=clock.size) / t_eff.size
    assert np.exp(log_w).sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(np.exp(log_w), sampled, atol=2e-3)


def test_switch_weights_over_a_high_barrier_have_finite_derivatives():
    # A passage law with an astronomically long scale (P dPhi ~ 1300): G underflows, and a
    # quotient of underflowed probabilities had a 0/0 derivative (NaN gradients of the
    # whole likelihood once escaped clustered starts were read on their way back).
    f = jax.jit(lambda ls: L.drain_time_log_weights(jnp.linspace(0.0, 50.0, 16), 1.02, ls, 120.0))
    for log_scale in (1330.0, 3.0):
        w, dw = jax.jvp(f, (log_scale,), (1.0,))
        assert np.all(np.isfinite(np.asarray(dw)))
        assert np.exp(np.asarray(w)).sum() == pytest.approx(1.0, abs=1e-9)


class _LinearDrain:
    """A stand-in line with dx/dt = B (a - x): exactly 0 at the fixed point x = a."""

    def __init__(self, a):
        self.a = a

    def h(self, x, B):
        return B * (self.a - x)


def test_drain_clock_is_exact_and_differentiable_where_the_drain_stops():
    # Drain time to each node of dx/dt = B (a - x) from x0: ln((a - x0)/(a - x)) / B,
    # which the trapezoid in ln|x - a| integrates exactly. A last node at the fixed point
    # itself (h = 0 exactly; in the fit, a drain that ends at the uniform state below the
    # fold) is never reached: a huge clock with a finite derivative. Before, its
    # derivative was 0/0 (NaN gradients of the whole likelihood at such runs).
    a = 0.25
    x = jnp.concatenate([jnp.linspace(0.05, 0.2, 7), jnp.asarray([a])])
    line = _LinearDrain(a)
    B = 0.8
    clock = L.line_drain_clock(line, B, x, a)
    exact = np.log((a - 0.05) / (a - np.asarray(x[:-1]))) / B
    np.testing.assert_allclose(np.asarray(clock[:-1]), exact, rtol=1e-12, atol=1e-14)
    assert clock[-1] > 1e250
    # Against another attractor (the fit's case: the drain heads elsewhere than x*).
    S = 3.0
    cut = lambda b, star: jnp.sum(jnp.minimum(L.line_drain_clock(line, b, x, star), S))  # noqa: E731
    for star in (a, 0.01):
        d = jax.grad(cut)(B, star)
        fd = (cut(B + 1e-6, star) - cut(B - 1e-6, star)) / 2e-6
        assert np.isfinite(float(d)) and abs(float(d) - float(fd)) < 1e-6 * max(1.0, abs(float(fd))), (star, d, fd)
