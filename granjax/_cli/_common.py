"""Argument parsing and output helpers shared by the CLI actions."""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np


class CLIError(ValueError):
    """A bad command-line value; printed as `granjax ACTION: error: ...`, exit status 2."""


def enable_x64() -> None:
    # The command line is an application, not a library: it owns the process, so it
    # switches JAX to float64 here (the library itself never does).
    import jax

    jax.config.update("jax_enable_x64", True)


def parse_number(text: str, option: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise CLIError(f"{option} expects a number, got {text!r}") from None
    if not math.isfinite(value):
        raise CLIError(f"{option} expects a finite number, got {text!r}")
    return value


def parse_range(text: str, option: str, *, default_count: int | None = None) -> np.ndarray:
    """`START:STOP:COUNT` (evenly spaced, both ends included), `START:STOP` when a
    default count is allowed, or a single number."""
    parts = text.split(":")
    if len(parts) == 1:
        return np.array([parse_number(parts[0], option)])
    if len(parts) == 2 and default_count is not None:
        parts = [*parts, str(default_count)]
    if len(parts) != 3:
        form = "START:STOP:COUNT" + (" or START:STOP" if default_count else "")
        raise CLIError(f"{option} expects a number or {form}, got {text!r}")
    start, stop = parse_number(parts[0], option), parse_number(parts[1], option)
    try:
        count = int(parts[2])
    except ValueError:
        raise CLIError(f"{option} COUNT must be an integer, got {parts[2]!r} in {text!r}") from None
    if count < 1:
        raise CLIError(f"{option} COUNT must be >= 1, got {count} in {text!r}")
    if count > 1 and stop <= start:
        raise CLIError(f"{option} needs STOP > START, got {text!r}")
    return np.linspace(start, stop, count)


def add_model_arguments(parser, *, topology_default: str = "cyclic") -> None:
    parser.add_argument("--boxes", type=int, default=3, help="number of boxes N (>= 2)")
    parser.add_argument(
        "--topology",
        default=topology_default,
        help="cyclic (ring; N=2 is the single-wall pair), row, or pair",
    )
    parser.add_argument("--flux", choices=("eggers", "power"), default="eggers",
                        help="eggers: A n^2 exp(-N^2 B n^2); power: A n^alpha exp(-N^2 B n^beta)")
    parser.add_argument("--alpha", type=float, default=None, help="power flux exponent alpha (needs --flux power)")
    parser.add_argument("--beta", type=float, default=None, help="power flux exponent beta (needs --flux power)")


def model_from_arguments(args):
    import granjax as gj

    topology = gj.Topology.from_name(args.topology, args.boxes)
    if args.flux == "power":
        alpha = 2.0 if args.alpha is None else args.alpha
        beta = 2.0 if args.beta is None else args.beta
        flux = gj.PowerFlux(alpha=alpha, beta=beta)
    else:
        if args.alpha is not None or args.beta is not None:
            raise CLIError("--alpha/--beta need --flux power")
        flux = gj.EggersFlux()
    return gj.GranularModel(topology, flux)


def emit_json(payload: dict) -> None:
    json.dump(to_jsonable(payload), sys.stdout)
    sys.stdout.write("\n")


def to_jsonable(x):
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return to_jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None  # JSON has no NaN/inf; null marks a missing value
    return x


class Progress:
    """Progress lines on stderr for long work (never on stdout, which may carry JSON)."""

    def __init__(self, label: str, total: int, *, enabled: bool = True):
        self.label, self.total, self.enabled = label, total, enabled
        self.start = time.perf_counter()

    def __call__(self, done: int) -> None:
        if self.enabled:
            elapsed = time.perf_counter() - self.start
            print(f"{self.label}: {done}/{self.total} ({elapsed:.1f} s)", file=sys.stderr, flush=True)
