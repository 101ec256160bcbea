"""`granjax sweep`: settle many B values from the chosen starts to their attractors."""

from __future__ import annotations

import sys

import numpy as np

from ._common import CLIError, check_B, Progress, add_model_arguments, emit_json, integer, model_from_arguments, parse_range, positive, seed


MAX_ELEMENTS = 4_000_000


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="integrate to the attractor for many B values (vmapped diffrax)",
        description="Integrate dn/dt from each start at each B until it rests at a stable "
        "equilibrium (unstable rest points are left with a small kick), in one compiled call.",
    )
    add_model_arguments(p)
    p.add_argument("--B", required=True, help="B values: a number or START:STOP:COUNT (both ends included)")
    p.add_argument("--start", default="uniform",
                   help="uniform, clustered, or both comma-separated (uniform,clustered)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the uniform start's 1e-6 perturbation")
    p.add_argument("--rtol", type=positive, default=1e-8, help="ODE relative tolerance")
    p.add_argument("--atol", type=positive, default=1e-10, help="ODE absolute tolerance")
    p.add_argument("--t-max", type=positive, default=None,
                   help="longest integration time (model units; default granjax.dynamics.DEFAULT_T_MAX, 1e9)")
    p.add_argument("--chunk-size", type=integer(low=1), default=None, help="elements per compiled call (default: 32 x lanes: 4096 on CPU, 524288 on GPU)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="draw the largest fraction against B to FILE (PNG)")
    p.add_argument("--max-elements", type=integer(low=1), default=None,
                   help="refuse sweeps of more (B, start) elements than this (default 4,000,000)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    import jax

    import granjax as gj

    limit = args.max_elements or MAX_ELEMENTS
    B = parse_range(args.B, "--B", max_count=limit, limit_option="--max-elements")
    B = check_B(B, "--B")
    starts = [s.strip() for s in args.start.split(",") if s.strip()]
    if not starts:
        raise CLIError(f"--start needs at least one of {', '.join(gj.dynamics.STARTS)}, got {args.start!r}")
    for s in starts:
        if s not in gj.dynamics.STARTS:
            raise CLIError(f"--start {s!r} is unknown; choose from {', '.join(gj.dynamics.STARTS)}")
    elements = len(B) * len(starts)
    if elements > limit:
        raise CLIError(f"{len(B):,} B values x {len(starts)} start(s) = {elements:,} elements, more than "
                       f"--max-elements {limit:,} (about a minute per million on 2 cores); ask for fewer "
                       "or raise --max-elements")
    model = model_from_arguments(args)
    key = jax.random.key(args.seed)
    all_B = np.concatenate([B] * len(starts))
    n0 = np.concatenate([
        np.repeat(np.asarray(gj.initial_state(model, s, key=key))[None], len(B), axis=0) for s in starts
    ])
    start_of = sum(([s] * len(B) for s in starts), [])
    show = (not args.quiet) and len(all_B) > (args.chunk_size or gj.dynamics.default_chunk_size())
    progress = Progress("granjax sweep", len(all_B), enabled=show)
    result = gj.sweep(model, all_B, n0, chunk_size=args.chunk_size, progress=progress,
                      rtol=args.rtol, atol=args.atol,
                      t_max=gj.dynamics.DEFAULT_T_MAX if args.t_max is None else args.t_max)
    converged = result.converged & result.stable
    n_bad = int((~converged).sum())
    if n_bad:
        names = [gj.dynamics.STATUS_NAMES[int(s)] for s in np.asarray(result.status)[~converged]]
        counts = {n: names.count(n) for n in dict.fromkeys(names)}
        hint = {"time limit reached": "the flow is slow there (deep in the clustered regime, the fluxes "
                                      "fall like exp(-N^2 B n^2)): raise --t-max",
                "max ODE steps reached": "raise the step limit or loosen --rtol/--atol"}
        detail = "; ".join(f"{k}: {v}" + (f" ({hint[k]})" if k in hint else "") for k, v in counts.items())
        # Several clusters that exchange beads only over near-empty boxes coarsen on times
        # that grow like 1/F(cluster) ~ exp(N^2 B n^2): no practical t_max ends that, and
        # the state at t_max is the metastable one a shaking of finite duration shows.
        clusters = (np.asarray(result.final)[~converged] > 2.0 / model.n_boxes).sum(axis=-1)
        several = sum(1 for n, c in zip(names, clusters) if n == "time limit reached" and c >= 2)
        if several:
            detail += (f"; of those, {several} hold several clusters (two or more boxes "
                       f"above 2/N of the beads) still coarsening at t_max: a metastable state")
        print(f"granjax sweep: {n_bad} of {len(all_B)} elements did not reach a stable equilibrium: "
              f"{detail} (see 'status' in --json)", file=sys.stderr)
    if args.json:
        emit_json({
            "boxes": model.n_boxes,
            "topology": model.topology.name,
            "B": all_B,
            "start": start_of,
            "final": result.final,
            "stable": result.stable,
            "converged": result.converged,
            "status": [gj.dynamics.STATUS_NAMES[int(s)] for s in result.status],
            "time": result.time,
            "kicks": result.kicks,
        })
    elif not args.plot:
        peak = result.final.max(axis=-1)
        for b, s, p, ok in zip(all_B, start_of, peak, converged):
            print(f"B={b:.6g} start={s} largest_fraction={p:.10f} {'ok' if ok else 'NOT CONVERGED'}")
    if args.plot:
        import granjax.plots as gp

        ax = gp.plot_sweep(all_B, result.final, start_of, converged,
                           title=f"N={model.n_boxes} {model.topology.name}")
        gp.save(ax, args.plot)
    return 0
