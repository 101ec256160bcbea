"""The uniform basin's area near B = 1 (separatrices, adaptive rays, lattice, Monte Carlo)
and the N = 4 Monte Carlo basins."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax.phase_plane import UNIFORM, settle_labels
from granjax.phase_plane import from_cartesian, to_cartesian


RING = gj.GranularModel(gj.Topology.cyclic(3))
ROW = gj.GranularModel(gj.Topology.row(3))
MODELS = {"ring": RING, "row": ROW}


def _distance_to_polyline(q, curve):
    a, b = curve[:-1], curve[1:]
    t = np.clip(np.sum((q - a) * (b - a), axis=1) / np.maximum(np.sum((b - a) ** 2, axis=1), 1e-300), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * (b - a) - q, axis=1)))


def separatrix_probes(model, B, s, per_branch=10, delta=1e-5, min_width=4e-6):
    """Points just inside and just outside the basin, on the normal to each traced branch.

    The base points are the solver's own steps (on the curve, not on a chord between
    them), the normal is that of the vector field there. The interior is on the left of
    the counter-clockwise branch (index 1, traced from the saddle outwards) and on the
    right of the clockwise one. The offset is `delta`, or a quarter of the arm's width
    where the arm is narrower (its width is the distance to the branch bounding the other
    side of the same arm); probes where the arm is narrower than `min_width` are skipped
    (`settle` resolves the boundary only to ~1e-7: its rest test fires that close to a
    saddle and the kick direction is fixed).
    """
    paths = np.asarray(s.paths)
    pts = [[p[np.all(np.isfinite(p), 1)] for p in saddle] for saddle in paths]
    xy = [[to_cartesian(p) for p in saddle] for saddle in pts]
    inside, outside = [], []
    for i in range(3):
        for b in range(2):
            other = xy[(i + 1) % 3][0] if b == 1 else xy[(i - 1) % 3][1]
            curve = xy[i][b]
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
            for j in np.unique(np.searchsorted(arc, np.linspace(0.02, 0.98, per_branch) * arc[-1])):
                n = pts[i][b][j]
                v = to_cartesian(np.asarray(model.vector_field(jnp.asarray(n), B)))
                t = -v / np.linalg.norm(v)  # the branch is traced backwards in time
                normal = np.array([-t[1], t[0]]) * (1.0 if b == 1 else -1.0)
                width = _distance_to_polyline(curve[j], other)
                if width < min_width:
                    continue
                d = min(delta, 0.25 * width)
                inside.append(from_cartesian(curve[j] + d * normal))
                outside.append(from_cartesian(curve[j] - d * normal))
    return np.array(inside), np.array(outside)


# ---- separatrices -------------------------------------------------------------------

NEAR_ONE = (0.9, 0.95, 0.98, 0.99, 0.9989717144057021, 0.9999)  # 0.99897: once lost its saddles
COARSE = dict(eps=1e-5, rtol=1e-10, atol=1e-12)
FINE = dict(eps=1e-7, rtol=1e-12, atol=1e-14)
EXTRA = (0.72, 1.2, 0.78)  # below B_sn, above 1, and one fat basin (fine tolerances)


@pytest.fixture(scope="module", params=["ring", pytest.param("row", marks=pytest.mark.slow)])
def separatrices(request):
    # One vmapped call per topology (one compilation): every B near 1 at coarse and fine
    # settings, plus EXTRA at fine settings. The row (its own compilations, ~45 s) runs
    # with the slow checks; its basin is checked by default in test_phase_plane.py.
    model = MODELS[request.param]
    B = jnp.array(NEAR_ONE + NEAR_ONE + EXTRA)
    k = len(NEAR_ONE)
    setting = lambda name: jnp.array([COARSE[name]] * k + [FINE[name]] * (k + len(EXTRA)))
    out = jax.vmap(lambda b, e, r, a: gj.phase_plane.uniform_basin_separatrices(model, b, eps=e, rtol=r, atol=a))(
        B, setting("eps"), setting("rtol"), setting("atol"))
    pick = lambda i: jax.tree_util.tree_map(lambda x: x[i], out)
    return request.param, model, out, pick


def test_separatrix_extremes_and_flags(separatrices):
    _, _, out, pick = separatrices
    k = 2 * len(NEAR_ONE)
    below, above = pick(k), pick(k + 1)  # below B_sn: no saddle; above 1: uniform unstable
    assert bool(below.ok) and float(below.fraction) == 1.0
    assert bool(above.ok) and float(above.fraction) == 0.0
    with pytest.raises(ValueError, match="needs the N=3 model .* got N=4"):
        gj.phase_plane.uniform_basin_separatrices(gj.GranularModel(gj.Topology.cyclic(4)), 0.8)
    with pytest.raises(ValueError, match="needs B > 0, got B=0.0"):
        gj.phase_plane.uniform_basin_separatrices(RING, 0.0)


@pytest.mark.slow
def test_separatrix_matches_lattice_at_078(separatrices):
    # The adaptive lattice (independent: forward settling of a refined grid) at a B where
    # the basin is a fat region and its refinement levels agree to 0.1%.
    name, model, _, pick = separatrices
    s = pick(2 * len(NEAR_ONE) + 2)
    lattice = gj.phase_plane.basin_map(model, 0.78, resolution=24, refine=3).fractions[UNIFORM]
    assert bool(s.ok)
    assert abs(float(s.fraction) / lattice - 1) < 0.005


def test_separatrix_refinement_changes_little(separatrices):
    # eps (start off the saddle) 100x smaller and solver tolerances 100x tighter: the
    # fraction must not move by more than 1e-5 relative, however thin the arms; and the
    # basin shrinks monotonically towards B = 1 without vanishing before it.
    _, _, out, _ = separatrices
    k = len(NEAR_ONE)
    coarse, fine = out.fraction[:k], out.fraction[k:2 * k]
    assert bool(jnp.all(out.ok))
    np.testing.assert_allclose(coarse, fine, rtol=1e-5)
    assert bool(jnp.all(jnp.diff(fine) < 0)) and float(fine[-1]) > 0


@pytest.mark.slow
def test_separatrix_vmap_equals_single_call():
    # (The fixture's results are vmapped; the CLI and figures call it unbatched.)
    out = jax.vmap(lambda b: gj.phase_plane.uniform_basin_separatrices(RING, b, **FINE))(jnp.array([0.9, 0.98]))
    single = gj.phase_plane.uniform_basin_separatrices(RING, 0.98, **FINE)
    np.testing.assert_allclose(out.fraction[1], single.fraction, rtol=1e-12)
    jitted = jax.jit(lambda b: gj.phase_plane.uniform_basin_separatrices(RING, b, **FINE).fraction)(0.98)
    np.testing.assert_allclose(jitted, single.fraction, rtol=1e-12)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_separatrix_is_the_settled_boundary(separatrices):
    # Independent of the area formula: starts just inside the traced boundary settle to
    # the uniform state, starts just outside to a single peak (forward integration).
    name, model, _, pick = separatrices
    s = pick(len(NEAR_ONE) + 2)  # B = 0.98
    inside, outside = separatrix_probes(model, 0.98, s, per_branch=6)
    assert len(inside) >= 30
    labels = settle_labels(model, 0.98, np.concatenate([inside, outside]))
    assert np.all(labels[: len(inside)] == UNIFORM)
    assert np.all(labels[len(inside):] >= 1)


@pytest.mark.slow
@pytest.mark.parametrize("B", [0.9, 0.95, 0.98, 0.99])
@pytest.mark.parametrize("name", ["ring", "row"])
def test_separatrix_is_the_settled_boundary_fine(name, B):
    model = MODELS[name]
    s = gj.phase_plane.uniform_basin_separatrices(model, B)
    inside, outside = separatrix_probes(model, B, s, per_branch=25)
    labels = settle_labels(model, B, np.concatenate([inside, outside]))
    assert np.all(labels[: len(inside)] == UNIFORM) and np.all(labels[len(inside):] >= 1)


# ---- adaptive rays: the second, independent area near B = 1 ---------------------------

@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_rays_find_thin_arms_and_agree_with_separatrices(separatrices):
    # At B = 0.98 a quarter of the ring's basin is three arms ~1e-4 wide along the
    # symmetry lines; uniform angles miss them, the refined rays must not. (The row's
    # curved arms are not star-shaped around the centre: rays do not apply there.)
    name, model, _, pick = separatrices
    if name == "row":
        pytest.skip("the row's basin is not star-shaped (checked by the lattice instead)")
    s = float(pick(len(NEAR_ONE) + 2).fraction)  # B = 0.98
    rays = gj.phase_plane.uniform_basin_rays(model, 0.98)
    assert rays.star_violations == 0
    assert abs(rays.fraction / s - 1) < 0.01
    assert rays.fraction_levels[0] < 0.9 * s  # the unrefined 60 rays miss the arms
    assert np.max(rays.radius) > 0.25  # a ray went far out along an arm


@pytest.mark.slow
@pytest.mark.parametrize("B", [0.95, 0.98, 0.99])
def test_rays_agree_with_separatrices_near_one(B):
    s = float(gj.phase_plane.uniform_basin_separatrices(RING, B).fraction)
    rays = gj.phase_plane.uniform_basin_rays(RING, B)  # defaults: 60 rays, 16 passes
    assert rays.star_violations == 0
    assert abs(rays.fraction / s - 1) < 0.002
    assert abs(rays.fraction_levels[-1] / rays.fraction_levels[-2] - 1) < 0.002


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ring", "row"])
def test_lattice_converges_to_separatrices(name):
    # The lattice's error shrinks with refinement towards the separatrix area, and is
    # within 0.2% once the finest cell (1/6144 of a side) is below the arms' width.
    model = MODELS[name]
    for B in (0.95, 0.98):
        s = float(gj.phase_plane.uniform_basin_separatrices(model, B).fraction)
        errors = [abs(gj.phase_plane.basin_map(model, B, resolution=48, refine=r).fractions[UNIFORM] / s - 1)
                  for r in (3, 5, 7)]
        assert errors[2] < 0.002 and errors[2] < errors[0]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ring", "row"])
def test_monte_carlo_agrees_with_separatrices(name):
    model = MODELS[name]
    for B in (0.85, 0.95):
        s = float(gj.phase_plane.uniform_basin_separatrices(model, B).fraction)
        mc, err = gj.phase_plane.basin_fractions_monte_carlo(model, B, samples=16384, key=jax.random.key(7))
        assert abs(mc.get(UNIFORM, 0.0) - s) < 4 * max(err.get(UNIFORM, 0.0), np.sqrt(s / 16384))


# ---- N = 4: Monte Carlo convergence ---------------------------------------------------

def sobol_simplex(samples, seed):
    # Scrambled Sobol points of the cube mapped onto the 3-simplex by sorted spacings
    # (measure preserving), an estimator independent of the library's Dirichlet draws.
    from scipy.stats import qmc

    u = np.sort(qmc.Sobol(d=3, scramble=True, seed=seed).random(samples), axis=1)
    return np.diff(np.concatenate([np.zeros((samples, 1)), u, np.ones((samples, 1))], axis=1), axis=1)


@pytest.mark.slow
def test_n4_monte_carlo_error_is_honest_and_matches_sobol():
    model = gj.GranularModel(gj.Topology.cyclic(4))
    B, batches, size = 0.8, 8, 256
    estimates = []
    for k in range(batches):
        frac, err = gj.phase_plane.basin_fractions_monte_carlo(model, B, samples=size, key=jax.random.key(100 + k))
        estimates.append(frac.get(UNIFORM, 0.0))
    p = float(np.mean(estimates))
    assert 0.05 < p < 0.95
    # The binomial standard error must describe the spread of independent batches
    # (chi-square with 7 dof: this ratio lies in [0.35, 1.7] with probability 0.99).
    predicted = np.sqrt(p * (1 - p) / size)
    assert 0.35 < np.std(estimates, ddof=1) / predicted < 1.7
    # Pooled, the error falls as 1/sqrt(samples); randomised quasi-Monte Carlo (2 scrambles
    # of 1024) is an independent estimate of the same fraction.
    pooled_err = np.sqrt(p * (1 - p) / (batches * size))
    qmc = [np.mean(settle_labels(model, B, sobol_simplex(1024, seed)) == UNIFORM)
           for seed in range(2)]
    qmc_err = np.std(qmc, ddof=1) / np.sqrt(2.0) + 1e-3
    assert abs(np.mean(qmc) - p) < 4 * np.hypot(pooled_err, qmc_err)


@pytest.mark.slow
def test_n4_basin_limits():
    # Independent anchors: below the N = 4 fold the uniform state is the only attractor;
    # above B = 1 it is unstable.
    model = gj.GranularModel(gj.Topology.cyclic(4))
    low, _ = gj.phase_plane.basin_fractions_monte_carlo(model, 0.3, samples=256, key=jax.random.key(0))
    high, _ = gj.phase_plane.basin_fractions_monte_carlo(model, 1.2, samples=256, key=jax.random.key(0))
    assert low == {UNIFORM: 1.0}
    assert UNIFORM not in high
