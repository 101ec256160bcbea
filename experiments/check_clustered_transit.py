"""Where a clustered start is at the end of a short run, near and below the fold: the
exact jump process against the likelihood's run law.

A clustered start at B a little below B_sn drains through the fold's ghost, slowly and
with a large spread in timing; a little above, it keeps its cluster or escapes. The
script simulates `--runs` exact runs (ring of 3 by default, P = 600, no spin-down) from
the clustered start and prints the histogram of the fullest box's fraction at the end
beside the likelihood's (`run_law`), by default (kept runs at the deterministic drain's
end, escaped ones at the uniform state) and with a clustered start's timing
(`escape_drain=True, kept_lag=True`: kept runs spread along the drain by their lag,
escaped ones on their way back), with the total variation distance between the
histograms and the mean log-likelihood of the exact runs under each.

    python experiments/check_clustered_transit.py [--geometry ring3] [--B 0.66,0.679,0.70]
        [--time 60,120] [--runs 1000]

Found (2026-12-23, ring of 3, B_sn = 0.728, 800 runs, T = 60): at B = 0.679 the jump
process's fullest box is spread over 0.33-0.8 (33% below 0.4, 24% in 0.4-0.5, 19% in
0.5-0.6, 19% in 0.6-0.7, 4% in 0.7-0.8); the default law puts 72% at 0.448 (total
variation 0.475), the timing reading 0.102. B = 0.70: 0.318 and 0.225; B = 0.72: 0.271
and 0.348 (the lag is applied to the whole drain). Before the passage-time quadrature
was fixed (2026-12-20) the default law put 99.6% at 0.448 at B = 0.679: this condition
held 85% of the variance of the beta score in `fit_score_test.py --geometry ring3
--kappa 500 --shake-time 60 --coverage-design`.

Row of 3 (2026-12-25, `--geometry row3 --B 0.655,0.69 --time 120 --runs 800`, B_sn =
0.728; 0.655 is the lowest B of `fit_geometries.py`'s design): at B = 0.655 the jump
process's fullest box is at 0.33-0.4 in 67% of the runs, 0.4-0.5 in 22%, 0.5-0.6 in 9%,
0.6-0.7 in 1.5%; the default law puts every run below 0.4 (total variation 0.332, mean
log-likelihood of the exact runs -11.51), the timing reading 0.191 (-8.98). B = 0.69:
0.289 and 0.166 (-8.60 both). That condition (clustered starts at 30.88 Hz) held 95% of
the variance of the beta score in `fit_score_test.py --geometry row3`, with mean scores
at the truth t = +2.3 (kappa) and -2.3 (beta) over 10 seeds x 3 runs.
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax.inference import Channels, clustered_start_fullest_box, run_law, run_log_likelihood  # noqa: E402
from granjax.stochastic import experiment  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from fit_geometries import GEOMETRIES  # noqa: E402

EDGES = np.array([0.0, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--geometry", default="ring3", choices=sorted(GEOMETRIES))
    parser.add_argument("--B", default="0.66,0.679,0.70")
    parser.add_argument("--time", default="60,120")
    parser.add_argument("--runs", type=int, default=1000)
    parser.add_argument("--beads", type=int, default=600)
    args = parser.parse_args()
    model = gj.GranularModel(GEOMETRIES[args.geometry](), gj.EggersFlux(A=1.0))
    channels = Channels.of(model.topology)
    P = args.beads
    print(f"{args.geometry}, P = {P}, clustered start in box 1, no spin-down; B_sn = "
          f"{float(gj.single_peak_fold(model).B):.4f}")
    print("fullest-box fraction bins: " + " ".join(f"[{a:.1f},{b:.1f})" for a, b in zip(EDGES[:-1], EDGES[1:])))
    for T in map(float, args.time.split(",")):
        for B in map(float, args.B.split(",")):
            counts = np.asarray(experiment(model, P, start="clustered", time=T, key=jax.random.key(1),
                                           runs=args.runs, B=jnp.asarray([B])))[0]
            jump = np.histogram(counts.max(axis=1) / P, bins=EDGES)[0] / args.runs
            print(f"B = {B:.3f}, T = {T:g}: jump {np.round(jump, 3)}")
            for label, timing in (("default", False), ("timing", True)):
                law = run_law(model, channels, float(P), B, True, T, 0.0, 2.0, use_spin_down=False,
                              escape_drain=timing, kept_lag=timing)
                hist = np.asarray(clustered_start_fullest_box(law, channels, EDGES))
                score = np.mean(np.asarray(jax.jit(jax.vmap(lambda c: run_log_likelihood(
                    model, channels, c, B, True, 0, T, 0.0, 2.0, use_spin_down=False, escape_drain=timing,
                    kept_lag=timing)))(jnp.asarray(counts))))
                print(f"{label:>17}  {np.round(hist, 3)}  (total variation {0.5 * np.abs(hist - jump).sum():.3f}, "
                      f"mean log-likelihood of the exact runs {score:.2f})")


if __name__ == "__main__":
    main()
