"""The counts of a kept cluster's nearly empty boxes: exact runs, the exact stationary law,
and the likelihood's Gaussian.

A clustered start above B_bif keeps its cluster; what a run then tells about the
parameters is in the few beads left in the other boxes. This script compares, on the ring
of 3 at P = 600 (Eggers' law, rate 1, gamma = 2, clustered start in box 1, every run of
which kept its cluster):

- the exact jump process (`granjax.stochastic.experiment`, with the spin-down if given):
  mean, variance and correlation of the two low boxes' counts;
- the exact stationary product-form law of the zero-range process (equal walls, no
  spin-down; the reference for T -> infinity; `product_form_stationary`), restricted to
  m_2, m_3 <= a cut far past the cluster's low-box spread;
- the likelihood's law of a kept cluster (`granjax.inference.run_law`, its last node):
  the counted state's low-box mean (the mean field moved by the next order's offset,
  `granjax.stochastic.linear_noise_moments`) and the marginal variance of its Gaussian
  on the simplex (with the lattice's 1/12 bead^2);
- without spin-down, the same next order of the system-size expansion from the exact
  start by an independent route (`moment_closure_low_boxes`: classical RK4 on the mean
  field, the linear-noise covariance and the mean's offset together at 30000 steps).

    python experiments/check_kept_cluster_counts.py [--B 1.0,1.25,1.42] [--shake-time 300]
        [--spin-down 0] [--runs 3000] [--seed 1]

Before the offset (to 2026-12-24) the likelihood's Gaussian sat at the mean-field state
P n* (8.260 / 1.828 / 0.477 beads at the default B), where the exact law of a box holding
a few beads does not: the product form's sum over j <= m is the continuum's
integral to m + 1/2 (half a bead lower) and its skew lifts the mean back by about
1/(2 alpha) of a bead (F ~ n^alpha), so its mean is about P n* - 1/4 for alpha = 2 and
further below once the box holds about one bead (issue 12, item 5: "the exact law where
P and N are small").
"""

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax.inference import Channels, run_law  # noqa: E402
from granjax.stochastic import experiment, noise_matrix, product_form_stationary  # noqa: E402

BEADS = 600
GAMMA = 2.0


def exact_runs(model, B, shake_time, spin_down, runs, seed):
    """(kept runs' low-box counts (k, 2), share kept) from the exact jump process."""
    counts = np.asarray(experiment(model, BEADS, start="clustered", time=shake_time, key=jax.random.key(seed),
                                   runs=runs, B=B, spin_down=spin_down if spin_down > 0 else None))
    kept = (np.argmax(counts, axis=1) == 0) & (counts[:, 0] > 0.6 * BEADS)
    return counts[kept][:, 1:].astype(float), float(np.mean(kept))


def product_form_low_boxes(model, B, cut):
    """Mean (2,), covariance (2, 2) of the low boxes' counts under the stationary product
    form (`granjax.stochastic.product_form_stationary`) restricted to m_2, m_3 <= cut (the
    basin of the cluster in box 1), and the restricted law's mass on the cut's edge (a cut
    that is not far enough past the cluster's spread is refused in `main`)."""
    states, pi = product_form_stationary(model, BEADS, B)
    states, pi = np.asarray(states), np.asarray(pi)
    inside = (states[:, 1] <= cut) & (states[:, 2] <= cut)
    low, pi = states[inside][:, 1:].astype(float), pi[inside] / pi[inside].sum()
    mean = pi @ low
    d = low - mean
    cov = (d * pi[:, None]).T @ d
    edge = float(pi[(low[:, 0] == cut) | (low[:, 1] == cut)].sum())
    return mean, cov, edge


def likelihood_kept_cluster(model, B, shake_time, spin_down):
    """The likelihood's kept cluster (last node of its clustered-start law): low-box mean
    counts (2,) and the marginal covariance (2, 2) of its Gaussian on the simplex."""
    channels = Channels.of(model.topology)
    law = run_law(model, channels, jnp.float64(BEADS), jnp.float64(B), jnp.asarray(True), jnp.float64(shake_time),
                  jnp.float64(spin_down), jnp.float64(GAMMA))
    n = np.asarray(law.counted[0][-1])
    g = np.asarray(law.g[0][-1])  # the precisions the density uses (floored, lattice cell added)
    s = 1.0 / g
    cov = BEADS * (np.diag(s) - np.outer(s, s) / s.sum())  # the Gaussian's covariance on sum m = P
    return BEADS * n[1:], cov[1:, 1:], float(np.exp(np.asarray(law.log_p_kept)[0]))


