"""Benchmark: fits with uncertainties from a cold start — the shipped 60-row ring of 3 and
a simulated ring of 4 with 90 runs (exact jump process, P = 600, both starts, 15
frequencies over the hysteresis band x 3 repetitions, spin-down on).

For each, reports the compile time of the likelihood (value and forward-mode gradient,
batched over starts: the one compiled function the fit uses, timed at its first call with
the fit's own batch shape) separately from the run time of the whole fit that then reuses
it (Adam over all starts, lockstep Newton finish, difference Hessian, profile intervals);
the cold fit is their sum. Baseline in the same process: one batched likelihood
evaluation, so each fit's cost is also given in evaluations. Run it in a fresh process:
"cold" means nothing compiled yet (the persistent cache is off here).

    python experiments/bench_fit.py [--starts 6] [--only ring3|ring4]

Targets (issue 12): ring of 3 under 60 s, ring of 4 with 90 runs under 90 s, cold, on 2 cores.
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax.inference import Evaluator, build_problem  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from fit_geometries import frequencies, simulate  # noqa: E402

TARGETS_S = {"ring3": 60.0, "ring4": 90.0}


def bench(name, dataset, topology, starts):
    t0 = time.perf_counter()
    problem = build_problem(dataset, topology=topology)
    load_s = time.perf_counter() - t0
    theta = jnp.asarray(problem.fixed)[jnp.array([problem.names.index(f) for f in problem.free])]
    # The fit's own program: `Evaluator(problem, batch=starts)` runs a batch of `starts`
    # rows as programs of ceil(starts / workers) rows, one per core. Its first call here is
    # the compile (plus one evaluation); the fit below then finds that program compiled
    # (same structure and shapes), so its time is the run, and compile + run is the cold fit.
    evaluate = Evaluator(problem, batch=starts)
    rows = evaluate.batch
    thetas = np.stack([np.asarray(theta)] * starts)
    t0 = time.perf_counter()
    evaluate(thetas)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(5):
        evaluate(thetas)
    evaluation_s = (time.perf_counter() - t0) / 5
    t0 = time.perf_counter()
    result = gj.fit(dataset, topology=topology, starts=starts, progress=False)
    run_s = time.perf_counter() - t0
    fit_s = compile_s + run_s
    report = {
        "geometry": name, "device": str(jax.devices()[0]), "runs": len(dataset), "starts": starts,
        "load_s": load_s, "compile_s": compile_s, "one_batched_evaluation_s": evaluation_s,
        "rows_per_program": rows, "fit_cold_s": fit_s, "fit_run_s": run_s,
        "fit_in_batched_evaluations": run_s / evaluation_s,
        "parameters": result.parameters, "stderr": result.stderr, "profile_intervals_95": result.profile_intervals,
        "converged": result.converged, "non_identifiable": list(result.non_identifiable),
    }
    print(json.dumps(report, indent=1, default=float))
    print(f"{name}: target < {TARGETS_S[name]:.0f} s cold with uncertainties; measured {fit_s:.1f} s "
          f"(compile {compile_s:.1f} s + run {run_s:.1f} s)", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--only", choices=sorted(TARGETS_S))
    args = parser.parse_args()
    if args.only in (None, "ring3"):
        bench("ring3", gj.load_counts(HERE.parent / "data" / "seed_N3_simulated.csv"), None, args.starts)
    if args.only in (None, "ring4"):
        ring4 = gj.Topology.cyclic(4)
        dataset = simulate(ring4, 4, repetitions=3, f=frequencies(ring4, count=15))
        bench("ring4", dataset, ring4, args.starts)


if __name__ == "__main__":
    main()
