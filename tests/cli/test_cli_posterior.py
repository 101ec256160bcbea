"""`granjax posterior` and `granjax design` from the shell: argument errors in one line
(fast), a broken sampler refused with exit status 3, and the JSON of a real run (slow)."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
import hostile_cli  # noqa: E402

SHIPPED = "data/seed_N3_simulated.csv"


@pytest.mark.parametrize("argv, message", [
    (["design", SHIPPED, "--runs", "3", "--frequencies", "30"], "--frequencies '30': expected LO:HI in Hz"),
    (["design", SHIPPED, "--runs", "3", "--frequencies", "30:20"], "--frequencies '30:20': need 0 < LO < HI"),
    (["design", SHIPPED, "--runs", "3", "--free", "kappa,rate"], "--target beta: beta is not free"),
    (["posterior", SHIPPED, "--free", "kappa,nope"], "--free has unknown parameter(s) ['nope']"),
    (["posterior", SHIPPED, "--compare", "nonsense"], "--flux expects power, eggers, MODULE:NAME or FILE.py:NAME"),
    (["posterior", "missing.csv"], "missing.csv"),
    (["posterior", SHIPPED, "--mass-matrix", "dense"], "--mass-matrix: invalid choice: 'dense'"),
])
def test_posterior_and_design_errors_are_one_line(argv, message):
    line = hostile_cli.one_line_error(argv)
    assert message in line, line


def test_design_needs_runs():
    status, _, err = hostile_cli.run_case(["design", SHIPPED])
    assert status == 2 and "--runs" in err


@pytest.mark.slow(seconds=120)
def test_a_step_size_far_too_large_is_refused_with_status_3():
    # kappa and beta free, 2 chains, like the JSON check below: run in the same process
    # after this one, it finds the fit's compiled likelihood ready.
    status, out, err = hostile_cli.run_case(["posterior", SHIPPED, "--json", "--quiet", "--step-size", "50",
                                             "--free", "kappa,beta", "--warmup", "0", "--draws", "20",
                                             "--chains", "2"])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert status == 3 and out == "", (status, err)
    assert len(lines) == 1 and lines[0].startswith("granjax posterior: error: the posterior failed its checks: ")
    assert "divergent transition" in lines[0]


@pytest.mark.slow(seconds=260)
def test_posterior_json_and_plot(tmp_path):
    # The command line's wiring (JSON, plot, exit status) on a short run of kappa and beta
    # only (rate and spin-down at their start values): 2 chains x 400 draws after 120
    # warm-up steps (with the window adaptation, 2 x 600 after 150 had R-hat 0.9992, ESS
    # 530, no divergences, in 500 s on 2 cores with the other worker busy; 2 x 200 failed
    # the checks: ESS 167; with the step-size-only warm-up this test took 467 s).
    # The four-parameter posterior itself is tested in tests/inference/test_posterior.py.
    plot = tmp_path / "ppc.png"
    status, out, err = hostile_cli.run_case(["posterior", SHIPPED, "--json", "--quiet", "--free", "kappa,beta",
                                             "--draws", "400", "--warmup", "120", "--chains", "2", "--seed", "0",
                                             "--plot", str(plot)])
    if status == 3:  # the checks refused this short run: say so rather than pass silently
        pytest.fail(f"the short posterior failed its checks: {err}")
    assert status == 0, err
    payload = json.loads(out)
    assert set(payload["parameters"]) == {"kappa", "beta"} and payload["free"] == ["kappa", "beta"]
    assert set(payload["derived"]) == {"B_sn", "B_bif", "f_sn_hz", "f_bif_hz", "ratio"}
    for entry in list(payload["parameters"].values()) + list(payload["derived"].values()):
        assert set(entry) == {"mean", "sd", "interval_95"}
        lo, hi = entry["interval_95"]
        assert lo <= entry["mean"] <= hi and entry["sd"] > 0
    d = payload["diagnostics"]
    assert d["r_hat_max"] < 1.01 and d["divergences"] == 0 and d["ess_min"] >= 200
    assert d["chains"] == 2 and d["draws"] == 400
    # The truth of the shipped simulation (kappa 625, Eggers beta = 2) is inside the intervals.
    assert payload["parameters"]["kappa"]["interval_95"][0] < 625 < payload["parameters"]["kappa"]["interval_95"][1]
    assert payload["parameters"]["beta"]["interval_95"][0] < 2 < payload["parameters"]["beta"]["interval_95"][1]
    assert len(payload["surprise"]) == 5 and payload["loo"]["method"] == "psis-loo"
    assert plot.stat().st_size > 10_000
