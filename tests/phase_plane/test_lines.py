"""Symmetry-line rate (seed eq. 6), its zeros and fold, the triangle's equilibria, basins."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax.phase_plane import UNIFORM, UNSETTLED
from helpers import central_difference, eggers_np


RING = gj.GranularModel(gj.Topology.cyclic(3))
ROW = gj.GranularModel(gj.Topology.row(3))
B_FIG3 = (0.72, 0.78, 1.0, 1.56)


def eq6(n, B):
    # Seed eq. (6) written out, independent of the model code.
    return eggers_np(1 - 2 * n, B, 3) - eggers_np(n, B, 3)


# ---- dn/dt on the symmetry lines ---------------------------------------------------------

@pytest.mark.parametrize("peak", [0, 1, 2])
def test_line_rate_is_seed_eq6(peak):
    n = np.linspace(0.0, 0.5, 101)
    for B in B_FIG3:
        got = np.asarray(gj.phase_plane.symmetry_line_rate(RING, B, jnp.asarray(n), peak=peak))
        np.testing.assert_allclose(got, eq6(n, B), rtol=1e-12, atol=1e-16)


def test_line_rate_row_middle_line_and_invariance():
    n = jnp.linspace(0.01, 0.49, 25)
    # Row 1-2-3: only swapping the end boxes is a symmetry, so only peak=1 is a line.
    np.testing.assert_allclose(np.asarray(gj.phase_plane.symmetry_line_rate(ROW, 0.9, n, peak=1)),
                               eq6(np.asarray(n), 0.9), rtol=1e-12, atol=1e-16)
    states = gj.phase_plane.line_state(n, peak=1)
    f = jax.vmap(lambda y: ROW.vector_field(y, 0.9))(states)
    np.testing.assert_allclose(f[:, 0], f[:, 2], atol=1e-16)  # the line is invariant
    with pytest.raises(ValueError, match="not invariant for the row topology"):
        gj.phase_plane.symmetry_line_rate(ROW, 0.9, n, peak=0)


def test_line_rate_jit_vmap_grad():
    n = jnp.linspace(0.05, 0.45, 9)
    f = lambda B: gj.phase_plane.symmetry_line_rate(RING, B, n)
    np.testing.assert_allclose(jax.jit(f)(0.8), f(0.8), rtol=1e-14)
    Bs = jnp.array([0.72, 0.8, 1.3])
    np.testing.assert_allclose(jax.vmap(f)(Bs), np.stack([f(b) for b in Bs]), rtol=1e-14)
    grad = jax.grad(lambda B: jnp.sum(f(B)))(0.8)
    np.testing.assert_allclose(grad, np.sum(central_difference(f, 0.8)), rtol=1e-7)


def test_line_errors():
    model4 = gj.GranularModel(gj.Topology.cyclic(4))
    with pytest.raises(ValueError, match="needs the N=3 model .* got N=4"):
        gj.phase_plane.symmetry_line_rate(model4, 0.8, jnp.array([0.2]))
    with pytest.raises(ValueError, match="needs the N=3 model .* got N=4"):
        gj.phase_plane.triangle_equilibria(model4, 0.8)
    with pytest.raises(ValueError, match="needs B > 0, got B=-0.5"):
        gj.phase_plane.symmetry_line_zeros(RING, -0.5)
    with pytest.raises(ValueError, match=r"peak=\.\.\.\)` must be a box 0, 1 or 2, got peak=3"):
        gj.phase_plane.symmetry_line_rate(RING, 0.8, jnp.array([0.2]), peak=3)


# ---- zeros on the line and the fold -----------------------------------------------------

def brute_force_zeros(B, points=200_001):
    # Sign changes of eq. (6) itself (not deflated) on a fine grid that avoids n = 1/3.
    n = (np.arange(points) + 0.37) * 0.5 / points
    v = eq6(n, B)
    i = np.flatnonzero(np.sign(v[:-1]) != np.sign(v[1:]))
    return np.sort(np.concatenate([n[i], [1 / 3]])) if not np.any(np.abs(n[i] - 1 / 3) < 1e-5) else np.sort(n[i])


@pytest.mark.parametrize("B", [0.72, 0.78, 0.9, 0.9989717144057021, 0.9999, 1.56, 3.0])
def test_line_zeros_against_brute_force_and_eigenvalues(B):
    # 0.99897...: the saddle's zero shares a grid interval with 1/3, whose midpoint is
    # exactly 1/3 (it was lost there once); 0.9999: the saddle 3e-5 from 1/3.
    z = gj.phase_plane.symmetry_line_zeros(RING, B)
    got = np.asarray(z.n)[np.asarray(z.valid)]
    np.testing.assert_allclose(got, brute_force_zeros(B), atol=5e-6)
    assert np.max(np.abs(eq6(got, B))) < 1e-12
    for k in np.flatnonzero(np.asarray(z.valid)):
        # Stability label against eigenvalues computed here by numpy from the full Jacobian.
        J = np.asarray(jax.jacfwd(RING.vector_field)(z.state[k], B))
        Q = gj.model.tangent_basis(3)
        eig = np.linalg.eigvals(Q.T @ J @ Q).real
        assert bool(z.stable[k]) == bool(np.all(eig < 0))
        assert int(z.n_unstable[k]) == int(np.sum(eig > 1e-12))
        # The along-line slope is the eigenvalue of the line direction (1-2n, n, n)'.
        assert np.min(np.abs(eig - float(z.slope[k]))) < 1e-9 * max(1.0, abs(float(z.slope[k])))


def test_fold_matches_zero_count_change():
    n_sn, B_sn, ok = gj.phase_plane.symmetry_line_fold(RING)
    assert bool(ok)
    # The seed quotes B_sn = 0.73 with n = 0.1255; issue 3's continuation gives 0.728078156873723.
    assert abs(float(B_sn) - 0.728078156873723) < 1e-12
    assert abs(float(n_sn) - 0.1255) < 1e-4
    count = lambda B: int(np.sum(np.asarray(gj.phase_plane.symmetry_line_zeros(RING, B).valid)))
    assert count(float(B_sn) - 1e-5) == 1
    assert count(float(B_sn) + 1e-5) == 3


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_line_zeros_jit_vmap():
    f = lambda B: gj.phase_plane.symmetry_line_zeros(RING, B).n
    Bs = jnp.array([0.78, 0.9, 1.56])
    batched = jax.vmap(f)(Bs)
    for b, row in zip(Bs, batched):
        np.testing.assert_allclose(row, f(b), rtol=1e-13, equal_nan=True)
    np.testing.assert_allclose(jax.jit(f)(0.9), f(0.9), rtol=1e-13, equal_nan=True)


# ---- every equilibrium of the triangle --------------------------------------------------

@eqx.filter_jit
def _newton_from(model, B, guesses):
    return jax.vmap(lambda y: gj.equilibrium(model, B, y))(guesses)


def brute_force_equilibria(model, B, m=14):
    # Newton from every point of a lattice; keep distinct converged roots.
    a, b = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
    keep = a + b <= m
    guesses = np.stack([m - a[keep] - b[keep], a[keep], b[keep]], -1) / m
    guesses = 0.98 * guesses + 0.02 / 3
    eq = _newton_from(model, jnp.asarray(B), jnp.asarray(guesses))
    roots = []
    for y, c in zip(np.asarray(eq.n), np.asarray(eq.converged)):
        if c and y.min() > 1e-6 and not any(np.max(np.abs(y - r)) < 1e-7 for r in roots):
            roots.append(y)
    return np.array(roots)


@pytest.mark.parametrize("B, expected", [(0.72, (1, 0, 0)), (0.78, (4, 3, 0)), (1.56, (3, 3, 1))])
@pytest.mark.parametrize("model", [RING, pytest.param(ROW, marks=pytest.mark.slow)], ids=["ring", "row"])
def test_triangle_equilibria(model, B, expected):
    eq = gj.phase_plane.triangle_equilibria(model, B)
    valid = np.asarray(eq.valid)
    states = np.asarray(eq.n)[valid]
    residual = jax.vmap(lambda y: jnp.max(jnp.abs(model.vector_field(y, B))))(jnp.asarray(states))
    assert np.max(residual) < 1e-10
    brute = brute_force_equilibria(model, B)
    assert len(brute) == len(states)
    for y in brute:
        assert np.min(np.max(np.abs(states - y), axis=1)) < 1e-8
    n_stable = int(np.sum(np.asarray(eq.stable)[valid]))
    n_saddle = int(np.sum(np.asarray(eq.n_unstable)[valid] == 1))
    n_source = int(np.sum(np.asarray(eq.n_unstable)[valid] == 2))
    assert (n_stable, n_saddle, n_source) == expected
    for y, st, nu in zip(states, np.asarray(eq.stable)[valid], np.asarray(eq.n_unstable)[valid]):
        s = gj.stability(model, B, jnp.asarray(y))
        assert bool(s.stable) == bool(st) and int(s.n_unstable) == int(nu)


def test_triangle_equilibria_unequal_walls_refused():
    topo = gj.Topology.from_walls(3, [(0, 1), (1, 2), (2, 0)], [1.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="needs equal wall factors, got \\[1.0, 1.0, 2.0\\]"):
        gj.phase_plane.triangle_equilibria(gj.GranularModel(topo), 0.8)


# ---- basins ------------------------------------------------------------------------------

def test_classify_attractor_jit_vmap():
    final = jnp.array([[1 / 3, 1 / 3, 1 / 3], [0.9, 0.05, 0.05], [0.05, 0.05, 0.9], [0.2, 0.5, 0.3]])
    settled = jnp.array([True, True, True, False])
    expected = [UNIFORM, 1, 3, UNSETTLED]
    assert np.asarray(gj.phase_plane.classify_attractor(final, settled)).tolist() == expected
    assert np.asarray(jax.jit(gj.phase_plane.classify_attractor)(final, settled)).tolist() == expected
    assert np.asarray(jax.vmap(gj.phase_plane.classify_attractor)(final, settled)).tolist() == expected


@pytest.mark.slow
def test_basins_extremes():
    whole = gj.phase_plane.basin_map(RING, 0.72, resolution=16, refine=1)
    assert whole.fractions == pytest.approx({UNIFORM: 1.0}, abs=1e-12)
    late = gj.phase_plane.basin_map(RING, 1.56, resolution=32, refine=2)
    assert UNIFORM not in late.fractions and late.unsettled == 0
    kites = np.array([late.fractions[k] for k in (1, 2, 3)])
    assert np.max(np.abs(kites / kites.mean() - 1)) < 0.01
    assert kites.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.slow
def test_uniform_basin_refinement_and_row_separatrices():
    # Grid at two refinements, and (for the row, whose curved arms rays cannot follow) the
    # independent separatrix area; the ring's is checked in tests/phase_plane/test_basins.py.
    B = 0.85
    coarse = gj.phase_plane.basin_map(ROW, B, resolution=24, refine=2)
    fine = gj.phase_plane.basin_map(ROW, B, resolution=24, refine=4)
    change = abs(fine.fractions[UNIFORM] - coarse.fractions[UNIFORM])
    assert change < 0.01 * fine.fractions[UNIFORM]
    assert fine.unresolved < coarse.unresolved
    s = gj.phase_plane.uniform_basin_separatrices(ROW, B)
    assert bool(s.ok)
    assert abs(float(s.fraction) / fine.fractions[UNIFORM] - 1) < 0.005


@pytest.mark.slow
def test_uniform_basin_decreases_between_fold_and_one():
    fractions = [gj.phase_plane.basin_map(RING, B, resolution=16, refine=3).fractions.get(UNIFORM, 0.0)
                 for B in (0.74, 0.8, 0.88, 0.96)]
    assert all(a > b for a, b in zip(fractions, fractions[1:]))
    assert fractions[0] < 1.0 and fractions[-1] > 0.0


@pytest.mark.slow
def test_monte_carlo_matches_grid():
    B = 0.8
    grid = gj.phase_plane.basin_map(RING, B, resolution=24, refine=3).fractions[UNIFORM]
    mc, err = gj.phase_plane.basin_fractions_monte_carlo(RING, B, samples=1024, key=jax.random.key(1))
    assert abs(mc[UNIFORM] - grid) < 4 * err[UNIFORM]


def test_basin_errors():
    with pytest.raises(ValueError, match="`basin_map` needs the N=3 model"):
        gj.phase_plane.basin_map(gj.GranularModel(gj.Topology.cyclic(4)), 0.8)
    with pytest.raises(ValueError, match="`basin_map` needs B > 0, got B=0.0"):
        gj.phase_plane.basin_map(RING, 0.0)
    with pytest.raises(ValueError, match="resolution >= 1 and refine >= 0, got resolution=0"):
        gj.phase_plane.basin_map(RING, 0.8, resolution=0)
    with pytest.raises(ValueError, match="samples >= 1, got samples=0"):
        gj.phase_plane.basin_fractions_monte_carlo(RING, 0.8, samples=0, key=jax.random.key(0))


@pytest.mark.slow
def test_kites_equal_and_basin_accuracy_fine():
    # The lattice against the separatrix area (its own refinement changes it by < 1e-5,
    # tests/phase_plane/test_basins.py): relative 1% along the curve, given cells finer than the arms,
    # which thin as B -> 1 (at 0.98 a cell must be 1/6144 of a side; at 0.99 such cells
    # still overestimate by 1%, see experiments/fig_basin_size.py).
    for B, refine in ((0.78, 3), (0.9, 3), (0.94, 5), (0.97, 5), (0.98, 7)):
        s = float(gj.phase_plane.uniform_basin_separatrices(RING, B).fraction)
        lattice = gj.phase_plane.basin_map(RING, B, resolution=48, refine=refine).fractions[UNIFORM]
        assert abs(lattice / s - 1) < 0.01
    late = gj.phase_plane.basin_map(RING, 1.56, resolution=48, refine=5)
    kites = np.array([late.fractions[k] for k in (1, 2, 3)])
    assert np.max(np.abs(kites / kites.mean() - 1)) < 0.002


def test_fold_gradient_matches_power_law_scaling():
    # Equilibria of A n^a exp(-9 B n^2) depend on B only through B/a, so B_sn(a) = a/2 * B_sn(2):
    # dB_sn/da = B_sn/2, from implicit differentiation through the Newton solve.
    def B_sn(alpha):
        return gj.phase_plane.symmetry_line_fold(gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(alpha=alpha)))[1]

    value, grad = jax.value_and_grad(B_sn)(jnp.asarray(2.0))
    np.testing.assert_allclose(value, 0.728078156873723, rtol=1e-12)
    np.testing.assert_allclose(grad, value / 2, rtol=1e-9)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_triangle_equilibria_vmap_over_B():
    Bs = jnp.array([0.78, 1.56])
    batched = jax.vmap(lambda B: gj.phase_plane.triangle_equilibria(RING, B))(Bs)
    for i, B in enumerate(Bs):
        single = gj.phase_plane.triangle_equilibria(RING, B)
        np.testing.assert_array_equal(batched.valid[i], single.valid)
        np.testing.assert_allclose(batched.n[i][single.valid], single.n[single.valid], atol=1e-14)
