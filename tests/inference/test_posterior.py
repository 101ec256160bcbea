"""The posterior on the shipped ring-of-3 data against independent references: the
maximum-likelihood fit's Laplace approximation (difference Hessian), the single-peak fold
found from scratch at individual draws, and the design's expected information against
the posterior's own covariance. Slow: each needs the NUTS run of one dataset."""

import numpy as np
import pytest

import granjax as gj
from granjax.inference import (design_runs, fit, pointwise_log_likelihood, psis_loo,
                               sample_posterior, waic)

# ~600 s on 2 cores together, most of it the fixture's fit and NUTS run (475 s, 2026-12-25).
pytestmark = pytest.mark.slow(seconds=175)


@pytest.fixture(scope="module")
def shipped():
    ds = gj.load_counts("data/seed_N3_simulated.csv")
    # One start per chain: the fit's compiled likelihood is then the chains' log density.
    # No profile intervals: only the optimum, its standard errors and loss are compared.
    result = fit(ds, starts=2, profile=(), progress=False)
    post = sample_posterior(ds, fit_result=result, chains=2, draws=120, warmup=80, seed=3, progress=False,
                            check=False)
    return ds, result, post


def test_posterior_agrees_with_the_laplace_approximation(shipped):
    _, result, post = shipped
    assert post.diagnostics["divergences"] == 0
    for name in ("kappa", "beta", "rate"):
        draws = post.parameters[name]
        sd, se = np.std(draws), result.stderr[name]
        # Weak priors and 60 runs: the posterior is close to the likelihood's Gaussian.
        assert abs(sd / se - 1) < 0.35, (name, sd, se)
        assert abs(np.mean(draws) - result.parameters[name]) < 1.0 * se, name


def test_derived_transitions_match_a_fold_found_from_scratch(shipped):
    _, _, post = shipped
    d = post.derived
    assert post.derived_failed["B_sn"] == 0 and post.derived_failed["B_bif"] == 0
    rows = post.derived_theta[[0, len(post.derived_theta) // 2, -1]]
    for k, theta in zip([0, len(post.derived_theta) // 2, len(post.derived_theta) - 1], rows):
        p = post.problem.parameters(theta)
        model = gj.GranularModel(post.problem.topology, post.problem.model(p).flux)
        fold = gj.single_peak_fold(model)
        assert abs(float(fold.B) - d["B_sn"][k]) < 1e-8
        B_bif, _ = gj.bifurcation_B(model)
        assert abs(float(B_bif) - d["B_bif"][k]) < 1e-10
        f_sn = (float(p["kappa"]) / float(fold.B)) ** (1 / float(p["gamma"]))
        assert abs(f_sn - d["f_sn_hz"][k]) < 1e-6
    # The ring of 3's hysteresis: B_sn < B_bif in every draw, ratio near the seed's 0.73.
    assert np.all(d["ratio"] < 1) and 0.6 < np.mean(d["ratio"]) < 0.85


def test_loo_and_waic_of_the_shipped_fit(shipped):
    _, result, post = shipped
    ll = pointwise_log_likelihood(post, draws_max=200)
    assert ll.shape == (200, 60)  # 240 draws thinned to 200
    loo, w = psis_loo(ll), waic(ll)
    # Four free parameters, weak priors: about four effective parameters, and the elpd a
    # little below the maximised log-likelihood (-loss) by about that many.
    assert 2 < loo.p_eff < 8 and 2 < w.p_eff < 8
    assert -result.loss - 10 < loo.elpd < -result.loss
    assert abs(loo.elpd - w.elpd) < 1.0


def test_design_reduces_the_expected_sd_and_prefers_the_transitions(shipped):
    ds, _, post = shipped
    design = design_runs(post, runs=4, draws=2, simulations=8, candidates=8, target="beta", progress=False)
    assert len(design.runs) == 4
    f = np.asarray(ds.frequency_hz)
    assert all(f.min() <= r[0] <= f.max() and r[1] in ("uniform", "clustered") for r in design.runs)
    sd = design.expected_sd["beta"]
    # "before" is the posterior's own sd of beta; four runs can only shrink it.
    assert abs(sd["before"] / np.std(post.parameters["beta"]) - 1) < 0.05
    assert sd["after_cross_fitted"]
    assert sd["after"] < sd["before"] and sd["after_even"] <= sd["before"]
    # Greedy design is at least as good as the even one under the same information (the
    # in-sample value: both from all draws' information).
    assert sd["after_in_sample"] <= sd["after_even"] * 1.0001
    # Deep in the clustered regime (lowest frequency, B far above B_bif) a run from a
    # clustered start tells almost nothing: it stays clustered whatever beta is.
    info = design.information
    assert np.trace(info[0, 1]) < np.max([np.trace(i) for i in info[:, 1]])
