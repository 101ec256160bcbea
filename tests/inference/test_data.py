"""Counts CSV loader/validator (granjax._inference._data): round trips, every bad-input rule, jit/vmap."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import CountsDataset, DataError, Topology, load_counts
from granjax.inference import write_counts


HEADER3 = "run,frequency_hz,start,count_1,count_2,count_3,n_boxes,topology,amplitude_mm,shake_time_s,operator,note"
ROWS3 = [
    "r1,11.0,uniform,200,200,200,3,cyclic,6.5,60,ab,first",
    "r2,9.5,uniform,300,290,10,3,cyclic,6.5,60,ab,",
    "r3,8.0,clustered,600,0,0,3,cyclic,6.5,,cd,\"comma, inside\"",
    "r4,7.25,clustered,5,590,5,3,cyclic,6.5,120,cd,last",
]


def write(tmp_path, text, name="data.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def good_file(tmp_path, rows=None, header=HEADER3, name="data.csv"):
    rows = ROWS3 if rows is None else rows
    return write(tmp_path, "\n".join([header, *rows]) + "\n", name)


def loc(path, row, column):
    """The start of an error message as a regex: file, row, line and column."""
    return re.escape(f"{path}, row {row} (line {row + 1}), column '{column}'")


def replace_cell(rows, row, column, value, header=HEADER3):
    """Copy of `rows` with the cell of 1-based data row `row` in `column` replaced."""
    j = header.split(",").index(column)
    out = list(rows)
    cells = out[row - 1].split(",")
    cells[j] = value
    out[row - 1] = ",".join(cells)
    return out


# ---------------------------------------------------------------- good input


def test_load_good_file(tmp_path):
    path = good_file(tmp_path)
    ds = load_counts(path)
    assert ds.n_boxes == 3 and ds.n_runs == 4 and len(ds) == 4
    assert ds.frequency_hz.dtype == jnp.float64
    assert ds.counts.dtype == jnp.int64
    np.testing.assert_array_equal(ds.frequency_hz, [11.0, 9.5, 8.0, 7.25])
    np.testing.assert_array_equal(ds.counts, [[200, 200, 200], [300, 290, 10], [600, 0, 0], [5, 590, 5]])
    np.testing.assert_array_equal(ds.start_clustered, [False, False, True, True])
    assert ds.start == ("uniform", "uniform", "clustered", "clustered")
    np.testing.assert_array_equal(ds.total, [600] * 4)
    np.testing.assert_array_equal(ds.amplitude_mm, [6.5] * 4)
    np.testing.assert_array_equal(ds.shake_time_s, [60.0, 60.0, np.nan, 120.0])
    assert ds.runs == ("r1", "r2", "r3", "r4")
    assert ds.topology == "cyclic"
    assert ds.beads is None
    assert ds.lines == (2, 3, 4, 5)
    assert ds.source == str(path)
    assert ds.columns == tuple(HEADER3.split(","))
    assert ds.extra_columns == {
        "operator": ("ab", "ab", "cd", "cd"),
        "note": ("first", "", "comma, inside", "last"),
    }
    topo = ds.make_topology()
    assert isinstance(topo, Topology) and topo.name == "cyclic" and topo.n_boxes == 3
    hash(ds.extra), hash(ds.columns), hash(ds.runs)  # static metadata is hashable


def test_minimal_file_and_number_forms(tmp_path):
    # integral floats count as integers; whitespace around cells is ignored; beads column
    # allows different bead numbers per row; empty lines are skipped but lines are counted.
    text = "frequency_hz,start,count_1,count_2,beads\n12,uniform,300.0, 300,600\n\n1e1,clustered,1E2,0,100\n"
    path = write(tmp_path, text)
    ds = load_counts(path)
    np.testing.assert_array_equal(ds.counts, [[300, 300], [100, 0]])
    np.testing.assert_array_equal(ds.frequency_hz, [12.0, 10.0])
    assert ds.beads == (600, 100)
    assert ds.lines == (2, 4)
    assert ds.topology is None and ds.runs is None and ds.extra == ()
    assert np.all(np.isnan(np.asarray(ds.shake_time_s)))
    assert np.all(np.isnan(np.asarray(ds.amplitude_mm)))


def test_round_trip(tmp_path):
    ds = load_counts(good_file(tmp_path))
    out = tmp_path / "copy.csv"
    write_counts(out, ds)
    back = load_counts(out)
    for name in ("frequency_hz", "counts", "start_clustered", "amplitude_mm", "shake_time_s", "total"):
        a, b = np.asarray(getattr(ds, name)), np.asarray(getattr(back, name))
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert back.columns == ds.columns
    assert back.extra == ds.extra
    assert back.extra_columns["note"][2] == "comma, inside"
    assert (back.runs, back.topology, back.n_boxes, back.beads) == (ds.runs, ds.topology, ds.n_boxes, ds.beads)
    # a second write gives the same text
    out2 = tmp_path / "copy2.csv"
    write_counts(out2, back)
    assert out2.read_text() == out.read_text()


def test_round_trip_from_arrays_exact_floats(tmp_path):
    rng = np.random.default_rng(0)
    f = rng.uniform(5, 20, size=7)  # arbitrary binary floats must survive the text form
    c1 = rng.integers(0, 601, size=7)
    counts = np.stack([c1, 600 - c1], axis=1)
    shake = np.where(np.arange(7) % 2 == 0, rng.uniform(10, 100, size=7), np.nan)
    ds = CountsDataset.from_arrays(
        f,
        rng.integers(0, 2, size=7).astype(bool),
        counts,
        run=[f"run{i}" for i in range(7)],
        topology="pair",
        shake_time_s=shake,
        beads=[600] * 7,
        extra={"remark": [f"x{i}" for i in range(7)]},
        source="synthetic",
    )
    assert ds.source == "synthetic" and ds.topology == "pair"
    path = tmp_path / "arrays.csv"
    write_counts(path, ds)
    back = load_counts(path)
    np.testing.assert_array_equal(back.frequency_hz, f)
    np.testing.assert_array_equal(back.counts, counts)
    np.testing.assert_array_equal(back.shake_time_s, shake)
    np.testing.assert_array_equal(back.start_clustered, ds.start_clustered)
    assert back.extra_columns == {"remark": tuple(f"x{i}" for i in range(7))}
    assert back.beads == (600,) * 7


# ----------------------------------------------------------------- bad input


def test_empty_and_header_only(tmp_path):
    p = write(tmp_path, "", "empty.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}: the file is empty")):
        load_counts(p)
    p = write(tmp_path, "\n\n", "blank.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}: the file is empty")):
        load_counts(p)
    p = write(tmp_path, HEADER3 + "\n", "header.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}: has a header but no data rows")):
        load_counts(p)


@pytest.mark.parametrize("column", ["frequency_hz", "start", "count_1"])
def test_missing_required_column(tmp_path, column):
    cols = HEADER3.split(",")
    j = cols.index(column)
    header = ",".join(c for c in cols if c != column)
    rows = [",".join(c for k, c in enumerate(r.split(",")) if k != j) for r in ROWS3[:2]]
    p = good_file(tmp_path, rows, header)
    want = "count_1" if column == "count_1" else column
    with pytest.raises(DataError, match=re.escape(f"{p}, line 1 (header), column '{want}': missing")):
        load_counts(p)


def test_count_column_gap(tmp_path):
    p = write(tmp_path, "frequency_hz,start,count_1,count_3\n10,uniform,300,300\n")
    with pytest.raises(DataError, match=re.escape(f"{p}, line 1 (header), column 'count_2': missing count column")):
        load_counts(p)


@pytest.mark.parametrize("name", ["count_0", "count_01", "count_x"])
def test_bad_count_column_name(tmp_path, name):
    p = write(tmp_path, f"frequency_hz,start,count_1,count_2,{name}\n10,uniform,300,300,0\n")
    with pytest.raises(DataError, match=re.escape(f"column '{name}': names starting with 'count_' are reserved")):
        load_counts(p)


def test_single_count_column(tmp_path):
    p = write(tmp_path, "frequency_hz,start,count_1\n10,uniform,600\n")
    with pytest.raises(DataError, match=re.escape(f"{p}: needs at least two count columns")):
        load_counts(p)


def test_duplicate_column(tmp_path):
    p = write(tmp_path, "frequency_hz,start,count_1,count_2,start\n10,uniform,300,300,uniform\n")
    with pytest.raises(DataError, match=re.escape(f"{p}, line 1 (header), column 'start': appears twice")):
        load_counts(p)


@pytest.mark.parametrize(
    "column, value, message",
    [
        ("count_2", "-3", "counts must be non-negative integers, got '-3'"),
        ("count_2", "12.5", "counts must be non-negative integers, got '12.5'"),
        ("count_3", "ten", "counts must be non-negative integers, got 'ten'"),
        ("count_1", "nan", "counts must be non-negative integers, got 'nan'"),
        ("count_2", "", "blank cell; counts are required"),
        ("frequency_hz", "0", "frequency must be a positive finite number (Hz), got '0'"),
        ("frequency_hz", "-9.5", "frequency must be a positive finite number (Hz), got '-9.5'"),
        ("frequency_hz", "inf", "frequency must be a positive finite number (Hz), got 'inf'"),
        ("frequency_hz", "", "blank cell; every run needs its shaking frequency"),
        ("start", "random", "unknown start 'random'"),
        ("start", "Uniform", "unknown start 'Uniform'"),
        ("start", "", "blank cell; write 'uniform'"),
        ("n_boxes", "2", "n_boxes is 2 but the file has 3 count columns"),
        ("n_boxes", "", "blank cell"),
        ("n_boxes", "three", "n_boxes must be a positive integer, got 'three'"),
        ("topology", "ring", "unknown topology 'ring'"),
        ("topology", "pair", "topology 'pair' has 2 boxes but the file has N=3"),
        ("topology", "row", "topology 'row' differs from 'cyclic' in row 1; one file holds a single topology"),
        ("amplitude_mm", "-6.5", "amplitude (mm) must be a positive finite number, got '-6.5'"),
        ("amplitude_mm", "0", "amplitude (mm) must be a positive finite number, got '0'"),
        ("shake_time_s", "0", "shake time (s) must be a positive finite number, got '0'"),
        ("shake_time_s", "soon", "shake time (s) must be a positive finite number, got 'soon'"),
    ],
)
def test_bad_cell(tmp_path, column, value, message):
    rows = replace_cell(ROWS3, 3, column, value)
    p = good_file(tmp_path, rows)
    with pytest.raises(DataError, match=loc(p, 3, column) + ": " + re.escape(message)):
        load_counts(p)


def test_spec_message_form(tmp_path):
    # the exact message form of the issue: file, row, line, column, rule, value as written
    rows = [f"{10 + i},uniform,300,300" for i in range(6)] + ["16,uniform,603,-3"]
    p = write(tmp_path, "\n".join(["frequency_hz,start,count_1,count_2", *rows]) + "\n", "data.csv")
    with pytest.raises(DataError) as info:
        load_counts(p)
    assert str(info.value) == f"{p}, row 7 (line 8), column 'count_2': counts must be non-negative integers, got '-3'."
    assert isinstance(info.value, ValueError)


def test_beads_disagree(tmp_path):
    header = HEADER3 + ",beads"
    rows = [r + ",600" for r in ROWS3]
    rows[1] = rows[1][: -len("600")] + "601"
    p = good_file(tmp_path, rows, header)
    with pytest.raises(DataError, match=loc(p, 2, "beads") + re.escape(": beads is 601 but the counts sum to 600 (300 + 290 + 10)")):
        load_counts(p)
    rows[1] = rows[1][: -len("601")]
    p = good_file(tmp_path, rows, header, "blank_beads.csv")
    with pytest.raises(DataError, match=loc(p, 2, "beads") + ": blank cell"):
        load_counts(p)


def test_totals_differ_without_beads(tmp_path):
    rows = replace_cell(ROWS3, 3, "count_3", "1")  # 601 beads in row 3, 600 elsewhere
    p = good_file(tmp_path, rows)
    msg = re.escape(f"{p}, row 3 (line 4), column 'count_1'..'count_3': the counts sum to 601 but rows 1, 2, 4 sum to 600")
    with pytest.raises(DataError, match=msg + ".*miscounted row"):
        load_counts(p)
    # the reference is the most common total, so a miscounted first row is the one named
    rows = replace_cell(ROWS3, 1, "count_1", "199")
    p = good_file(tmp_path, rows, name="first.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}, row 1 (line 2), column 'count_1'..'count_3': the counts sum to 599")):
        load_counts(p)


def test_zero_total(tmp_path):
    p = write(tmp_path, "frequency_hz,start,count_1,count_2\n10,uniform,0,0\n")
    with pytest.raises(DataError, match=re.escape(f"{p}, row 1 (line 2), column 'count_1'..'count_2': the counts sum to 0")):
        load_counts(p)


def test_mixed_n_in_one_file(tmp_path):
    # an N=2 run in an N=3 file: its count_3 cell is blank, and its n_boxes says 2
    header = "frequency_hz,start,count_1,count_2,count_3"
    p = write(tmp_path, f"{header}\n10,uniform,200,200,200\n10,uniform,300,300,\n")
    with pytest.raises(DataError, match=re.escape(f"{p}, row 2 (line 3), column 'count_3': blank cell") + ".*one N per file"):
        load_counts(p)
    p = write(tmp_path, f"{header},n_boxes\n10,uniform,200,200,200,3\n10,uniform,300,300,0,2\n", "nbox.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}, row 2 (line 3), column 'n_boxes': n_boxes is 2") + ".*mixed N"):
        load_counts(p)


def test_ragged_rows(tmp_path):
    p = write(tmp_path, "frequency_hz,start,count_1,count_2\n10,uniform,300,300\n11,uniform,300,300,7\n")
    with pytest.raises(DataError, match=re.escape(f"{p}, row 2 (line 3): has 5 cells but the header has 4 columns")):
        load_counts(p)
    p = write(tmp_path, "frequency_hz,start,count_1,count_2\n10,uniform,300\n", "short.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}, row 1 (line 2): has 3 cells")):
        load_counts(p)


def test_line_numbers_count_empty_lines(tmp_path):
    p = write(tmp_path, "frequency_hz,start,count_1,count_2\n10,uniform,300,300\n\n\n11,uniform,300,x\n")
    with pytest.raises(DataError, match=re.escape(f"{p}, row 2 (line 5), column 'count_2'")):
        load_counts(p)


def test_from_arrays_messages_name_argument():
    f = [10.0, 11.0, 12.0]
    s = ["uniform", "uniform", "clustered"]
    c = np.array([[300, 300], [300, 300], [600, 0]])
    ok = CountsDataset.from_arrays(f, s, c)
    assert ok.columns == ("frequency_hz", "start", "count_1", "count_2")
    where = "CountsDataset.from_arrays"
    bad = c.copy()
    bad[2, 1] = -3
    with pytest.raises(DataError, match=re.escape(f"{where}(counts=...), row 3 (counts[2, 1]), column 'count_2': counts must be non-negative integers, got -3")):
        CountsDataset.from_arrays(f, s, bad)
    with pytest.raises(DataError, match=re.escape(f"{where}(counts=...), row 2 (counts[1, 0]), column 'count_1': counts must be non-negative integers, got 299.5")):
        CountsDataset.from_arrays(f, s, np.array([[300, 300], [299.5, 300.5], [600, 0]]))
    with pytest.raises(DataError, match=re.escape(f"{where}(frequency_hz=...), row 2 (frequency_hz[1]), column 'frequency_hz': frequency must be a positive")):
        CountsDataset.from_arrays([10.0, -1.0, 12.0], s, c)
    with pytest.raises(DataError, match=re.escape(f"{where}(start=...), row 1 (start[0]), column 'start': unknown start 'dots'")):
        CountsDataset.from_arrays(f, ["dots", "uniform", "clustered"], c)
    with pytest.raises(DataError, match=re.escape(f"{where}(beads=...), row 3 (beads[2]), column 'beads': beads is 599")):
        CountsDataset.from_arrays(f, s, c, beads=[600, 600, 599])
    with pytest.raises(DataError, match=re.escape(f"{where}(shake_time_s=...), row 1 (shake_time_s[0]), column 'shake_time_s'")):
        CountsDataset.from_arrays(f, s, c, shake_time_s=[-1.0, 2.0, 3.0])
    with pytest.raises(DataError, match=re.escape(f"{where}(topology=...), row 1 (topology[0]), column 'topology': unknown topology 'ring'")):
        CountsDataset.from_arrays(f, s, c, topology="ring")
    with pytest.raises(DataError, match=re.escape(f"{where}(n_boxes=...), row 1 (n_boxes[0]), column 'n_boxes': n_boxes is 3")):
        CountsDataset.from_arrays(f, s, c, n_boxes=3)
    with pytest.raises(DataError, match=re.escape(f"{where}(counts=...), row 3 (counts[2]), column 'count_1'..'count_2': the counts sum to 601")):
        CountsDataset.from_arrays(f, s, np.array([[300, 300], [300, 300], [601, 0]]))
    with pytest.raises(DataError, match=re.escape(f"{where}: `start` has 2 entries but `counts` has 3 rows")):
        CountsDataset.from_arrays(f, s[:2], c)
    with pytest.raises(DataError, match=re.escape(f"{where}: `counts` must have shape (M, N)")):
        CountsDataset.from_arrays(f, s, c[:, 0])
    with pytest.raises(DataError, match=re.escape(f"{where}: no runs")):
        CountsDataset.from_arrays([], [], np.zeros((0, 2), dtype=int))
    with pytest.raises(DataError, match=re.escape(f"{where}: `extra` column 'beads' clashes")):
        CountsDataset.from_arrays(f, s, c, extra={"beads": [1, 2, 3]})
    # booleans are accepted for start (True = clustered)
    b = CountsDataset.from_arrays(f, [False, False, True], c)
    np.testing.assert_array_equal(b.start_clustered, ok.start_clustered)


def test_needs_x64(tmp_path, monkeypatch):
    import granjax._inference._data as data

    def refuse(where):
        raise TypeError(f"`{where}` needs float64 but jax_enable_x64 is off")

    monkeypatch.setattr(data, "require_x64", refuse)
    with pytest.raises(TypeError, match="load_counts"):
        load_counts(good_file(tmp_path))
    with pytest.raises(TypeError, match="from_arrays"):
        CountsDataset.from_arrays([10.0], ["uniform"], [[300, 300]])


# ----------------------------------------------------------------- jit / vmap


def test_jit_largest_fraction(tmp_path):
    ds = load_counts(good_file(tmp_path))

    @jax.jit
    def largest(d):
        return jnp.max(d.counts / d.total[:, None], axis=1)

    counts = np.array([[200, 200, 200], [300, 290, 10], [600, 0, 0], [5, 590, 5]])
    expected = counts.max(axis=1) / counts.sum(axis=1)
    np.testing.assert_allclose(largest(ds), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(jax.jit(lambda d: d.largest_fraction)(ds), expected, rtol=0, atol=1e-15)
    # a jitted function that uses the start codes and NaN-marked shake times
    mean_clustered = jax.jit(lambda d: jnp.sum(jnp.where(d.start_clustered, d.largest_fraction, 0.0)) / jnp.sum(d.start_clustered))
    np.testing.assert_allclose(mean_clustered(ds), expected[2:].mean(), rtol=1e-15)
    n_timed = jax.jit(lambda d: jnp.sum(~jnp.isnan(d.shake_time_s)))(ds)
    assert int(n_timed) == 3
    # the static metadata rides along: partitioning keeps it out of the leaves
    arrays, static = eqx.partition(ds, eqx.is_array)
    assert len(jax.tree_util.tree_leaves(arrays)) == 7  # six per-run arrays and start_box
    assert eqx.combine(arrays, static).runs == ds.runs


def test_vmap_over_runs(tmp_path):
    ds = load_counts(good_file(tmp_path))

    def per_run(d):
        assert d.counts.shape == (3,)  # one run inside vmap
        return jnp.max(d.counts) / d.total, jnp.where(d.start_clustered, d.frequency_hz, -d.frequency_hz)

    frac, signed = jax.jit(jax.vmap(per_run))(ds)
    counts = np.asarray(ds.counts)
    np.testing.assert_allclose(frac, counts.max(1) / counts.sum(1), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(signed, [-11.0, -9.5, 8.0, 7.25])


def test_select_and_leafwise_indexing(tmp_path):
    ds = load_counts(good_file(tmp_path))
    sub = ds.select(np.array([False, True, False, True]))
    assert sub.n_runs == 2
    np.testing.assert_array_equal(sub.counts, np.asarray(ds.counts)[[1, 3]])
    assert sub.runs == ("r2", "r4") and sub.lines == (3, 5)
    assert sub.extra_columns == {"operator": ("ab", "cd"), "note": ("", "last")}
    assert ds[2].runs == ("r3",) and ds[2].counts.shape == (1, 3)
    assert ds[1:3].runs == ("r2", "r3")
    assert ds[[3, 0]].runs == ("r4", "r1")
    np.testing.assert_array_equal(ds[[3, 0]].frequency_hz, [7.25, 11.0])
    with pytest.raises(IndexError, match="boolean mask"):
        ds.select(np.array([True, False]))
    # the subset writes and reloads
    out = tmp_path / "sub.csv"
    write_counts(out, sub)
    again = load_counts(out)
    assert again.runs == ("r2", "r4")
    np.testing.assert_array_equal(again.counts, sub.counts)
    # leaf-wise indexing under jit (traced index) touches only the arrays
    row = jax.jit(lambda d, i: jax.tree.map(lambda x: x[i], d))(ds, 2)
    np.testing.assert_array_equal(row.counts, [600, 0, 0])
    assert bool(row.start_clustered) and float(row.frequency_hz) == 8.0
    with pytest.raises(ValueError, match="was it vmapped or indexed leaf-wise"):
        write_counts(tmp_path / "row.csv", row)


def test_file_level_problems(tmp_path):
    p = write(tmp_path, 'frequency_hz,start,count_1,count_2\n10,"unif"orm,300,300\n', "quote.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}, line 2: malformed CSV")):
        load_counts(p)
    p = tmp_path / "latin1.csv"
    p.write_bytes(b"frequency_hz,start,count_1,count_2,note\n10,uniform,300,300,\xe9\n")
    with pytest.raises(DataError, match=re.escape(f"{p}: not UTF-8 text")):
        load_counts(p)
    p = write(tmp_path, "\nfrequency_hz,start,count_1,count_2\n10,uniform,300,300\n", "late_header.csv")
    with pytest.raises(DataError, match=re.escape(f"{p}, line 2: the header must be line 1")):
        load_counts(p)
    # a byte-order mark (spreadsheet export) and spaces around names are accepted
    p = tmp_path / "bom.csv"
    p.write_bytes(b"\xef\xbb\xbffrequency_hz, start ,count_1,count_2\n10,uniform,300,300\n")
    assert load_counts(p).columns == ("frequency_hz", "start", "count_1", "count_2")


def test_readme_example_loads(tmp_path):
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "data" / "README.md").read_text()
    block = re.search(r"```csv\n(.*?)```", readme, re.S).group(1)
    ds = load_counts(write(tmp_path, block, "example.csv"))
    assert ds.n_boxes == 3 and ds.n_runs == 4 and ds.topology == "cyclic"
    np.testing.assert_array_equal(ds.total, [600] * 4)
    assert ds.extra_columns["note"][3] == "time not noted, see log"
    assert np.isnan(float(ds.shake_time_s[3])) and bool(ds.start_clustered[3])


# ---------------------------------------------------------------- start_box

HEADER_SB = "frequency_hz,start,count_1,count_2,count_3,topology,start_box"
ROWS_SB = ["20.0,clustered,580,10,10,row,1", "20.0,clustered,10,580,10,row,2", "20.0,clustered,500,50,50,row,",
           "21.0,uniform,200,200,200,row,"]


def test_start_box_column_round_trips(tmp_path):
    path = good_file(tmp_path, ROWS_SB, HEADER_SB)
    ds = load_counts(path)
    np.testing.assert_array_equal(ds.start_box, [0, 1, -1, -1])  # 0-based; -1 = not recorded / uniform
    assert ds.select([1, 2]).start_box.tolist() == [1, -1]
    out = tmp_path / "copy.csv"
    write_counts(out, ds)
    assert out.read_text().splitlines()[1:] == ROWS_SB
    arrays = CountsDataset.from_arrays(frequency_hz=[20.0, 21.0], start=["clustered", "uniform"],
                                       counts=[[580, 10, 10], [200, 200, 200]], start_box=[3, None])
    assert arrays.start_box.tolist() == [2, -1]
    # Without the column every run's start box is unknown.
    assert load_counts(good_file(tmp_path, name="plain.csv")).start_box.tolist() == [-1, -1, -1, -1]


@pytest.mark.parametrize("row, value, message", [
    (1, "0", "start_box must be a box number 1..3 (1-based), got '0'"),
    (1, "4", "start_box must be a box number 1..3 (1-based), got '4'"),
    (1, "1.5", "start_box must be a box number 1..3 (1-based), got '1.5'"),
    (1, "end", "start_box must be a box number 1..3 (1-based), got 'end'"),
    (4, "2", "start_box is 2 but the run started uniform; start_box names the box a clustered start was "
             "filled in (leave it blank for uniform starts)"),
])
def test_bad_start_box(tmp_path, row, value, message):
    path = good_file(tmp_path, replace_cell(ROWS_SB, row, "start_box", value, HEADER_SB), HEADER_SB)
    with pytest.raises(DataError, match=loc(path, row, "start_box") + ": " + re.escape(message)):
        load_counts(path)
