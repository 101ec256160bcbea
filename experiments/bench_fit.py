"""Benchmark: fit the shipped 60-row N = 3 dataset with uncertainties, from a cold start.

Reports the compile time of the likelihood (value and forward-mode gradient, batched
over starts: the one compiled function the fit uses) separately from the run time of the
whole fit (Adam over all starts, lockstep Newton finish, difference Hessian, profile
intervals). Baseline in the same process: one batched likelihood evaluation, so the
fit's cost is also given in evaluations.

    python experiments/bench_fit.py [--starts 6]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402

import granjax as gj  # noqa: E402
from granjax._inference._fit import _batched_value_and_grad, build_problem  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--data", default=str(pathlib.Path(__file__).resolve().parent.parent
                                              / "data" / "seed_N3_simulated.csv"))
    args = parser.parse_args()
    t0 = time.perf_counter()
    dataset = gj.load_counts(args.data)
    problem = build_problem(dataset)
    load_s = time.perf_counter() - t0
    theta = jnp.asarray(problem.fixed)[jnp.array([problem.names.index(f) for f in problem.free])]
    t0 = time.perf_counter()
    thetas = jnp.stack([theta] * args.starts)
    jax.block_until_ready(_batched_value_and_grad(thetas, problem))  # compiles (and caches)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(10):
        out = _batched_value_and_grad(thetas, problem)
    jax.block_until_ready(out)
    evaluation_s = (time.perf_counter() - t0) / 10
    t0 = time.perf_counter()
    result = gj.fit(dataset, starts=args.starts, progress=False)
    fit_s = time.perf_counter() - t0
    report = {
        "device": str(jax.devices()[0]), "runs": len(dataset), "starts": args.starts,
        "load_s": load_s, "compile_s": compile_s, "fit_run_s": fit_s,
        "total_cold_s": load_s + compile_s + fit_s,
        "one_batched_evaluation_s": evaluation_s, "fit_in_batched_evaluations": fit_s / evaluation_s,
        "start_losses": list(result.starts_losses),
        "kappa": result.parameters["kappa"], "beta": result.parameters["beta"],
        "stderr": result.stderr, "profile_intervals_95": result.profile_intervals,
        "converged": result.converged, "non_identifiable": list(result.non_identifiable),
    }
    print(json.dumps(report, indent=1))
    print(f"target: < 60 s cold with uncertainties; measured {report['total_cold_s']:.1f} s "
          f"(compile {compile_s:.1f} s + fit {fit_s:.1f} s)")


if __name__ == "__main__":
    main()
