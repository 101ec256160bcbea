"""Recovery and coverage of the fit on every geometry: simulate datasets with known truth
from granjax's exact jump process (P = 600 beads, both starts, 10 frequencies x 3 or 4
repetitions spread over each geometry's hysteresis band and a little beyond, spin-down
on, T = 120 s; the clustered start fills box 1, recorded in `start_box`), fit each, and
print the table: kappa within 5% and beta within 0.15 of the truth, and whether the 95%
profile intervals cover it (and beta's Wald intervals, with the curvature's and with the
robust, sandwich, standard error; the median ratio of the two).

    python experiments/fit_geometries.py [--geometry row3 ring4 ...] [--seeds 10]
        [--first-seed 100] [--starts 4] [--repetitions 3] [--no-langer] [--clustered-timing]
        [--out FILE]

Geometries: pair, ring3, row3, ring4, row4, ring5, row3_high (a row of 3 whose
middle-to-right wall is 20% higher). Writes experiments/output/fit_geometries.json
(one entry per geometry and seed); progress on stderr.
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
BEADS = 600
SHAKE_TIME_S = 120.0
GEOMETRIES = {
    "pair": lambda: gj.Topology.pair(),
    "ring3": lambda: gj.Topology.cyclic(3),
    "row3": lambda: gj.Topology.row(3),
    "ring4": lambda: gj.Topology.cyclic(4),
    "row4": lambda: gj.Topology.row(4),
    "ring5": lambda: gj.Topology.cyclic(5),
    "row3_high": lambda: gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row"),
}


def frequencies(topology, kappa=TRUTH["kappa"], count=10):
    """Frequencies whose B spans the hysteresis band [B_sn, B_bif] and a little beyond
    (B from 0.9 B_sn to 1.15 B_bif; for the pair, 0.8 to 1.25 B_bif)."""
    # (Unequal walls: the band of the same graph with equal walls, scaled by the mean factor.)
    factor = float(np.mean(np.asarray(topology.wall_factors)))
    if not gj.model.equal_walls(topology):
        topology = gj.Topology.from_name(topology.name, topology.n_boxes)
        kappa = kappa * factor
    model = gj.GranularModel(topology, gj.EggersFlux(A=1.0))
    B_bif, _ = gj.bifurcation_B(model)
    B_bif = float(B_bif)
    if topology.n_boxes == 2:
        lo, hi = 0.8 * B_bif, 1.25 * B_bif
    else:
        B_sn = float(gj.single_peak_fold(model).B)
        lo, hi = 0.9 * min(B_sn, B_bif), 1.15 * max(B_sn, B_bif)
    B = np.linspace(lo, hi, count)
    return np.sqrt(kappa / B)


def simulate(topology, seed, *, repetitions=3, kappa=TRUTH["kappa"], spin_down=TRUTH["spin_down"],
             shake_time_s=SHAKE_TIME_S, rate=TRUTH["rate"], f=None):
    """One dataset from the exact jump process with Eggers' law (alpha = beta = 2)."""
    model = gj.GranularModel(topology, gj.EggersFlux(A=rate))
    fmap = gj.FrequencyMap(kappa=kappa, gamma=2.0)
    f = frequencies(topology, kappa) if f is None else f
    key = jax.random.key(seed)
    rows_f, rows_start, rows_counts = [], [], []
    for name in ("uniform", "clustered"):
        key, sub = jax.random.split(key)
        c = np.asarray(experiment(model, BEADS, start=name, time=shake_time_s, key=sub, runs=repetitions,
                                  frequency=jnp.asarray(f), frequency_map=fmap, spin_down=spin_down))
        for i, fi in enumerate(f):
            for r in range(repetitions):
                rows_f.append(fi)
                rows_start.append(name)
                rows_counts.append(c[i, r])
    M = len(rows_f)
    return gj.CountsDataset.from_arrays(
        frequency_hz=np.array(rows_f), start=rows_start, counts=np.array(rows_counts),
        shake_time_s=np.full(M, shake_time_s), topology=topology.name if topology.n_boxes > 2 else "pair",
        start_box=[1 if s == "clustered" else None for s in rows_start])


