r"""Model comparison from posterior draws: PSIS-LOO and WAIC, per run and in total.

Both estimate the expected log predictive density of a new run, $\mathrm{elpd} =
\sum_i \log p(y_i \mid y_{-i})$, from the matrix $\ell_{si} = \log p(y_i \mid \theta_s)$
of S posterior draws and n runs (`pointwise_log_likelihood`).

* **PSIS-LOO** (Vehtari, Gelman & Gabry 2017; Vehtari et al. 2024): leave-one-out by
  importance sampling with ratios $r_s \propto 1/p(y_i \mid \theta_s)$, the largest
  $M = \lceil\min(S/5, 3\sqrt S)\rceil$ of them replaced by the expected order statistics
  of a generalized Pareto fit (`fit_generalized_pareto`, Zhang & Stephens 2009 with the
  weakly informative prior on the shape), truncated at the largest raw ratio. The fitted
  shape $\hat k_i$ is the diagnostic: above 0.7 the estimate for run i is unreliable (the
  run is influential: the posterior moves when it is left out).
* **WAIC** (Watanabe 2010): $\sum_i \log \overline{p(y_i \mid \theta)} - \mathrm{Var}_s
  \ell_{si}$.

Standard errors are $\sqrt{n\,\mathrm{Var}_i(\mathrm{elpd}_i)}$; differences between two
models use the pointwise differences (same runs), so the se of a difference is not the
two se's combined.
"""

from __future__ import annotations

import dataclasses

import numpy as np


K_WARN = 0.7  # PSIS shape above which a run's leave-one-out estimate is unreliable


def fit_generalized_pareto(x) -> tuple[float, float]:
    r"""(k, σ) of a generalized Pareto law $1 - (1 + k x/σ)^{-1/k}$ fitted to the positive
    exceedances `x`: the empirical-Bayes estimate of Zhang & Stephens (2009), a posterior
    mean of $b = -k/σ$ over a grid of $30 + \sqrt n$ values, then the profile estimate of
    k at it, shrunk towards 0.5 with the weight of 10 pseudo-observations (the prior of
    Vehtari et al.)."""
    x = np.sort(np.asarray(x, dtype=float))
    n = x.size
    if n < 5 or not np.all(np.isfinite(x)) or x[-1] <= 0:
        return float("inf"), float("nan")
    m = 30 + int(np.sqrt(n))
    b = 1 - np.sqrt(m / (np.arange(1, m + 1) - 0.5))
    b = b / (3 * x[max(int(n / 4 + 0.5) - 1, 0)]) + 1 / x[-1]
    k = np.mean(np.log1p(-b[:, None] * x), axis=1)
    log_like = n * (np.log(-b / k) - k - 1)
    with np.errstate(over="ignore"):  # far-off grid points: weight 1/inf = 0, as it should be
        weights = 1 / np.sum(np.exp(log_like[None, :] - log_like[:, None]), axis=1)
    b_hat = np.sum(b * weights)
    k_hat = np.mean(np.log1p(-b_hat * x))
    sigma = -k_hat / b_hat
    k_hat = (n * k_hat + 10 * 0.5) / (n + 10)
    return float(k_hat), float(sigma)  # k > 0: a heavy tail, as in the PSIS papers


def psis_log_weights(log_ratios) -> tuple[np.ndarray, float]:
    """Pareto-smoothed log importance weights (normalised to log-sum-exp 0) of one run's
    log ratios (S,), and the fitted shape k̂."""
    r = np.asarray(log_ratios, dtype=float)
    S = r.size
    r = r - np.max(r)
    M = int(np.ceil(min(0.2 * S, 3 * np.sqrt(S))))
    order = np.argsort(r)
    smoothed = r.copy()
    k = float("inf")
    if M >= 5 and S > M + 1:
        tail = order[-M:]
        cutoff = r[order[-M - 1]]
        w_tail = np.exp(r[tail])
        w_cut = np.exp(cutoff)
        k, sigma = fit_generalized_pareto(w_tail - w_cut)
        if np.isfinite(k) and np.isfinite(sigma) and sigma > 0:
            p = (np.arange(1, M + 1) - 0.5) / M
            if abs(k) < 1e-8:
                q = -sigma * np.log1p(-p)
            else:
                q = sigma / k * ((1 - p) ** (-k) - 1)
            # Expected order statistics, truncated at the largest raw weight (exp(0) = 1).
            smoothed[tail] = np.log(np.minimum(w_cut + q, 1.0))
    log_w = smoothed - np.logaddexp.reduce(smoothed)
    return log_w, k


