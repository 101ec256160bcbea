"""Argument parsing and output helpers shared by the CLI actions."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np


MAX_BOXES = 64  # a wall graph's Jacobians are dense N x N: beyond this, use the library


class CLIError(ValueError):
    """A bad command-line value; printed as `granjax ACTION: error: ...`, exit status 2."""


PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff",
                 ".webp")
GRANJAX_FLUX_LAWS = ("eggers", "power")  # the --flux names that are granjax's own code


def check_output_file(path: str, option: str) -> None:
    """Refuse, before any work, an output file that cannot be written."""
    import os

    if os.path.isdir(path):
        raise CLIError(f"{option} {path!r} is a folder; give a file name such as "
                       f"{os.path.join(path, 'plot.png')!r}")
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in PLOT_SUFFIXES:
        raise CLIError(f"{option} {path!r} needs a file suffix that names the format, one of "
                       f"{', '.join(PLOT_SUFFIXES)}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise CLIError(f"{option} {path!r}: the folder {folder!r} does not exist")
    existed = os.path.exists(path)
    try:
        with open(path, "ab"):
            pass
    except OSError as err:
        raise CLIError(f"{option} {path!r} cannot be written ({err.strerror or err})") from None
    if not existed:
        os.remove(path)


# Exceptions that come from what the user gave (values, files, settings): exit status 2.
def _user_error_types():
    # OSError: files, folders, permissions, a full disk; MemoryError: asked for too much.
    types = [ValueError, TypeError, OverflowError, OSError, UnicodeDecodeError, MemoryError]
    try:
        import equinox as eqx

        types.append(eqx.EquinoxRuntimeError)
    except (ImportError, AttributeError):
        pass
    return tuple(types)


def describe_error(err: BaseException) -> tuple[int, str]:
    """`(exit status, one line)` for an exception that reached the command line's boundary.

    Errors raised inside compiled programs arrive wrapped in pages of equinox/XLA text:
    the line kept is the first that carries the message.
    """
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    text = lines[0] if lines else type(err).__name__
    for ln in lines:  # equinox's runtime errors put the user's message after a preamble
        if ln.startswith(("An error was raised", "-----", "Traceback")):
            continue
        text = ln
        break
    if isinstance(err, OSError) and getattr(err, "filename", None):
        text = f"{err.strerror or text}: {err.filename!r}"
    if isinstance(err, MemoryError):
        text = "out of memory" + (f" ({text})" if text != "MemoryError" else "") + \
            "; ask for less work (fewer runs, B values or a smaller resolution)"
    status = 2 if isinstance(err, _user_error_types()) else 1
    if status == 1:
        text = f"{type(err).__name__}: {text}"
    return status, text


def enable_x64() -> None:
    # The command line is an application, not a library: it owns the process, so it
    # switches JAX to float64 here (the library itself never does).
    import jax

    jax.config.update("jax_enable_x64", True)


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block): `granjax ACTION: error: ...`, status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _plain(text: str) -> str:
    # Python's float() and int() also read "2_1" (21) and " 3 "; a number on the command
    # line is digits, sign, point and exponent only.
    if not isinstance(text, str) or "_" in text or text != text.strip():
        raise ValueError(text)
    return text


def _number(text: str) -> float:
    return float(_plain(text))


def _as_int(text: str) -> int:
    return int(_plain(text))


def real(*, low=None, high=None, low_open=False):
    """An argparse type: a finite float within the bounds (both closed unless `low_open`)."""

    def convert(text):
        try:
            value = _number(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expects a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expects a finite number, got {text!r}")
        if low is not None and (value < low or (low_open and value == low)):
            raise argparse.ArgumentTypeError(f"must be {'>' if low_open else '>='} {low:g}, got {text!r}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be <= {high:g}, got {text!r}")
        return value

    return convert


def integer(*, low=None, high=None):
    """An argparse type: an integer within the bounds (both closed)."""

    def convert(text):
        try:
            value = _as_int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expects an integer, got {text!r}") from None
        if low is not None and value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be <= {high}, got {value}")
        return value

    return convert


positive = real(low=0.0, low_open=True)
non_negative = real(low=0.0)
seed = integer(low=0, high=2**63 - 1)


def parse_number(text: str, option: str) -> float:
    try:
        value = _number(text)
    except ValueError:
        raise CLIError(f"{option} expects a number, got {text!r}") from None
    if not math.isfinite(value):
        raise CLIError(f"{option} expects a finite number, got {text!r}")
    return value


def parse_range(text: str, option: str, *, default_count: int | None = None,
                max_count: int | None = None, limit_option: str | None = None) -> np.ndarray:
    """`START:STOP:COUNT` (evenly spaced, both ends included), `START:STOP` when a
    default count is allowed, or a single number. A COUNT above `max_count` is refused
    before the values are made (naming `limit_option`, which raises it)."""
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
        count = _as_int(parts[2])
    except ValueError:
        raise CLIError(f"{option} COUNT must be an integer, got {parts[2]!r} in {text!r}") from None
    if count < 1:
        raise CLIError(f"{option} COUNT must be >= 1, got {count} in {text!r}")
    if max_count is not None and count > max_count:
        raise CLIError(f"{option} asks for {count:,} values, more than "
                       f"{limit_option + ' ' if limit_option else ''}{max_count:,}; ask for fewer"
                       + (f" or raise {limit_option}" if limit_option else ""))
    if count > 1 and stop <= start:
        raise CLIError(f"{option} needs STOP > START, got {text!r}")
    return np.linspace(start, stop, count)


def limit_error(err: Exception, options: dict[str, str]) -> Exception:
    """A library error about a resource limit, its keyword (`raise max_bytes`) renamed to the
    command-line option that sets it (`raise --max-memory-gb`); any other error unchanged."""
    text = str(err)
    hits = [keyword for keyword in options if f"raise {keyword}" in text]
    for keyword in hits:
        text = text.replace(f"raise {keyword}", f"raise {options[keyword]}")
    return CLIError(text) if hits else err


def check_B(values, option: str) -> np.ndarray:
    """B values from the command line, by the library's own rule (finite, > 0, not subnormal)."""
    from granjax._core import check_positive_B

    values = np.atleast_1d(np.asarray(values, dtype=np.float64))
    try:
        check_positive_B(option, values)
    except ValueError as err:
        raise CLIError(str(err).replace(f"`{option}` needs", f"{option} needs")) from None
    return values


