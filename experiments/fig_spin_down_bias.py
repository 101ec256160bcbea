"""The N = 2 spin-down bias (seed Fig. 1 discussion): counting after the shaker stops pushes
the counts towards {1, 0}.

P = 600 beads in two boxes, shaken at B for T seconds from the uniform start
(A = `--rate`/s), then counted either while shaking or after a spin-down over t_off seconds
(f falls linearly to 0, B = B0 (1 - s)^-2 -> infinity). Plotted: the mean fraction in the
emptier box against B, beside the deterministic stable branch of F(n) = F(1 - n) and the
exact finite-P stationary law (product form). SIMULATED DATA.
Writes experiments/output/fig_spin_down_bias.png and .json.

    python experiments/fig_spin_down_bias.py [--quick] [--rate 1]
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
from granjax.stochastic import product_form_stationary  # noqa: E402
from granjax.stochastic import experiment  # noqa: E402


OUT = pathlib.Path(__file__).resolve().parent / "output"


def minority_branch(model, B):
    """Deterministic stable minority fraction: the root n < 1/2 of F(n) = F(1 - n) (B > 1)."""
    if B <= 1:
        return 0.5
    grid = np.linspace(1e-6, 0.5 - 1e-9, 20001)
    F = lambda n: np.asarray(model.flux(jnp.asarray(n), B, 2))
    g = F(grid) - F(1 - grid)
    i = int(np.flatnonzero(np.sign(g[1:]) != np.sign(g[:-1]))[0])
    eq = gj.equilibrium(model, B, jnp.array([grid[i], 1 - grid[i]]))
    return float(jnp.min(eq.n))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--rate", type=float, default=1.0, help="flux prefactor A in 1/s")
    parser.add_argument("--runs", type=int, default=200)
    args = parser.parse_args()
    P, A = 600, args.rate
    model = gj.GranularModel(gj.Topology.pair(), gj.EggersFlux(A=A))
    if args.quick:
        B_grid, T, t_offs, runs = np.linspace(1.1, 2.0, 4), 60.0 / A, [30.0 / A], 40
    else:
        B_grid, T, t_offs, runs = np.linspace(1.05, 2.5, 12), 200.0 / A, [10.0 / A, 30.0 / A, 100.0 / A], args.runs
    t0 = time.perf_counter()
    key = jax.random.PRNGKey(7)
    live = np.asarray(experiment(model, P, start="uniform", time=T, key=key, runs=runs, B=jnp.asarray(B_grid)))
    rest = {t: np.asarray(experiment(model, P, start="uniform", time=T, key=key, runs=runs,
                                     B=jnp.asarray(B_grid), spin_down=t)) for t in t_offs}
    wall = time.perf_counter() - t0
    det = [minority_branch(model, float(b)) for b in B_grid]
    exact = []
    for b in B_grid:
        states, pi = product_form_stationary(model, P, float(b))
        exact.append(float(np.asarray(pi) @ states.min(1)) / P)
    m_live = live.min(-1).mean(-1) / P
    m_rest = {t: r.min(-1).mean(-1) / P for t, r in rest.items()}
    zero_rest = {t: (r.min(-1) == 0).mean(-1) for t, r in rest.items()}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    ax.plot(B_grid, det, "k-", label="deterministic stable branch")
    ax.plot(B_grid, exact, "k:", label=f"exact stationary law, P={P}")
    ax.plot(B_grid, m_live, "o", color="C0", label="simulated, counted while shaking")
    for i, t in enumerate(t_offs):
        ax.plot(B_grid, m_rest[t], "s", color=f"C{i + 1}", label=f"counted after spin-down, A t_off = {A * t:g}")
    ax.set_xlabel("B")
    ax.set_ylabel("mean fraction in the emptier box")
    ax.legend(fontsize=7)
    ax = axes[1]
    for i, t in enumerate(t_offs):
        ax.plot(B_grid, zero_rest[t], "s-", color=f"C{i + 1}", label=f"A t_off = {A * t:g}")
    ax.plot(B_grid, (live.min(-1) == 0).mean(-1), "o-", color="C0", label="while shaking")
    ax.set_xlabel("B")
    ax.set_ylabel("fraction of runs counted exactly {1, 0}")
    ax.legend(fontsize=7)
    fig.suptitle(f"N=2, P={P}, A={A:g}/s, shaken {T:g} s, {runs} runs per point (SIMULATED)", fontsize=10)
    fig.tight_layout()
    OUT.mkdir(exist_ok=True)
    fig.savefig(OUT / "fig_spin_down_bias.png", dpi=130)
    (OUT / "fig_spin_down_bias.json").write_text(json.dumps(dict(
        P=P, A=A, T=T, runs=runs, B=B_grid.tolist(), deterministic=det, exact_stationary=exact,
        live_minority=m_live.tolist(), rest_minority={str(t): v.tolist() for t, v in m_rest.items()},
        rest_exactly_one_zero={str(t): v.tolist() for t, v in zero_rest.items()},
        simulation_seconds=wall, simulated=True), indent=1))
    print(f"{runs * len(B_grid) * (1 + len(t_offs))} simulated experiments in {wall:.1f} s")
    for j, b in enumerate(B_grid):
        print(f"B={b:.3f}: deterministic {det[j]:.4f}, exact {exact[j]:.4f}, live {m_live[j]:.4f}, "
              + ", ".join(f"spin-down {A * t:g}: {m_rest[t][j]:.4f}" for t in t_offs))


if __name__ == "__main__":
    main()
