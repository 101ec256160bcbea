"""The `granjax` command line: one module per action, each with --json and --plot."""

from __future__ import annotations

import argparse
import importlib
import os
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


def entry() -> None:
    """The `granjax` console script: `main()`, then a fast exit.

    After an action has returned, its JSON and plot are written; what is left is the
    interpreter tearing down jax, XLA and scipy, which takes 0.4-0.8 s on a 2-core machine
    (measured: `import jax` alone then exit spends 0.4 s after the last line of the
    script). The command line skips it with `os._exit` once stdout and stderr are flushed.
    Every file the actions write (JSON, plots, the XLA and exported-program caches) is
    written and closed synchronously before `main` returns. Errors and argparse exits
    propagate normally; `main(argv)` itself (used by tests and scripts) never exits.
    """
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
