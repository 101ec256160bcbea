"""The spread of a clustered start that stayed: the linear noise approximation along its
drain, against a brute-force noise sum, the stationary Lyapunov solution and the
product-form law it must reach, finite differences, and the exact jump process."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import granjax as gj
from granjax._inference import _likelihood as L
from granjax.inference import Channels
from granjax.model import tangent_basis
from granjax.stochastic import experiment, linear_noise_covariance, linear_noise_moments, noise_matrix


def rk4_mean_offset(model, n0, B, S, steps):
    """Reference: mean field, covariance and the mean's offset integrated together by
    classical RK4 at fine steps from the exact start, with the Jacobian by jax.jacfwd and
    the vector field's Hessian by jax.hessian (dn = f dt, dC = (J C + C J^T + D) dt,
    d delta = (J delta + v'':C / 2) dt, C(0) = 0, delta(0) = 0)."""
    dt = S / steps
    field = lambda n: model.vector_field(n, B)  # noqa: E731
    jac, hessian = jax.jacfwd(field), jax.hessian(field)

    def rhs(y):
        n, C, delta = y
        J = jac(n)
        return field(n), J @ C + C @ J.T + noise_matrix(model, n, B), J @ delta + 0.5 * jnp.einsum(
            "kij,ij->k", hessian(n), C)

    def step(y, _):
        add = lambda y, k, c: jax.tree_util.tree_map(lambda a, b: a + c * b, y, k)  # noqa: E731
        k1 = rhs(y)
        k2 = rhs(add(y, k1, dt / 2))
        k3 = rhs(add(y, k2, dt / 2))
        k4 = rhs(add(y, k3, dt))
        return jax.tree_util.tree_map(lambda a, b1, b2, b3, b4: a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4),
                                      y, k1, k2, k3, k4), None

    N = n0.shape[0]
    (n, C, delta), _ = jax.lax.scan(step, (n0, jnp.zeros((N, N)), jnp.zeros(N)), None, length=steps)
    return n, C, delta


def test_noise_matrix_is_the_sum_over_both_directions_of_every_wall():
    # A row of 3 whose second wall is 30% higher: every wall (i, j) carries F(n_i; c_w B)
    # from i to j and F(n_j; c_w B) back, each adding (e_j - e_i)(e_j - e_i)^T.
    topology = gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.3], name="row")
    model = gj.GranularModel(topology, gj.EggersFlux(A=0.7))
    n, B = np.array([0.5, 0.2, 0.3]), 0.8
    expected = np.zeros((3, 3))
    for (i, j), c in zip([(0, 1), (1, 2)], [1.0, 1.3]):
        e = np.zeros(3)
        e[j], e[i] = 1.0, -1.0
        F = 0.7 * np.array([n[i], n[j]]) ** 2 * np.exp(-9 * c * B * np.array([n[i], n[j]]) ** 2)
        expected += (F[0] + F[1]) * np.outer(e, e)
    D = np.asarray(noise_matrix(model, jnp.asarray(n), B))
    np.testing.assert_allclose(D, expected, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(D.sum(axis=1), 0.0, atol=1e-16)  # beads are conserved


@pytest.mark.slow  # the default suite checks the scheme at rest (exact there) and its derivative
def test_the_drains_covariance_matches_fine_rk4_during_the_transient():
    # Ring of 4 at B = 0.6 for S = 120: the low boxes are still filling from the cluster.
    # The likelihood's scheme (exact frozen-J steps on the 128-step stored drain) against
    # RK4 on mean and covariance together at 2048 steps.
    model = gj.GranularModel(gj.Topology.cyclic(4), gj.PowerFlux(alpha=2.0, beta=2.0))
    B, S = 0.6, 120.0
    path = L.drain_path(model, model.clustered_state(0), B, S)
    C = np.asarray(linear_noise_covariance(model, path, B, S))
    n_ref, C_ref, _ = rk4_mean_offset(model, model.clustered_state(0), B, S, 2048)
    np.testing.assert_allclose(np.asarray(path[-1]), np.asarray(n_ref), rtol=1e-6)
    np.testing.assert_allclose(np.diagonal(C)[1:], np.diagonal(np.asarray(C_ref))[1:], rtol=5e-3)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_long_shaking_reaches_the_stationary_covariance_of_the_product_form_law():
    # Ring of 3 at B = 0.8, where the one-high cluster is stable: after a long time (its
    # slowest mode decays at 0.044, so by S = 600 both mean and covariance have) the
    # linear noise covariance from the exact start must solve J C + C J^T + D = 0 at the
    # cluster (scipy's Lyapunov solver, on the tangent space) and, since equal walls
    # satisfy detailed balance, equal the product-form law's: Q (Q^T diag(G'') Q)^-1 Q^T.
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(alpha=2.0, beta=2.0))
    B = 0.8
    C = np.asarray(linear_noise_covariance(model, L.drain_path(model, model.clustered_state(0), B, 600.0), B, 600.0))
    well = gj.equilibrium(model, B, jnp.array([0.9, 0.05, 0.05]))
    assert bool(well.converged)
    n = np.asarray(well.n)
    Q = tangent_basis(3)
    J = np.asarray(jax.jacfwd(model.vector_field)(jnp.asarray(n), B))
    D = np.asarray(noise_matrix(model, jnp.asarray(n), B))
    lyapunov = Q @ scipy.linalg.solve_continuous_lyapunov(Q.T @ J @ Q, -Q.T @ D @ Q) @ Q.T
    g = 2 / n - 18 * B * n  # G'' = F'/F of the power law alpha = beta = 2, N = 3
    product_form = Q @ np.linalg.inv(Q.T @ np.diag(g) @ Q) @ Q.T
    np.testing.assert_allclose(C.sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(C, lyapunov, rtol=2e-6, atol=1e-9)
    np.testing.assert_allclose(lyapunov, product_form, rtol=1e-9, atol=1e-12)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_linear_noise_covariance_is_differentiable_in_B_and_vmaps():
    model = gj.GranularModel(gj.Topology.row(3), gj.PowerFlux(alpha=2.0, beta=2.0))
    start = model.clustered_state(0)
    spread = jax.jit(lambda B: jnp.trace(linear_noise_covariance(model, L.drain_path(model, start, B, 40.0, steps=32),
                                                                 B, 40.0)))
    B, h = 0.85, 1e-5
    central = (spread(B + h) - spread(B - h)) / (2 * h)
    # Through the drain in forward mode, as the likelihood differentiates it (the drain's
    # substep count is a dynamic trip count, which reverse mode cannot run).
    np.testing.assert_allclose(jax.jacfwd(spread)(B), central, rtol=1e-6)
    # The public function itself in reverse mode, along a fixed drain.
    path = L.drain_path(model, start, B, 40.0, steps=32)
    at_path = jax.jit(lambda B: jnp.trace(linear_noise_covariance(model, path, B, 40.0)))
    np.testing.assert_allclose(jax.grad(at_path)(B), (at_path(B + h) - at_path(B - h)) / (2 * h), rtol=1e-6)
    batch = jax.vmap(spread)(jnp.array([0.8, B]))
    np.testing.assert_allclose(batch[1], spread(B), rtol=1e-13)


@pytest.mark.slow  # 40 s each: the full run law, twice
@pytest.mark.parametrize("topology, B", [(gj.Topology.cyclic(4), 0.6), (gj.Topology.row(3), 0.9)])
def test_a_kept_clusters_count_widths_are_the_jump_processes(topology, B):
    # 400 exact jump-process runs (P = 600, every bead in box 0, T = 120 at A = 1, no
    # spin-down): the variance of each low box's count against the likelihood's own
    # width for that run (P / g at the last node). The relative error of a variance from
    # 400 runs is ~7%; the product-form widths the likelihood used before were up to 1.9x
    # too narrow here (ring of 4: box 2, which fills only through boxes 1 and 3).
    P, T = 600, 120.0
    counts = np.asarray(experiment(gj.GranularModel(topology, gj.EggersFlux(A=1.0)), P, start="clustered",
                                   time=T, key=jax.random.key(3), runs=400, B=jnp.asarray([B])))[0]
    assert np.all(counts[:, 0] > P / 2)  # every run kept its cluster
    model = gj.GranularModel(topology, gj.PowerFlux(alpha=2.0, beta=2.0))
    channels = Channels.of(topology)
    box0 = channels.orbit[0]
    widths = {}
    for linear_noise in (True, False):
        law = L.run_law(model, channels, P, B, True, T, 0.0, 2.0, use_spin_down=False, linear_noise=linear_noise)
        widths[linear_noise] = P / np.asarray(law.g[box0])[-1]
        mean = P * np.asarray(law.counted[box0])[-1]
    low = slice(1, None)
    np.testing.assert_allclose(counts.mean(axis=0)[low], mean[low], rtol=0.08)
    ratio = counts.var(axis=0)[low] / widths[True][low]
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio
    assert np.max(counts.var(axis=0)[low] / widths[False][low]) > 1.3


def _row3(walls):
    return gj.GranularModel(gj.Topology.from_walls(3, [(0, 1), (1, 2)], walls, name="row"))


@pytest.mark.slow  # 16-20 s: keeps the default suite under 5 minutes
def test_unequal_walls_uniform_covariance_is_the_master_equations_and_the_product_form_is_not():
    # Row of 3, the middle-to-right wall 20% higher, B = 0.45 (no cluster at any P here):
    # the exact stationary law of P = 90 beads (dense master equation) against the
    # linear-noise Lyapunov solution and against the equal-wall product form at the same B.
    from granjax.stochastic import MasterEquation, master_stationary

    B, P = 0.45, 90
    Q = np.asarray(tangent_basis(3))

    def exact(model):
        me = MasterEquation(model, P)
        p = np.asarray(master_stationary(me, B))
        n = np.asarray(me.states) / P
        d = n - p @ n
        return Q.T @ ((d.T * p) @ d * P) @ Q

    high = _row3([1.0, 1.2])
    lyapunov = np.linalg.inv(np.asarray(L.unequal_walls_uniform_precision(high, jnp.asarray(B), 1.0, 2.0, False)))
    product_form = np.eye(2) / float(L.curvature(Channels.of(gj.Topology.row(3)).line(high, 0), jnp.asarray(1 / 3), B))
    reference = exact(high)
    err = lambda S: np.linalg.norm(S - reference) / np.linalg.norm(reference)  # noqa: E731
    # O(1/P) finite-size error (the same size as with equal walls, checked next); the
    # product form misses the anisotropy: the mode across the high wall is softer.
    assert err(lyapunov) < 0.08, (lyapunov, reference)
    assert err(product_form) > 2.5 * err(lyapunov), (product_form, lyapunov, reference)
    eq = _row3([1.0, 1.0])
    lyapunov_eq = np.linalg.inv(np.asarray(L.unequal_walls_uniform_precision(eq, jnp.asarray(B), 1.0, 2.0, False)))
    ref_eq = exact(eq)
    assert np.linalg.norm(lyapunov_eq - ref_eq) / np.linalg.norm(ref_eq) < 0.08


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
@pytest.mark.parametrize("topology", [gj.Topology.row(3), gj.Topology.cyclic(4)])
def test_uniform_precision_of_equal_walls_is_the_same_by_the_linear_noise_path(topology):
    # The general (unequal-walls) path run on equal walls against the product-form path:
    # at rest G''(1/N) I exactly; through the spin-down, the matrix Lyapunov recursion
    # against the per-mode scalar one (two implementations; 1e-5 is the block
    # exponential's Taylor error).
    model = gj.GranularModel(topology)
    channels = Channels.of(topology)
    line = channels.line(model, 0)
    for B, A_t_off, spin in ((0.6, 1.0, False), (0.6, 1.5, True), (0.95, 3.0, True), (1.2, 0.5, True)):
        general = L.unequal_walls_uniform_precision(model, jnp.asarray(B), A_t_off, 2.0, spin)
        product = L.uniform_precision(line, channels, jnp.asarray(B), A_t_off, 2.0, spin)
        np.testing.assert_allclose(np.asarray(general), np.asarray(product), rtol=1e-5, atol=1e-9)


def test_linear_noise_step_is_the_exact_frozen_solution_under_jit_vmap_and_grad():
    # Reference: C(dt) = e^{J dt} C0 e^{J^T dt} + int_0^dt e^{J s} D e^{J^T s} ds, the
    # integral by 400-point Gauss-Legendre with scipy's expm (an independent route).
    from granjax.stochastic import linear_noise_step

    rng = np.random.default_rng(3)
    J = -np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    R = rng.standard_normal((3, 3))
    D, C0 = R @ R.T, np.eye(3) * 0.2
    dt = 0.7
    s, w = np.polynomial.legendre.leggauss(400)
    s, w = 0.5 * dt * (s + 1), 0.5 * dt * w
    integral = sum(wk * scipy.linalg.expm(J * sk) @ D @ scipy.linalg.expm(J * sk).T for sk, wk in zip(s, w))
    E = scipy.linalg.expm(J * dt)
    reference = E @ C0 @ E.T + integral
    step = jax.jit(linear_noise_step)
    np.testing.assert_allclose(np.asarray(step(jnp.asarray(C0), jnp.asarray(J), jnp.asarray(D), dt)),
                               reference, rtol=1e-5)
    batch = jax.vmap(step, in_axes=(None, None, None, 0))(jnp.asarray(C0), jnp.asarray(J), jnp.asarray(D),
                                                          jnp.array([dt, 0.5 * dt]))
    np.testing.assert_allclose(np.asarray(batch[0]), reference, rtol=1e-5)
    trace = lambda h: jnp.trace(linear_noise_step(jnp.asarray(C0), jnp.asarray(J), jnp.asarray(D), h))  # noqa: E731
    fd = (trace(dt + 1e-6) - trace(dt - 1e-6)) / 2e-6
    np.testing.assert_allclose(float(jax.grad(trace)(dt)), float(fd), rtol=1e-6)


@pytest.mark.parametrize("dt", [12.0, 60.0, 400.0])
def test_linear_noise_step_stays_exact_on_steps_far_past_the_van_loan_range(dt):
    # A long run's covariance steps are S / 32 (75 model time units at S = 2400). Van
    # Loan's block exponential there is dominated by e^{-J dt} (e^{+200}); its rounding
    # gave negative variances. Reference: the same frozen solution, e^{J dt} C0 e^{J^T dt}
    # plus the noise integral, by scipy's expm and Gauss-Legendre on [0, dt] split into
    # unit cells (the integrand decays like e^{-2 s}); at dt = 400 it is the stationary
    # Lyapunov solution of J C + C J^T + D = 0.
    from granjax.stochastic import linear_noise_step

    rng = np.random.default_rng(5)
    J = -np.diag([1.0, 1.8, 2.6]) + 0.2 * rng.standard_normal((3, 3))
    R = rng.standard_normal((3, 3))
    D, C0 = R @ R.T, np.eye(3) * 0.2
    s, w = np.polynomial.legendre.leggauss(40)
    integral = np.zeros((3, 3))
    for a in np.arange(0.0, min(dt, 40.0)):
        for sk, wk in zip(a + 0.5 * (s + 1), 0.5 * w):
            E = scipy.linalg.expm(J * sk)
            integral += wk * E @ D @ E.T
    E = scipy.linalg.expm(J * dt)
    reference = E @ C0 @ E.T + integral
    if dt == 400.0:
        np.testing.assert_allclose(reference, scipy.linalg.solve_continuous_lyapunov(J, -D), rtol=1e-10)
    step = jax.jit(linear_noise_step)
    C = np.asarray(step(jnp.asarray(C0), jnp.asarray(J), jnp.asarray(D), dt))
    np.testing.assert_allclose(C, reference, rtol=1e-5)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    # Differentiable through the halvings (their count is piecewise constant in dt): the
    # derivative in dt is the equation itself, d tr C / dt = tr(J C + C J^T + D), to the
    # scheme's accuracy (Taylor's T4 on each piece: ~1e-5 of C, ~1e-8 of tr C per unit time
    # at rest).
    trace = lambda h: jnp.trace(linear_noise_step(jnp.asarray(C0), jnp.asarray(J), jnp.asarray(D), h))  # noqa: E731
    rate = np.trace(J @ reference + reference @ J.T + D)
    # Under jit the halvings' count is traced: reverse mode must still run (a loop with a
    # data-dependent count cannot be transposed; eager grad had hidden that).
    for gradient in (jax.grad(trace), jax.jit(jax.grad(trace))):
        np.testing.assert_allclose(float(gradient(dt)), rate, rtol=1e-4, atol=1e-7 * np.trace(reference))


def test_a_step_past_the_halvings_cap_is_nan_not_garbage():
    from granjax.stochastic import linear_noise_step
    from granjax._stochastic._linear_noise import MAX_HALVINGS, VAN_LOAN_NORM

    J = -np.diag([1.0, 2.0])
    D, C0 = np.eye(2), np.zeros((2, 2))
    norm_1 = 2.0 + 1.0  # |M|_1 per unit time: the block column of J^T and D
    within = 0.5 * VAN_LOAN_NORM * 2.0**MAX_HALVINGS / norm_1
    step = jax.jit(linear_noise_step)
    # Inside the cap a step of ~1e6 units is at rest: the stationary spread D / 2|J|, to
    # the scheme's accuracy (T4 on each piece, as above).
    np.testing.assert_allclose(np.asarray(step(C0, J, D, within)), np.diag([0.5, 0.25]), rtol=1e-4)
    assert np.all(np.isnan(np.asarray(step(C0, J, D, 4 * within))))


def test_a_long_drain_stays_on_the_simplex_and_reaches_the_stationary_covariance():
    # A row of 4 at B = 0.3 (only the uniform state is stable) shaken for S = 2400 model
    # time units (e.g. 40 flux events a second for 60 s): stored steps of 18.75 units,
    # far past RK4's stability (|lambda| dt < 2.8). The drain from a full end box must
    # follow an independent adaptive integrator (scipy's DOP853 at rtol 1e-11) at every
    # stored time (to the accuracy of the usual S = 120 drain's 0.94-unit steps during the
    # cluster's fast dissolution, 1e-9 at the end), stay on the simplex, and its linear
    # noise covariance must be the
    # stationary Lyapunov solution at the uniform state (scipy, on the tangent space).
    # Before the drain took substeps it ended at [1, 0, 1, 0]: two boxes full.
    import scipy.integrate

    model = gj.GranularModel(gj.Topology.row(4), gj.EggersFlux(A=1.0))
    B, S = 0.3, 2400.0
    n0 = model.clustered_state(0)
    path = np.asarray(L.drain_path(model, n0, B, S))
    ts = np.linspace(0.0, S, path.shape[0])
    field = jax.jit(lambda n: model.vector_field(n, B))
    sol = scipy.integrate.solve_ivp(lambda t, n: np.asarray(field(jnp.asarray(n))), (0.0, S), np.asarray(n0),
                                    method="DOP853", t_eval=ts, rtol=1e-11, atol=1e-13)
    reference = sol.y.T
    np.testing.assert_allclose(path, reference, atol=5e-4)
    np.testing.assert_allclose(path[-1], reference[-1], atol=1e-9)
    np.testing.assert_allclose(path.sum(axis=1), 1.0, atol=1e-12)
    assert path.min() >= 0.0 and path.max() <= 1.0
    C = np.asarray(linear_noise_covariance(model, jnp.asarray(path[::L.LINEAR_NOISE_STRIDE]), B, S))
    n = np.full(4, 0.25)
    Q = tangent_basis(4)
    J = np.asarray(jax.jacfwd(model.vector_field)(jnp.asarray(n), B))
    D = np.asarray(noise_matrix(model, jnp.asarray(n), B))
    lyapunov = Q @ scipy.linalg.solve_continuous_lyapunov(Q.T @ J @ Q, -Q.T @ D @ Q) @ Q.T
    np.testing.assert_allclose(C, lyapunov, rtol=1e-5, atol=1e-12)


def test_a_drain_too_stiff_for_its_steps_is_flagged_not_clipped_into_counts():
    # A flux a million times faster at unit rate needs ~4e5 RK4 substeps per stored
    # step; past MAX_DRAIN_SUBSTEPS the steps blow up, and clipping alone would hand on
    # states that are not on the simplex. The path must come back NaN (the run's
    # likelihood is then non-finite and the fit says so), and a law within reach must not.
    stiff = gj.GranularModel(gj.Topology.row(3), gj.EggersFlux(A=1e6))
    assert np.all(np.isnan(np.asarray(L.drain_path(stiff, stiff.clustered_state(0), 0.5, 120.0))))
    mild = gj.GranularModel(gj.Topology.row(3), gj.EggersFlux(A=1e2))
    path = np.asarray(L.drain_path(mild, mild.clustered_state(0), 0.5, 120.0))
    np.testing.assert_allclose(path[-1], 1 / 3, atol=1e-9)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_the_mean_offset_along_a_filling_matches_fine_rk4_and_ends_at_the_stationary_offset():
    # A row of 3 whose second wall is 20% higher, filled from its end box at B = 1.2 and
    # S = 60 (the low boxes still filling, B above the fold): the likelihood's scheme (exact
    # frozen steps on every 4th state of the 128-step drain) against RK4 on (n, C, delta)
    # at 4096 steps. Then at S = 6000 (the slowest mode, the far box filling through the
    # middle one, decays at 0.0035: e^-21) the offset must be at rest, solving
    # J delta + v'':C / 2 = 0 on the tangent space (a linear solve at the drain's end),
    # through steps of 190 units (the halvings).
    topology = gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row")
    model = gj.GranularModel(topology, gj.PowerFlux(alpha=2.0, beta=2.0))
    B, n0 = 1.2, model.clustered_state(0)
    moments = jax.jit(lambda path, S: linear_noise_moments(model, path[::L.LINEAR_NOISE_STRIDE], B, S))
    S = 60.0
    path = L.drain_path(model, n0, B, S)
    C, delta = (np.asarray(a) for a in moments(path, S))
    n_ref, C_ref, delta_ref = (np.asarray(a) for a in rk4_mean_offset(model, n0, B, S, 4096))
    np.testing.assert_allclose(np.asarray(path[-1]), n_ref, rtol=1e-6)
    np.testing.assert_allclose(np.diagonal(C), np.diagonal(C_ref), rtol=5e-3, atol=1e-9)
    np.testing.assert_allclose(delta, delta_ref, rtol=5e-3, atol=1e-6 * np.abs(delta_ref).max())
    np.testing.assert_allclose(delta.sum(), 0.0, atol=1e-12)  # the offset moves beads, never adds them
    assert delta[1] < -0.05  # the spread pulls the box next to the cluster below the mean field
    S = 6000.0
    path = L.drain_path(model, n0, B, S)
    C, delta = (np.asarray(a) for a in moments(path, S))
    n = path[-1]
    Q = tangent_basis(3)
    J = np.asarray(jax.jacfwd(model.vector_field)(n, B))
    drive = 0.5 * np.einsum("kij,ij->k", np.asarray(jax.hessian(model.vector_field)(n, B)), C)
    at_rest = -Q @ np.linalg.solve(Q.T @ J @ Q, Q.T @ drive)
    np.testing.assert_allclose(delta, at_rest, rtol=1e-4)


def test_mean_offset_step_is_the_exact_frozen_solution_under_jit_vmap_and_grad():
    # Reference: e^{J dt} delta0 + int_0^dt e^{J s} ds b, the integral by Gauss-Legendre
    # with scipy's expm, over unit cells (an independent route); dt = 400 is far past the
    # Van Loan range (halvings), where the answer is the rest point -J^{-1} b.
    from granjax.stochastic import mean_offset_step

    rng = np.random.default_rng(7)
    J = -np.diag([1.0, 1.8, 2.6]) + 0.2 * rng.standard_normal((3, 3))
    b, delta0 = rng.standard_normal(3), rng.standard_normal(3)
    s, w = np.polynomial.legendre.leggauss(40)
    step = jax.jit(mean_offset_step)
    for dt in (0.7, 12.0, 400.0):
        integral = np.zeros(3)
        for a in np.arange(0.0, min(dt, 40.0)):
            width = min(1.0, dt - a)
            for sk, wk in zip(a + 0.5 * width * (s + 1), 0.5 * width * w):
                integral += wk * scipy.linalg.expm(J * sk) @ b
        reference = scipy.linalg.expm(J * dt) @ delta0 + integral
        if dt == 400.0:
            np.testing.assert_allclose(reference, -np.linalg.solve(J, b), rtol=1e-10)
        np.testing.assert_allclose(np.asarray(step(delta0, J, b, dt)), reference, rtol=1e-5)
    batch = jax.vmap(step, in_axes=(None, None, None, 0))(delta0, J, b, jnp.array([0.7, 12.0]))
    np.testing.assert_allclose(np.asarray(batch[1]), np.asarray(step(delta0, J, b, 12.0)), rtol=1e-13)
    # The derivative in dt is the equation itself: d delta / dt = J delta + b.
    for dt in (0.7, 12.0):
        end = np.asarray(step(delta0, J, b, dt))
        rate = jax.jit(jax.jacfwd(lambda h: mean_offset_step(delta0, J, b, h)))(dt)
        np.testing.assert_allclose(np.asarray(rate), J @ end + b, rtol=1e-4, atol=1e-6)
        first = jax.jit(jax.grad(lambda h: mean_offset_step(delta0, J, b, h)[0]))(dt)
        np.testing.assert_allclose(float(first), (J @ end + b)[0], rtol=1e-4, atol=1e-6)
