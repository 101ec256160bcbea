"""`granjax simulate` end to end: JSON fields, reproducibility, frequency drive, plots, errors."""

import json
import subprocess
import sys

import pytest


def granjax(*args, check=True):
    """End to end, in a fresh process (as a user runs it)."""
    done = subprocess.run([sys.executable, "-m", "granjax", "simulate", *args],
                          capture_output=True, text=True, timeout=300)
    if check:
        assert done.returncode == 0, done.stderr
    return done


def in_process(capsys, *args):
    """The same entry point in this process: no interpreter start-up, compiled kernels reused."""
    from granjax._cli import main

    code = main(["simulate", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


BASE = ["--boxes", "3", "--beads", "30", "--time", "3", "--runs", "16"]


def test_json_counts_are_conserved_and_reproducible(tmp_path, capsys):
    plot = tmp_path / "hist.png"
    a = json.loads(granjax(*BASE, "--B", "0.9", "--seed", "4", "--json", "--plot", str(plot)).stdout)
    b = json.loads(in_process(capsys, *BASE, "--B", "0.9", "--seed", "4", "--json")[1])
    c = json.loads(in_process(capsys, *BASE, "--B", "0.9", "--seed", "5", "--json")[1])
    assert len(a["counts"]) == 16 and all(len(r) == 3 for r in a["counts"])
    assert all(isinstance(x, int) and x >= 0 for r in a["counts"] for x in r)
    assert all(sum(r) == 30 for r in a["counts"])
    assert a["counts"] == b["counts"] and a["counts"] != c["counts"]
    assert plot.stat().st_size > 5_000


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_frequency_with_kappa_equals_B_and_spin_down_and_record(tmp_path, capsys):
    # kappa / f^gamma = 360 / 20^2 = 0.9.
    f = json.loads(in_process(capsys, *BASE, "--frequency", "20", "--kappa", "360", "--spin-down", "2", "--json")[1])
    b = json.loads(in_process(capsys, *BASE, "--B", "0.9", "--spin-down", "2", "--json")[1])
    assert f["B"] == pytest.approx(0.9) and f["counts"] == b["counts"]
    plot = tmp_path / "runs.png"
    r = json.loads(in_process(capsys, *BASE, "--B", "0.9", "--start", "clustered", "--record", "5", "--json",
                              "--plot", str(plot))[1])
    assert len(r["trajectories"]) == 16 and len(r["trajectories"][0]) == 5
    assert plot.stat().st_size > 5_000


@pytest.mark.parametrize("args, message", [
    (["--beads", "0", "--B", "1", "--time", "1"], "argument --beads: must be >= 1, got 0"),
    (["--boxes", "1", "--beads", "5", "--B", "1", "--time", "1"], "argument --boxes: must be >= 2, got 1"),
    (["--beads", "5", "--B", "1", "--time", "-1"], "argument --time: must be >= 0, got '-1'"),
    (["--beads", "5", "--B", "1", "--time", "1", "--rate", "-2"], "argument --rate: must be > 0, got '-2'"),
    (["--beads", "5", "--B", "1", "--time", "1", "--start", "peaked"], "--start 'peaked' is unknown"),
    (["--beads", "5", "--B", "-1", "--time", "1"], "argument --B: must be > 0"),
    (["--beads", "5", "--time", "1"], "give exactly one of --B or --frequency"),
    (["--beads", "5", "--frequency", "20", "--time", "1"], "--frequency needs --kappa"),
    (["--beads", "5", "--B", "1", "--time", "1", "--runs", "0"], "argument --runs: must be >= 1, got 0"),
])
def test_bad_arguments_are_named(args, message, capsys):
    code, _, err = in_process(capsys, *args)
    assert code == 2
    assert message in err
