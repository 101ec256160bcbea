"""Where the likelihood is misspecified: a per-condition score test at the truth.

If the model is right, every run's score at the true parameters has mean zero,
E[d log p(counts_i | theta) / d theta] = 0, whatever the run's condition. This script
simulates datasets with `fit_geometries.simulate` (exact jump process, P = 600, both
starts, spin-down on), evaluates each run's score at the truth (forward mode,
`run_log_likelihoods`, the fit's coordinates: log kappa, beta, log rate, sqrt spin_down)
and prints, per condition (frequency, start U/C), the mean score with its t statistic
over seeds x repetitions, and the condition's share of the variance of the dataset's
total beta score (what makes the intervals too narrow when it is heavy-tailed).

    python experiments/fit_score_test.py [--geometry row3_high] [--seeds 10] [--first-seed 100]
        [--kappa K] [--shake-time T] [--spin-down S]

`--kappa`, `--shake-time`, `--spin-down`: another protocol (the frequencies follow kappa,
`fit_geometries.frequencies`, or with `--coverage-design` `fit_coverage.py`'s), e.g.
`fit_coverage.py`'s "soft_short": --geometry ring3 --kappa 500 --shake-time 60
--coverage-design.
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fit_geometries as fg  # noqa: E402
from granjax.inference import build_problem, run_log_likelihoods, to_internal  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--geometry", default="row3_high", choices=sorted(fg.GEOMETRIES))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--kappa", type=float, default=fg.TRUTH["kappa"])
    parser.add_argument("--shake-time", type=float, default=fg.SHAKE_TIME_S)
    parser.add_argument("--spin-down", type=float, default=fg.TRUTH["spin_down"])
    parser.add_argument("--coverage-design", action="store_true",
                        help="fit_coverage.py's frequencies (B 0.57-1.42, scaled to --kappa) instead of "
                             "fit_geometries.py's band")
    args = parser.parse_args()
    topology = fg.GEOMETRIES[args.geometry]()
    truth = {**fg.TRUTH, "gamma": 2.0, "kappa": args.kappa, "spin_down": args.spin_down}
    score = jax.jit(jax.jacfwd(run_log_likelihoods))
    if args.coverage_design:
        import fit_coverage

        frequencies = fit_coverage.protocol_frequencies(args.kappa)
    else:
        frequencies = None  # fit_geometries.frequencies(topology, kappa)
    scores, keys, t0 = [], None, time.perf_counter()
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        dataset = fg.simulate(topology, seed, kappa=args.kappa, spin_down=args.spin_down,
                              shake_time_s=args.shake_time, f=frequencies)
        problem = build_problem(dataset, topology=topology)
        theta = jnp.array([to_internal(n, truth[n]) for n in problem.free])
        scores.append(np.asarray(score(theta, problem)))  # (runs, free)
        keys = list(zip(np.round(np.asarray(dataset.frequency_hz), 3),
                        ["C" if c else "U" for c in np.asarray(problem.clustered)]))
        print(f"seed {seed}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    S = np.stack(scores)  # (seeds, runs, free)
    free = problem.free
    beta = free.index("beta") if "beta" in free else 0
    total = S.sum(axis=1)
    print(f"{args.geometry}, {args.seeds} seeds; free {free}")
    print("dataset total score: mean", np.round(total.mean(0), 2), " sd", np.round(total.std(0, ddof=1), 2))
    print(f"{'f_hz':>8} {'st':>2} " + " ".join(f"{n:>16}" for n in free) + "  beta-var share")
    for c in sorted(set(keys)):
        idx = [i for i, k in enumerate(keys) if k == c]
        x = S[:, idx, :].reshape(-1, len(free))
        m, se = x.mean(0), x.std(0, ddof=1) / np.sqrt(len(x))
        share = S[:, idx, beta].sum(1).var(ddof=1) / total[:, beta].var(ddof=1)
        print(f"{c[0]:>8} {c[1]:>2} " + " ".join(f"{mm:+8.3f} {_t_statistic(mm, ss)}" for mm, ss in zip(m, se))
              + f"  {share:6.2f}")


def _t_statistic(mean, se):
    # Where every run of a condition gave the same counts (a cluster that holds every bead)
    # the score is the same in each and its standard error is rounding: a t statistic
    # would be meaningless (it printed as 1e300), so "t=const" instead.
    if not se > 1e-9 * max(abs(mean), 1e-12):
        return "t=const"
    return f"t={mean / se:+5.1f}"


if __name__ == "__main__":
    main()
