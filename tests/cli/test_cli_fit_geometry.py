"""`granjax fit` on rows, rings and unequal walls: the geometry options and their errors
(each one line naming the bad value, exit status 2, before any numerical work)."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
import hostile_cli  # noqa: E402


def _csv(tmp_path, name, header, rows):
    path = tmp_path / name
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return str(path)


@pytest.fixture
def files(tmp_path):
    row3 = _csv(tmp_path, "row3.csv", "frequency_hz,start,count_1,count_2,count_3,topology",
                ["25,uniform,200,200,200,row", "25,clustered,580,10,10,row"])
    plain4 = _csv(tmp_path, "ring4.csv", "frequency_hz,start,count_1,count_2,count_3,count_4",
                  ["25,uniform,150,150,150,150", "25,clustered,540,20,20,20"])
    nine = _csv(tmp_path, "nine.csv", "frequency_hz,start," + ",".join(f"count_{k}" for k in range(1, 10)),
                ["25,uniform," + ",".join(["100"] * 9)])
    return {"row3": row3, "ring4": plain4, "nine": nine}


@pytest.mark.parametrize("key, extra, message", [
    ("row3", ["--walls", "1,1.2,1"], "--walls '1,1.2,1' gives 3 height(s) but the row of N=3 has 2 wall(s) "
                                     "(1|2, 2|3); give one height per wall"),
    ("row3", ["--walls", "1,0"], "--walls '1,0': wall height '0' is not a positive number"),
    ("row3", ["--walls", "1,-2"], "--walls '1,-2': wall height '-2' is not a positive number"),
    ("row3", ["--walls", "1,high"], "--walls expects a number, got 'high'"),
    ("ring4", ["--walls", "1,1,1"], "--walls '1,1,1' gives 3 height(s) but the cyclic of N=4 has 4 wall(s) "
                                    "(1|2, 2|3, 3|4, 4|1)"),
    ("row3", ["--topology", "cyclic"], "says topology 'row' in its `topology` column, but the fit was asked for "
                                       "'cyclic'; drop one of the two"),
    ("nine", [], "`fit` supports rings and rows of N = 2..8 boxes"),
    ("ring4", ["--topology", "star"], "argument --topology: invalid choice: 'star'"),
])
def test_geometry_errors_are_one_line(files, key, extra, message):
    line = hostile_cli.one_line_error(["fit", files[key], *extra])
    assert message in line, line


@pytest.mark.slow(seconds=160)
def test_fit_with_unequal_walls_end_to_end(tmp_path):
    # A row of 3 whose second wall is 20% higher, simulated by the exact jump process: the
    # fit runs on those walls, reports them, and flags the transitions it cannot compute
    # for unequal walls as null instead of failing after the fit.
    import json

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "experiments"))
    from fit_geometries import GEOMETRIES, simulate

    topology = GEOMETRIES["row3_high"]()
    path = tmp_path / "row3_high.csv"
    from granjax.inference import write_counts

    write_counts(path, simulate(topology, 5, repetitions=2))
    status, out, err = hostile_cli.run_case(["fit", str(path), "--walls", "1,1.2", "--starts", "2", "--json",
                                             "--quiet"])
    assert status == 0, err
    payload = json.loads(out)
    assert payload["topology"] == "row" and payload["wall_factors"] == [1.0, 1.2]
    assert payload["B_bif"] is None and payload["transitions_converged"]["B_bif"] is False
    assert abs(payload["parameters"]["kappa"]["value"] / 625 - 1) < 0.1
