"""Simulated dots and crosses at P = 600 (seed Fig. 2) beside the deterministic diagram.

For each shaking frequency, `--runs` simulated experiments start from the uniform state
(dots) and from all beads in box 1 (crosses), are shaken for T seconds with the exact
jump process (A = 1/s) and are counted; plotted is the fraction in the fullest box. The
deterministic equilibria on the symmetry line n2 = n3 (seed eq. 6) are drawn solid (stable)
and dashed (unstable). The frequency axis uses B = kappa / f^2 with kappa from seed eq. (2)
for the seed's beads and wall (an illustration, not a calibration). SIMULATED DATA.
Writes experiments/output/fig_dots_crosses_P600.png and .json.

    python experiments/fig_dots_crosses_P600.py [--quick] [--time 120] [--runs 12]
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
from granjax.stochastic import experiment  # noqa: E402


OUT = pathlib.Path(__file__).resolve().parent / "output"
SEED_SETUP = dict(bead_radius_m=1.25e-3, restitution=0.97, wall_height_m=23.0e-3, amplitude_m=6.5e-3,
                  beads=600, box_width_m=27.5e-3)


def symmetric_line_branches(model, B_values):
    """Equilibria with n2 = n3 = n: roots of F(1 - 2n) = F(n) on 0 < n < 1/2 (sign changes,
    refined by Newton through gj.equilibrium), labelled by gj.stability. Returns a list of
    (B, largest fraction, stable)."""
    out = []
    grid = np.linspace(1e-4, 0.5 - 1e-4, 4001)
    for B in B_values:
        F = lambda n: np.asarray(model.flux(jnp.asarray(n), B, 3))
        g = F(1 - 2 * grid) - F(grid)
        for i in np.flatnonzero(np.sign(g[1:]) != np.sign(g[:-1])):
            n = grid[i]
            eq = gj.equilibrium(model, B, jnp.array([1 - 2 * n, n, n]))
            if bool(eq.converged):
                st = gj.stability(model, B, eq.n)
                out.append((float(B), float(jnp.max(eq.n)), bool(st.stable)))
    return out


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--time", type=float, default=120.0, help="shaking time T in s (A = 1/s)")
    parser.add_argument("--runs", type=int, default=12, help="experiments per frequency and start")
    args = parser.parse_args()
    P, N = 600, 3
    n_f, runs, T = (8, 4, 30.0) if args.quick else (28, args.runs, args.time)
    model = gj.GranularModel(gj.Topology.cyclic(N), gj.EggersFlux(A=1.0))
    kappa = float(gj.B_from_experiment(frequency_hz=1.0, n_boxes=N, **SEED_SETUP))
    fmap = gj.FrequencyMap(kappa=kappa, gamma=2.0)
    B_grid = np.linspace(0.6, 1.25, n_f)
    freqs = np.asarray(fmap.frequency(jnp.asarray(B_grid)))
    t0 = time.perf_counter()
    data = {}
    for i, start in enumerate(("uniform", "clustered")):
        counts = experiment(model, P, start=start, time=T, key=jax.random.PRNGKey(100 + i), runs=runs,
                            frequency=jnp.asarray(freqs), frequency_map=fmap)
        data[start] = np.asarray(counts).max(-1) / P  # (n_f, runs)
    wall = time.perf_counter() - t0
    branches = symmetric_line_branches(model, np.linspace(0.55, 1.3, 41 if args.quick else 121))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, xs_of_B, label in ((axes[0], lambda b: np.asarray(b), "B"),
                               (axes[1], lambda b: np.asarray(fmap.frequency(jnp.asarray(b))), "frequency f (Hz)")):
        Bb = np.linspace(0.55, 1.3, 151)
        ax.plot(xs_of_B(Bb[Bb <= 1]), np.full((Bb <= 1).sum(), 1 / 3), "k-", lw=1.2)
        ax.plot(xs_of_B(Bb[Bb >= 1]), np.full((Bb >= 1).sum(), 1 / 3), "k--", lw=1.2)
        for stable, color in ((True, "k"), (False, "0.55")):
            pts = np.array([(b, m) for b, m, s in branches if s == stable and m > 1 / 3 + 1e-6])
            if len(pts):
                ax.plot(xs_of_B(pts[:, 0]), pts[:, 1], ".", color=color, ms=2.5 if stable else 1.5,
                        label=f"{'stable' if stable else 'unstable'} equilibria")
        x = xs_of_B(B_grid)
        jitter = 0.004 * (x.max() - x.min())
        for r in range(runs):
            ax.plot(x + jitter * (r / runs - 0.5), data["uniform"][:, r], "o", color="C0", ms=3, alpha=0.6,
                    label="simulated, uniform start" if r == 0 else None)
            ax.plot(x + jitter * (r / runs - 0.5), data["clustered"][:, r], "x", color="C3", ms=4, alpha=0.6,
                    label="simulated, clustered start" if r == 0 else None)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction in the fullest box")
        ax.set_ylim(0.25, 1.02)
    axes[0].axvline(1.0, color="0.7", lw=0.8)
    axes[0].axvline(0.73, color="0.7", lw=0.8)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"N=3 ring, P={P}, shaken {T:g} s at A=1/s, {runs} runs per point (SIMULATED)", fontsize=10)
    fig.tight_layout()
    OUT.mkdir(exist_ok=True)
    fig.savefig(OUT / "fig_dots_crosses_P600.png", dpi=130)
    frac_clustered = {s: (data[s] > 2 / 3).mean(1).tolist() for s in data}
    summary = dict(P=P, N=N, T=T, A=1.0, runs=runs, kappa=kappa, gamma=2.0, B=B_grid.tolist(),
                   frequency=freqs.tolist(), max_fraction={s: data[s].tolist() for s in data},
                   clustered_fraction=frac_clustered, simulation_seconds=wall, simulated=True)
    (OUT / "fig_dots_crosses_P600.json").write_text(json.dumps(summary, indent=1))
    print(f"simulated {2 * n_f * runs} experiments in {wall:.1f} s")
    for b, pu, pc in zip(B_grid, frac_clustered["uniform"], frac_clustered["clustered"]):
        print(f"B={b:.3f}: clustered from uniform {pu:.2f}, still clustered from clustered {pc:.2f}")


if __name__ == "__main__":
    main()
