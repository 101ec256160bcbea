"""`granjax ramp`: B raised slowly and lowered back; the hysteresis loop and its switching values."""

from __future__ import annotations

import numpy as np

from ._common import CLIError, add_model_arguments, emit_json, model_from_arguments, parse_number, parse_range


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "ramp",
        help="quasi-static ramp of B up and back down: hysteresis loop and switching values",
        description="Raise B linearly at --rate from START to STOP and lower it back, with a "
        "small constant imperfection (--perturbation) so the uniform state can be left; "
        "report where the largest fraction crosses --threshold on each leg.",
    )
    add_model_arguments(p)
    p.add_argument("--B", required=True, help="START:STOP, the range of the ramp (0 < START < STOP)")
    p.add_argument("--rate", required=True, help="dB/dt (> 0)")
    p.add_argument("--perturbation", type=float, default=1e-10, help="size of the constant imperfection")
    p.add_argument("--points", type=int, default=4001, help="saved points per leg")
    p.add_argument("--threshold", type=float, default=None,
                   help="switch when max n crosses this (default 1/N + (1-1/N)/4)")
    p.add_argument("--max-steps", type=int, default=2_000_000, help="ODE steps per leg")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="draw the hysteresis loop to FILE (PNG)")
    p.set_defaults(func=run)


def run(args) -> int:
    import granjax as gj

    span = parse_range(args.B, "--B", default_count=2)
    if len(span) != 2:
        raise CLIError(f"--B expects START:STOP, got {args.B!r}")
    B_low, B_high = float(span[0]), float(span[1])
    if not B_low > 0:
        raise CLIError(f"--B START must be > 0, got {args.B!r}")
    rate = parse_number(args.rate, "--rate")
    if not rate > 0:
        raise CLIError(f"--rate must be > 0, got {args.rate!r}")
    if args.points < 3:
        raise CLIError(f"--points must be >= 3, got {args.points}")
    model = model_from_arguments(args)
    result = gj.ramp(model, B_low, B_high, rate, perturbation=args.perturbation, points=args.points,
                     threshold=args.threshold, max_steps=args.max_steps)
    up, down = float(result.up_switch_B), float(result.down_switch_B)
    if not bool(result.ok):
        raise CLIError("the ODE solve did not finish; raise --max-steps for this slow a --rate")
    if args.plot:
        import granjax.plots as pp

        fig, ax = pp.figure(figsize=(6.0, 4.0))
        pp.plot_ramp_loop(ax, [result], [f"rate {rate:g}"])
        ax.set_title(f"N={model.n_boxes} {model.topology.name}: up switch {up:.4f}, down switch {down:.4f}",
                     fontsize=9)
        pp.save(fig, args.plot)
    if args.json:
        stride = max(1, (args.points - 1) // 500)
        emit_json({
            "boxes": model.n_boxes,
            "topology": model.topology.name,
            "B_low": B_low, "B_high": B_high, "rate": rate, "perturbation": args.perturbation,
            "up_switch_B": up, "down_switch_B": down,
            "B_up": np.asarray(result.B_up)[::stride],
            "max_n_up": np.asarray(result.n_up).max(-1)[::stride],
            "B_down": np.asarray(result.B_down)[::stride],
            "max_n_down": np.asarray(result.n_down).max(-1)[::stride],
        })
    else:
        print(f"up switch at B = {up:.6f}; down switch at B = {down:.6f} (rate {rate:g})")
    return 0
