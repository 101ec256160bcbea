"""Area fraction of the uniform state's basin against B over (B_sn, 1): N = 3 ring and row
(adaptive lattice at two refinements, and ray search for the ring), and N = 4 ring and row
as a fraction of the 3-simplex (Monte Carlo starts, binomial error bars).

Writes output/fig_basin_size.png and .json. Usage: python experiments/fig_basin_size.py [--quick]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax import _plots_phase as pp  # noqa: E402


OUT = pathlib.Path(__file__).parent / "output"


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="few B values, coarse lattices")
    args = parser.parse_args()
    OUT.mkdir(exist_ok=True)
    ring3 = gj.GranularModel(gj.Topology.cyclic(3))
    B_sn = float(gj.symmetry_line_fold(ring3)[1])
    count = 6 if args.quick else 16
    B3 = np.linspace(B_sn + 0.002, 0.995, count)
    resolution, refine = (16, 2) if args.quick else (32, 3)
    report = {"B_sn": B_sn, "resolution": resolution, "refine": [refine, refine + 1], "N3": {}, "N4": {}}
    fig, (a3, a4) = pp.plt.subplots(1, 2, figsize=(11.0, 4.2))
    for name in ("cyclic", "row"):
        model = gj.GranularModel(gj.Topology.from_name(name, 3))
        t0 = time.perf_counter()
        coarse, fine, unresolved, rays = [], [], [], []
        for B in B3:
            c = gj.basin_map(model, B, resolution=resolution, refine=refine)
            f = gj.basin_map(model, B, resolution=resolution, refine=refine + 1)
            coarse.append(c.fractions.get(0, 0.0))
            fine.append(f.fractions.get(0, 0.0))
            unresolved.append(f.unresolved)
            if name == "cyclic":
                r = gj.uniform_basin_rays(model, B, rays=90 if args.quick else 360)
                rays.append(r.fraction)
        coarse, fine = np.array(coarse), np.array(fine)
        change = np.abs(fine - coarse)
        report["N3"][name] = {"B": B3.tolist(), "fraction": fine.tolist(), "fraction_coarse": coarse.tolist(),
                              "refinement_change": change.tolist(), "unresolved_area": unresolved,
                              "fraction_rays": rays, "monotone": bool(np.all(np.diff(fine) < 0)),
                              "seconds": time.perf_counter() - t0}
        a3.plot(B3, fine, "o-" if name == "cyclic" else "s--", ms=3, label=f"N=3 {name} (lattice)")
        if rays:
            a3.plot(B3, rays, "x", color="k", ms=5, label="N=3 cyclic (ray search)")
        print(f"N=3 {name}: fraction {np.round(fine, 5).tolist()}")
        print(f"   refinement change max {change.max():.2e} (relative {np.max(change / np.maximum(fine, 1e-300)):.2e});"
              f" monotone decreasing: {report['N3'][name]['monotone']}; {time.perf_counter() - t0:.1f} s")
        if rays:
            print(f"   rays - lattice max {np.max(np.abs(np.array(rays) - fine)):.2e}")
    a3.axvline(B_sn, color="0.5", ls=":", lw=0.8)
    a3.axvline(1.0, color="0.5", ls=":", lw=0.8)
    a3.set_xlabel("B")
    a3.set_ylabel("area fraction of the uniform basin")
    a3.legend(fontsize=8)
    a3.set_title("N = 3 (triangle)", fontsize=9)
    samples = 512 if args.quick else 4096
    B4 = np.linspace(0.42, 0.995, 5 if args.quick else 14)  # N = 4 uniform basin is everything below ~0.45
    key = jax.random.key(4)
    for name in ("cyclic", "row"):
        model = gj.GranularModel(gj.Topology.from_name(name, 4))
        t0 = time.perf_counter()
        p, e = [], []
        for i, B in enumerate(B4):
            frac, err = gj.basin_fractions_monte_carlo(model, B, samples=samples, key=jax.random.fold_in(key, i))
            p.append(frac.get(0, 0.0))
            e.append(err.get(0, 0.0))
        report["N4"][name] = {"B": B4.tolist(), "fraction": p, "stderr": e, "samples": samples,
                              "seconds": time.perf_counter() - t0}
        a4.errorbar(B4, p, yerr=e, fmt="o-" if name == "cyclic" else "s--", ms=3, capsize=2, label=f"N=4 {name}")
        print(f"N=4 {name} (Monte Carlo, {samples} starts): {np.round(p, 4).tolist()} ({time.perf_counter() - t0:.1f} s)")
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
