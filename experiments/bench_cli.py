"""Benchmark: every command as a physicist meets it — a new process, first with an empty
cache folder, then repeated — beside `python -c "import jax"` (the floor) and, for the
sweep, a scipy solve_ivp loop over the same 4096 B values, all in one run.

    python experiments/bench_cli.py [--repeats 2] [--skip-fit] [--skip-scipy]

Prints a table of wall times (s) and the ratios the issue asks for. Each command runs with
GRANJAX_CACHE_DIR pointing at a fresh folder for its first call, then the same folder.
"""

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time


ROOT = pathlib.Path(__file__).resolve().parent.parent
COMMANDS = {
    "sweep": ["sweep", "--boxes", "3", "--topology", "cyclic", "--B", "0.5:1.5:4096", "--start", "uniform", "--json"],
    "flow": ["flow", "--boxes", "3", "--B", "0.78", "--json"],
    "bifurcation": ["bifurcation", "--boxes", "3", "--json"],
    "sensitivity": ["sensitivity", "--boxes", "3", "--flux", "power", "--alpha", "2", "--beta", "2.2", "--json"],
    "simulate": ["simulate", "--boxes", "3", "--beads", "600", "--B", "0.9", "--time", "120", "--runs", "1000", "--json"],
    "fit": ["fit", "data/seed_N3_simulated.csv", "--json", "--quiet"],
}
TARGETS = {  # (empty cache, repeated) in seconds, from the issue; None: no target
    "flow": (10.0, 3.0), "bifurcation": (8.0, 2.0), "sensitivity": (8.0, 2.0),
    "simulate": (None, 4.0), "fit": (45.0, 30.0),
}


def timed(argv, env):
    t0 = time.perf_counter()
    done = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode not in (0, 1):
        raise SystemExit(f"{' '.join(argv)} failed ({done.returncode}): {done.stderr[-400:]}")
    return wall, done.stdout


def scipy_loop_seconds(count=4096):
    sys.path.insert(0, str(ROOT / "experiments"))
    import numpy as np

    from bench_sweep import scipy_settle

    B = np.linspace(0.5, 1.5, count)
    n0 = np.array([1 / 3 + 1e-6, 1 / 3 - 5e-7, 1 / 3 - 5e-7])
    t0 = time.perf_counter()
    for b in B:
        scipy_settle(float(b), n0, rtol=1e-8, atol=1e-10, steady_tol=1e-7, t_max=1e7)
    return time.perf_counter() - t0


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--skip-fit", action="store_true")
    parser.add_argument("--skip-scipy", action="store_true")
    parser.add_argument("--only", default=None, help="comma-separated command names")
    args = parser.parse_args()
    names = [n for n in COMMANDS if (args.only is None or n in args.only.split(","))
             and not (args.skip_fit and n == "fit")]
    base = {k: v for k, v in os.environ.items() if k != "GRANJAX_CACHE_DIR"}
    floor = statistics.median(timed([sys.executable, "-c", "import jax"], base)[0] for _ in range(3))
    rows = {}
    for name in names:
        with tempfile.TemporaryDirectory() as cache:
            env = {**base, "GRANJAX_CACHE_DIR": cache}
            argv = [sys.executable, "-m", "granjax", *COMMANDS[name]]
            first, out_first = timed(argv, env)
            again = []
            for _ in range(args.repeats):
                wall, out = timed(argv, env)
                again.append(wall)
                if name != "simulate" and out != out_first:
                    print(f"warning: {name}: repeated output differs from the first", file=sys.stderr)
        rows[name] = (first, min(again), max(again))
        print(f"{name:12s} empty cache {first:6.2f} s   repeated {min(again):6.2f}-{max(again):6.2f} s",
              flush=True)
    scipy_s = None if args.skip_scipy or "sweep" not in rows else scipy_loop_seconds()
    print()
    print(f"python -c 'import jax': {floor:.2f} s (the floor)")
    print(f"{'command':12s} {'empty':>7s} {'repeat':>7s} {'target':>13s}  {'x floor':>7s}")
    report = {"import_jax_s": floor, "commands": {}}
    for name, (first, lo, hi) in rows.items():
        target = TARGETS.get(name)
        tt = "" if not target else f"{target[0] or '-'}/{target[1]}"
        print(f"{name:12s} {first:7.2f} {lo:7.2f} {tt:>13s}  {lo / floor:7.2f}")
        report["commands"][name] = {"empty_cache_s": first, "repeated_min_s": lo, "repeated_max_s": hi}
    if scipy_s is not None:
        first, lo, _ = rows["sweep"]
        print(f"\nscipy solve_ivp loop, 4096 B: {scipy_s:.1f} s; sweep empty cache {scipy_s / first:.1f}x "
              f"faster (target 5x), repeated {scipy_s / lo:.1f}x (target 10x)")
        report["scipy_loop_s"] = scipy_s
    out = ROOT / "experiments" / "output"
    out.mkdir(exist_ok=True)
    (out / "bench_cli.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
