"""Coverage of the fit's 95% intervals: simulate many datasets with known truth (exact
jump process, as for the shipped data: P = 600, N = 3 ring, both starts, 10 frequencies
x 3 repetitions, kappa = 625 Hz^2, A = 1/s, T = 120 s, t_off = 0.5 s), fit each, and count
how often the truth lies inside the reported intervals (profile and Wald ±1.96 s.e.).

    python experiments/fit_coverage.py [--seeds 20] [--starts 6] [--out FILE]

Writes experiments/output/fit_coverage.json; progress on stderr. The likelihood compiles
once (every dataset has the same shape), so each fit after the first costs only its run.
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
from granjax.stochastic import experiment  # noqa: E402

TRUTH = {"kappa": 625.0, "beta": 2.0, "rate": 1.0, "spin_down": 0.5}
FREQUENCIES = np.linspace(21.0, 33.0, 10)
REPETITIONS = 3
BEADS = 600
SHAKE_TIME_S = 120.0


def simulate(seed, *, law=None, kappa=TRUTH["kappa"], spin_down=TRUTH["spin_down"]):
    """One dataset of the design above from the exact jump process (the N = 3 ring), with
    Eggers' law at rate TRUTH["rate"] unless `law` is given."""
    law = gj.EggersFlux(A=TRUTH["rate"]) if law is None else law
    model = gj.GranularModel(gj.Topology.cyclic(3), law)
    fmap = gj.FrequencyMap(kappa=kappa, gamma=2.0)
    key = jax.random.key(seed)
    f, start, counts = [], [], []
    for name in ("uniform", "clustered"):
        key, sub = jax.random.split(key)
        c = np.asarray(experiment(model, BEADS, start=name, time=SHAKE_TIME_S, key=sub, runs=REPETITIONS,
                                  frequency=jnp.asarray(FREQUENCIES), frequency_map=fmap, spin_down=spin_down))
        for i, fi in enumerate(FREQUENCIES):
            for r in range(REPETITIONS):
                f.append(fi)
                start.append(name)
                counts.append(c[i, r])
    return gj.CountsDataset.from_arrays(frequency_hz=np.array(f), start=start, counts=np.array(counts),
                                        shake_time_s=np.full(len(f), SHAKE_TIME_S), topology="cyclic")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).resolve().parent / "output" / "fit_coverage.json"))
    args = parser.parse_args()
    rows = []
    t0 = time.perf_counter()
    for k in range(args.seeds):
        seed = args.first_seed + k
        dataset = simulate(seed)
        try:
            r = gj.fit(dataset, starts=args.starts, seed=seed, progress=False)
        except Exception as err:  # a failed fit is reported, not dropped
            rows.append({"seed": seed, "failed": f"{type(err).__name__}: {err}"})
            print(f"seed {seed}: fit FAILED: {err}", file=sys.stderr, flush=True)
            continue
        row = {"seed": seed, "loss": r.loss, "converged": r.converged, "non_identifiable": list(r.non_identifiable),
               "start_losses": list(r.starts_losses)}
        for name in ("kappa", "beta", "rate", "spin_down"):
            value, se = r.parameters[name], r.stderr.get(name, float("nan"))
            row[name] = value
            row[name + "_stderr"] = se
            row[name + "_wald_covers"] = bool(abs(value - TRUTH[name]) <= 1.959964 * se) if np.isfinite(se) else None
        for name, (lo, hi) in r.profile_intervals.items():
            row[name + "_profile"] = [lo, hi]
            row[name + "_profile_covers"] = bool(lo <= TRUTH[name] <= hi) if np.isfinite(lo) and np.isfinite(hi) else None
        rows.append(row)
        print(f"seed {seed}: kappa {row['kappa']:.1f} ± {row['kappa_stderr']:.1f}, beta {row['beta']:.3f} ± "
              f"{row['beta_stderr']:.3f}, profile covers kappa {row.get('kappa_profile_covers')}, beta "
              f"{row.get('beta_profile_covers')} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    failed = [r for r in rows if "failed" in r]
    rows_ok = [r for r in rows if "failed" not in r]

    def rate(key):
        vals = [r[key] for r in rows_ok if r.get(key) is not None]
        return {"covered": int(sum(vals)), "of": len(vals)}

    summary = {
        "truth": TRUTH, "seeds": args.seeds, "starts": args.starts, "wall_s": time.perf_counter() - t0,
        "failed_fits": len(failed),
        "kappa_relative_error": {"mean": float(np.mean([r["kappa"] / TRUTH["kappa"] - 1 for r in rows_ok])),
                                 "max_abs": float(np.max([abs(r["kappa"] / TRUTH["kappa"] - 1) for r in rows_ok]))},
        "beta_error": {"mean": float(np.mean([r["beta"] - TRUTH["beta"] for r in rows_ok])),
                       "max_abs": float(np.max([abs(r["beta"] - TRUTH["beta"]) for r in rows_ok]))},
        "within_targets": int(sum(abs(r["kappa"] / TRUTH["kappa"] - 1) < 0.05 and abs(r["beta"] - 2) < 0.15
                                  for r in rows_ok)),
        "coverage": {k: rate(k) for k in ("kappa_profile_covers", "beta_profile_covers", "kappa_wald_covers",
                                          "beta_wald_covers", "rate_wald_covers", "spin_down_wald_covers")},
        "runs": rows,
    }
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()
