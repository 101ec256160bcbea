"""Apparent B_sn / B_bif that an experiment of P beads, shaking time T and R repetitions
measures (seed: 0.88 measured at P = 600 against 0.73 in the deterministic model).

For each (P, T), simulated experiments (exact jump process, A = 1/s) on a grid of B give
p_up(B) = P(clustered after T | uniform start) and p_down(B) = P(no longer clustered after
T | clustered start). The apparent B_bif is where p_up crosses 1/2 scanning B upwards, the
apparent B_sn where p_down crosses 1/2 scanning B downwards (the many-repetition limit);
the expected value for R = 5 repetitions per B (first majority) is reported too.
SIMULATED DATA. Writes experiments/output/fig_apparent_ratio.png and .json.

    python experiments/fig_apparent_ratio.py [--quick]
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
from granjax.stochastic import apparent_ratio, switched_fraction  # noqa: E402


OUT = pathlib.Path(__file__).resolve().parent / "output"
B_SN_DETERMINISTIC = 0.7284  # N = 3 Eggers fold on the symmetry line (seed: 0.73)


def measure(model, P, T, B_grid, runs, key, repetitions):
    k1, k2 = jax.random.split(key)
    up = experiment(model, P, start="uniform", time=T, key=k1, runs=runs, B=jnp.asarray(B_grid))
    down = experiment(model, P, start="clustered", time=T, key=k2, runs=runs, B=jnp.asarray(B_grid))
    p_up = np.asarray(switched_fraction(up, "uniform"))
    p_down = np.asarray(switched_fraction(down, "clustered"))
    b, s, r = apparent_ratio(B_grid, p_up, p_down)
    bR, sR, rR = apparent_ratio(B_grid, p_up, p_down, repetitions=repetitions)
    return dict(P=P, T=T, p_up=p_up.tolist(), p_down=p_down.tolist(), B_bif=b, B_sn=s, ratio=r,
                B_bif_R=bR, B_sn_R=sR, ratio_R=rR)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--runs", type=int, default=64, help="simulated experiments per B and start")
    args = parser.parse_args()
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux(A=1.0))
    if args.quick:
        Ps, Ts, B_grid, runs = [150, 600], [60.0], np.linspace(0.6, 1.1, 11), 16
    else:
        Ps, Ts, B_grid, runs = [50, 100, 200, 400, 600, 1200], [30.0, 120.0, 480.0], np.linspace(0.6, 1.1, 21), args.runs
    repetitions = 5
    key = jax.random.PRNGKey(2024)
    rows = []
    t0 = time.perf_counter()
    for T in Ts:
        for P in Ps:
            key, sub = jax.random.split(key)
            row = measure(model, P, T, B_grid, runs, sub, repetitions)
            rows.append(row)
            print(f"T={T:5g} s P={P:5d}: B_bif={row['B_bif']:.3f} B_sn={row['B_sn']:.3f} ratio={row['ratio']:.3f} "
                  f"(R={repetitions}: {row['ratio_R']:.3f})  [{time.perf_counter() - t0:.0f} s]", flush=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for T in Ts:
        sel = [r for r in rows if r["T"] == T]
        axes[0].plot([r["P"] for r in sel], [r["ratio"] for r in sel], "o-", label=f"T = {T:g} s (p = 1/2)")
        axes[0].plot([r["P"] for r in sel], [r["ratio_R"] for r in sel], "x:", color=axes[0].lines[-1].get_color(),
                     label=f"T = {T:g} s, R = {repetitions}")
    axes[0].axhline(B_SN_DETERMINISTIC, color="k", lw=0.8, ls="--", label="deterministic 0.73")
    axes[0].axhline(0.88, color="C3", lw=0.8, ls="--", label="seed experiment 0.88")
    axes[0].set_xscale("log")
    axes[0].set_xlabel("beads P")
    axes[0].set_ylabel("apparent B_sn / B_bif")
    axes[0].legend(fontsize=7)
    last = [r for r in rows if r["T"] == Ts[min(1, len(Ts) - 1)]]
    for r in last:
        line, = axes[1].plot(B_grid, r["p_up"], "-", label=f"P={r['P']} up")
        axes[1].plot(B_grid, r["p_down"], "--", color=line.get_color())
    axes[1].axhline(0.5, color="0.6", lw=0.8)
    axes[1].set_xlabel("B")
    axes[1].set_ylabel("switching probability")
    axes[1].set_title(f"T = {last[0]['T']:g} s: solid from uniform, dashed from clustered", fontsize=9)
    axes[1].legend(fontsize=7)
    fig.suptitle("N=3 ring, A=1/s: apparent hysteresis ratio at finite P (SIMULATED)", fontsize=10)
    fig.tight_layout()
    OUT.mkdir(exist_ok=True)
    fig.savefig(OUT / "fig_apparent_ratio.png", dpi=130)
    (OUT / "fig_apparent_ratio.json").write_text(json.dumps(
        dict(B_grid=B_grid.tolist(), runs=runs, repetitions=repetitions, A=1.0, rows=rows, simulated=True), indent=1))


if __name__ == "__main__":
    main()
