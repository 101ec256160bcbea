"""`granjax ramp`: B raised slowly and lowered back; the hysteresis loop and its switching values."""

from __future__ import annotations

import sys

import numpy as np

from ._common import CLIError, check_B, add_model_arguments, emit_json, integer, model_from_arguments, non_negative, parse_number, parse_range, real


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
    p.add_argument("--perturbation", type=non_negative, default=1e-10, help="size of the constant imperfection")
    p.add_argument("--points", type=integer(low=3, high=1_000_000), default=4001, help="saved points per leg")
    p.add_argument("--threshold", type=real(low=0.0, high=1.0, low_open=True), default=None,
                   help="switch when max n crosses this (default 1/N + (1-1/N)/4)")
    p.add_argument("--max-steps", type=integer(low=1), default=2_000_000, help="ODE steps per leg")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="draw the hysteresis loop to FILE (PNG)")
    p.set_defaults(func=run)


def run(args) -> int:
    import granjax as gj

    span = parse_range(args.B, "--B", default_count=2)
    if len(span) != 2:
        raise CLIError(f"--B expects START:STOP, got {args.B!r}")
    B_low, B_high = float(span[0]), float(span[1])
    check_B(span, "--B")
    rate = parse_number(args.rate, "--rate")
    if not rate > 0:
        raise CLIError(f"--rate must be > 0, got {args.rate!r}")
    model = model_from_arguments(args)
    result = gj.ramp(model, B_low, B_high, rate, perturbation=args.perturbation, points=args.points,
                     threshold=args.threshold, max_steps=args.max_steps)
    up, down = float(result.up_switch_B), float(result.down_switch_B)
    threshold = gj.dynamics.default_ramp_threshold(model.n_boxes) if args.threshold is None else args.threshold
    missing = [leg for leg, x in (("up", up), ("down", down)) if not np.isfinite(x)]
    note = None
    if missing:
        note = (f"max n never crossed {threshold:g} on the {' and '.join(missing)} leg(s) within "
                f"B = {B_low:g}..{B_high:g}: slow the ramp (--rate), widen --B, or change --threshold")
        print(f"granjax ramp: {note}", file=sys.stderr)
    if not bool(result.ok):
        raise CLIError("the ODE solve did not finish; raise --max-steps for this slow a --rate")
    if args.json:
        stride = max(1, (args.points - 1) // 500)
        emit_json({
            "boxes": model.n_boxes,
            "topology": model.topology.name,
            "B_low": B_low, "B_high": B_high, "rate": rate, "perturbation": args.perturbation,
            "up_switch_B": up, "down_switch_B": down,
            # A null switch is a leg on which max n never crossed the threshold: say so.
            "up_switch_found": bool(np.isfinite(up)), "down_switch_found": bool(np.isfinite(down)),
            "threshold": threshold,
            "note": note,
            "B_up": np.asarray(result.B_up)[::stride],
            "max_n_up": np.asarray(result.n_up).max(-1)[::stride],
            "B_down": np.asarray(result.B_down)[::stride],
            "max_n_down": np.asarray(result.n_down).max(-1)[::stride],
        })
    else:
        print(f"up switch at B = {up:.6f}; down switch at B = {down:.6f} (rate {rate:g})")
    if args.plot:
        import granjax.plots as pp

        fig, ax = pp.figure(figsize=(6.0, 4.0))
        pp.plot_ramp_loop(ax, [result], [f"rate {rate:g}"])
        ax.set_title(f"N={model.n_boxes} {model.topology.name}: up switch {up:.4f}, down switch {down:.4f}",
                     fontsize=9)
        pp.save(fig, args.plot)
    return 0
