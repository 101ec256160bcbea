"""Leaving the uniform state: the exact jump process's first passage against the likelihood's
passage law, channel by channel.

For a geometry of `fit_geometries` and one B: the exact jump process (P beads, vectorised
Gillespie on `granjax.stochastic.hop_rates`, any walls and wall factors) from the uniform state, recording
when a box first holds as many beads as the likelihood's exit point of its channel
(`run_law`'s x_exit: delta past the saddle on the line of that box) and which box it was;
beside it, per box and in total, the likelihood's probability of having passed by each
time (`_channel_law`, Langer's factors and the channels' competition included), and the
exact law of the 1-D line diffusion the passage moments come from (its generator on a fine
grid, reflecting at the uniform state, absorbing at the exit, by the matrix exponential).
Separates what the passage law gets wrong from what happens after the exit (recrossing,
drains).

    python experiments/check_uniform_passage.py [--geometry row3] [--B 0.9] [--runs 800]
        [--times 15 30 60 120] [--seed 1]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

import fit_geometries as fg  # noqa: E402
import granjax as gj  # noqa: E402
from granjax.inference import Channels  # noqa: E402
from granjax.stochastic import hop_rates, start_counts  # noqa: E402
from granjax._inference._likelihood import (_channel_law, diffusivity, passage_probability,  # noqa: E402
                                            potential_at_nodes)


def jump_first_passage(model, P, B, thresholds, t_max, runs, rng):
    """(time, box) of the first hop that brings some box k up to thresholds[k] beads."""
    N = model.n_boxes
    src, dst, _ = model.topology.hops
    # The jump process's own hop rates, compiled once for the whole batch (every run,
    # every step: one shape, one program).
    rates_of = jax.jit(lambda m: hop_rates(model, jnp.asarray(B), m, P))
    m = np.repeat(start_counts("uniform", N, P)[None], runs, axis=0)
    t = np.zeros(runs)
    hit, which = np.full(runs, np.inf), np.full(runs, -1)
    alive = np.ones(runs, bool)
    rows = np.arange(runs)
    while alive.any():
        rates = np.asarray(rates_of(jnp.asarray(m, jnp.float64)))
        total = rates.sum(1)
        t = np.where(alive, t + rng.exponential(1 / total), t)
        k = (np.cumsum(rates, 1) < (rng.random(runs) * total)[:, None]).sum(1)
        step = alive.astype(int)
        m[rows, src[k]] -= step
        m[rows, dst[k]] += step
        first = alive & (m[rows, dst[k]] >= thresholds[dst[k]]) & np.isinf(hit)
        hit[first] = t[first]
        which[first] = dst[k][first]
        alive = alive & (t < t_max) & np.isinf(hit)
    return hit, which


def exact_line_passage(line, B, P, x_exit, times, cells=400):
    """P(passage by t) of the line's diffusion dx = -D Phi' dt + sqrt(2D/P) dW from 1/N
    (reflecting) to x_exit (absorbing): the generator on `cells` nodes (rates symmetric in
    e^{-P Phi}), by the matrix exponential."""
    x = np.linspace(1.0 / line.N, x_exit, cells)
    h = abs(x[1] - x[0])
    phi = P * np.asarray(potential_at_nodes(line, jnp.asarray(x), jnp.asarray(B)))
    D = np.asarray(jax.vmap(lambda v: diffusivity(line, v, B))(jnp.asarray(x)))
    D_mid = 0.5 * (D[1:] + D[:-1]) / P
    up = D_mid / h**2 * np.exp(-(phi[1:] - phi[:-1]) / 2)
    down = D_mid / h**2 * np.exp((phi[1:] - phi[:-1]) / 2)
    Q = np.zeros((cells, cells))
    for j in range(cells - 1):
        Q[j, j + 1] += up[j]
        Q[j, j] -= up[j]
        Q[j + 1, j] += down[j]
        Q[j + 1, j + 1] -= down[j]
    Q[-1, :] = 0.0
    return [float(scipy.linalg.expm(Q * T)[0, -1]) for T in times]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--geometry", default="row3", choices=sorted(fg.GEOMETRIES))
    parser.add_argument("--B", type=float, default=0.9)
    parser.add_argument("--runs", type=int, default=800)
    parser.add_argument("--times", type=float, nargs="+", default=[15.0, 30.0, 60.0, 120.0])
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    topology = fg.GEOMETRIES[args.geometry]()
    model = gj.GranularModel(topology, gj.EggersFlux(A=1.0))
    channels = Channels.of(topology)
    N, P, B = topology.n_boxes, fg.BEADS, args.B
    laws = {}
    for i, box in enumerate(channels.reps):
        line = channels.line(model, i)
        laws[box] = (line, _channel_law(line, jnp.asarray(float(P)), jnp.asarray(B), jnp.asarray(False), True))
    x_exit = np.array([float(laws[channels.reps[channels.orbit[k]]][1].x_start) for k in range(N)])
    thresholds = np.ceil(P * (1 - (N - 1) * x_exit)).astype(int)
    hit, which = jump_first_passage(model, P, B, thresholds, max(args.times), args.runs,
                                    np.random.default_rng(args.seed))
    print(f"{args.geometry} at B = {B:g}, P = {P}, {args.runs} exact runs from the uniform state; "
          f"exit thresholds (beads) per box {thresholds.tolist()}")
    print("P(first passage by t): t, jump process per box | total; likelihood per box | total; "
          "exact 1-D line law per channel (one line, no competition)")
    exact = {box: exact_line_passage(line, B, P, float(law.x_start), args.times) for box, (line, law) in laws.items()}
    for j, T in enumerate(args.times):
        jump = [float(np.mean((hit <= T) & (which == k))) for k in range(N)]
        H = []
        for k in range(N):
            law = laws[channels.reps[channels.orbit[k]]][1]
            p = float(passage_probability(law.shape, law.log_scale, T))
            H.append(-np.log1p(-min(p, 1 - 1e-15)))
        total = 1 - np.exp(-sum(H))
        shares = [total * h / sum(H) for h in H]
        print(f"t = {T:6.1f}: jump {np.round(jump, 3).tolist()} | {np.mean(hit <= T):.3f};  likelihood "
              f"{np.round(shares, 3).tolist()} | {total:.3f};  1-D exact "
              f"{ {box: round(v[j], 3) for box, v in exact.items()} }")


if __name__ == "__main__":
    main()
