"""`single_peak_fold` against the closed form of the single-peak family and against the
continuation from the branch point."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

import granjax as gj


def _closed_form_fold(N, alpha, beta, x_lo):
    """B_sn of F = n^alpha exp(-N^2 B n^beta) with equal walls: on the family (box 1 at
    1 - (N-1)x, the others at x) F(high) = F(x) gives B*(x) = alpha ln(h/x) / (N^2 (h^beta -
    x^beta)); the fold is its first minimum below the branch point (scipy, bounded)."""
    def B_star(x):
        h = 1 - (N - 1) * x
        return alpha * np.log(h / x) / (N**2 * (h**beta - x**beta))

    res = minimize_scalar(B_star, bounds=(x_lo, 1.0 / N - 1e-6), method="bounded",
                          options={"xatol": 1e-14, "maxiter": 500})
    return res.fun, res.x


@pytest.mark.parametrize("topology, alpha, beta", [
    (gj.Topology.cyclic(3), 2.0, 2.0),   # the seed's ring of 3: B_sn ~ 0.728, x ~ 0.1255
    (gj.Topology.row(4), 2.0, 2.5),
    # (each topology compiles its own fold: the ring of 8 and the row of 5 in the slow suite)
    pytest.param(gj.Topology.cyclic(8), 2.0, 2.0, marks=pytest.mark.slow),
    pytest.param(gj.Topology.row(5), 2.0, 1.5, marks=pytest.mark.slow),
    (gj.Topology.cyclic(3), 2.0, 8.0),   # the fold at ~B_bif/150, below the old continuation window
])
def test_fold_matches_the_closed_form_of_the_family(topology, alpha, beta):
    N = topology.n_boxes
    model = gj.GranularModel(topology, gj.PowerFlux(alpha=alpha, beta=beta))
    fold = gj.single_peak_fold(model)
    B_ref, x_ref = _closed_form_fold(N, alpha, beta, 1e-4)
    assert bool(fold.converged)
    np.testing.assert_allclose(float(fold.B), B_ref, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(fold.n), [1 - (N - 1) * x_ref] + [x_ref] * (N - 1), atol=1e-6)
    # The null vector lies along the family's line (box 1 against the others).
    v = np.asarray(fold.v) / np.linalg.norm(np.asarray(fold.v))
    line = np.r_[N - 1.0, -np.ones(N - 1)] / np.sqrt(N * (N - 1))
    np.testing.assert_allclose(abs(v @ line), 1.0, atol=1e-10)


def test_the_seed_fold_with_the_eggers_law():
    fold = gj.single_peak_fold(gj.GranularModel(gj.Topology.cyclic(3)))
    B_ref, x_ref = _closed_form_fold(3, 2.0, 2.0, 1e-4)  # Eggers' flux is the power law alpha = beta = 2
    np.testing.assert_allclose(float(fold.B), B_ref, rtol=1e-10)
    np.testing.assert_allclose(float(fold.n[1]), x_ref, atol=1e-6)
    assert abs(float(fold.B) - 0.7281) < 1e-4 and abs(float(fold.n[1]) - 0.1255) < 1e-4


def test_the_pair_has_no_fold():
    with pytest.raises(RuntimeError, match="found no fold on the single-peak branch on the line of one high box"):
        gj.single_peak_fold(gj.GranularModel(gj.Topology.pair()))


@pytest.mark.slow  # ~5 s of compilation per geometry for the continuation path
@pytest.mark.parametrize("topology, alpha, beta", [
    (gj.Topology.cyclic(3), 2.0, 2.0),
    (gj.Topology.row(4), 2.0, 2.5),
    (gj.Topology.cyclic(5), 3.0, 2.0),
])
def test_line_path_equals_the_continuation_from_the_branch_point(topology, alpha, beta):
    model = gj.GranularModel(topology, gj.PowerFlux(alpha=alpha, beta=beta))
    B_bif = float(gj.bifurcation_B(model)[0])
    settings = gj.ContinuationSettings(B_min=jnp.asarray(B_bif / 60), B_max=jnp.asarray(1.5 * B_bif),
                                       ds_max=jnp.asarray(B_bif / 30))
    line = gj.single_peak_fold(model)
    continued = gj.single_peak_fold(model, settings=settings)
    np.testing.assert_allclose(float(line.B), float(continued.B), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(line.n), np.asarray(continued.n), atol=1e-12)
