import json
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from lines import make_line, run_ll  # noqa: F401  (tests/inference is on sys.path)
from granjax.inference import build_problem, negative_log_likelihood
from granjax.inference import line_equilibria
from helpers import central_difference


LINE3 = make_line(3)


@pytest.mark.slow  # compile-bound (8 s; test_general_likelihood checks the line states in the default suite)
def test_line_roots_are_the_full_model_equilibria():
    model = gj.GranularModel(gj.Topology.cyclic(3))
    for B in (0.75, 0.9):
        x_c, x_s, exists = line_equilibria(LINE3, jnp.asarray(B))
        assert bool(exists)
        for x, unstable in ((x_c, 0), (x_s, 1)):
            guess = jnp.array([1 - 2 * x, x, x]) + jnp.array([1e-4, -5e-5, -5e-5])
            eq = gj.equilibrium(model, B, guess)
            np.testing.assert_allclose(eq.n, [1 - 2 * x, x, x], atol=1e-11)
            assert int(gj.stability(model, B, eq.n).n_unstable) == unstable
    assert not bool(line_equilibria(LINE3, jnp.asarray(0.72))[2])  # below B_sn: no cluster
    assert float(LINE3.B_bif()) == pytest.approx(1.0, abs=1e-15)


def test_cluster_root_appears_at_the_seed_saddle_node():
    B_sn = 0.728078156873723
    assert bool(line_equilibria(LINE3, jnp.asarray(B_sn + 1e-9))[2])
    assert not bool(line_equilibria(LINE3, jnp.asarray(B_sn - 1e-9))[2])


def test_quasi_potential_matches_exact_product_form():
    # -log pi(m) of the zero-range stationary law, from its exact product form, against
    # P * Phi at the cluster and at the saddle: they differ by O(log P / P) (Stirling terms),
    # so at P = 6000 the barrier agrees to 2%.
    P, B = 6000, 0.85
    x_c, x_s, _ = line_equilibria(LINE3, jnp.asarray(B))
    i = np.arange(1, P + 1)
    log_u = np.log(P * (i / P) ** 2 * np.exp(-9 * B * (i / P) ** 2))
    cum = np.concatenate([[0.0], np.cumsum(log_u)])  # log prod_{i<=m} u(i)

    def minus_log_pi(x):
        low = int(round(float(x) * P))
        return cum[P - 2 * low] + 2 * cum[low]

    exact = (minus_log_pi(x_s) - minus_log_pi(x_c)) / P
    approx = float(LINE3.potential(x_s, B) - LINE3.potential(x_c, B))
    assert approx > 0
    assert exact == pytest.approx(approx, rel=0.02)
    # The stationary points of Phi on the line are the equilibria.
    dPhi = jax.grad(lambda x: LINE3.potential(x, B))
    assert abs(float(dPhi(x_c))) < 1e-9 and abs(float(dPhi(x_s))) < 1e-9


def _small_dataset():
    f = np.array([22.0, 24.0, 26.0, 28.0, 30.0, 22.0, 26.0, 30.0])
    start = ["uniform"] * 5 + ["clustered"] * 3
    counts = np.array([[7, 586, 7], [5, 590, 5], [200, 198, 202], [203, 199, 198], [201, 200, 199],
                       [590, 5, 5], [585, 8, 7], [199, 201, 200]])
    return gj.CountsDataset.from_arrays(frequency_hz=f, start=start, counts=counts,
                                        shake_time_s=np.full(8, 120.0))


@pytest.mark.slow(seconds=90)
def test_likelihood_gradient_matches_finite_differences():
    problem = build_problem(_small_dataset())
    # (kappa, beta, log A, sqrt(t_off)); at 30 Hz the clustered start is below B_sn, so the
    # ghost's bottleneck enters too.
    theta = jnp.asarray([np.log(640.0), 2.05, np.log(0.8), np.sqrt(0.6)])
    g = jax.jit(jax.grad(negative_log_likelihood))(theta, problem)
    nll = jax.jit(negative_log_likelihood)
    for j in range(4):
        # Steps of 1e-5: the fixed-step flow changes its step count with A T, which puts
        # jumps of ~1e-8 in the likelihood, too small to matter but not to a 1e-6 step.
        fd = central_difference(lambda t: nll(theta.at[j].set(t), problem), float(theta[j]), rel_step=1e-5)
        np.testing.assert_allclose(g[j], fd, rtol=2e-5, atol=1e-6)


