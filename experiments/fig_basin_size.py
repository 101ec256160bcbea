"""Area fraction of the uniform state's basin against B over (B_sn, 1).

N = 3 ring and row: the area enclosed by the saddles' stable manifolds
(`uniform_basin_separatrices`, Green's theorem along the traced branches), with its
refinement change (start 10x nearer the saddle, tolerances 100x tighter) as the error
estimate, checked against two independent estimators that settle starts forward in time:
adaptive ray bisection (ring: the basin is star-shaped there) and the adaptive lattice
(`basin_map`, at two refinements). A log-log panel shows how the basin vanishes as
B -> 1. N = 4 ring and row: Monte Carlo fraction of the 3-simplex with binomial error bars,
and an independent scrambled-Sobol estimate at the same B.

Writes output/fig_basin_size.png and .json. Usage: python experiments/fig_basin_size.py [--quick]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
import granjax.plots as pp  # noqa: E402
from granjax.phase_plane import settle_labels  # noqa: E402


OUT = pathlib.Path(__file__).parent / "output"


def sobol_simplex(samples, seed):
    from scipy.stats import qmc  # a benchmark/test dependency

    u = np.sort(qmc.Sobol(d=3, scramble=True, seed=seed).random(samples), axis=1)
    return np.diff(np.concatenate([np.zeros((samples, 1)), u, np.ones((samples, 1))], axis=1), axis=1)


def separatrix_curve(model, Bs):
    fine = jax.vmap(lambda B: gj.phase_plane.uniform_basin_separatrices(model, B, eps=1e-7, rtol=1e-12, atol=1e-14))(Bs)
    coarse = jax.vmap(lambda B: gj.phase_plane.uniform_basin_separatrices(model, B, eps=1e-5, rtol=1e-10, atol=1e-12))(Bs)
    f, c = np.asarray(fine.fraction), np.asarray(coarse.fraction)
    return f, np.abs(f - c), bool(np.all(np.asarray(fine.ok) & np.asarray(coarse.ok)))


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="few B values, coarse checks")
    args = parser.parse_args()
    OUT.mkdir(exist_ok=True)
    ring3 = gj.GranularModel(gj.Topology.cyclic(3))
    B_sn = float(gj.phase_plane.symmetry_line_fold(ring3)[1])
    # Dense in B, and geometric in 1 - B towards 1 (the basin vanishes there).
    B3 = np.unique(np.concatenate([np.linspace(B_sn + 1e-3, 0.95, 40 if not args.quick else 12),
                                   1 - np.geomspace(0.05, 1e-4, 25 if not args.quick else 8)]))
    B_check = (0.8, 0.9, 0.95, 0.98, 0.99) if not args.quick else (0.9, 0.98)
    B_lattice = (0.8, 0.9, 0.95) if not args.quick else (0.9,)
    resolution, refine = (48, 4) if not args.quick else (24, 2)
    report = {"B_sn": B_sn, "N3": {}, "N4": {}}
    fig, (a3, alog, a4) = pp.figure(1, 3, figsize=(15.0, 4.2))
    for name, style in (("cyclic", "-"), ("row", "--")):
        model = gj.GranularModel(gj.Topology.from_name(name, 3))
        t0 = time.perf_counter()
        frac, err, ok = separatrix_curve(model, jnp.asarray(B3))
        entry = {"B": B3.tolist(), "fraction": frac.tolist(), "refinement_change": err.tolist(),
                 "max_relative_refinement_change": float(np.max(err / frac)), "all_ok": ok,
                 "monotone": bool(np.all(np.diff(frac) < 0)), "seconds_separatrices": time.perf_counter() - t0}
        near = (1 - B3) <= 0.01
        slope = np.polyfit(np.log(1 - B3[near]), np.log(frac[near]), 1)[0]
        entry["exponent_near_1"] = float(slope)  # fraction ~ (1 - B)^exponent for 1 - B <= 0.01
        a3.plot(B3, frac, style, color="k", lw=1.2, label=f"N=3 {name}: separatrices")
        alog.loglog(1 - B3, frac, style, color="k", lw=1.2,
                    label=f"N=3 {name}  (slope {slope:.2f} for 1-B ≤ 0.01)")
        # Independent check 1: adaptive rays (star-shaped basin: ring only; for the row the
        # curved arms are not star-shaped and rays undercount, reported as violations).
        t0 = time.perf_counter()
        rays = [gj.phase_plane.uniform_basin_rays(model, B, chunk_size=256) for B in B_check]
        ref = np.array([float(gj.phase_plane.uniform_basin_separatrices(model, B).fraction) for B in B_check])
        entry["rays"] = {"B": list(B_check), "fraction": [r.fraction for r in rays],
                         "relative_to_separatrices": [r.fraction / s - 1 for r, s in zip(rays, ref)],
                         "last_refinement_change": [abs(r.fraction_levels[-1] / r.fraction_levels[-2] - 1)
                                                    for r in rays],
                         "rays_used": [len(r.angles) for r in rays],
                         "star_violations": [r.star_violations for r in rays],
                         "seconds": time.perf_counter() - t0}
        marker = "x" if name == "cyclic" else "+"
        a3.plot(B_check, [r.fraction for r in rays], marker, color="C0", ms=7, label=f"{name}: adaptive rays")
        alog.loglog(1 - np.array(B_check), [r.fraction for r in rays], marker, color="C0", ms=7)
        # Independent check 2: the adaptive lattice at two refinements.
        t0 = time.perf_counter()
        lat = [[gj.phase_plane.basin_map(model, B, resolution=resolution, refine=r, chunk_size=256).fractions.get(0, 0.0)
                for r in (refine, refine + 1)] for B in B_lattice]
        ref_l = np.array([float(gj.phase_plane.uniform_basin_separatrices(model, B).fraction) for B in B_lattice])
        entry["lattice"] = {"B": list(B_lattice), "resolution": resolution, "refine": [refine, refine + 1],
                            "fraction": lat, "relative_to_separatrices": [[x / s - 1 for x in pair]
                                                                          for pair, s in zip(lat, ref_l)],
                            "seconds": time.perf_counter() - t0}
        a3.plot(B_lattice, [p[1] for p in lat], "o" if name == "cyclic" else "s", mfc="none", color="C3",
                ms=6, label=f"{name}: lattice")
        report["N3"][name] = entry
        print(f"N=3 {name}: separatrix fraction at B = {[round(float(b), 5) for b in B3[-6:]]}: "
              f"{[f'{x:.4g}' for x in frac[-6:]]}")
        print(f"   max relative refinement change {entry['max_relative_refinement_change']:.1e}; "
              f"monotone {entry['monotone']}; ok {ok}; exponent near 1: {slope:.3f}")
        print(f"   rays - separatrices (relative): "
              f"{[f'{x:+.1e}' for x in entry['rays']['relative_to_separatrices']]}, star violations "
              f"{entry['rays']['star_violations']}")
        print(f"   lattice - separatrices (relative, refine {refine}, {refine + 1}): "
              f"{[[f'{x:+.1e}' for x in p] for p in entry['lattice']['relative_to_separatrices']]}")
    worst = max(e["max_relative_refinement_change"] for e in report["N3"].values())
    a3.axvline(B_sn, color="0.5", ls=":", lw=0.8)
    a3.axvline(1.0, color="0.5", ls=":", lw=0.8)
    a3.set_xlabel("B")
    a3.set_ylabel("area fraction of the uniform basin")
    a3.legend(fontsize=7)
    a3.set_title(f"N = 3 (triangle); separatrix refinement change ≤ {worst:.0e} relative", fontsize=9)
    alog.set_xlabel("1 - B")
    alog.set_ylabel("area fraction of the uniform basin")
    alog.legend(fontsize=7)
    alog.set_title("N = 3: the basin vanishes as B -> 1", fontsize=9)
    samples = 512 if args.quick else 4096
    B4 = np.linspace(0.42, 0.995, 5 if args.quick else 14)  # N = 4 uniform basin is everything below ~0.45
    key = jax.random.key(4)
    for name in ("cyclic", "row"):
        model = gj.GranularModel(gj.Topology.from_name(name, 4))
        t0 = time.perf_counter()
        p, e, q = [], [], []
        for i, B in enumerate(B4):
            frac, err = gj.phase_plane.basin_fractions_monte_carlo(model, B, samples=samples, key=jax.random.fold_in(key, i))
            p.append(frac.get(0, 0.0))
            e.append(err.get(0, 0.0))
            # Independent estimate: scrambled Sobol starts (sorted spacings map the cube
            # onto the simplex, measure preserving).
            q.append(float(np.mean(settle_labels(model, B, sobol_simplex(samples, seed=i)) == 0)))
        z = np.abs(np.array(p) - np.array(q)) / np.maximum(np.sqrt(2) * np.array(e), 1.0 / samples)
        report["N4"][name] = {"B": B4.tolist(), "fraction": p, "stderr": e, "samples": samples,
                              "fraction_sobol": q, "max_difference_in_stderr": float(z.max()),
                              "seconds": time.perf_counter() - t0}
        a4.errorbar(B4, p, yerr=e, fmt="o-" if name == "cyclic" else "s--", ms=3, capsize=2, label=f"N=4 {name}")
        a4.plot(B4, q, "x", color="k", ms=5, label="Sobol starts" if name == "row" else None)
        print(f"N=4 {name} (Monte Carlo, {samples} starts): {np.round(p, 4).tolist()}; Sobol {np.round(q, 4).tolist()}"
              f" (max |MC - Sobol| = {z.max():.1f} s.e.; {time.perf_counter() - t0:.1f} s)")
    a4.axvline(1.0, color="0.5", ls=":", lw=0.8)
    a4.set_xlabel("B")
    a4.set_ylabel("fraction of the 3-simplex")
    a4.legend(fontsize=8)
    a4.set_title("N = 4 (Monte Carlo starts, ±1 s.e.)", fontsize=9)
    pp.save(fig, OUT / "fig_basin_size.png")
    (OUT / "fig_basin_size.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {OUT / 'fig_basin_size.png'} and .json")


if __name__ == "__main__":
    main()
