"""Transient saddle states (seed, Fig. 3d discussion): from near-uniform, one box empties and
two fill equally (the saddle) before one of them takes all; at B >> 1 the system is frozen
there. Time series at B = 1.56 and B = 5 from (1/3, 1/3, 1/3) + 1e-3 (-2, 1, 1)/sqrt6 +
eta (0, 1, -1)/sqrt2, with the time spent within 0.05 of the saddle against eta, compared
with the linear escape law dwell(eta/10) - dwell(eta) = ln(10) / lambda_u.

Writes output/fig_transients.png and .json. Usage: python experiments/fig_transients.py [--quick]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
import granjax.plots as pp  # noqa: E402


OUT = pathlib.Path(__file__).parent / "output"
RADIUS = 0.05


def start(eta):
    return (jnp.full(3, 1 / 3) + 1e-3 * jnp.array([-2.0, 1.0, 1.0]) / np.sqrt(6)
            + eta * jnp.array([0.0, 1.0, -1.0]) / np.sqrt(2))


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer offsets")
    args = parser.parse_args()
    OUT.mkdir(exist_ok=True)
    model = gj.GranularModel(gj.Topology.cyclic(3))
    run = eqx.filter_jit(lambda m, B, n0, ts: gj.phase_plane.saddle_transient(m, B, n0, ts, radius=RADIUS))
    etas = (1e-5, 1e-6, 1e-7) if args.quick else (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9)
    fig, axes = pp.figure(1, 2, figsize=(11.0, 4.0))
    report = {"radius": RADIUS, "cases": []}
    for ax, (B, t_max) in zip(axes, ((1.56, 1e4), (5.0, 1e10))):
        ts = jnp.concatenate([jnp.zeros(1), jnp.logspace(-2, np.log10(t_max), 4000)])
        outs = [run(model, jnp.asarray(B), start(eta), ts) for eta in etas]
        dwell = np.array([float(o.dwell) for o in outs])
        lam = float(outs[0].unstable_eigenvalue)
        saddle = np.asarray(outs[0].saddles)[np.asarray(outs[0].saddle_valid)][0]
        shown = outs[len(outs) // 2]
        for k in range(3):
            ax.semilogx(np.asarray(ts)[1:], np.asarray(shown.ys)[1:, k], label=f"$n_{k + 1}$")
        near = np.asarray(shown.distance) < RADIUS
        ax.fill_between(np.asarray(ts)[1:], 0, 1, where=near[1:], color="0.85", label="near the saddle")
        ax.set_xlabel("t")
        ax.set_ylabel("box fractions")
        ax.set_ylim(0, 1)
        ax.set_title(f"B = {B:g}: eta = {etas[len(etas) // 2]:.0e}, {float(shown.dwell):.4g} time units within "
                     f"{RADIUS} of {np.round(saddle, 3).tolist()}", fontsize=8)
        ax.legend(fontsize=8, loc="center left")
        per_decade = np.diff(dwell)
        report["cases"].append({"B": B, "saddle": saddle.tolist(), "lambda_u": lam, "eta": list(etas),
                                "dwell": dwell.tolist(), "dwell_per_decade": per_decade.tolist(),
                                "ln10_over_lambda_u": np.log(10) / lam, "ok": [bool(o.ok) for o in outs]})
        print(f"B={B}: saddle {np.round(saddle, 5).tolist()}, lambda_u={lam:.4g}; dwell within {RADIUS}: "
              f"{np.round(dwell, 2).tolist()}; per decade of eta {np.round(per_decade, 2).tolist()} "
              f"vs ln10/lambda_u = {np.log(10) / lam:.4g}")
    pp.save(fig, OUT / "fig_transients.png")
    (OUT / "fig_transients.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {OUT / 'fig_transients.png'} and .json")


if __name__ == "__main__":
    main()
