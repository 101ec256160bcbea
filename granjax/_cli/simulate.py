"""`granjax simulate`: the exact P-bead jump process under the seed's protocol (shake, spin down, count)."""

from __future__ import annotations

import sys

import numpy as np

from granjax._core import compiled

from ._common import CLIError, check_B, real, Progress, add_model_arguments, emit_json, integer, model_from_arguments, non_negative, positive, seed


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="finite-P stochastic runs (exact Gillespie or tau-leaping): counts after shaking",
        description="Start --runs runs of --beads beads from --start, shake for --time seconds at "
        "constant drive (--B, or --frequency with B = kappa / f^gamma), optionally spin the shaker "
        "down over --spin-down seconds, and report the counts in every box. A bead leaves a box "
        "over one wall at rate P F(m/P) with F = A n^2 exp(-N^2 B n^2), A = --rate per second.",
    )
    add_model_arguments(p)
    p.add_argument("--beads", type=integer(low=1), required=True, help="number of beads P (>= 1)")
    p.add_argument("--B", type=positive, default=None, help="drive B (> 0)")
    p.add_argument("--frequency", type=positive, default=None, help="shaking frequency f in Hz (needs --kappa)")
    p.add_argument("--kappa", type=positive, default=None, help="B = kappa / f^gamma")
    p.add_argument("--gamma", type=positive, default=2.0, help="exponent gamma of B = kappa / f^gamma (default 2)")
    p.add_argument("--rate", type=positive, default=1.0, help="flux prefactor A in 1/s (default 1); times are seconds")
    p.add_argument("--time", type=non_negative, required=True, help="shaking time T in seconds (>= 0)")
    p.add_argument("--start", default="uniform", help="uniform (counts as equal as possible) or clustered (all in box 1)")
    p.add_argument("--runs", type=integer(low=1), default=100, help="number of independent runs (>= 1)")
    p.add_argument("--seed", type=seed, default=0, help="random seed (same seed, same runs)")
    p.add_argument("--spin-down", type=non_negative, default=None, metavar="T_OFF",
                   help="the shaker stops over T_OFF seconds (f -> 0, B -> infinity); count at rest")
    p.add_argument("--method", choices=("exact", "tau"), default="exact",
                   help="exact Gillespie (default) or binomial tau-leaping (approximate, faster at large P)")
    p.add_argument("--record", type=integer(low=0, high=100_000), default=0, metavar="K",
                   help="also record K evenly spaced times during the shaking, in a second set of "
                   "--runs runs from the same seed (statistically equivalent, not the same runs)")
    p.add_argument("--max-events", type=real(low=1.0), default=None,
                   help="refuse work beyond this many hops over all runs (default 2e9, by an upper bound)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="histogram of the final counts, or the runs over time with --record")
    p.set_defaults(func=run)


def _drive(args):
    import granjax as gj

    if (args.B is None) == (args.frequency is None):
        raise CLIError("give exactly one of --B or --frequency (with --kappa)")
    if args.B is not None:
        if args.kappa is not None:
            raise CLIError("--kappa goes with --frequency, not with --B")
        return float(check_B(args.B, "--B")[0]), None
    if args.kappa is None:
        raise CLIError("--frequency needs --kappa (B = kappa / f^gamma)")
    fmap = gj.FrequencyMap(kappa=args.kappa, gamma=args.gamma)
    B = float(fmap.B(args.frequency))
    check_B(B, f"B = kappa / f^gamma = {args.kappa:g} / {args.frequency:g}^{args.gamma:g}:")
    return B, fmap


MAX_EVENTS = 2_000_000_000  # hops over all runs, by the bound below


def _event_bound(model, B, P, time):
    """An upper bound on the hops of one run: P beads, each wall's flux at its largest."""
    F_max = float(_largest_flux(model, np.asarray(B, np.float64)))
    walls = len(model.topology.walls)
    return 2 * walls * P * F_max * time


@compiled
def _largest_flux(model, B):
    # One program (op by op the flux on the grid is eight eager ones, each compiled on a
    # new machine); a program of granjax's, so the command line stores it with the others.
    import jax.numpy as jnp

    n = jnp.linspace(0.0, 1.0, 4097)
    return jnp.max(model.flux(n, B * jnp.min(model.topology.wall_factors), model.n_boxes))


def run(args) -> int:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from granjax.stochastic import simulate_runs
    from granjax.stochastic import STARTS, experiment, start_counts
    from granjax.stochastic import is_clustered

    if args.start not in STARTS:
        raise CLIError(f"--start {args.start!r} is unknown; choose uniform or clustered")
    B, fmap = _drive(args)
    model = model_from_arguments(args)
    model = eqx.tree_at(lambda m: m.flux.A, model, jnp.asarray(args.rate, dtype=jnp.float64))
    per_run = _event_bound(model, B, args.beads, args.time + (args.spin_down or 0.0))
    limit = args.max_events or MAX_EVENTS
    if per_run * args.runs > limit:
        raise CLIError(
            f"{args.runs:,} runs of {args.time:g} s at P={args.beads} could take up to "
            f"{per_run * args.runs:.3g} hops (bound: every wall at its largest flux), more than "
            f"--max-events {limit:.3g}; shorten --time, lower --runs, or raise --max-events")
    if per_run * args.runs > 1e8 and not args.quiet:
        print(f"simulate: {args.runs:,} runs, up to {per_run * args.runs:.3g} hops; this may take a while",
              file=sys.stderr, flush=True)
    key = jax.random.PRNGKey(args.seed)
    progress = Progress("simulate", args.runs, enabled=not args.quiet)
    kwargs = {"B": B} if fmap is None else {"frequency": args.frequency, "frequency_map": fmap}
    counts = np.asarray(experiment(model, args.beads, start=args.start, time=args.time, key=key,
                                   runs=args.runs, spin_down=args.spin_down, method=args.method, **kwargs))
    progress(args.runs)
    traj = ts = None
    if args.record:
        ts = np.linspace(args.time / args.record, args.time, args.record)
        c0 = jnp.asarray(start_counts(args.start, model.n_boxes, args.beads))
        path = simulate_runs(model, B, c0, jnp.asarray(ts), key=key, runs=args.runs, method=args.method)
        traj = np.asarray(path.counts)
    P = args.beads
    clustered = np.asarray(is_clustered(counts))
    if args.json:
        payload = {
            "boxes": model.n_boxes, "topology": model.topology.name, "beads": P, "B": B,
            "frequency": args.frequency, "rate": args.rate, "time": args.time, "start": args.start,
            "runs": args.runs, "seed": args.seed, "spin_down": args.spin_down, "method": args.method,
            "counts": counts.astype(int).tolist(),
            "mean_fractions": (counts.mean(axis=0) / P).tolist(),
            "clustered_fraction": float(clustered.mean()),
            "clustered_threshold": 0.5 * (1 + 1 / model.n_boxes),
        }
        if traj is not None:
            payload["record_times"] = ts.tolist()
            payload["trajectories"] = traj.astype(int).tolist()
        emit_json(payload)
    else:
        print(f"{args.runs} runs, P={P}, N={model.n_boxes}, B={B:.6g}, T={args.time:g} s, start {args.start}"
              + (f", spin-down {args.spin_down:g} s" if args.spin_down is not None else ""))
        print(f"mean fractions {np.round(counts.mean(axis=0) / P, 4).tolist()}; clustered in {clustered.mean():.3f} of runs")
    if args.plot:
        _plot(args.plot, counts, traj, ts, model.n_boxes, P, B)
    return 0


def _plot(path, counts, traj, ts, N, P, B):
    import granjax.plots as gp

    fig, ax = gp.figure(figsize=(6.0, 4.0))
    if traj is None:
        bins = np.linspace(0, 1, min(P, 60) + 1)
        for k in range(N):
            ax.hist(counts[:, k] / P, bins=bins, alpha=0.5, label=f"box {k + 1}")
        ax.set_xlabel("fraction n_k at the end")
        ax.set_ylabel("runs")
    else:
        for r in range(min(len(traj), 12)):
            for k in range(N):
                ax.plot(ts, traj[r, :, k] / P, color=f"C{k}", lw=0.7, alpha=0.7)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("fraction n_k")
    ax.set_title(f"N={N}, P={P}, B={B:.4g}: {len(counts)} runs", fontsize=9)
    ax.legend(fontsize=8) if traj is None else None
    gp.save(fig, path)
