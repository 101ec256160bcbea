"""The command line's error boundary: malformed invocations end in one line, status 2."""

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import hostile_cli  # noqa: E402
from granjax._cli import main  # noqa: E402


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return str(tmp_path_factory.mktemp("hostile"))


def _ids(folder="F"):
    return [" ".join(argv).replace(folder, "F")[:70] for _, argv in hostile_cli.cases(folder, write=False)]


@pytest.mark.parametrize("index", range(len(hostile_cli.cases("/tmp/x", write=False))),
                         ids=_ids("/tmp/x"))
def test_malformed_invocation_is_one_line_status_2(folder, index):
    action, argv = hostile_cli.cases(folder)[index]
    status, out, err = hostile_cli.run_case(argv)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert status == 2, (argv, status, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert out == ""
    assert lines[0].startswith(f"granjax {action}: error: ") or lines[0].startswith("granjax: error:")


def test_twenty_per_action():
    counts = {}
    for action, _ in hostile_cli.cases("/tmp/x", write=False):
        counts[action] = counts.get(action, 0) + 1
    assert counts == {a: 20 for a in ("fit", "sweep", "simulate", "flow", "ramp", "bifurcation", "sensitivity")}


# The cases of issue 14, each with its message.
@pytest.mark.parametrize("argv, message", [
    (["fit", "missing.csv"], "No such file or directory: 'missing.csv'"),
    (["sweep", "--B", "0.5", "--plot", "/proc/x.png"], "--plot '/proc/x.png' cannot be written"),
    (["sweep", "--B", "0.5", "--seed", str(2**64)], "argument --seed: must be <= 9223372036854775807"),
    (["sweep", "--B", "1e-320"], "--B needs B > 0 (at least 2.23e-308), got B=1e-320."),
    (["fit", "data/seed_N3_simulated.csv", "--shake-time", "-60"], "argument --shake-time: must be > 0, got '-60'"),
    (["flow", "--B", "0.78", "--resolution", "100000"], "needs a finest lattice of 640,001,600,001 entries"),
    (["sweep", "--B", "0.5", "--rtol", "-1"], "argument --rtol: must be > 0, got '-1'"),
    (["sweep", "--B", "0.5", "--rtol", "nan"], "argument --rtol: expects a finite number, got 'nan'"),
    (["sweep", "--B", "0.5", "--atol", "inf"], "argument --atol: expects a finite number, got 'inf'"),
    (["sweep", "--B", "0.5", "--t-max", "0"], "argument --t-max: must be > 0, got '0'"),
    (["sweep", "--B", "0.5", "--t-max", "-5"], "argument --t-max: must be > 0, got '-5'"),
    (["sweep", "--B", "0.5", "--flux", "power", "--beta", "inf"], "argument --beta: expects a finite number"),
    (["ramp", "--B", "0.5:1.5", "--rate", "1e-3", "--threshold", "2"], "argument --threshold: must be <= 1"),
    (["simulate", "--boxes", "3", "--beads", "600", "--B", "inf", "--time", "1"], "argument --B: expects a finite number"),
    (["simulate", "--boxes", "3", "--beads", "600", "--B", "0.9", "--time", "1e12"], "more than --max-events"),
    (["simulate", "--boxes", "3", "--beads", "600", "--B", "0.9", "--time", "120", "--runs", "10000000"],
     "more than --max-events"),
    (["sweep", "--B", "1:2:100000000"], "--B asks for 100,000,000 values, more than --max-elements 4,000,000"),
    (["sweep", "--B", "1:2:3000000", "--start", "uniform,clustered"], "= 6,000,000 elements, more than --max-elements"),
    (["sweep", "--B", "0.5", "--start", ","], "--start needs at least one of uniform, clustered"),
    (["ramp", "--B", "0.5:1.5", "--rate", "-1e-3"], "--rate must be > 0, got '-1e-3'"),
    (["ramp", "--B", "0.5:1.5", "--rate", "1e-3", "--max-steps", "0"], "argument --max-steps: must be >= 1, got 0"),
    (["sweep", "--B", "0.5", "--plot", "/tmp"], "--plot '/tmp' is a folder"),
    (["sweep", "--B", "2_1"], "--B expects a number, got '2_1'"),
    (["bifurcation", "--B-range", "-1:2"], "--B-range needs B > 0, got B=-1.0."),
    (["fit", "data/seed_N3_simulated.csv", "--profile", "kappa,rate2"],
     "--profile 'kappa,rate2': ['rate2'] not among the free parameters ['kappa', 'beta', 'rate', 'spin_down']"),
    (["fit", "data/seed_N3_simulated.csv", "--flux", "eggers", "--profile", "beta"],
     "--profile 'beta': ['beta'] not among the free parameters ['kappa', 'rate', 'spin_down']"),
    (["fit", "data/seed_N3_simulated.csv", "--profile", ","], "--profile ',' names no parameter"),
])
def test_issue_cases(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert len(err.strip().splitlines()) == 1


def test_internal_failure_is_status_1_and_debug_shows_the_traceback(capsys, monkeypatch):
    from granjax._cli import sweep

    def broken(args):
        raise RuntimeError("a bug\nwith a second line")

    monkeypatch.setattr(sweep, "run", broken)
    from granjax._cli import build_parser  # noqa: F401 - the parser binds run at registration

    import granjax._cli as cli

    real = cli.build_parser

    def parser():
        p = real()
        for action in p._subparsers._group_actions[0].choices.values():
            if action.prog.endswith("sweep"):
                action.set_defaults(func=broken)
        return p

    monkeypatch.setattr(cli, "build_parser", parser)
    assert cli.main(["sweep", "--B", "0.5"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "granjax sweep: error: RuntimeError: a bug"
    assert "internal failure" in err[1] and "--debug" in err[1]
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["--debug", "sweep", "--B", "0.5"])


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_json_is_printed_before_the_plot_is_drawn(capsys, monkeypatch, tmp_path):
    # A plot that fails after the computation must not lose the JSON.
    import granjax.plots as gp

    def failing_save(*args, **kwargs):
        raise OSError(28, "No space left on device", str(tmp_path / "s.png"))

    monkeypatch.setattr(gp, "save", failing_save)
    status = main(["sweep", "--B", "0.5:1.5:3", "--json", "--plot", str(tmp_path / "s.png")])
    out, err = capsys.readouterr()
    assert status == 2 and "No space left on device" in err
    payload = json.loads(out)
    assert len(payload["B"]) == 3 and np.all(np.asarray(payload["converged"]))


def test_n2_row_topology_is_the_pair(tmp_path):
    # data/README.md: for two boxes pair, cyclic and row are the same single wall.
    import granjax as gj

    path = tmp_path / "row2.csv"
    path.write_text("frequency_hz,start,count_1,count_2,topology\n20,uniform,590,10,row\n30,uniform,300,300,row\n")
    ds = gj.load_counts(str(path))
    gj.inference.build_problem(ds)  # not refused


def test_counts_overflowing_int64_are_refused(tmp_path):
    import granjax as gj

    path = tmp_path / "big.csv"
    big = 2**63 - 1
    path.write_text(f"frequency_hz,start,count_1,count_2\n25,uniform,{big},{big}\n")
    with pytest.raises(gj.DataError, match="beyond the largest 64-bit integer"):
        gj.load_counts(str(path))
    path.write_text("frequency_hz,start,count_1,count_2\n2_1,uniform,300,300\n")
    with pytest.raises(gj.DataError, match="frequency must be a positive finite number"):
        gj.load_counts(str(path))
    path.write_text("frequency_hz,start,count_1,count_2\n21,uniform,1_0,300\n")
    with pytest.raises(gj.DataError, match="counts must be non-negative integers, got '1_0'"):
        gj.load_counts(str(path))


def test_fit_memory_is_bounded_before_allocation(tmp_path, capsys):
    rows = ["frequency_hz,start,count_1,count_2,count_3"] + [f"{20 + i % 10},uniform,200,200,200"
                                                             for i in range(100_000)]
    path = tmp_path / "big.csv"
    path.write_text("\n".join(rows) + "\n")
    assert main(["fit", str(path), "--json"]) == 2
    err = capsys.readouterr().err
    assert "100,000 runs with 6 starts would need about 83.8 GiB" in err and "--max-memory-gb" in err


@pytest.mark.slow
def test_sensitivity_without_a_fold_reports_nulls_and_why(capsys):
    # The pair's pitchfork has no fold: nulls, flags and the reason, exit 0 (an answer).
    assert main(["sensitivity", "--boxes", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["B_sn"] is None and out["converged"] == {"B_sn": False, "B_bif": True}
    assert out["B_bif"] == pytest.approx(1.0, abs=1e-12) and "no fold" in out["note"]


@pytest.mark.parametrize("sigma", [pytest.param("1e-4", marks=pytest.mark.slow), "1"])
def test_ramp_never_leaves_the_simplex_and_flags_missing_switches(capsys, sigma):
    assert main(["ramp", "--B", "0.5:1.5", "--rate", "1e-2", "--points", "201", "--perturbation", sigma,
                 "--json"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    for key in ("max_n_up", "max_n_down"):
        assert max(out[key]) <= 1.0 + 1e-9 and min(out[key]) >= 1 / 3 - 1e-9
    for leg in ("up", "down"):
        assert out[f"{leg}_switch_found"] == (out[f"{leg}_switch_B"] is not None)
    if not (out["up_switch_found"] and out["down_switch_found"]):
        assert "never crossed" in out["note"] and "never crossed" in captured.err


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_fast_ramp_null_switches_are_flagged(capsys):
    assert main(["ramp", "--B", "0.5:1.5", "--rate", "10", "--points", "51", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["up_switch_B"] is None and out["up_switch_found"] is False
    assert "slow the ramp" in out["note"]


def test_profile_option_names_free_parameters_or_none():
    # `fit --profile`: the names go to `fit(profile=...)` as given; none is no intervals;
    # absent, the fit's default (kappa and the law's free shape parameters).
    from granjax._cli.fit import profile_option

    free = ("kappa", "beta", "rate", "spin_down")
    assert profile_option(None, free) is None
    assert profile_option("none", free) == () and profile_option(" None ", free) == ()
    assert profile_option("beta, kappa", free) == ("beta", "kappa")
