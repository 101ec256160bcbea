"""Coverage of the fit's 95% intervals: simulate many datasets with known truth (exact
jump process, as for the shipped data: P = 600, N = 3 ring, both starts, 10 frequencies
x 3 repetitions, kappa = 625 Hz^2, A = 1/s, T = 120 s, t_off = 0.5 s), fit each, and count
how often the truth lies inside the reported intervals (profile, and Wald ±1.96 s.e. with the
curvature's and with the robust, sandwich, standard error).

    python experiments/fit_coverage.py [--seeds 20] [--starts 6] [--out FILE]
    python experiments/fit_coverage.py --protocols all [--seeds 20]

`--protocols` runs other protocols (`PROTOCOLS`: kappa 500-5000 Hz^2, shaking times
60-300 s, spin-down times 0.5-3 s; issue 12's "uncertainties that hold across
protocols") with the same design in B: the frequencies are the shipped ones scaled by
sqrt(kappa / 625), so every protocol spans B = 0.57-1.42 (the ring of 3's hysteresis
band 0.73-1 and a little beyond). It prints one coverage table per protocol and writes
experiments/output/fit_coverage_protocols.json.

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
# name: (kappa in Hz^2, shaking time in s, spin-down time t_off in s); "shipped" first.
PROTOCOLS = {
    "shipped": (625.0, 120.0, 0.5),
    "soft_short": (500.0, 60.0, 0.5),
    "slow_stop": (625.0, 120.0, 3.0),
    "stiff_long": (5000.0, 300.0, 1.5),
    "stiff_short_slow_stop": (5000.0, 60.0, 3.0),
    "mid_long_slow_stop": (2000.0, 300.0, 3.0),
}


def covers(interval, truth):
    """Whether the interval (lo, hi) holds the truth; None where it is not finite."""
    lo, hi = interval
    return bool(lo <= truth <= hi) if np.isfinite(lo) and np.isfinite(hi) else None


def protocol_frequencies(kappa):
    """The shipped frequencies scaled to `kappa`: the same B = kappa/f^2 at every run."""
    return FREQUENCIES * np.sqrt(kappa / TRUTH["kappa"])


def simulate(seed, *, law=None, kappa=TRUTH["kappa"], spin_down=TRUTH["spin_down"], shake_time_s=SHAKE_TIME_S,
             frequencies=FREQUENCIES):
    """One dataset of the design above from the exact jump process (the N = 3 ring), with
    Eggers' law at rate TRUTH["rate"] unless `law` is given."""
    law = gj.EggersFlux(A=TRUTH["rate"]) if law is None else law
    model = gj.GranularModel(gj.Topology.cyclic(3), law)
    fmap = gj.FrequencyMap(kappa=kappa, gamma=2.0)
    key = jax.random.key(seed)
    f, start, counts = [], [], []
    for name in ("uniform", "clustered"):
        key, sub = jax.random.split(key)
        c = np.asarray(experiment(model, BEADS, start=name, time=shake_time_s, key=sub, runs=REPETITIONS,
                                  frequency=jnp.asarray(frequencies), frequency_map=fmap, spin_down=spin_down))
        for i, fi in enumerate(frequencies):
            for r in range(REPETITIONS):
                f.append(fi)
                start.append(name)
                counts.append(c[i, r])
    return gj.CountsDataset.from_arrays(frequency_hz=np.array(f), start=start, counts=np.array(counts),
                                        shake_time_s=np.full(len(f), shake_time_s), topology="cyclic")


