import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import granjax as gj
from helpers import central_difference, eggers_np


def depleted_fraction_on_symmetry_line(B, lo, hi):
    """Independent 1-D root of seed eq. (6), F(1-2n) = F(n), with scipy's brentq."""
    return brentq(lambda n: eggers_np(1 - 2 * n, B, 3) - eggers_np(n, B, 3), lo, hi, xtol=1e-15, rtol=1e-15)


@pytest.mark.parametrize("name", ["cyclic", "row"])
@pytest.mark.parametrize("N", [2, 3, 4] + [pytest.param(N, marks=pytest.mark.slow) for N in (5, 6, 7, 8)])
def test_uniform_state_loses_stability_at_B_equal_1(name, N):
    model = gj.GranularModel(gj.Topology.from_name(name, N))
    uniform = model.uniform_state()
    L = model.topology.laplacian
    laplacian_modes = np.sort(np.linalg.eigvalsh(L))[1:]  # drop the zero mode (mass)
    for B in (0.9, 0.99, 1.01, 1.2):
        assert float(jnp.max(jnp.abs(model.vector_field(uniform, B)))) < 1e-16
        # Analytic: J = -L F'(1/N) with F'(1/N) = (2/N) e^{-B} (1 - B).
        Fprime = 2.0 / N * np.exp(-B) * (1 - B)
        expected = np.sort(-laplacian_modes * Fprime)
        st = gj.stability(model, B, uniform)
        np.testing.assert_allclose(np.sort(st.eigenvalues.real), expected, rtol=1e-10, atol=1e-15)
        assert bool(st.stable) == (B < 1)
        assert int(st.n_unstable) == (N - 1 if B > 1 else 0)


def test_clustered_equilibrium_matches_independent_1d_root():
    model = gj.GranularModel(gj.Topology.cyclic(3))
    for B in (0.75, 0.9, 1.3):
        eq = gj.equilibrium(model, B, jnp.array([0.9, 0.05, 0.05]))
        assert bool(eq.converged)
        x = depleted_fraction_on_symmetry_line(B, 1e-6, 0.124)
        np.testing.assert_allclose(eq.n, [1 - 2 * x, x, x], atol=1e-13)
        assert bool(gj.stability(model, B, eq.n).stable)
        # The partner root on the same line (between the fold value and 1/3) is a saddle.
        xs = depleted_fraction_on_symmetry_line(B, 0.1256, 1 / 3 - 1e-9) if B < 1 else None
        if xs is not None:
            sad = gj.equilibrium(model, B, jnp.array([1 - 2 * xs + 1e-3, xs - 5e-4, xs - 5e-4]))
            np.testing.assert_allclose(sad.n, [1 - 2 * xs, xs, xs], atol=1e-12)
            st = gj.stability(model, B, sad.n)
            assert int(st.n_unstable) == 1 and not bool(st.stable)


# B in the default suite; each flux parameter compiles its own gradient (3-4 s each).
@pytest.mark.parametrize("param", ["B", pytest.param("alpha", marks=pytest.mark.slow),
                                   pytest.param("beta", marks=pytest.mark.slow),
                                   pytest.param("A", marks=pytest.mark.slow)])
def test_implicit_gradients_match_central_differences(param):
    guess = jnp.array([0.8, 0.1, 0.1])

    def n_star(value):
        kw = {"B": 0.85, "alpha": 1.9, "beta": 2.1, "A": 1.3}
        kw[param] = value
        model = gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(A=kw["A"], alpha=kw["alpha"], beta=kw["beta"]))
        return gj.equilibrium(model, kw["B"], guess).n

    x0 = {"B": 0.85, "alpha": 1.9, "beta": 2.1, "A": 1.3}[param]
    forward = jax.jacfwd(n_star)(x0)
    reverse = jax.jacrev(n_star)(x0)
    fd = central_difference(n_star, x0, rel_step=1e-5)
    np.testing.assert_allclose(forward, fd, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(reverse, forward, rtol=1e-12, atol=1e-15)
    if param == "A":  # A only sets the time scale: equilibria do not depend on it.
        assert float(jnp.max(jnp.abs(forward))) < 1e-12


def test_equilibria_depend_on_B_through_B_over_alpha():
    guess = jnp.array([0.85, 0.1, 0.05])
    a = gj.equilibrium(gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(alpha=2.0)), 0.9, guess)
    b = gj.equilibrium(gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(alpha=3.0)), 1.35, guess)
    np.testing.assert_allclose(a.n, b.n, atol=1e-13)


