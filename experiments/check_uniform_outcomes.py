"""Outcomes of uniform starts: the exact jump process against the likelihood's run law.

For a geometry of `fit_geometries` and a few B, run the exact jump process from the
uniform state (P = 600 beads, model time A T, no spin-down) and count where each run ended:
clustered in box k (its fullest box holds more than (1 + 1/N)/2 of the beads) or not
clustered; beside them the likelihood's outcome probabilities (`run_law`: each box, and
the uniform state) at the same conditions. Unclustered runs are summarised by their
per-box spread and their fullest box (runs still in transit when the shaker stops).

    python experiments/check_uniform_outcomes.py [--geometry row3_high] [--B 0.8 0.85 0.9]
        [--runs 1500] [--time 120] [--seed 7]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fit_geometries as fg  # noqa: E402
import granjax as gj  # noqa: E402
from granjax.inference import Channels, run_law  # noqa: E402
from granjax.stochastic import experiment  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--geometry", default="row3_high", choices=sorted(fg.GEOMETRIES))
    parser.add_argument("--B", type=float, nargs="+", default=[0.8, 0.85, 0.9])
    parser.add_argument("--runs", type=int, default=1500)
    parser.add_argument("--time", type=float, default=120.0, help="A T, model time")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    topology = fg.GEOMETRIES[args.geometry]()
    model = gj.GranularModel(topology, gj.EggersFlux(A=1.0))
    channels = Channels.of(topology)
    N, P = topology.n_boxes, fg.BEADS
    print(f"{args.geometry}: {args.runs} uniform starts per B, P = {P}, A T = {args.time:g}, no spin-down")
    for B in args.B:
        c = np.asarray(experiment(model, P, start="uniform", time=args.time, key=jax.random.key(args.seed),
                                  runs=args.runs, B=jnp.asarray(B)))
        clustered = c.max(axis=1) > 0.5 * (1 + 1 / N) * P
        shares = [float(np.mean(clustered & (np.argmax(c, axis=1) == k))) for k in range(N)]
        law = run_law(model, channels, jnp.asarray(float(P)), jnp.asarray(B), jnp.asarray(False),
                      jnp.asarray(args.time), jnp.asarray(0.5), jnp.asarray(2.0), use_spin_down=False)
        print(f"B = {B:g}: jump process, boxes {np.round(shares, 3).tolist()}, not clustered "
              f"{1 - float(np.mean(clustered)):.3f}; likelihood, boxes "
              f"{np.round(np.exp(np.asarray(law.log_p_box)), 3).tolist()}, uniform {float(np.exp(law.log_p_uniform)):.3f}")
        rest = c[~clustered]
        if len(rest):
            print(f"    {len(rest)} not clustered: per-box sd {np.round(np.std(rest - P / N, axis=0), 1).tolist()} beads, "
                  f"fullest box quartiles {np.percentile(rest.max(axis=1), [25, 50, 75]).tolist()}, "
                  f"95th percentile {np.percentile(rest.max(axis=1), 95):.0f}")


if __name__ == "__main__":
    main()
