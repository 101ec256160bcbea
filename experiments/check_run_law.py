"""The likelihood's run law against the exact jump process, condition by condition: where
the calibration's uncertainties come from, and where the model still departs from it.

For each B, many exact runs (P beads, T model time units at A = 1, no spin-down) from
  * a uniform start: the fraction still below the one-high saddle's high box at the end
    (a proxy for "still uniform") against the law's P(still at the uniform state);
  * a clustered start (every bead in box 1): the mean and variance of each low box's count
    among runs that kept their cluster, against the law's kept state and its width P/g,
    with the linear-noise widths (default) and the product-form ones (--compare).

    python experiments/check_run_law.py [--geometry ring3 row3 ring4 ...] [--B 0.8,0.9]
        [--runs 600] [--beads 600] [--time 120]

Prints one line per geometry, B and start. Runs on the CPU in about a minute per geometry.
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax.inference import Channels  # noqa: E402
from granjax.inference import line_equilibria, line_of  # noqa: E402
from granjax.stochastic import experiment  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from fit_geometries import GEOMETRIES  # noqa: E402


def run_law(model, channels, P, B, clustered, T, linear_noise=True):
    # The likelihood's law of one run's end state, without spin-down (A t_off = 0).
    return gj.inference.run_law(model, channels, P, B, clustered, T, 0.0, 2.0, use_spin_down=False,
                                linear_noise=linear_noise)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--geometry", nargs="+", default=["ring3", "row3", "ring4"], choices=sorted(GEOMETRIES))
    parser.add_argument("--B", default="0.6,0.75,0.85,0.9,0.93")
    parser.add_argument("--runs", type=int, default=600)
    parser.add_argument("--beads", type=int, default=600)
    parser.add_argument("--time", type=float, default=120.0)
    parser.add_argument("--compare", action="store_true", help="also the product-form widths")
    args = parser.parse_args()
    Bs = [float(b) for b in args.B.split(",")]
    P, T = args.beads, args.time
    for name in args.geometry:
        topology = GEOMETRIES[name]()
        model = gj.GranularModel(topology, gj.PowerFlux(alpha=2.0, beta=2.0))
        simulator = gj.GranularModel(topology, gj.EggersFlux(A=1.0))
        channels = Channels.of(topology)
        box0 = channels.orbit[0]
        runs = {start: np.asarray(experiment(simulator, P, start=start, time=T, key=jax.random.key(11),
                                             runs=args.runs, B=jnp.asarray(Bs)))
                for start in ("uniform", "clustered")}
        for i, B in enumerate(Bs):
            law = run_law(model, channels, P, B, False, T)
            _, x_saddle, exists = line_equilibria(line_of(model, 0), B)
            saddle_high = 1 - (topology.n_boxes - 1) * float(x_saddle) if bool(exists) else 1.0 / topology.n_boxes
            below = np.mean(runs["uniform"][i].max(axis=1) / P < saddle_high)
            se = np.sqrt(max(below * (1 - below), 1.0 / args.runs) / args.runs)
            print(f"{name:>9} B={B:.3f} uniform start: P(max box < saddle's {saddle_high:.3f}) exact "
                  f"{below:.3f} ± {se:.3f}, law P(uniform) {float(np.exp(law.log_p_uniform)):.3f}", flush=True)
            counts = runs["clustered"][i]
            kept = counts[counts[:, 0] > P / 2]
            line = f"{name:>9} B={B:.3f} clustered start: kept {len(kept) / len(counts):.3f}"
            if len(kept) > 10:
                for linear_noise in (True, False) if args.compare else (True,):
                    law = run_law(model, channels, P, B, True, T, linear_noise)
                    var = P / np.asarray(law.g[box0])[-1]
                    if linear_noise:
                        mean = P * np.asarray(law.counted[box0])[-1]
                        line += f"; low boxes' mean exact {np.round(kept.mean(0)[1:], 1)} law {np.round(mean[1:], 1)}"
                    tag = "linear noise" if linear_noise else "product form"
                    line += f"; variance exact/law ({tag}) {np.round(kept.var(0)[1:] / var[1:], 2)}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