def test_vmap_and_jit_match_loop_and_failures_are_flagged():
    model = gj.GranularModel(gj.Topology.cyclic(3))
    Bs = jnp.array([0.8, 0.9, 1.1, 1.4])
    guess = jnp.array([0.9, 0.05, 0.05])
    solve = jax.jit(jax.vmap(lambda b: gj.equilibrium(model, b, guess)))
    batched = solve(Bs)
    for i, b in enumerate(Bs):
        single = gj.equilibrium(model, b, guess)
        np.testing.assert_allclose(batched.n[i], single.n, rtol=1e-14)
        assert bool(batched.converged[i])
    # A guess on the sterile corner (F' = 0 in two boxes) is a singular start: refused on the
    # host with a message that says where to start instead ...
    with pytest.raises(ValueError, match=r"needs every fraction > 0, got \[1.0, 0.0, 0.0\]"):
        gj.equilibrium(model, 5.0, jnp.array([1.0, 0.0, 0.0]), max_steps=5)
    # ... and inside a traced program (no host check) it is flagged, not hidden.
    bad = jax.jit(lambda g: gj.equilibrium(model, 5.0, g, max_steps=5))(jnp.array([1.0, 0.0, 0.0]))
    assert not bool(bad.converged)


def test_bad_inputs_are_named():
    model = gj.GranularModel(gj.Topology.cyclic(3))
    with pytest.raises(ValueError, match="needs B > 0, got B=0.0"):
        gj.equilibrium(model, 0.0, jnp.array([0.4, 0.3, 0.3]))
    with pytest.raises(ValueError, match="needs B > 0, got B=-2.0"):
        gj.sweep(model, jnp.array([0.5, -2.0]), model.uniform_state())
    with pytest.raises(ValueError, match=r"must have shape \(3,\), got \(4,\)"):
        gj.equilibrium(model, 0.8, jnp.array([0.25, 0.25, 0.25, 0.25]))
    # equilibrium refuses what sweep refuses (issue 14): off the simplex, or not finite.
    for bad in ([0.9, 0.5, 0.5], [float("nan"), 0.5, 0.5]):
        with pytest.raises(ValueError, match="n_guess=...\\)` (fractions must sum to 1|has non-finite)"):
            gj.equilibrium(model, 0.9, jnp.array(bad))
        with pytest.raises(ValueError, match="n0=...\\)` (fractions must sum to 1|has non-finite)"):
            gj.sweep(model, 0.9, jnp.array(bad))
        with pytest.raises(ValueError, match="stability\\(n=...\\)` (fractions must sum to 1|has non-finite)"):
            gj.stability(model, 0.9, jnp.array(bad))
    with pytest.raises(TypeError, match=r"n_guess=...\)` has dtype float32"):
        gj.equilibrium(model, 0.8, np.array([0.4, 0.3, 0.3], dtype=np.float32))
    with pytest.raises(ValueError, match=r"fractions must sum to 1 .* got sum 1.1"):
        gj.settle(model, 0.8, jnp.array([0.5, 0.3, 0.3]))
    with pytest.raises(ValueError, match="negative fractions"):
        gj.settle(model, 0.8, jnp.array([1.2, -0.1, -0.1]))
    with pytest.raises(ValueError, match=r"length N=3 in its last axis, got shape \(2,\)"):
        gj.settle(model, 0.8, jnp.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="unknown start 'peaked'"):
        gj.initial_state(model, "peaked")


def test_host_eigen_path_matches_native():
    # The accelerator path (numpy on the host through pure_callback) must give the same
    # spectrum as XLA's CPU routine, also under vmap.
    from granjax._core._linalg import eig, eigvals

    rng = np.random.default_rng(3)
    J = jnp.asarray(rng.normal(size=(5, 4, 4)))
    native = jax.vmap(lambda a: eigvals(a, host=False))(J)
    host = jax.jit(jax.vmap(lambda a: eigvals(a, host=True)))(J)
    np.testing.assert_allclose(np.sort_complex(np.asarray(host)), np.sort_complex(np.asarray(native)), rtol=1e-12)
    w, v = eig(J[0], host=True)
    np.testing.assert_allclose(J[0] @ v, v * w[None, :], atol=1e-12)


