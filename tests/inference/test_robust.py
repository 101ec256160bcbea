"""The fit's robust (sandwich) covariance and the per-run scores it rests on."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax.inference import (Evaluator, build_problem, influential_runs, robust_covariance, run_influence,
                               run_log_likelihoods, run_shifts, to_internal)
from helpers import central_difference


def _least_squares_replicates(sigma_of_x, replicates=4000, n=80, seed=0):
    """Straight-line fits y = a + b x by the likelihood of unit Gaussian noise, to data
    whose noise has the sd sigma_of_x(x): each replicate's estimate, curvature inverse
    (X^T X)^-1 and scores x_i (y_i - x_i . beta)."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-1.0, 2.0, n)
    X = np.stack([np.ones(n), x], axis=1)
    H_inv = np.linalg.inv(X.T @ X)
    estimates, sandwiches = [], []
    for _ in range(replicates):
        y = 0.3 + 1.2 * x + sigma_of_x(x) * rng.normal(size=n)
        b = H_inv @ X.T @ y
        scores = X * (y - X @ b)[:, None]
        estimates.append(b)
        sandwiches.append(robust_covariance(H_inv, scores))
    return np.array(estimates), np.mean(sandwiches, axis=0), H_inv


def test_sandwich_is_the_scatter_of_the_estimates_when_the_likelihood_is_wrong():
    # Monte Carlo against the formula: noise whose sd grows with x (0.2 to 2.6) read with
    # a unit-noise likelihood. The curvature's (X^T X)^-1 is then wrong by factors of ~3
    # in the slope's variance, the sandwich's average is the estimates' own covariance.
    estimates, sandwich, curvature = _least_squares_replicates(lambda x: 0.2 + 0.8 * (x + 1.0))
    scatter = np.cov(estimates.T)
    np.testing.assert_allclose(np.diag(sandwich), np.diag(scatter), rtol=0.08)
    np.testing.assert_allclose(sandwich[0, 1], scatter[0, 1], rtol=0.12)
    assert np.diag(scatter)[1] > 2.0 * np.diag(curvature)[1]  # the case is a real test
    # Well specified (unit noise): the sandwich, the curvature and the scatter agree.
    estimates, sandwich, curvature = _least_squares_replicates(lambda x: np.ones_like(x), seed=1)
    np.testing.assert_allclose(np.diag(sandwich), np.diag(curvature), rtol=0.05)
    np.testing.assert_allclose(np.diag(np.cov(estimates.T)), np.diag(curvature), rtol=0.08)


def test_robust_covariance_leaves_unpinned_parameters_out():
    # A non-identifiable parameter's NaN row and column stay NaN, the others are the
    # sandwich over the pinned ones alone; fewer runs than parameters give no sandwich.
    rng = np.random.default_rng(3)
    scores = rng.normal(size=(30, 3))
    C = np.array([[2.0, 0.3, np.nan], [0.3, 1.0, np.nan], [np.nan, np.nan, np.nan]])
    out = robust_covariance(C, scores)
    J = scores[:, :2].T @ scores[:, :2] * 30 / 28
    np.testing.assert_allclose(out[:2, :2], C[:2, :2] @ J @ C[:2, :2], rtol=1e-12)
    assert np.isnan(out[2]).all() and np.isnan(out[:, 2]).all()
    assert np.isnan(robust_covariance(C, scores[:2])).all()


def test_run_influence_is_the_leave_one_out_shift_to_first_order():
    # Brute force: refit a straight line without each run in turn. Its exact shift
    # theta_{-i} - theta is -H^-1 s_i / (1 - h_i), h_i the hat matrix's diagonal, so the
    # one-step Cook's distance is the exact one times (1 - h_i)^2; and an outlying run is
    # the one named.
    rng = np.random.default_rng(5)
    x = np.linspace(0.0, 3.0, 25)
    X = np.stack([np.ones_like(x), x], axis=1)
    y = 1.0 + 0.5 * x + 0.3 * rng.normal(size=x.size)
    y[-1] += 3.0  # an outlier at the end, where leverage is high
    H = X.T @ X / 0.3**2  # the Gaussian likelihood's curvature, noise sd 0.3
    b = np.linalg.solve(X.T @ X, X.T @ y)
    scores = X * ((y - X @ b) / 0.3**2)[:, None]
    D = run_influence(np.linalg.inv(H), scores)
    hat = np.einsum("ij,jk,ik->i", X, np.linalg.inv(X.T @ X), X)
    for i in range(x.size):
        keep = np.arange(x.size) != i
        shift = np.linalg.lstsq(X[keep], y[keep], rcond=None)[0] - b
        np.testing.assert_allclose(D[i], shift @ H @ shift * (1 - hat[i]) ** 2, rtol=1e-9)
        # Each parameter's own shift in its standard errors, likewise.
        se = np.sqrt(np.diagonal(np.linalg.inv(H)))
        np.testing.assert_allclose(run_shifts(np.linalg.inv(H), scores)[i], shift * (1 - hat[i]) / se, rtol=1e-9, atol=1e-10)
    assert np.argmax(D) == x.size - 1 and np.sqrt(D[-1]) > 1.0
    # The runs named: those above one standard error, largest first, never a NaN.
    named = influential_runs(np.concatenate([D, [np.nan]]))
    assert named[0] == x.size - 1 and list(named) == sorted(np.flatnonzero(D > 1.0), key=lambda i: -D[i])
    assert np.isnan(run_influence(np.full((2, 2), np.nan), scores)).all()


