"""N = 2 with the spin-down counting bias: fit kappa with and without the bias model.

After the shaker stops (f falls to 0 over t_off), B grows past B_bif = 1 and beads
that were spread evenly start to cluster before the counting, so dots near the
pitchfork read as clustered. The fit without the bias model must then move B_bif, i.e.
kappa; with it, kappa is recovered. Datasets: the shipped data/seed_N2_simulated.csv
(t_off = 0.5 s) and one simulated here with a slower stop (t_off = 3 s), both by the exact
jump process, P = 600, uniform starts, kappa = 625 Hz^2, A = 1/s, T = 120 s.

    python experiments/fit_spin_down_N2.py [--starts 6]

Writes experiments/output/fit_spin_down_N2.json.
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

ROOT = pathlib.Path(__file__).resolve().parent.parent
KAPPA = 625.0


def simulate(spin_down_s, seed=7):
    model = gj.GranularModel(gj.Topology.pair(), gj.EggersFlux(A=1.0))
    f = np.linspace(18.0, 32.0, 15)
    c = np.asarray(experiment(model, 600, start="uniform", time=120.0, key=jax.random.key(seed), runs=4,
                              frequency=jnp.asarray(f), frequency_map=gj.FrequencyMap(kappa=KAPPA, gamma=2.0),
                              spin_down=spin_down_s))
    return gj.CountsDataset.from_arrays(frequency_hz=np.repeat(f, 4), start=["uniform"] * 60,
                                        counts=c.reshape(60, 2), shake_time_s=np.full(60, 120.0), topology="pair")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--out", default=str(ROOT / "experiments" / "output" / "fit_spin_down_N2.json"))
    args = parser.parse_args()
    datasets = {"shipped, t_off = 0.5 s": gj.load_counts(ROOT / "data" / "seed_N2_simulated.csv"),
                "simulated, t_off = 3 s": simulate(3.0)}
    report = {"truth": {"kappa": KAPPA, "beta": 2.0, "rate": 1.0, "f_bif_hz": 25.0}, "fits": []}
    # With uniform starts only, N = 2 data pin the pitchfork frequency, sqrt(kappa / B_bif)
    # with B_bif = 2^(beta-1)/beta, much better than kappa and beta apart: the comparison is
    # made with beta free and with beta fixed at the beads' value 2.
    variants = [(label, free, use) for label in datasets
                for free in (("kappa", "beta", "rate", "spin_down"), ("kappa", "rate", "spin_down"))
                for use in (True, False)]
    for label, free, use in variants:
        dataset = datasets[label]
        t0 = time.perf_counter()
        r = gj.fit(dataset, free=free, use_spin_down=use, starts=args.starts, progress=False)
        B_bif = 2 ** (r.parameters["beta"] - 1) / r.parameters["beta"]
        entry = {"data": label, "free": list(r.free), "spin_down_model": use, "kappa": r.parameters["kappa"],
                 "f_bif_hz": (r.parameters["kappa"] / B_bif) ** 0.5,
                 "kappa_stderr": r.stderr["kappa"], "kappa_relative_error": r.parameters["kappa"] / KAPPA - 1,
                 "beta": r.parameters["beta"], "rate": r.parameters["rate"],
                 "spin_down": r.parameters["spin_down"] if use else None, "loss": r.loss,
                 "converged": r.converged, "non_identifiable": list(r.non_identifiable),
                 "profile_intervals_95": r.profile_intervals, "wall_s": time.perf_counter() - t0}
        report["fits"].append(entry)
        print(f"{label}, free {','.join(r.free)}, spin-down model {'on ' if use else 'off'}: kappa "
              f"{entry['kappa']:.1f} ± {entry['kappa_stderr']:.1f} ({100 * entry['kappa_relative_error']:+.1f}%), "
              f"f_bif {entry['f_bif_hz']:.2f} Hz (truth 25), loss {r.loss:.2f}", file=sys.stderr, flush=True)
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