def test_gradient_with_respect_to_the_problem_is_refused_not_zero():
    # The likelihood's custom VJP carries no cotangent for the problem: asking for one must
    # raise, not return a silent zero.
    problem = build_problem(_small_dataset())
    theta = jnp.asarray([np.log(640.0), 2.05, np.log(0.8), np.sqrt(0.6)])
    with_f = lambda f: eqx.tree_at(lambda p: p.frequency_hz, problem, f)
    with pytest.raises(ValueError, match="differentiable in theta only"):
        jax.grad(lambda f: jnp.sum(negative_log_likelihood(theta, with_f(f))))(problem.frequency_hz)


def test_fit_rejects_bad_requests():
    ds = _small_dataset()
    with pytest.raises(ValueError, match="unknown parameter"):
        build_problem(ds, free=("kappa", "width"))
    nine = gj.CountsDataset.from_arrays(frequency_hz=np.array([20.0]), start=["uniform"],
                                        counts=np.array([[100] * 9]))
    with pytest.raises(ValueError, match="rings and rows of N = 2..8 boxes.*N=9"):
        build_problem(nine)
    four = gj.CountsDataset.from_arrays(frequency_hz=np.array([20.0]), start=["uniform"],
                                        counts=np.array([[150, 150, 150, 150]]), topology="row")
    with pytest.raises(ValueError, match="says topology 'row' in its `topology` column, but the fit was asked "
                                         "for 'cyclic'"):
        build_problem(four, topology="cyclic")
    with pytest.raises(ValueError, match="supports the topologies pair, cyclic, row.*'custom'"):
        build_problem(four, topology=gj.Topology.from_walls(4, [(0, 1), (1, 2), (2, 3), (0, 2)]))
    with pytest.raises(ValueError, match="topology has N=3 boxes but the dataset"):
        build_problem(four, topology=gj.Topology.row(3))