def moment_closure_low_boxes(model, B, shake_time, steps=30000):
    r"""Low-box mean counts (2,) of the next order of the system-size expansion from the
    exact start (every bead in box 1), no spin-down: the mean field n(t), the linear-noise
    covariance $\dot C = JC + CJ^\top + D$ and the mean's offset
    $\dot\delta = J\delta + \tfrac12 \sum_{ij} \partial_i\partial_j v\, C_{ij}/P$
    (classical RK4 on the three together; P(n + delta) is the mean in beads)."""
    v = lambda n: model.vector_field(n, B)  # noqa: E731
    hessian = jax.hessian(v)

    def rates(y):
        n, C, delta = y
        J = jax.jacfwd(v)(n)
        return (v(n), J @ C + C @ J.T + noise_matrix(model, n, B),
                J @ delta + 0.5 * jnp.einsum("kij,ij->k", hessian(n), C) / BEADS)

    h = shake_time / steps

    def step(y, _):
        add = lambda y, k, c: jax.tree_util.tree_map(lambda a, b: a + c * b, y, k)  # noqa: E731
        k1 = rates(y)
        k2 = rates(add(y, k1, h / 2))
        k3 = rates(add(y, k2, h / 2))
        k4 = rates(add(y, k3, h))
        return jax.tree_util.tree_map(lambda a, b1, b2, b3, b4: a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4),
                                      y, k1, k2, k3, k4), None

    start = (model.clustered_state(0), jnp.zeros((3, 3)), jnp.zeros(3))
    (n, _, delta), _ = jax.jit(lambda y: jax.lax.scan(step, y, None, length=steps))(start)
    return BEADS * np.asarray(n + delta)[1:]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--B", default="1.0,1.25,1.42")
    parser.add_argument("--shake-time", type=float, default=300.0)
    parser.add_argument("--spin-down", type=float, default=0.0, help="t_off in model time (rate 1); 0: none")
    parser.add_argument("--runs", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--cut", type=int, default=60, help="largest low-box count summed in the product form")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    truth = gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux(A=1.0))
    fitted = gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux())  # alpha = beta = 2: the same law
    rows = []
    for B in (float(b) for b in args.B.split(",")):
        low, kept = exact_runs(truth, B, args.shake_time, args.spin_down, args.runs, args.seed)
        pf_mean, pf_cov, edge = product_form_low_boxes(truth, B, args.cut)
        if edge > 1e-9:
            raise SystemExit(f"check_kept_cluster_counts: at B = {B} the product form has mass {edge:.1e} on the "
                             f"cut m = {args.cut}: raise --cut")
        lk_mean, lk_cov, lk_kept = likelihood_kept_cluster(fitted, B, args.shake_time, args.spin_down)
        mc_mean = moment_closure_low_boxes(truth, B, args.shake_time) if args.spin_down == 0 else np.full(2, np.nan)
        rows.append({
            "B": B, "kept": kept, "kept_model": lk_kept, "runs": len(low),
            "exact_mean": float(low.mean()), "exact_mean_se": float(low.std(ddof=1) / np.sqrt(2 * len(low))),
            "exact_var": float(low.var(axis=0, ddof=1).mean()), "exact_corr": float(np.corrcoef(low.T)[0, 1]),
            "product_form_mean": float(pf_mean.mean()), "product_form_var": float(np.diag(pf_cov).mean()),
            "product_form_corr": float(pf_cov[0, 1] / np.sqrt(pf_cov[0, 0] * pf_cov[1, 1])),
            "product_form_edge_mass": edge,
            "likelihood_mean": float(lk_mean.mean()), "likelihood_var": float(np.diag(lk_cov).mean()),
            "likelihood_corr": float(lk_cov[0, 1] / np.sqrt(lk_cov[0, 0] * lk_cov[1, 1])),
            "moment_closure_mean": float(mc_mean.mean()),
        })
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"ring of 3, P = {BEADS}, clustered start, T = {args.shake_time:g}, t_off = {args.spin_down:g} "
          f"(product form: T -> infinity, no spin-down); low-box counts in beads, averaged over the two boxes")
    print(f"{'B':>5s} {'kept':>5s} | {'exact mean':>14s} {'var':>6s} {'corr':>5s} | {'prod.form mean':>14s} "
          f"{'var':>6s} {'corr':>5s} | {'likelihood mean':>15s} {'var':>6s} {'corr':>5s} | {'next order mean':>15s}")
    for r in rows:
        print(f"{r['B']:5.3f} {r['kept']:5.3f} | {r['exact_mean']:8.3f}+-{r['exact_mean_se']:.3f} "
              f"{r['exact_var']:6.3f} {r['exact_corr']:5.2f} | {r['product_form_mean']:14.3f} "
              f"{r['product_form_var']:6.3f} {r['product_form_corr']:5.2f} | {r['likelihood_mean']:15.3f} "
              f"{r['likelihood_var']:6.3f} {r['likelihood_corr']:5.2f} | {r['moment_closure_mean']:15.3f}")


if __name__ == "__main__":
    main()