@dataclasses.dataclass(frozen=True)
class Elpd:
    """An elpd estimate: total, its standard error, the effective number of parameters,
    the pointwise values (n,) and, for PSIS-LOO, the shapes k̂ (n,) (NaN for WAIC)."""

    method: str
    elpd: float
    se: float
    p_eff: float
    pointwise: np.ndarray
    pareto_k: np.ndarray

    @property
    def bad_runs(self) -> np.ndarray:
        """Indices of runs whose PSIS shape exceeds `K_WARN`."""
        return np.flatnonzero(np.asarray(self.pareto_k) > K_WARN)

    def as_dict(self) -> dict:
        return {"method": self.method, "elpd": self.elpd, "se": self.se, "p_eff": self.p_eff,
                "runs_k_above_0.7": [int(i) for i in self.bad_runs]}


def _check_matrix(log_lik):
    ll = np.asarray(log_lik, dtype=float)
    if ll.ndim != 2 or ll.shape[0] < 2:
        raise ValueError(f"expected log-likelihoods of shape (draws >= 2, runs), got {ll.shape}")
    bad = ~np.isfinite(ll)
    if bad.any():
        s, i = np.argwhere(bad)[0]
        raise ValueError(f"log-likelihood of run {i} at draw {s} is {float(ll[s, i])}; every entry must be finite")
    return ll


def _log_mean_exp(a, axis=0):
    return np.logaddexp.reduce(a, axis=axis) - np.log(a.shape[axis])


def psis_loo(log_lik) -> Elpd:
    """PSIS-LOO from a (draws, runs) matrix of log-likelihoods (module docstring)."""
    ll = _check_matrix(log_lik)
    n = ll.shape[1]
    pointwise, ks = np.empty(n), np.empty(n)
    for i in range(n):
        log_w, ks[i] = psis_log_weights(-ll[:, i])
        pointwise[i] = np.logaddexp.reduce(log_w + ll[:, i])
    lppd = _log_mean_exp(ll, axis=0)
    return Elpd("psis-loo", float(pointwise.sum()), float(np.sqrt(n * np.var(pointwise))),
                float(np.sum(lppd - pointwise)), pointwise, ks)


def waic(log_lik) -> Elpd:
    """WAIC from a (draws, runs) matrix of log-likelihoods (module docstring)."""
    ll = _check_matrix(log_lik)
    n = ll.shape[1]
    p_i = np.var(ll, axis=0, ddof=1)
    pointwise = _log_mean_exp(ll, axis=0) - p_i
    return Elpd("waic", float(pointwise.sum()), float(np.sqrt(n * np.var(pointwise))), float(p_i.sum()),
                pointwise, np.full(n, np.nan))


def compare(estimates: dict) -> list[dict]:
    """Rank models (name -> `Elpd`, all of the same runs) by elpd, best first, with each
    one's difference from the best and the standard error of that difference (from the
    pointwise differences)."""
    names = sorted(estimates, key=lambda k: -estimates[k].elpd)
    if not names:
        return []
    best = estimates[names[0]]
    rows = []
    for name in names:
        e = estimates[name]
        if e.pointwise.shape != best.pointwise.shape:
            raise ValueError(f"model {name!r} has {e.pointwise.size} runs, {names[0]!r} has {best.pointwise.size}: "
                             "compare models on the same runs")
        d = e.pointwise - best.pointwise
        rows.append({"model": name, **e.as_dict(), "elpd_diff": float(d.sum()),
                     "se_diff": float(np.sqrt(d.size * np.var(d)))})
    return rows