def test_cli_fit_unknown_parameter_is_named(tmp_path):
    done = subprocess.run([sys.executable, "-m", "granjax", "fit", "data/seed_N3_simulated.csv",
                           "--free", "kappa,width", "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--free has unknown parameter(s) ['width']" in done.stderr


@pytest.mark.slow(seconds=120)
def test_cli_fit_recovers_shipped_truth(tmp_path, capsys):
    # In this process, not a new one (`python -m granjax` is run by the default suite's
    # test_cli_fit_unknown_parameter_is_named): the six starts' compiled likelihood is
    # then shared with test_six_spread_starts_reach_the_same_optimum below.
    from granjax._cli import main

    truth = json.loads(open("data/seed_N3_simulated.truth.json").read())
    assert main(["fit", "data/seed_N3_simulated.csv", "--json", "--plot", str(tmp_path / "fit.png"), "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (tmp_path / "fit.png").stat().st_size > 10_000
    for key in ("parameters", "B_sn", "B_bif", "f_sn_hz", "f_bif_hz", "loss", "converged", "non_identifiable"):
        assert key in out
    kappa = out["parameters"]["kappa"]["value"]
    beta = out["parameters"]["beta"]["value"]
    # The targets: kappa within 5%, beta within 0.15 of the truth; the truth inside
    # the 95% profile intervals; the transition frequencies within 1 Hz of the truth's
    # (25 Hz and 29.3 Hz).
    assert abs(kappa / truth["kappa_hz2"] - 1) < 0.05
    assert abs(beta - 2.0) < 0.15
    lo, hi = out["profile_intervals_95"]["kappa"]
    assert lo < truth["kappa_hz2"] < hi
    lo, hi = out["profile_intervals_95"]["beta"]
    assert lo < 2.0 < hi
    assert abs(out["f_bif_hz"] - 25.0) < 1.0 and abs(out["f_sn_hz"] - (625 / 0.728078) ** 0.5) < 1.0
    assert out["converged"]
    # Every start ends at the same optimum.
    assert max(out["start_losses"]) - min(out["start_losses"]) < 1e-6
    assert out["starts_at_optimum"] == len(out["start_losses"]) == 6
    # Data simulated by the exact process, which the likelihood nearly is: the sandwich
    # agrees with the curvature (the information equality) within the noise of 60 runs
    # (2026-12-25: 0.96, 0.92, 0.91, 0.90 for kappa, beta, rate, spin_down), and no note.
    for name, entry in out["parameters"].items():
        assert 0.67 < entry["robust_stderr"] / entry["stderr"] < 1.5, name
    assert not any("scatter" in note for note in out["notes"])
    # Simulated by the exact process: no single run moves this fit by a standard error
    # (test_robust.py plants one that does).
    assert out["influential_runs"] == []
    assert not any("leans on single runs" in note for note in out["notes"])


@pytest.mark.slow
def test_six_spread_starts_reach_the_same_optimum():
    # Six initial points spread over kappa 450..800 Hz^2 (B_bif between 21 and 28 Hz),
    # beta 1.6..2.5, A 0.4..2.5 /s and t_off 0.05..2 s, each optimised on its own. (Six,
    # the command line's default number of starts: the compiled likelihood of the test
    # above serves this one.)
    ds = gj.load_counts("data/seed_N3_simulated.csv")
    rng = np.random.default_rng(3)
    k = 6
    initial = np.column_stack([np.log(rng.uniform(450, 800, k)), rng.uniform(1.6, 2.5, k),
                               np.log(rng.uniform(0.4, 2.5, k)), np.sqrt(rng.uniform(0.05, 2.0, k))])
    result = gj.fit(ds, initial=initial, progress=False, profile=())
    losses = np.array(result.starts_losses)
    assert np.ptp(losses) < 1e-6, losses
    assert result.starts_at_optimum == k
    ends = np.array(result.starts_parameters)
    np.testing.assert_allclose(ends[:, :3], np.broadcast_to(ends[0, :3], (k, 3)), atol=1e-4)  # log kappa, beta, log A
    # sqrt(t_off) enters squared: +u and -u are the same spin-down.
    np.testing.assert_allclose(np.abs(ends[:, 3]), np.full(k, abs(ends[0, 3])), atol=1e-3)


def test_fit_rejects_wrong_initial_points():
    with pytest.raises(ValueError, match="initial has 3 columns"):
        gj.fit(_small_dataset(), initial=np.zeros((2, 3)), progress=False)


def test_newton_survives_a_non_finite_difference_hessian():
    # A quadratic bowl around (1, 1) whose value is NaN where theta_0 > 5: the row started
    # at the edge gets a non-finite difference Hessian on its first iteration and must
    # still reach the minimum (by a gradient step first), as must the ordinary row.
    from granjax._inference._fit import _newton

    def evaluate(thetas):
        thetas = np.atleast_2d(thetas)
        values = np.sum((thetas - 1.0) ** 2, axis=1)
        grads = 2 * (thetas - 1.0)
        bad = thetas[:, 0] > 5.0
        return np.where(bad, np.nan, values), np.where(bad[:, None], np.nan, grads)

    theta, values, gnorm, _ = _newton(evaluate, np.array([[4.9999, -2.0], [0.0, 0.0]]), iterations=60)
    np.testing.assert_allclose(theta, np.ones((2, 2)), atol=1e-6)
    assert np.all(values < 1e-10)


def _subset(tmp_path, name, keep):
    import csv

    rows = list(csv.DictReader(open("data/seed_N3_simulated.csv")))
    chosen = [r for r in rows if keep(r)]
    path = tmp_path / name
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(chosen)
    return str(path)


@pytest.mark.slow(seconds=50)
@pytest.mark.parametrize("name, keep", [
    ("one_frequency.csv", lambda r: r["frequency_hz"] == "25.0"),
    ("clustered_only.csv", lambda r: r["start"] == "clustered"),
])
def test_fit_on_small_valid_files_reports_instead_of_crashing(tmp_path, name, keep):
    # Issue 14: valid but uninformative files end in a result that says what the data cannot
    # pin down (non_identifiable, NaN standard errors, notes), never in an exception. (Two
    # starts, not the default six: a third of the cost, and the same paths.)
    fit = gj.fit(gj.load_counts(_subset(tmp_path, name, keep)), starts=2, progress=False)
    assert np.isfinite(fit.loss)
    for parameter in fit.free:  # a number or flagged, never both, never garbage
        se = fit.stderr[parameter]
        if parameter in fit.non_identifiable:
            assert not np.isfinite(se)
        else:
            assert np.isfinite(se) and se > 0, (parameter, se)
        assert np.isfinite(fit.parameters[parameter])
    assert set(fit.interval_notes) >= set(fit.non_identifiable)


def test_fit_refuses_profiles_of_parameters_that_are_not_free():
    # A name that is not free was silently skipped before: now refused, before any work.
    with pytest.raises(ValueError, match=r"\['alpha'\] are not among the free parameters \['kappa', 'beta', 'rate', "
                                         r"'spin_down'\]"):
        gj.fit(gj.load_counts("data/seed_N3_simulated.csv"), profile=("kappa", "alpha"), progress=False)


def test_fit_refuses_fewer_runs_than_parameters():
    one = gj.CountsDataset.from_arrays(frequency_hz=np.array([25.0]), start=["uniform"],
                                       counts=np.array([[200, 200, 200]]))
    with pytest.raises(ValueError, match=r"`fit` has 1 run\(s\) for 4 free parameters"):
        gj.fit(one, progress=False)


@pytest.mark.slow(seconds=125)
def test_alpha_kappa_beta_fit_converges_and_covers_the_truth(capsys):
    # Issue 14: `--free kappa,alpha,beta` once ended in "not finite a small step from the
    # optimum" with all three non-identifiable: clustered starts far below the fold took
    # their passage target from a ghost that does not exist there (a Newton step off the
    # line). With that fixed the data separate all three: every start reaches one optimum
    # and the 95% profile intervals hold the shipped truth (kappa 625, alpha = beta = 2).
    from granjax._cli import main

    truth = json.loads(open("data/seed_N3_simulated.truth.json").read())
    assert main(["fit", "data/seed_N3_simulated.csv", "--json", "--quiet", "--free", "kappa,alpha,beta"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["converged"] and out["non_identifiable"] == [] and not out["notes"], out
    assert out["starts_at_optimum"] == len(out["start_losses"])
    for name, value in (("kappa", truth["kappa_hz2"]), ("alpha", 2.0), ("beta", 2.0)):
        assert out["parameters"][name]["stderr"] > 0
        lo, hi = out["profile_intervals_95"][name]
        assert lo < value < hi, (name, lo, hi)


def test_open_profile_interval_ends_are_explained():
    # Issue 14: a null interval end must come with the reason, not alone.
    from granjax._inference._fit import explain_intervals

    notes = explain_intervals({"kappa": (600.0, 640.0), "beta": (1.9, float("nan")),
                               "c": (float("nan"), float("nan"))}, ("rate",))
    assert "kappa" not in notes
    assert notes["beta"].startswith("open upper end: the profile stayed below the 95% level out to 3")
    assert notes["c"].startswith("open lower and upper end")
    assert notes["rate"] == "no interval: the data do not pin this parameter down"


@pytest.mark.slow(seconds=165)  # two likelihood compilations
def test_threaded_evaluator_rows_are_the_unbatched_likelihood():
    # Evaluator's rows run as two programs on two host threads: each row must be the
    # likelihood of that row alone (jit of the plain function, no vmap, no threads), in
    # order, with the padding dropped; 5 rows on 2 workers of 2 rows = 3 programs.
    from granjax.inference import Evaluator

    problem = build_problem(_small_dataset())
    base = np.array([np.log(640.0), 2.05, np.log(0.8), np.sqrt(0.6)])
    thetas = base + np.outer(np.arange(5), [0.02, -0.03, 0.05, 0.1])
    evaluate = Evaluator(problem, batch=4, workers=2)
    assert (evaluate.batch, evaluate.workers) == (2, 2)
    values, grads = evaluate(thetas)
    values2, _ = evaluate(thetas[::-1])  # a second call: all programs on the threads
    assert evaluate.calls == 6
    single = jax.jit(jax.value_and_grad(negative_log_likelihood))
    for i, theta in enumerate(thetas):
        v, g = single(jnp.asarray(theta), problem)
        np.testing.assert_allclose(values[i], v, rtol=1e-12)
        np.testing.assert_allclose(grads[i], g, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(values2[::-1], values, rtol=1e-12)
    with pytest.raises(ValueError, match="workers=0"):
        Evaluator(problem, batch=4, workers=0)