def _mp_eigenvalues_of_cluster(L, n64, B, digits=50):
    """Tangent-space eigenvalues of J = -L diag(F'(n)) at the cluster, F = n² exp(-N²Bn²),
    with the equilibrium refined by Newton at `digits` digits (mpmath): independent of
    granjax's float64 Jacobian and LAPACK."""
    import mpmath as mp

    mp.mp.dps = digits
    N = len(n64)
    Bm = mp.mpf(B)
    F = lambda x: x**2 * mp.exp(-N**2 * Bm * x**2)  # noqa: E731
    dF = lambda x: mp.diff(F, x)  # noqa: E731
    Lm = mp.matrix([[int(v) for v in row] for row in np.asarray(L)])
    n = mp.matrix([mp.mpf(float(v)) for v in n64])
    for _ in range(60):  # dn/dt = -L F(n) with the mass row replacing the first equation
        r = -(Lm * mp.matrix([F(x) for x in n]))
        r[0] = sum(n) - 1
        J = -(Lm * mp.diag([dF(x) for x in n]))
        for j in range(N):
            J[0, j] = 1
        n = n - mp.lu_solve(J, r)
    J = -(Lm * mp.diag([dF(x) for x in n]))
    lam = [complex(v).real for v in mp.eig(J, left=False, right=False)]
    lam.sort(key=abs)
    return np.sort(lam[1:])  # drop the structural zero of mass conservation


@pytest.mark.parametrize("N, B", [(4, 4.0), pytest.param(5, 2.0, marks=pytest.mark.slow),
                                  pytest.param(6, 1.5, marks=pytest.mark.slow)])
def test_deep_cluster_is_stable_and_counts_agree_with_high_precision(N, B):
    # Deep in the clustered regime the nearly empty boxes' eigenvalues are tiny (-1e-11 to
    # -1e-14 here) but resolved: 50-digit arithmetic agrees with float64, and the state
    # is stable under the one classification rule (an absolute margin, as before, called
    # it marginal).
    model = gj.GranularModel(gj.Topology.cyclic(N))
    eq = gj.equilibrium(model, B, jnp.full(N, 0.02 / (N - 1)).at[0].set(0.98))
    assert bool(eq.converged)
    st = gj.stability(model, B, eq.n)
    reference = _mp_eigenvalues_of_cluster(model.topology.laplacian, np.asarray(eq.n), B)
    assert np.all(reference < 0) and reference.max() > -1e-10
    # To 3 digits at -1e-14 (the float64 state's nearly empty boxes carry the Newton
    # solve's absolute tolerance, 1e-15): the sign is resolved, not noise.
    np.testing.assert_allclose(np.sort(np.asarray(st.eigenvalues.real)), reference, rtol=1e-3)
    assert bool(st.stable) and int(st.n_unstable) == 0


def test_traced_bad_inputs_are_flagged_not_answered():
    # Inside a user's jit the values are not known when the program is built: a B <= 0
    # (where the uniform state is still a root of the flow) must not come back as a
    # converged equilibrium, and a state off the simplex gets NaN eigenvalues.
    model = gj.GranularModel(gj.Topology.cyclic(3))
    guess = jnp.array([0.5, 0.3, 0.2])
    solve = jax.jit(lambda B: gj.equilibrium(model, B, guess))
    assert bool(solve(0.8).converged)
    for bad in (-1.0, 0.0, float("inf"), float("nan")):
        assert not bool(solve(bad).converged), bad
    eig = jax.jit(lambda n: gj.stability(model, 0.8, n))
    assert np.all(np.isfinite(np.asarray(eig(guess).eigenvalues)))
    for n in ([0.5, 0.3, 0.3], [0.6, 0.5, -0.1], [np.nan, 0.5, 0.5]):
        s = eig(jnp.asarray(n))
        assert np.all(np.isnan(np.asarray(s.eigenvalues))) and not bool(s.stable), n
    with pytest.raises(ValueError, match=r"`stability` needs B > 0, got B=-1.0"):
        gj.stability(model, -1.0, guess)


@pytest.mark.slow  # 11 s compiling settle and locate_fold with their checks: keeps the default suite under 5 minutes
def test_traced_bad_B_raises_a_runtime_error_that_names_the_call():
    # What the README promises for the other verbs inside a user's jit.
    import equinox as eqx

    model = gj.GranularModel(gj.Topology.cyclic(3))
    n = jnp.array([0.5, 0.3, 0.2])
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"`settle` needs B > 0"):
        eqx.filter_jit(lambda B: gj.settle(model, B, n).final)(-1.0)
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"`locate_fold` needs B > 0"):
        eqx.filter_jit(lambda B: gj.locate_fold(model, B, n, jnp.array([1.0, -0.5, -0.5])).B)(0.0)
