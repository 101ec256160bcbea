"""The `granjax` command line: one module per action, each with --json and --plot."""

from __future__ import annotations

import argparse
import importlib
import sys


# Each action lives in granjax/_cli/<name>.py and defines `register(subparsers)`, which
# adds its parser and sets `func(args) -> int` as the default.
ACTIONS = ("sweep", "bifurcation", "sensitivity", "flow", "ramp", "simulate", "fit")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="granjax",
        description="Flux model of vibrated granular gas in N connected boxes (float64, JAX).",
    )
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    for name in ACTIONS:
        importlib.import_module(f"granjax._cli.{name}").register(sub)
    return parser


def main(argv=None) -> int:
    from ._common import CLIError, enable_x64

    enable_x64()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CLIError as err:
        print(f"granjax {args.action}: error: {err}", file=sys.stderr)
        return 2
    except (ValueError, TypeError) as err:
        print(f"granjax {args.action}: error: {err}", file=sys.stderr)
        return 2