def fit_row(geometry, topology, seed, args, truth=TRUTH, **simulate_kw):
    dataset = simulate(topology, seed, repetitions=args.repetitions, **simulate_kw)
    t0 = time.perf_counter()
    try:
        r = gj.fit(dataset, topology=topology, starts=args.starts, seed=seed, progress=False,
                   **({"langer": False} if args.no_langer else {}),
                   **({"clustered_timing": True} if args.clustered_timing else {}))
    except Exception as err:  # a failed fit is reported, not dropped
        return {"geometry": geometry, "seed": seed, "failed": f"{type(err).__name__}: {err}"}
    row = {"geometry": geometry, "seed": seed, "runs": len(dataset), "fit_s": time.perf_counter() - t0,
           "loss": r.loss, "converged": r.converged, "non_identifiable": list(r.non_identifiable)}
    for name in ("kappa", "beta", "rate", "spin_down"):
        row[name] = r.parameters[name]
        row[name + "_stderr"] = r.stderr.get(name, float("nan"))
        row[name + "_robust_stderr"] = r.robust_stderr.get(name, float("nan"))
    for name in ("kappa", "beta"):  # Wald intervals, curvature's and the sandwich's
        for kind in ("", "robust_"):
            se = row[f"{name}_{kind}stderr"]
            row[f"{name}_{kind}wald_covers"] = bool(abs(row[name] - truth[name]) <= 1.96 * se) if np.isfinite(se) else None
    for name, (lo, hi) in r.profile_intervals.items():
        row[name + "_profile"] = [lo, hi]
        row[name + "_covers"] = bool(lo <= truth[name] <= hi) if np.isfinite(lo) and np.isfinite(hi) else None
    row["within_targets"] = bool(abs(row["kappa"] / truth["kappa"] - 1) < 0.05 and abs(row["beta"] - truth["beta"]) < 0.15)
    return row


def table(rows):
    lines = [f"{'geometry':>10} {'seeds':>5} {'within 5%/0.15':>14} {'kappa covered':>13} {'beta covered':>12} "
             f"{'beta Wald':>9} {'beta robust':>11} {'robust/se beta':>14} "
             f"{'max |dk/k|':>10} {'max |db|':>8} {'fit s':>6}"]
    for g in dict.fromkeys(r["geometry"] for r in rows):
        ok = [r for r in rows if r["geometry"] == g and "failed" not in r]
        failed = sum(1 for r in rows if r["geometry"] == g and "failed" in r)
        if not ok:
            lines.append(f"{g:>10} all {failed} fits failed")
            continue
        lines.append(
            f"{g:>10} {len(ok):>5} {sum(r['within_targets'] for r in ok):>14} "
            f"{sum(bool(r.get('kappa_covers')) for r in ok):>13} {sum(bool(r.get('beta_covers')) for r in ok):>12} "
            f"{sum(bool(r.get('beta_wald_covers')) for r in ok):>9} {sum(bool(r.get('beta_robust_wald_covers')) for r in ok):>11} "
            f"{np.nanmedian([r['beta_robust_stderr'] / r['beta_stderr'] for r in ok]):>14.2f} "
            f"{max(abs(r['kappa'] / TRUTH['kappa'] - 1) for r in ok):>10.3f} "
            f"{max(abs(r['beta'] - TRUTH['beta']) for r in ok):>8.3f} {np.mean([r['fit_s'] for r in ok]):>6.0f}"
            + (f"  ({failed} failed)" if failed else ""))
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--geometry", nargs="+", default=["row3", "ring4", "row4", "ring5", "row3_high"],
                        choices=sorted(GEOMETRIES))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--starts", type=int, default=4)
    parser.add_argument("--repetitions", type=int, default=3)
    parser.add_argument("--no-langer", action="store_true", help="the line model's escape rates")
    parser.add_argument("--clustered-timing", action="store_true",
                        help="read clustered starts by their timing (fit(..., clustered_timing=True))")
    parser.add_argument("--out", default=str(pathlib.Path(__file__).resolve().parent / "output" / "fit_geometries.json"))
    args = parser.parse_args()
    rows = []
    t0 = time.perf_counter()
    for g in args.geometry:
        topology = GEOMETRIES[g]()
        for k in range(args.seeds):
            row = fit_row(g, topology, args.first_seed + k, args)
            rows.append(row)
            if "failed" in row:
                print(f"{g} seed {row['seed']}: FAILED {row['failed']}", file=sys.stderr, flush=True)
            else:
                print(f"{g} seed {row['seed']}: kappa {row['kappa']:.1f} ± {row['kappa_stderr']:.1f}, beta "
                      f"{row['beta']:.3f} ± {row['beta_stderr']:.3f}, covers {row.get('kappa_covers')}/"
                      f"{row.get('beta_covers')}, {row['fit_s']:.0f} s ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr, flush=True)
            pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            pathlib.Path(args.out).write_text(json.dumps({"truth": TRUTH, "rows": rows}, indent=1) + "\n")
    print(table(rows))


if __name__ == "__main__":
    main()
