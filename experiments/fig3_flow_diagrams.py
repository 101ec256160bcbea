"""The seed's Fig. 3: dn/dt on the symmetry line (seed eq. 6) and the triangular flow diagram
with basins of attraction, at B = 0.72, 0.78, 1.0, 1.56 (cyclic N = 3).

Writes output/fig3_flow_diagrams.png and .json: every equilibrium (state, residual, eigenvalues,
label) and the uniform basin's area fraction at two lattice refinements, by ray search, and
from the separatrices (the saddles' stable manifolds, drawn in red).
Usage: python experiments/fig3_flow_diagrams.py [--quick]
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
import matplotlib  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


B_VALUES = (0.72, 0.78, 1.0, 1.56)
OUT = pathlib.Path(__file__).parent / "output"


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="coarse lattices (a smoke run)")
    args = parser.parse_args()
    resolution, refine = (16, 2) if args.quick else (48, 3)
    rays = 30 if args.quick else 60  # starting rays; refined adaptively near the arms
    OUT.mkdir(exist_ok=True)
    model = gj.GranularModel(gj.Topology.cyclic(3))
    fig = Figure(figsize=(12.0, 6.6))
    top = fig.add_axes([0.3, 0.58, 0.4, 0.38])
    n = np.linspace(0.0, 0.5, 600)
    report = {"resolution": resolution, "refine": refine, "panels": []}
    for k, B in enumerate(B_VALUES):
        t0 = time.perf_counter()
        rates = np.asarray(gj.phase_plane.symmetry_line_rate(model, B, jnp.asarray(n)))
        z = gj.phase_plane.symmetry_line_zeros(model, B)
        ok = np.asarray(z.valid)
        letter = "abcd"[k]
        pp.plot_line_rate(top, n, rates, np.asarray(z.n)[ok], np.asarray(z.stable)[ok],
                          np.asarray(z.n_unstable)[ok], label=f"{letter}) B = {B:g}",
                          colour=matplotlib.colormaps["copper"](k / 3.5))
        eq = gj.phase_plane.triangle_equilibria(model, B)
        valid = np.asarray(eq.valid)
        basins = gj.phase_plane.basin_map(model, B, resolution=resolution, refine=refine)
        finer = gj.phase_plane.basin_map(model, B, resolution=resolution, refine=refine + 1)
        by_rays = gj.phase_plane.uniform_basin_rays(model, B, rays=rays)
        separatrices = gj.phase_plane.uniform_basin_separatrices(model, B)
        ax = fig.add_axes([0.02 + 0.245 * k, 0.02, 0.23, 0.5])
        field = jax.jit(jax.vmap(lambda y, B=B: model.vector_field(y, B)))
        pp.plot_flow_triangle(ax, field, (np.asarray(eq.n)[valid], np.asarray(eq.stable)[valid],
                                          np.asarray(eq.n_unstable)[valid]), basin=basins,
                              title=f"{letter}) B = {B:g}: uniform basin {basins.fractions.get(0, 0.0):.4f}")
        if bool(separatrices.ok) and 0.0 < float(separatrices.fraction) < 1.0:
            pp.plot_separatrices(ax, separatrices)
        residual = [float(jnp.max(jnp.abs(model.vector_field(y, B)))) for y in np.asarray(eq.n)[valid]]
        panel = {
            "B": B,
            "equilibria": [{"n": y.tolist(), "residual": r, "eigenvalues": np.asarray(e).real.tolist(),
                            "label": gj.dynamics.stability_label(int(u), bool(s), 3)}
                           for y, r, e, u, s in zip(np.asarray(eq.n)[valid], residual,
                                                    np.asarray(eq.eigenvalues)[valid],
                                                    np.asarray(eq.n_unstable)[valid], np.asarray(eq.stable)[valid])],
            "line_zeros": np.asarray(z.n)[ok].tolist(),
            "basin_fraction": {str(k): v for k, v in basins.fractions.items()},
            "basin_fraction_finer": {str(k): v for k, v in finer.fractions.items()},
            "uniform_fraction_rays": by_rays.fraction,
            "uniform_fraction_separatrices": float(separatrices.fraction),
            "separatrices_ok": bool(separatrices.ok),
            "star_violations": by_rays.star_violations,
            "unresolved_area": [basins.unresolved, finer.unresolved],
            "seconds": time.perf_counter() - t0,
        }
        report["panels"].append(panel)
        print(f"B={B:5.2f}: {int(valid.sum())} equilibria, max residual {max(residual):.1e}; uniform basin "
              f"{basins.fractions.get(0, 0.0):.5f} -> {finer.fractions.get(0, 0.0):.5f} (refined), "
              f"rays {by_rays.fraction:.5f}, separatrices {float(separatrices.fraction):.5f}; kites {[round(basins.fractions.get(j, 0.0), 5) for j in (1, 2, 3)]}"
              f" ({panel['seconds']:.1f} s)")
    top.legend(fontsize=8, loc="lower left")
    top.set_title("dn/dt along the symmetry line (seed eq. 6); closed: stable, open: unstable, "
                  "square: saddle", fontsize=9)
    pp.save(fig, OUT / "fig3_flow_diagrams.png")
    (OUT / "fig3_flow_diagrams.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {OUT / 'fig3_flow_diagrams.png'} and .json")


if __name__ == "__main__":
    main()