def _dataset():
    f = np.array([22.0, 26.0, 30.0, 22.0, 26.0, 30.0])
    counts = np.array([[7, 586, 7], [200, 198, 202], [201, 200, 199], [590, 5, 5], [585, 8, 7], [199, 201, 200]])
    return gj.CountsDataset.from_arrays(frequency_hz=f, start=["uniform"] * 3 + ["clustered"] * 3,
                                        counts=counts, shake_time_s=np.full(6, 120.0))


@pytest.mark.slow(seconds=80)  # two likelihood compilations
def test_run_scores_are_each_runs_derivatives():
    # The fit's batched program returns each run's score: against central differences of
    # that run's log-likelihood (a separately compiled plain function), row by row of a
    # batch; its value against that plain function's.
    problem = build_problem(_dataset())
    thetas = np.array([[np.log(640.0), 2.05, np.log(0.8), np.sqrt(0.6)],
                       [np.log(600.0), 1.95, np.log(1.1), np.sqrt(1.2)]])
    values, _, scores = Evaluator(problem, batch=2, workers=1).with_run_scores(thetas)
    assert scores.shape == (2, 6, 4)
    per_run = jax.jit(run_log_likelihoods)
    # Steps per coordinate: a clustered start near the fold is sharply curved in log kappa
    # (at 1e-5 the difference's truncation error is 4e-5 of the score, at 1e-6 4e-7); in
    # log A the fixed-step flow's step count jumps with A T, noise that wants a long step.
    steps = (1e-6, 1e-5, 1e-4, 1e-5)
    for row, theta in enumerate(thetas):
        np.testing.assert_allclose(-np.sum(per_run(jnp.asarray(theta), problem)), values[row], rtol=1e-12)
        for j in range(4):
            fd = central_difference(lambda t: np.asarray(per_run(jnp.asarray(theta).at[j].set(t), problem)),
                                    float(theta[j]), rel_step=steps[j])
            np.testing.assert_allclose(scores[row, :, j], fd, rtol=2e-5, atol=1e-6)


@pytest.mark.slow(seconds=200)  # three fits of the shipped design (one compilation)
def test_a_planted_outlier_is_named_and_its_pull_predicted(tmp_path, capsys):
    # The shipped ring of 3 with one uniform start at 27.7 Hz (B = 0.81, where its two
    # neighbours stayed uniform) rewritten as clustered: the fit names that run among those
    # it leans on, and the one-step Cook's distance predicts how far the outlier pulled the
    # fit (in the curvature's metric) against the fit of the clean data: dropping the run
    # and restoring its real counts differ by the clean run's own small pull.
    clean = gj.load_counts("data/seed_N3_simulated.csv")
    lines = open("data/seed_N3_simulated.csv").read().splitlines()
    row = 16  # line 18: 27.67 Hz, uniform, counts 194/163/243
    cells = lines[row + 1].split(",")
    assert cells[1] == "uniform" and abs(float(cells[0]) - 27.667) < 1e-3
    cells[2:5] = ["560", "20", "20"]
    lines[row + 1] = ",".join(cells)
    (tmp_path / "outlier.csv").write_text("\n".join(lines) + "\n")
    planted = gj.load_counts(str(tmp_path / "outlier.csv"))
    fit_clean = gj.fit(clean, progress=False)
    fit_planted = gj.fit(planted, progress=False)
    assert fit_planted.run_influence[row] > 1.0 > fit_clean.run_influence[row]
    assert any(f"line {row + 2} of" in note for note in fit_planted.notes)
    names = fit_planted.free
    shift = np.array([to_internal(n, fit_clean.parameters[n]) - to_internal(n, fit_planted.parameters[n])
                      for n in names])
    pulled = np.sqrt(shift @ np.linalg.inv(fit_planted.covariance) @ shift)
    assert 0.6 < np.sqrt(fit_planted.run_influence[row]) / pulled < 1.6, (pulled, fit_planted.run_influence[row])
    # beta's own pull, in its standard errors (the larger part of it), predicted likewise.
    b = names.index("beta")
    actual = shift[b] / np.sqrt(fit_planted.covariance[b, b])
    assert abs(actual) > 0.5 and 0.6 < fit_planted.run_shifts[row, b] / actual < 1.6, (actual, fit_planted.run_shifts[row])
    # The command line names it: row, file line, run id, each parameter's shift, none
    # larger than the largest over all combinations (Cauchy-Schwarz).
    from granjax._cli import main

    assert main(["fit", str(tmp_path / "outlier.csv"), "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    named = {r["line"]: r for r in out["influential_runs"]}
    entry = named[row + 2]
    assert (entry["row"], entry["run_id"], entry["start"]) == (row + 1, cells[5], "uniform")
    assert set(entry["shift_stderr"]) == set(names)
    assert all(abs(v) <= entry["max_shift_stderr"] + 1e-12 for v in entry["shift_stderr"].values())