def coverage(seeds, first_seed, starts, *, kappa=TRUTH["kappa"], shake_time_s=SHAKE_TIME_S,
             spin_down=TRUTH["spin_down"], label="shipped"):
    """Fit `seeds` simulated datasets of one protocol; the summary with per-seed rows."""
    truth = dict(TRUTH, kappa=kappa, spin_down=spin_down)
    frequencies = protocol_frequencies(kappa)
    rows = []
    t0 = time.perf_counter()
    for k in range(seeds):
        seed = first_seed + k
        dataset = simulate(seed, kappa=kappa, spin_down=spin_down, shake_time_s=shake_time_s, frequencies=frequencies)
        try:
            r = gj.fit(dataset, starts=starts, seed=seed, progress=False)
        except Exception as err:  # a failed fit is reported, not dropped
            rows.append({"seed": seed, "failed": f"{type(err).__name__}: {err}"})
            print(f"{label} seed {seed}: fit FAILED: {err}", file=sys.stderr, flush=True)
            continue
        row = {"seed": seed, "loss": r.loss, "converged": r.converged, "non_identifiable": list(r.non_identifiable),
               "start_losses": list(r.starts_losses)}
        for name in ("kappa", "beta", "rate", "spin_down"):
            value, se = r.parameters[name], r.stderr.get(name, float("nan"))
            row[name] = value
            row[name + "_stderr"] = se
            row[name + "_wald_covers"] = covers((value - 1.959964 * se, value + 1.959964 * se), truth[name])
            robust = r.robust_stderr.get(name, float("nan"))  # the sandwich's standard error
            row[name + "_robust_stderr"] = robust
            row[name + "_robust_wald_covers"] = covers((value - 1.959964 * robust, value + 1.959964 * robust),
                                                       truth[name])
        for name, (lo, hi) in r.profile_intervals.items():
            row[name + "_profile"] = [lo, hi]
            row[name + "_profile_covers"] = covers((lo, hi), truth[name])
        rows.append(row)
        print(f"{label} seed {seed}: kappa {row['kappa']:.1f} ± {row['kappa_stderr']:.1f}, beta {row['beta']:.3f} ± "
              f"{row['beta_stderr']:.3f}, profile covers kappa {row.get('kappa_profile_covers')}, beta "
              f"{row.get('beta_profile_covers')} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    failed = [r for r in rows if "failed" in r]
    rows_ok = [r for r in rows if "failed" not in r]

    def rate(key):
        vals = [r[key] for r in rows_ok if r.get(key) is not None]
        return {"covered": int(sum(vals)), "of": len(vals)}

    def errors(f):
        values = [f(r) for r in rows_ok]
        return {"mean": float(np.mean(values)), "max_abs": float(np.max(np.abs(values)))} if values else {}

    return {
        "protocol": label, "truth": truth, "shake_time_s": shake_time_s, "frequencies_hz": frequencies.tolist(),
        "seeds": seeds, "starts": starts, "wall_s": time.perf_counter() - t0,
        "failed_fits": len(failed),
        "kappa_relative_error": errors(lambda r: r["kappa"] / truth["kappa"] - 1),
        "beta_error": errors(lambda r: r["beta"] - truth["beta"]),
        "within_targets": int(sum(abs(r["kappa"] / truth["kappa"] - 1) < 0.05 and abs(r["beta"] - truth["beta"]) < 0.15
                                  for r in rows_ok)),
        "coverage": {k: rate(k) for k in ("kappa_profile_covers", "beta_profile_covers", "kappa_wald_covers",
                                          "beta_wald_covers", "rate_wald_covers", "spin_down_wald_covers",
                                          "kappa_robust_wald_covers", "beta_robust_wald_covers")},
        "runs": rows,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--protocols", nargs="+", choices=["all", *PROTOCOLS],
                        help="run these protocols (all: every one in PROTOCOLS) instead of the shipped one alone")
    parser.add_argument("--out", help="JSON output (default experiments/output/fit_coverage.json, or "
                                      "fit_coverage_protocols.json with --protocols)")
    args = parser.parse_args()
    output = pathlib.Path(__file__).resolve().parent / "output"
    if not args.protocols:
        summary = coverage(args.seeds, args.first_seed, args.starts)
        out = pathlib.Path(args.out or output / "fit_coverage.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(summary, indent=1) + "\n")
        print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))
        return
    names = list(PROTOCOLS) if "all" in args.protocols else args.protocols
    out = pathlib.Path(args.out or output / "fit_coverage_protocols.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    summaries = []
    for name in names:
        kappa, shake_time_s, spin_down = PROTOCOLS[name]
        summaries.append(coverage(args.seeds, args.first_seed, args.starts, kappa=kappa, shake_time_s=shake_time_s,
                                  spin_down=spin_down, label=name))
        out.write_text(json.dumps(summaries, indent=1) + "\n")
    print("| protocol | kappa | T (s) | t_off (s) | fits | within 5%/0.15 | kappa profile | beta profile | "
          "kappa Wald | beta Wald | rate Wald | t_off Wald | kappa robust Wald | beta robust Wald | "
          "max abs dkappa/kappa | max abs dbeta |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for s in summaries:
        c = s["coverage"]
        cell = {k: f"{v['covered']}/{v['of']}" for k, v in c.items()}
        ok = s["seeds"] - s["failed_fits"]
        print(f"| {s['protocol']} | {s['truth']['kappa']:g} | {s['shake_time_s']:g} | {s['truth']['spin_down']:g} | "
              f"{ok}/{s['seeds']} | {s['within_targets']} | {cell['kappa_profile_covers']} | "
              f"{cell['beta_profile_covers']} | {cell['kappa_wald_covers']} | {cell['beta_wald_covers']} | "
              f"{cell['rate_wald_covers']} | {cell['spin_down_wald_covers']} | "
              f"{cell['kappa_robust_wald_covers']} | {cell['beta_robust_wald_covers']} | "
              f"{s['kappa_relative_error'].get('max_abs', float('nan')):.3f} | "
              f"{s['beta_error'].get('max_abs', float('nan')):.3f} |")


if __name__ == "__main__":
    main()
