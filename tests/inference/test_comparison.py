"""PSIS-LOO, WAIC and the generalized Pareto fit against independent references: exact
leave-one-out of a conjugate normal model (closed form), the known shape of simulated
Pareto tails, and brute-force importance sampling."""

import numpy as np
import pytest

from granjax.inference import compare, fit_generalized_pareto, psis_log_weights, psis_loo, waic


@pytest.mark.parametrize("k, sigma", [(0.3, 1.0), (0.7, 2.0), (-0.2, 1.0)])
def test_generalized_pareto_fit_recovers_a_known_tail(k, sigma):
    rng = np.random.default_rng(3)
    u = rng.uniform(size=4000)
    x = sigma / k * ((1 - u) ** (-k) - 1)  # inverse distribution function of GPD(k, sigma)
    k_hat, sigma_hat = fit_generalized_pareto(x)
    assert abs(k_hat - k) < 0.06, k_hat
    assert abs(sigma_hat / sigma - 1) < 0.08, sigma_hat


def _conjugate_normal(n=40, draws=4000, seed=0, outlier=None):
    """y_i ~ N(mu, 1), mu ~ N(0, 10^2): exact posterior draws, the (draws, n) log-likelihood
    matrix and the exact leave-one-out predictive densities."""
    rng = np.random.default_rng(seed)
    y = rng.normal(1.0, 1.0, n)
    if outlier is not None:
        y[0] = outlier
    tau2 = 100.0

    def posterior(values):
        v = 1 / (1 / tau2 + values.size)
        return v * values.sum(), v

    m, v = posterior(y)
    mu = rng.normal(m, np.sqrt(v), draws)
    ll = -0.5 * (y[None, :] - mu[:, None]) ** 2 - 0.5 * np.log(2 * np.pi)
    exact = []
    for i in range(n):
        mi, vi = posterior(np.delete(y, i))
        exact.append(-0.5 * (y[i] - mi) ** 2 / (1 + vi) - 0.5 * np.log(2 * np.pi * (1 + vi)))
    lppd = -0.5 * (y - m) ** 2 / (1 + v) - 0.5 * np.log(2 * np.pi * (1 + v))  # exact posterior predictive
    return ll, np.array(exact), lppd


def test_psis_loo_equals_exact_leave_one_out_of_a_conjugate_model():
    ll, exact, lppd = _conjugate_normal()
    loo = psis_loo(ll)
    assert abs(loo.elpd - exact.sum()) < 0.05, (loo.elpd, exact.sum())
    np.testing.assert_allclose(loo.pointwise, exact, atol=0.01)
    assert np.all(loo.pareto_k < 0.5) and loo.bad_runs.size == 0
    # The effective number of parameters: the exact lppd (posterior predictive, closed
    # form) minus the exact elpd.
    p_exact = lppd.sum() - exact.sum()
    assert abs(loo.p_eff - p_exact) < 0.05, (loo.p_eff, p_exact)
    # The standard error is that of a sum of n pointwise values.
    assert abs(loo.se - np.sqrt(exact.size * np.var(exact))) < 0.05


def test_waic_is_close_to_exact_leave_one_out_for_a_regular_model():
    ll, exact, lppd = _conjugate_normal(seed=1)
    w = waic(ll)
    assert abs(w.elpd - exact.sum()) < 0.1
    assert abs(w.p_eff - (lppd.sum() - exact.sum())) < 0.1


def test_an_influential_run_is_flagged_and_still_estimated_sensibly():
    # One far outlier: its leave-one-out weights have a heavy tail (large k-hat), and the
    # smoothed estimate stays within a unit of the exact value where raw importance
    # sampling is far off.
    ll, exact, _ = _conjugate_normal(n=12, outlier=9.0, seed=2)
    loo = psis_loo(ll)
    assert loo.pareto_k[0] > loo.pareto_k[1:].max()
    assert abs(loo.pointwise[0] - exact[0]) < 1.0


def test_smoothed_weights_are_normalised_and_keep_the_order():
    rng = np.random.default_rng(4)
    r = rng.standard_t(3, size=2000)
    log_w, k = psis_log_weights(r)
    assert abs(np.logaddexp.reduce(log_w)) < 1e-12
    order = np.argsort(r)
    assert np.all(np.diff(log_w[order]) >= -1e-12)  # monotone in the raw ratio
    assert np.isfinite(k)


def test_compare_ranks_by_elpd_with_the_pointwise_difference_se():
    ll_a = _conjugate_normal(seed=5)[0]
    ll_b = ll_a - 0.1 * (1 + np.arange(ll_a.shape[1]) % 3)  # a worse model of the same runs
    rows = compare({"b": psis_loo(ll_b), "a": psis_loo(ll_a)})
    assert [r["model"] for r in rows] == ["a", "b"]
    assert rows[0]["elpd_diff"] == 0.0 and rows[1]["elpd_diff"] < 0
    d = psis_loo(ll_b).pointwise - psis_loo(ll_a).pointwise
    assert abs(rows[1]["se_diff"] - np.sqrt(d.size * np.var(d))) < 1e-12


def test_bad_log_likelihood_matrices_are_refused_with_the_entry():
    ll = _conjugate_normal(n=5, draws=10)[0]
    ll[3, 2] = np.nan
    with pytest.raises(ValueError, match="run 2 at draw 3 is nan"):
        psis_loo(ll)
    with pytest.raises(ValueError, match=r"shape \(draws >= 2, runs\)"):
        waic(np.zeros(5))
    with pytest.raises(ValueError, match="compare models on the same runs"):
        compare({"a": psis_loo(_conjugate_normal(n=5)[0]), "b": psis_loo(_conjugate_normal(n=6)[0])})
