"""`granjax flow` and `granjax ramp`: JSON content, plots, and error messages."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax._cli import main


def run_json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_flow_json_and_plot(capsys, tmp_path):
    png = tmp_path / "flow.png"
    out = run_json(capsys, ["flow", "--boxes", "3", "--B", "0.78", "--resolution", "8", "--refine", "2",
                            "--json", "--plot", str(png)])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    model = gj.GranularModel(gj.Topology.cyclic(3))
    assert len(out["equilibria"]) == 7
    for e in out["equilibria"]:
        n = jnp.asarray(e["n"])
        # Each reported equilibrium is a root, and its label matches eigenvalues computed here.
        assert float(jnp.max(jnp.abs(model.vector_field(n, 0.78)))) < 1e-10
        J = np.asarray(jax.jacfwd(model.vector_field)(n, 0.78))
        Q = gj.model.tangent_basis(3)
        eig = np.sort(np.linalg.eigvals(Q.T @ J @ Q).real)
        np.testing.assert_allclose(np.sort(e["eigenvalues"]), eig, atol=1e-12)
        assert e["stable"] == bool(np.all(eig < 0))
        assert e["stability"] == ("stable" if e["stable"] else "saddle (1 unstable)")
    fractions = out["basin_fraction"]
    assert set(fractions) == {"uniform", "peak_box_1", "peak_box_2", "peak_box_3"}
    assert sum(fractions.values()) == pytest.approx(1.0, abs=1e-12)
    # Same numbers as the library call with the same lattice.
    direct = gj.phase_plane.basin_map(model, 0.78, resolution=8, refine=2)
    assert fractions["uniform"] == pytest.approx(direct.fractions[0], abs=1e-12)
    # The separatrix area is the library's, and lies within the coarse lattice's own
    # error bound (the area of its still-mixed cells).
    sep = out["uniform_basin_fraction_separatrices"]
    assert sep == pytest.approx(float(gj.phase_plane.uniform_basin_separatrices(model, 0.78).fraction), rel=1e-12)
    assert abs(sep - fractions["uniform"]) < out["basin_unresolved_area"]


@pytest.mark.slow
def test_flow_row_topology(capsys):
    out = run_json(capsys, ["flow", "--boxes", "3", "--topology", "row", "--B", "0.72",
                            "--resolution", "6", "--refine", "0", "--json"])
    assert out["topology"] == "row" and out["basin_fraction"] == {"uniform": pytest.approx(1.0)}
    assert len(out["equilibria"]) == 1


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_ramp_json_and_plot(capsys, tmp_path):
    png = tmp_path / "ramp.png"
    out = run_json(capsys, ["ramp", "--boxes", "3", "--B", "0.5:1.5", "--rate", "1e-3", "--points", "1001",
                            "--json", "--plot", str(png)])
    assert png.read_bytes()[:4] == b"\x89PNG"
    model = gj.GranularModel(gj.Topology.cyclic(3))
    direct = gj.ramp(model, 0.5, 1.5, 1e-3, points=1001)
    assert out["up_switch_B"] == pytest.approx(float(direct.up_switch_B), rel=1e-12)
    assert out["down_switch_B"] == pytest.approx(float(direct.down_switch_B), rel=1e-12)
    B_sn = float(gj.phase_plane.symmetry_line_fold(model)[1])
    assert out["up_switch_B"] > 1.0 > B_sn > out["down_switch_B"]


@pytest.mark.parametrize("argv, message", [
    (["flow", "--boxes", "4", "--B", "0.8"], "flow diagrams need --boxes 3 (the triangle), got --boxes 4"),
    (["flow", "--B", "-0.2"], "--B needs B > 0, got B=-0.2."),
    (["flow", "--B", "0.8", "--resolution", "0"], "argument --resolution: must be >= 1, got 0"),
    (["ramp", "--B", "0.5:1.5", "--rate", "0"], "--rate must be > 0, got '0'"),
    (["ramp", "--B", "1.5", "--rate", "1e-3"], "--B expects START:STOP, got '1.5'"),
    (["ramp", "--B", "0:1.5", "--rate", "1e-3"], "--B needs B > 0, got B=0.0."),
    (["ramp", "--B", "1.5:0.5", "--rate", "1e-3"], "--B needs STOP > START"),
])
def test_cli_errors(capsys, argv, message):
    assert main(argv) == 2
    assert message in capsys.readouterr().err
