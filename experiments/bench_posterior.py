"""Benchmark: the NUTS posterior of the shipped ring-of-3 dataset (4 chains x 1000 draws
after 300 warm-up steps by default) and a design of 10 runs, from a cold start.

Reports separately: the maximum-likelihood fit that places the chains, the compile of the
warm-up and of the sampling programs (ahead of time), warm-up and sampling run times, the
derived quantities, and the design. Baseline in the same process: one evaluation of the
log density's value and gradient for one chain ("sequential" chains, the CPU default) or
for all chains at once ("vectorized"): the sampler's unit of work, so the sampling time is
also given in units of it.

    python experiments/bench_posterior.py [--draws 1000] [--chains 4] [--warmup 300] [--no-design]
        [--baseline-mass-matrix diagonal]

`--baseline-mass-matrix diagonal` first samples with blackjax's window adaptation (the
warm-up before 2026-12-25) from the same fit and seed, and reports the default warm-up's
times and leapfrog steps as ratios against it.

Targets (issue 16): 4 chains x 1000 draws under 300 s including compile; a design of 10
runs under 60 s; on 2 cores.
"""

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402

import granjax as gj  # noqa: E402
from granjax.inference import build_problem, design_runs, negative_log_likelihood, sample_posterior  # noqa: E402

SHIPPED = "data/seed_N3_simulated.csv"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--no-design", action="store_true")
    parser.add_argument("--chain-method", choices=("sequential", "vectorized"), default=None)
    parser.add_argument("--baseline-mass-matrix", choices=("diagonal",), default=None)
    args = parser.parse_args()
    ds = gj.load_counts(SHIPPED)
    baseline = None
    fit_result = None
    if args.baseline_mass_matrix:
        # One fit for both runs (as sample_posterior's own on a CPU: 2 starts, no profiles).
        t0 = time.perf_counter()
        fit_result = gj.fit(ds, starts=2, profile=(), progress=False)
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        base = sample_posterior(ds, chains=args.chains, draws=args.draws, warmup=args.warmup, fit_result=fit_result,
                                chain_method=args.chain_method, mass_matrix=args.baseline_mass_matrix, check=False)
        baseline = {"total_s": time.perf_counter() - t0, **_run_summary(base)}
    t_start = time.perf_counter()
    post = sample_posterior(ds, chains=args.chains, draws=args.draws, warmup=args.warmup, fit_result=fit_result,
                            chain_method=args.chain_method, check=False)
    method = post.diagnostics["chain_method"]
    total_s = time.perf_counter() - t_start
    # Baseline: the value and gradient the sampler needs per leapfrog step (one chain's,
    # or the chains' batch).
    problem = build_problem(ds)
    thetas = jnp.asarray(post.flat_theta()[: args.chains if method == "vectorized" else 1])
    batched = jax.jit(jax.vmap(jax.value_and_grad(negative_log_likelihood), in_axes=(0, None)))
    jax.block_until_ready(batched(thetas, problem))
    t0 = time.perf_counter()
    for _ in range(5):
        out = batched(thetas + 1e-3, problem)
    jax.block_until_ready(out)
    evaluation_s = (time.perf_counter() - t0) / 5
    # The target includes the fit: where it was shared with the baseline, add its time.
    with_fit_s = total_s + (fit_s if baseline is not None else 0.0)
    report = {
        "dataset": SHIPPED, "chains": args.chains, "draws": args.draws, "warmup": args.warmup,
        "total_s": total_s, **_run_summary(post),
        "chain_method": method, "unit_gradient_s": evaluation_s,
        "sampling_in_units": post.timings["sampling_s"] / evaluation_s, "passed": post.passed,
        "target_s": 300.0, "within_target": with_fit_s < 300.0,
    }
    if baseline is not None:
        # (total_s here is without the shared fit, fit_s.)
        report["fit_s"] = fit_s
        report["baseline"] = baseline
        report["ratio_to_baseline"] = {k: report[k] / baseline[k] for k in ("warmup_s", "sampling_s", "total_s",
                                                                               "mean_leapfrog_steps")}
    if not args.no_design and post.passed:
        t0 = time.perf_counter()
        design = design_runs(post, runs=10, target="beta")
        report["design_s"] = time.perf_counter() - t0
        report["design_target_s"] = 60.0
        report["design_expected_sd_beta"] = design.expected_sd["beta"]
    print(json.dumps(report, indent=1))


def _run_summary(post):
    """A posterior run's timings and the sampler diagnostics both runs report."""
    d = post.diagnostics
    return {**{k: post.timings[k] for k in sorted(post.timings)},
            **{k: d[k] for k in ("mean_leapfrog_steps", "r_hat_max", "ess_min", "divergences", "mass_matrix",
                                 "step_size")}}


if __name__ == "__main__":
    main()