def add_model_arguments(parser, *, topology_default: str = "cyclic") -> None:
    parser.add_argument("--boxes", type=integer(low=2, high=MAX_BOXES), default=3,
                        help=f"number of boxes N (2 to {MAX_BOXES})")
    parser.add_argument(
        "--topology",
        default=topology_default,
        help="cyclic (ring; N=2 is the single-wall pair), row, or pair",
    )
    parser.add_argument("--flux", choices=GRANJAX_FLUX_LAWS, default="eggers",
                        help="eggers: A n^2 exp(-N^2 B n^2); power: A n^alpha exp(-N^2 B n^beta)")
    parser.add_argument("--alpha", type=positive, default=None, help="power flux exponent alpha > 0 (needs --flux power)")
    parser.add_argument("--beta", type=positive, default=None, help="power flux exponent beta > 0 (needs --flux power)")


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
    sys.stdout.flush()  # the JSON is out before anything else (a plot) can fail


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


def runs_only_granjax_laws(args) -> bool:
    """Whether every flux law the action was given (`--flux`, and `posterior`'s
    `--compare`) is one of granjax's own, whose source the exported programs' keys hash."""
    laws = [getattr(args, "flux", None)] + (getattr(args, "compare", None) or "").split(",")
    return all(law.strip() in GRANJAX_FLUX_LAWS for law in laws if law and law.strip())


# Actions whose programs XLA compiles at backend optimisation level 0: many small loops
# (continuation, Newton, eigenvalues), each run a few times, where the optimiser's time is
# not paid back. `granjax bifurcation --boxes 3 --json`, new process, empty cache, 2 cores
# (2026-12-25, level 2 and 0 alternately, twice): 8.56, 8.88 -> 7.22, 6.36 s; repeated
# 1.6-1.9 s either way; every number in its JSON within 5e-14. Not the sweep (its warm lanes are the point, and one of 4096 elements settled
# differently at level 0), nor the fit (its likelihood runs thousands of times).
FAST_COMPILE_ACTIONS = ("bifurcation",)
OPTIMISATION_LEVEL = "xla_backend_optimization_level"
FAST_COMPILE_FLAG = f"--{OPTIMISATION_LEVEL}=0"
# Programs of other actions compiled at level 0 on their own (by the program cache):
# `flow`'s equilibria on the symmetry lines and its separatrices, each run once per call
# (in-process, 2 cores: compile 2.25 -> 1.50 s and 3.58 -> 2.46 s, results to rounding);
# not its basin lattice, whose settling runs twice as long at level 0 (0.32 -> 0.65 s).
FAST_COMPILE_PROGRAMS = ("granjax._phase_plane._lines._triangle_equilibria",
                         "granjax._phase_plane._separatrix._separatrices")


def fast_compile_program_options() -> dict:
    """{program: {level: 0}} for `FAST_COMPILE_PROGRAMS` on a CPU, none where the user's
    XLA_FLAGS set the level (`granjax._core.cpu_options_unless_set`)."""
    from granjax._core import cpu_options_unless_set

    options = cpu_options_unless_set({OPTIMISATION_LEVEL: 0})
    return {name: options for name in FAST_COMPILE_PROGRAMS} if options else {}


def prefer_fast_compilation(action: str) -> None:
    """Before JAX starts its backend: XLA's optimisation level 0 for `FAST_COMPILE_ACTIONS`
    (a user's own XLA_FLAGS setting of the level wins). A start-up choice of the console
    script (it sets the environment, which child processes inherit); the library
    compiles at XLA's default."""
    import os

    # (Not `cpu_options_unless_set`: asking for the backend would start it, and XLA
    # reads XLA_FLAGS only then.)
    flags = os.environ.get("XLA_FLAGS", "")
    if action in FAST_COMPILE_ACTIONS and OPTIMISATION_LEVEL not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAG}".strip()


def enable_compilation_cache(*, exported: bool = True, compiler_options: dict | None = None,
                             program_options: dict | None = None) -> None:
    # The command line runs the same few programs again and again: a persistent XLA cache
    # turns their compile time (seconds) into a load on every call after the first.
    # `exported=False`: the XLA cache only (keyed on the compiled program itself, so always
    # safe), not the `jax.export` artifacts, whose keys hash granjax's source but not a
    # user's flux law (an edited law would load the program of its old formula).
    import os

    import jax

    from granjax._cli import _program_cache as _exported

    path = os.environ.get("GRANJAX_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "granjax-xla"))
    if not exported or not path:
        # (An earlier command in this process may have enabled them: a user's law must not
        # be stored under a key that does not hash it.)
        _exported.disable()
    if not path:  # GRANJAX_CACHE_DIR="" switches the cache off
        return
    try:
        jax.config.update("jax_compilation_cache_dir", path)
        # Every program, however quick to compile: the command line runs few, and a load
        # from disk beats even a 0.1 s compile.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except Exception:  # an old jax without the option: just compile
        pass
    if exported:
        _exported.enable(path, compiler_options=compiler_options, program_options=program_options)
