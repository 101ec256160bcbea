"""Malformed command lines, 20 per action: each must end in one line on stderr naming the
bad value, exit status 2, no traceback and nothing on stdout.

Run as a script (`python tests/cli/hostile_cli.py`) it prints the table; tests/cli/test_cli_hostile.py
asserts every row. Each case fails before any numerical work, so the whole table runs in
seconds in-process.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile


def _files(folder, write=True):
    """Small malformed CSVs in `folder` (written unless `write` is false); returns their paths by name."""
    rows = {
        "wrong_columns.csv": "freq,start,count_1,count_2\n25,uniform,300,300\n",
        "negative.csv": "frequency_hz,start,count_1,count_2\n25,uniform,-3,603\n",
        "noninteger.csv": "frequency_hz,start,count_1,count_2\n25,uniform,300.5,299.5\n",
        "underscore.csv": "frequency_hz,start,count_1,count_2\n2_1,uniform,300,300\n",
        "beads.csv": "frequency_hz,start,count_1,count_2,beads\n25,uniform,300,300,601\n",
        "overflow.csv": ("frequency_hz,start,count_1,count_2\n"
                         "25,uniform,9223372036854775807,9223372036854775807\n"),
        "start.csv": "frequency_hz,start,count_1,count_2\n25,dots,300,300\n",
        "empty.csv": "",
        "header_only.csv": "frequency_hz,start,count_1,count_2\n",
        "zero_freq.csv": "frequency_hz,start,count_1,count_2\n0,uniform,300,300\n",
        "topology.csv": "frequency_hz,start,count_1,count_2,count_3,topology\n25,uniform,200,200,200,star\n",
    }
    paths = {}
    for name, text in rows.items():
        path = os.path.join(folder, name)
        if write:
            with open(path, "w") as f:
                f.write(text)
        paths[name] = path
    return paths


def cases(folder, write=True):
    """(action, argv) for every malformed invocation; `write=False` only names the files
    (for test ids at collection, before any folder exists)."""
    f = _files(folder, write)
    missing = os.path.join(folder, "missing.csv")
    no_dir = os.path.join(folder, "no", "such", "x.png")
    shipped = "data/seed_N3_simulated.csv"
    table = {
        "fit": [
            [missing], [folder], [f["wrong_columns.csv"]], [f["negative.csv"]], [f["noninteger.csv"]],
            [f["underscore.csv"]], [f["beads.csv"]], [f["overflow.csv"]], [f["start.csv"]], [f["empty.csv"]],
            [f["header_only.csv"]], [f["zero_freq.csv"]], [f["topology.csv"]],
            [shipped, "--shake-time", "-60"], [shipped, "--starts", "0"], [shipped, "--seed", "-1"],
            [shipped, "--free", "kappa,width"], [shipped, "--plot", no_dir], [shipped, "--plot", folder],
            [shipped, "--flux", "nonexistent_module:Law"],
        ],
        "sweep": [
            ["--B", "0"], ["--B", "-1"], ["--B", "1e-320"], ["--B", "inf"], ["--B", "nan"], ["--B", "2_1"],
            ["--B", "1:2:0"], ["--B", "2:1:10"], ["--B", "1:2:1e8"], ["--B", "1:2:100000000"],
            ["--B", "0.5", "--start", ","], ["--B", "0.5", "--start", "peaked"], ["--B", "0.5", "--rtol", "-1"],
            ["--B", "0.5", "--atol", "inf"], ["--B", "0.5", "--t-max", "0"], ["--B", "0.5", "--seed", str(2**70)],
            ["--B", "0.5", "--boxes", "1"], ["--B", "0.5", "--topology", "star"],
            ["--B", "0.5", "--flux", "power", "--beta", "inf"], ["--B", "0.5", "--plot", no_dir],
        ],
        "simulate": [
            ["--beads", "0", "--B", "0.9", "--time", "1"], ["--beads", "6.5", "--B", "0.9", "--time", "1"],
            ["--beads", "600", "--time", "1"], ["--beads", "600", "--B", "0.9", "--frequency", "25", "--time", "1"],
            ["--beads", "600", "--B", "-0.9", "--time", "1"], ["--beads", "600", "--B", "inf", "--time", "1"],
            ["--beads", "600", "--B", "1e-320", "--time", "1"], ["--beads", "600", "--frequency", "25", "--time", "1"],
            ["--beads", "600", "--frequency", "0", "--kappa", "625", "--time", "1"],
            ["--beads", "600", "--frequency", "1e-300", "--kappa", "625", "--time", "1"],
            ["--beads", "600", "--B", "0.9", "--time", "-1"], ["--beads", "600", "--B", "0.9", "--time", "1e12"],
            ["--beads", "600", "--B", "0.9", "--time", "120", "--runs", "10000000"],
            ["--beads", "600", "--B", "0.9", "--time", "1", "--runs", "0"],
            ["--beads", "600", "--B", "0.9", "--time", "1", "--seed", str(2**64)],
            ["--beads", "600", "--B", "0.9", "--time", "1", "--start", "peaked"],
            ["--beads", "600", "--B", "0.9", "--time", "1", "--rate", "-1e-3"],
            ["--beads", "600", "--B", "0.9", "--time", "1", "--spin-down", "-2"],
            ["--beads", "600", "--B", "0.9", "--time", "1", "--method", "fast"],
            ["--beads", "600", "--B", "0.9", "--time", "1", "--plot", no_dir],
        ],
        "flow": [
            ["--B", "0"], ["--B", "-0.2"], ["--B", "inf"], ["--B", "x"], ["--B", "1e-320"], ["--B", "0.78", "--boxes", "4"],
            ["--B", "0.78", "--resolution", "0"], ["--B", "0.78", "--resolution", "100000"],
            ["--B", "0.78", "--refine", "-1"], ["--B", "0.78", "--refine", "50"], ["--B", "0.78", "--resolution", "1.5"],
            ["--B", "0.78", "--topology", "star"], ["--B", "0.78", "--flux", "power", "--alpha", "0"],
            ["--B", "0.78", "--flux", "eggers", "--beta", "2"], ["--B", "0.78", "--plot", no_dir],
            ["--B", "0.78", "--plot", folder], ["--B", "0.78", "--plot", os.path.join(folder, "noext")],
            ["--B", "0.78", "--max-lattice", "0"], ["--B", "0.78", "--resolution", "3000"], [],
        ],
        "ramp": [
            ["--B", "0.5:1.5", "--rate", "0"], ["--B", "0.5:1.5", "--rate", "-1e-3"], ["--B", "1.5", "--rate", "1e-3"],
            ["--B", "0:1.5", "--rate", "1e-3"], ["--B", "1.5:0.5", "--rate", "1e-3"], ["--B", "0.5:inf", "--rate", "1e-3"],
            ["--B", "0.5:1.5", "--rate", "nan"], ["--B", "0.5:1.5", "--rate", "1e-3", "--threshold", "2"],
            ["--B", "0.5:1.5", "--rate", "1e-3", "--threshold", "0.2"],
            ["--B", "0.5:1.5", "--rate", "1e-3", "--perturbation", "-1"],
            ["--B", "0.5:1.5", "--rate", "1e-3", "--max-steps", "0"], ["--B", "0.5:1.5", "--rate", "1e-3", "--points", "2"],
            ["--B", "0.5:1.5", "--rate", "1e-3", "--boxes", "0"], ["--B", "0.5:1.5", "--rate", "1e-3", "--topology", "x"],
            ["--B", "0.5:1.5", "--rate", "1e-3", "--plot", no_dir], ["--B", "0.5:1.5", "--rate", "1e-3", "--plot", folder],
            ["--B", "0.5:1.5"], ["--rate", "1e-3"], ["--B", "a:b", "--rate", "1e-3"], ["--B", "0.5:1.5", "--rate", "1_0"],
        ],
        "bifurcation": [
            ["--B-range", "1.0"], ["--B-range", "0:2"], ["--B-range", "-1:2"], ["--B-range", "2:1"],
            ["--B-range", "1e-320:2"], ["--B-range", "0.1:inf"], ["--B-range", "a:b"], ["--max-points", "0"],
            ["--max-points", "5"], ["--ds-max", "0"], ["--ds-max", "-0.1"], ["--ds-max", "nan"], ["--boxes", "1"],
            ["--boxes", "1000"], ["--topology", "star"], ["--flux", "bad"], ["--flux", "power", "--beta", "-2"],
            ["--alpha", "2"], ["--plot", no_dir], ["--plot", folder],
        ],
        "sensitivity": [
            ["--boxes", "1"], ["--boxes", "x"], ["--boxes", "1000"], ["--topology", "star"], ["--flux", "bad"],
            ["--flux", "power", "--alpha", "0"], ["--flux", "power", "--alpha", "-1"], ["--flux", "power", "--beta", "inf"],
            ["--flux", "power", "--beta", "nan"], ["--flux", "power", "--beta", "2_2"], ["--alpha", "2"], ["--beta", "2"],
            ["--plot", no_dir], ["--plot", folder], ["--plot", os.path.join(folder, "noext")],
            ["--plot", "/proc/x.png"], ["--boxes", "3", "--topology", "pair"], ["--boxes", "-3"],
            ["--flux", "power", "--alpha", ""], ["--unknown-option"],
        ],
    }
    return [(action, [action, *argv]) for action, rows in table.items() for argv in rows]


def run_case(argv):
    """(status, stdout, stderr) of `granjax ARGV` run in-process."""
    from granjax._cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = main(argv)
        except SystemExit as done:  # would be a defect: main() never exits
            status = f"SystemExit({done.code})"
    return status, out.getvalue(), err.getvalue()


def one_line_error(argv):
    """The single stderr line of `granjax ARGV` run in-process, after asserting what every
    user error must give: exit status 2, nothing on stdout, one line, no traceback, and the
    prefix `granjax ACTION: error: `."""
    status, out, err = run_case(argv)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert status == 2 and out == "" and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"granjax {argv[0]}: error: "), lines[0]
    return lines[0]


def main():
    with tempfile.TemporaryDirectory() as folder:
        rows = [(action, argv, *run_case(argv)) for action, argv in cases(folder)]
    counts = {}
    print(f"{'action':12s} {'status':>6s}  message")
    for action, argv, status, out, err in rows:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        ok = status == 2 and len(lines) == 1 and "Traceback" not in err and not out
        counts.setdefault(action, [0, 0])[0 if ok else 1] += 1
        print(f"{action:12s} {status!s:>6s}  {'ok ' if ok else 'BAD'} {' '.join(argv[1:])[:60]!r}: "
              f"{lines[0][:110] if lines else '(nothing on stderr)'}")
    print()
    print(f"{'action':12s} {'clean':>6s} {'bad':>4s}")
    for action, (good, bad) in counts.items():
        print(f"{action:12s} {good:6d} {bad:4d}")
    return 0 if all(bad == 0 for _, bad in counts.values()) else 1


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.exit(main())
