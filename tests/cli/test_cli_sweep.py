import json
import os
import subprocess
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
import hostile_cli  # noqa: E402


def granjax(*args, check=True):
    done = subprocess.run([sys.executable, "-m", "granjax", *args], capture_output=True, text=True, timeout=300)
    if check:
        assert done.returncode == 0, done.stderr
    return done


@pytest.mark.slow  # 9 s of compiling: keeps the default suite under 5 minutes
def test_sweep_json_keys_and_physics(tmp_path):
    plot = tmp_path / "sweep.png"
    out = granjax("sweep", "--boxes", "3", "--topology", "cyclic", "--B", "0.6:1.4:5",
                  "--start", "uniform,clustered", "--json", "--plot", str(plot))
    data = json.loads(out.stdout)
    for key in ("B", "final", "stable", "converged", "start", "status"):
        assert key in data
    assert data["B"] == pytest.approx([0.6, 0.8, 1.0, 1.2, 1.4] * 2)
    assert len(data["final"]) == 10 and all(len(s) == 3 for s in data["final"])
    assert all(data["converged"]) and all(data["stable"])
    peaks = [max(s) for s in data["final"]]
    # Uniform start: uniform below B = 1, clustered above. Clustered start at B = 0.8: still clustered.
    assert peaks[0] == pytest.approx(1 / 3, abs=1e-10) and peaks[4] > 0.9
    assert peaks[6] > 0.85
    assert plot.stat().st_size > 10_000


@pytest.mark.slow
def test_single_B_value_and_power_flux():
    data = json.loads(granjax("sweep", "--boxes", "2", "--B", "1.5", "--start", "clustered",
                              "--flux", "power", "--alpha", "2", "--beta", "2", "--json").stdout)
    assert data["B"] == [1.5] and data["stable"] == [True]
    assert max(data["final"][0]) > 0.9


@pytest.mark.parametrize(
    "args, message",
    [
        (["--B", "1:0:5"], "--B needs STOP > START, got '1:0:5'"),
        (["--B", "0.5:1.5:x"], "--B COUNT must be an integer, got 'x'"),
        (["--B", "0.5:1.5:0"], "--B COUNT must be >= 1"),
        (["--B", "a"], "--B expects a number, got 'a'"),
        (["--B", "0.5:1:2:3"], "--B expects a number or START:STOP:COUNT"),
        (["--B", "-1"], "--B needs B > 0, got B=-1.0."),
        (["--B", "1", "--boxes", "1"], "argument --boxes: must be >= 2, got 1"),
        (["--B", "1", "--topology", "star"], "unknown topology 'star'"),
        (["--B", "1", "--start", "peaked"], "--start 'peaked' is unknown"),
        (["--B", "1", "--alpha", "2"], "--alpha/--beta need --flux power"),
    ],
)
def test_bad_arguments_are_named(args, message):
    # In-process (each case fails before any numerical work; a new process costs ~2.5 s
    # of imports); one case from the shell below.
    line = hostile_cli.one_line_error(["sweep", *args])
    assert message in line, line


def test_a_bad_argument_from_the_shell_exits_with_status_2():
    done = granjax("sweep", "--B", "-1", check=False)
    assert done.returncode == 2 and done.stdout == ""
    assert "--B needs B > 0, got B=-1.0." in done.stderr and "Traceback" not in done.stderr


@pytest.mark.slow
def test_a_ring_of_six_swept_past_B_bif_rests_or_says_why():
    # Issue 14: `sweep --boxes 6 --B 0.2:3:120` flagged 86 of 120 elements "time limit
    # reached" (t_max was 1e7): single clusters whose empty boxes drain like 1/t. With the
    # default t_max (1e9) they rest; what still moves at t_max is several clusters that
    # exchange beads over near-empty boxes (a coarsening slower than any practical t_max),
    # and the summary says so for each such element.
    import numpy as np

    out = granjax("sweep", "--boxes", "6", "--topology", "cyclic", "--B", "0.2:3:120", "--json")
    data = json.loads(out.stdout)
    status, final = np.array(data["status"]), np.array(data["final"])
    assert (status == "steady").sum() >= 100
    assert set(status) <= {"steady", "time limit reached"}
    np.testing.assert_allclose(final.sum(axis=1), 1.0, atol=1e-12)
    assert (final >= 0).all()
    steady = status == "steady"
    B = np.array(data["B"])
    # Uniform below B_bif = 1, one cluster (> 0.99 of the beads) above it.
    np.testing.assert_allclose(final[steady & (B < 1)], 1 / 6, atol=1e-10)
    assert (final[steady & (B > 1)].max(axis=1) > 0.99).all()
    several = (~steady) & ((final > 2 / 6).sum(axis=1) >= 2)
    assert several.sum() >= 1
    assert f"{(~steady).sum()} of 120 elements did not reach a stable equilibrium" in out.stderr
    assert f"of those, {several.sum()} hold several clusters" in out.stderr and "metastable" in out.stderr
