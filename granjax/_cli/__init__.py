"""The `granjax` command line: one module per action, each with --json and --plot.

One error boundary (`main`): whatever an action raises ends as one line on stderr naming
the action and the cause, exit status 2 for bad input (a value, a file, a setting the user
can change) and 1 for an internal failure. `--debug` (before the action) or
GRANJAX_DEBUG=1 shows the traceback instead. Output files are checked writable before any
work starts, and each action prints its JSON before it draws its plot.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys


# Each action lives in granjax/_cli/<name>.py and defines `register(subparsers)`, which
# adds its parser and sets `func(args) -> int` as the default.
ACTIONS = ("sweep", "bifurcation", "sensitivity", "flow", "ramp", "simulate", "fit", "posterior", "design")


def build_parser() -> argparse.ArgumentParser:
    from ._common import Parser

    parser = Parser(
        prog="granjax",
        description="Flux model of vibrated granular gas in N connected boxes (float64, JAX).",
    )
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (also GRANJAX_DEBUG=1)")
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    for name in ACTIONS:
        importlib.import_module(f"granjax._cli.{name}").register(sub)
    return parser


def main(argv=None, *, fresh_process: bool = False) -> int:
    """Run one action; `fresh_process=True` (the console script) also makes the start-up
    choices that only hold before JAX starts its backend (`prefer_fast_compilation`): a
    test or script that calls `main(argv)` in its own process keeps its environment."""
    from ._common import (check_output_file, describe_error, enable_compilation_cache, enable_x64,
                          fast_compile_program_options, prefer_fast_compilation, runs_only_granjax_laws)

    enable_x64()
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    # argparse reads "-1e-3" as an option; a negative number given to an option is a value.
    try:
        args = parser.parse_args(_negative_numbers_as_values(argv))
    except SystemExit as done:  # argparse has printed its one line (or --help)
        return int(done.code or 0) if not isinstance(done.code, str) else 2
    debug = args.debug or os.environ.get("GRANJAX_DEBUG", "") not in ("", "0")
    if fresh_process:
        prefer_fast_compilation(args.action)
    try:
        if getattr(args, "plot", None):
            check_output_file(args.plot, "--plot")
        # One persistent cache for every action. A user's flux law (`--flux MODULE:NAME`
        # or FILE.py:NAME, in fit, posterior, design) is code the exported programs' keys
        # do not hash: with one, only the XLA cache (keyed on the compiled program itself).
        # The loaded programs get the options the library compiles its own with, so a
        # program from the cache and one compiled in-process are the same program, except
        # the few compiled at XLA's optimisation level 0 (`FAST_COMPILE_PROGRAMS`: the same
        # results to rounding).
        from granjax._core import compile_options

        enable_compilation_cache(exported=runs_only_granjax_laws(args), compiler_options=compile_options(),
                                 program_options=fast_compile_program_options())
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"granjax {args.action}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the one boundary: every failure ends in one line
        if debug:
            raise
        status, text = describe_error(err)
        print(f"granjax {args.action}: error: {text}", file=sys.stderr)
        if status == 1:
            print("granjax: this is an internal failure, not a problem with your input; "
                  "rerun with --debug (or GRANJAX_DEBUG=1) for the traceback", file=sys.stderr)
        return status


def _negative_numbers_as_values(argv):
    out = []
    for i, a in enumerate(argv):
        prev = argv[i - 1] if i else ""
        if i and prev.startswith("--") and "=" not in prev and _is_number(a):
            out[-1] = f"{prev}={a}"
            continue
        out.append(a)
    return out


def _is_number(text: str) -> bool:
    # "-1e-3", "-.5", "-1:2" (a range): a dash then a digit or a point is a value; granjax's
    # options are all "--name" (and "-h").
    return len(text) > 1 and text[0] == "-" and (text[1].isdigit() or text[1] == ".")


def entry() -> None:
    """The `granjax` console script: `main()`, then a fast exit.

    After an action has returned, its JSON and plot are written; what is left is the
    interpreter tearing down jax, XLA and scipy (0.4-0.8 s on a 2-core machine). The
    command line skips it with `os._exit` once stdout and stderr are flushed. Every file
    the actions write (JSON, plots, the XLA and exported-program caches) is written and
    closed synchronously before `main` returns. argparse exits propagate normally;
    `main(argv)` itself (used by tests and scripts) never exits.
    """
    code = main(fresh_process=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
