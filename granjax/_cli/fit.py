"""`granjax fit FILE.csv`: calibrate kappa (B = kappa / f^gamma), the flux shape and the
time scales to measured end counts, with uncertainties."""

from __future__ import annotations

import sys

import numpy as np

from ._common import GRANJAX_FLUX_LAWS, CLIError, emit_json, limit_error, integer, parse_number, positive, seed


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="calibrate the model to a CSV of bead counts (see data/README.md)",
        description="Maximum-likelihood fit of B = kappa/f^gamma, the flux law's shape (beta by default, "
        "or the parameters of a user's law, --flux), the flux rate A and the spin-down time to end counts from uniform (dots) and clustered (crosses) starts.",
    )
    add_calibration_options(p)
    p.add_argument("--max-memory-gb", type=positive, default=None,
                   help="refuse fits that would need more memory than this (default 8 GiB, ~150 kB per run and start)")
    p.add_argument("--starts", type=integer(low=1, high=64), default=6, help="optimiser starts (run side by side)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the random starts")
    p.add_argument("--profile", default=None, metavar="NAMES",
                   help="free parameters that get 95%% profile intervals, comma-separated (default kappa and "
                   "the flux law's free shape parameters); none: standard errors only (faster on large geometries)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="data over the fitted diagram, to FILE (PNG)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def add_calibration_options(p) -> None:
    """The data and model options `fit`, `posterior` and `design` share."""
    p.add_argument("file", help="CSV with frequency_hz, start, count_1..count_N (data/README.md)")
    p.add_argument("--flux", default="power", metavar="LAW",
                   help="the flux law: power (A n^alpha exp(-N^2 B n^beta), the default), eggers (alpha = "
                   "beta = 2, nothing to fit in its shape), or a user's law as MODULE:NAME or FILE.py:NAME, "
                   "NAME a granjax.AbstractFlux subclass or instance whose scalar float fields are its parameters")
    p.add_argument("--flux-param", action="append", default=[], metavar="NAME=VALUE",
                   help="start (or, if not free, fixed) value of a flux-law parameter; repeatable")
    p.add_argument("--free", default=None,
                   help="comma-separated parameters to fit, from kappa, gamma, the law's parameters (alpha, beta "
                   "for power), rate, spin_down; default kappa, the law's shape parameters (beta only for power: "
                   "alpha is tied to kappa), rate, spin_down")
    p.add_argument("--topology", choices=("pair", "cyclic", "row"), default=None,
                   help="the wall graph (rings and rows of N = 2..8); default the file's topology column, else "
                   "the ring; an error if it contradicts the column")
    p.add_argument("--walls", default=None, metavar="H1,H2,...",
                   help="relative wall heights, one per wall in the topology's order (row: box 1|2, 2|3, ...; "
                   "ring: 1|2, ..., N|1); B grows with wall height (seed eq. 2), so each wall's B is "
                   "B * h_w / h_1, and kappa refers to the first wall")
    p.add_argument("--no-spin-down", action="store_true", help="model counting without the spin-down bias")
    p.add_argument("--shake-time", type=positive, default=60.0,
                   help="shaking time (s) for rows without shake_time_s")


def calibration_setup(args):
    """(dataset, law, free, topology) from the shared options, with one-line errors."""
    import granjax as gj
    from granjax.inference import default_free, fit_topology, parameter_names, unfittable_note

    law = load_flux_law(args.flux, args.flux_param)
    try:
        names = parameter_names(law)
    except (TypeError, ValueError) as error:
        raise CLIError(f"--flux {args.flux!r}: {error}") from None
    if args.free is None:
        free = default_free(law)
    else:
        free = tuple(s.strip() for s in args.free.split(",") if s.strip())
    bad = [f for f in free if f not in names]
    if bad:
        raise CLIError(f"--free has unknown parameter(s) {bad}; with --flux {args.flux} choose from "
                       f"{', '.join(names)}{unfittable_note(law)}")
    dataset = gj.load_counts(args.file)
    topology = _topology(args, dataset, fit_topology)
    return dataset, law, free, topology


def load_flux_law(spec: str, params: list[str]):
    """The flux law named on the command line, with `--flux-param` values applied."""
    import dataclasses
    import importlib
    import importlib.util
    import pathlib

    import granjax as gj

    values = {}
    for item in params:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise CLIError(f"--flux-param expects NAME=VALUE, got {item!r}")
        name = name.strip()
        if name == "A":
            raise CLIError("--flux-param A: the law's overall rate is the fit's `rate` parameter (fitted by "
                           "default; see --free), not a shape parameter")
        values[name] = parse_number(text, f"--flux-param {name}")
    if spec in GRANJAX_FLUX_LAWS:
        cls = gj.PowerFlux if spec == "power" else gj.EggersFlux
        target = cls
    else:
        module_name, sep, attr = spec.rpartition(":")
        if not sep or not module_name or not attr:
            raise CLIError(f"--flux expects power, eggers, MODULE:NAME or FILE.py:NAME, got {spec!r}")
        try:
            if module_name.endswith(".py"):
                path = pathlib.Path(module_name)
                if not path.is_file():
                    raise CLIError(f"--flux {spec!r}: no file {str(path)!r}")
                # Registered under a private name before it runs: dataclasses (equinox
                # Modules) look their module up in sys.modules, e.g. for string annotations.
                name = f"_granjax_user_flux_{path.stem}"
                module_spec = importlib.util.spec_from_file_location(name, path)
                module = importlib.util.module_from_spec(module_spec)
                sys.modules[name] = module
                module_spec.loader.exec_module(module)
            else:
                module = importlib.import_module(module_name)
        except CLIError:
            raise
        except Exception as error:  # the user's module failed to import: say so, with why
            raise CLIError(f"--flux {spec!r}: importing {module_name!r} failed: {type(error).__name__}: {error}") from None
        if not hasattr(module, attr):
            raise CLIError(f"--flux {spec!r}: {module_name!r} has no attribute {attr!r}")
        target = getattr(module, attr)
    if isinstance(target, type):
        if not issubclass(target, gj.AbstractFlux):
            raise CLIError(f"--flux {spec!r}: {target.__name__} is not a granjax.AbstractFlux subclass")
        try:
            law = target(**values)
        except (TypeError, ValueError) as error:
            raise CLIError(f"--flux {spec!r} with --flux-param {values}: {error}") from None
        return law
    if not isinstance(target, gj.AbstractFlux):
        raise CLIError(f"--flux {spec!r} is a {type(target).__name__}, not a granjax.AbstractFlux (class or instance)")
    fields = {f.name: f for f in dataclasses.fields(target)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise CLIError(f"--flux-param {unknown}: {type(target).__name__} has fields {sorted(fields)}")
    static = sorted(n for n in values if fields[n].metadata.get("static", False))
    if static:
        raise CLIError(f"--flux-param {static}: static field(s) of {type(target).__name__}, not parameters")
    from granjax.inference import law_with

    return law_with(target, values)


def profile_option(text, free):
    """`--profile`: None (the fit's default), () for "none", else the names, each free."""
    if text is None:
        return None
    if text.strip().lower() == "none":
        return ()
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise CLIError(f"--profile {text!r} names no parameter; name free parameters {list(free)}, "
                       "comma-separated, or none")
    unknown = [n for n in names if n not in free]
    if unknown:
        raise CLIError(f"--profile {text!r}: {unknown} not among the free parameters {list(free)}; "
                       "name free parameters, comma-separated, or none")
    return names


def run(args) -> int:
    import granjax as gj
    from granjax.inference import fit, flux_parameter_names, line_equilibria, line_of, parameter_names

    # The likelihood's compile (~20 s) is saved to disk (the XLA cache, keyed on the program,
    # so also safe for a user's law): a second fit of data of the same shape loads it.
    dataset, law, free, topology = calibration_setup(args)
    names = parameter_names(law)
    limits = {} if args.max_memory_gb is None else {"max_bytes": int(args.max_memory_gb * 2**30)}
    profile = profile_option(args.profile, free)
    try:
        result = fit(dataset, flux=law, topology=topology, free=free, use_spin_down=not args.no_spin_down, starts=args.starts,
                     seed=args.seed, progress=not args.quiet, default_shake_time_s=args.shake_time, profile=profile,
                     **limits)
    except ValueError as err:
        raise limit_error(err, {"max_bytes": "--max-memory-gb"}) from None
    p = result.parameters
    model = gj.GranularModel(topology, result.flux)
    line = line_of(model)
    # The transitions at the fitted law, by the full model's bifurcation analysis; a
    # solver failure is reported (null, flag), not a number.
    try:
        B_bif, bif_ok = gj.bifurcation_B(model)
    except ValueError as err:  # unequal walls: the transitions are not computed (null, flag)
        print(f"granjax fit: note: {err} The fit stands; B_sn and B_bif are reported as null.", file=sys.stderr)
        B_bif, bif_ok = float("nan"), False
    bif_ok = bool(bif_ok)
    B_bif = float(B_bif) if bif_ok else float("nan")
    if dataset.n_boxes >= 3:
        try:
            fold = gj.single_peak_fold(model)
            sn_ok = bool(fold.converged)
            B_sn = float(fold.B) if sn_ok else float("nan")
        except (RuntimeError, ValueError):  # no fold at the fitted law (or unequal walls): null with the flag
            sn_ok, B_sn = False, float("nan")
    else:  # N = 2 has a pitchfork (no fold): the two transitions coincide.
        sn_ok, B_sn = bif_ok, B_bif
    if not (bif_ok and sn_ok):
        print(f"granjax fit: warning: at the fitted law the {'B_bif' if not bif_ok else 'B_sn'} solve did not "
              f"converge; reported as null", file=sys.stderr)
    f_of = lambda B: (p["kappa"] / B) ** (1 / p["gamma"])  # noqa: E731
    payload = {
        "file": args.file,
        "n_boxes": dataset.n_boxes,
        "topology": topology.name,
        "wall_factors": [float(c) for c in np.asarray(topology.wall_factors)],
        "runs": len(dataset),
        # stderr from the likelihood's curvature; robust_stderr the sandwich's (see `notes`
        # where they differ by more than 1.5 times)
        "parameters": {name: {"value": p[name], "stderr": result.stderr.get(name),
                              "robust_stderr": result.robust_stderr.get(name)} for name in result.free},
        "fixed": {name: p[name] for name in names if name not in result.free},
        "flux": {"law": args.flux, "class": type(law).__name__,
                 "parameters": list(flux_parameter_names(law))},
        "B_sn": B_sn,
        "B_bif": B_bif,
        "transitions_converged": {"B_sn": sn_ok, "B_bif": bif_ok},
        "f_sn_hz": f_of(B_sn),
        "f_bif_hz": f_of(B_bif),
        "loss": result.loss,
        "converged": result.converged,
        "non_identifiable": list(result.non_identifiable),
        "profile_intervals_95": {k: list(v) for k, v in result.profile_intervals.items()},
        # Why an interval end is null (open) or an interval missing; empty when all closed.
        "profile_interval_notes": dict(result.interval_notes),
        "notes": list(result.notes),
        # Runs whose removal would move the estimate by more than one standard error in
        # some combination of the parameters, to first order (granjax.inference's
        # run_influence; each parameter's own shift in its standard errors, run_shifts),
        # the largest first. "row": the 1-based data row; "line": its line in the file.
        "influential_runs": _influential_runs(dataset, result),
        "start_losses": list(result.starts_losses),
        "starts_at_optimum": result.starts_at_optimum,
        "gradient_norm": result.gradient_norm,
        "spin_down_model": not args.no_spin_down,
    }
    if args.json:
        emit_json(payload)
    else:
        for name, entry in payload["parameters"].items():
            print(f"{name:>10} = {entry['value']:.6g} ± {entry['stderr']:.2g} (robust ± {entry['robust_stderr']:.2g})")
        print(f"B_sn = {B_sn:.6g} (f = {payload['f_sn_hz']:.4g} Hz), B_bif = {B_bif:.6g} "
              f"(f = {payload['f_bif_hz']:.4g} Hz), loss = {result.loss:.6g}, converged = {result.converged}")
        for note in result.notes:
            print(f"granjax fit: note: {note}", file=sys.stderr)
    if args.plot:
        _plot(args.plot, dataset, p, line, B_sn, B_bif, line_equilibria)
    return 0


def _influential_runs(dataset, result):
    import numpy as np
    from granjax.inference import influential_runs

    influence = result.run_influence
    return [{"row": i + 1, "line": None if dataset.lines is None else int(dataset.lines[i]),
             "run_id": None if dataset.runs is None else dataset.runs[i],
             "frequency_hz": float(dataset.frequency_hz[i]), "start": dataset.start[i],
             "max_shift_stderr": float(np.sqrt(influence[i])),
             "shift_stderr": {name: float(result.run_shifts[i, j]) for j, name in enumerate(result.free)}}
            for i in (int(k) for k in influential_runs(influence))]


def _topology(args, dataset, fit_topology):
    """The wall graph from --topology / the file's column, with --walls' factors."""
    import granjax as gj

    try:
        topology = fit_topology(dataset, args.topology)
    except ValueError as err:
        raise CLIError(f"{err}") from None
    if args.walls is None:
        return topology
    heights = []
    for text in args.walls.split(","):
        value = parse_number(text.strip(), "--walls")
        if value <= 0:
            raise CLIError(f"--walls {args.walls!r}: wall height {text.strip()!r} is not a positive number")
        heights.append(value)
    W = len(topology.walls)
    if len(heights) != W:
        order = ", ".join(f"{i + 1}|{j + 1}" for i, j in topology.walls)
        raise CLIError(f"--walls {args.walls!r} gives {len(heights)} height(s) but the {topology.name} of "
                       f"N={topology.n_boxes} has {W} wall(s) ({order}); give one height per wall")
    factors = np.asarray(heights) / heights[0]
    return gj.Topology.from_walls(topology.n_boxes, topology.walls, factors, name=topology.name)


def _plot(path, dataset, p, line, B_sn, B_bif, line_equilibria):
    import jax.numpy as jnp

    import granjax.plots as gp

    N = dataset.n_boxes
    fig, ax = gp.figure(figsize=(6.6, 4.4))
    f = np.asarray(dataset.frequency_hz)
    peak = np.asarray(dataset.largest_fraction)
    clustered = np.asarray(dataset.start_clustered, dtype=bool)
    ax.plot(f[~clustered], peak[~clustered], "o", color="tab:blue", ms=4, label="start uniform (dots)")
    ax.plot(f[clustered], peak[clustered], "x", color="tab:red", ms=5, label="start clustered (crosses)")
    f_grid = np.linspace(f.min() * 0.9, f.max() * 1.1, 300)
    B_grid = p["kappa"] / f_grid ** p["gamma"]
    import jax

    c, s, ok = (np.asarray(a) for a in jax.jit(jax.vmap(lambda b: line_equilibria(line, b)))(jnp.asarray(B_grid)))
    xc = np.where(ok, c, np.nan)
    xs = np.where(ok & (B_grid < B_bif), s, np.nan)
    high = lambda x: 1 - (N - 1) * x  # noqa: E731
    ax.plot(f_grid, high(xc), "k-", lw=1.5, label="fitted stable cluster")
    ax.plot(f_grid, high(xs), "k--", lw=1, label="fitted unstable (saddle)")
    ax.plot(f_grid[B_grid < B_bif], np.full((B_grid < B_bif).sum(), 1 / N), "k-", lw=1.5)
    ax.plot(f_grid[B_grid >= B_bif], np.full((B_grid >= B_bif).sum(), 1 / N), "k--", lw=1)
    f_sn = (p["kappa"] / B_sn) ** (1 / p["gamma"])
    f_bif = (p["kappa"] / B_bif) ** (1 / p["gamma"])
    if np.isfinite(f_sn) and np.isfinite(f_bif):
        ax.axvspan(min(f_sn, f_bif), max(f_sn, f_bif), color="0.9", zorder=0, label="hysteresis band (fit)")
    ax.set_xlabel("shaking frequency f (Hz)")
    ax.set_ylabel("largest box fraction")
    from granjax.inference import DRIVE_PARAMETERS, TIME_PARAMETERS

    shape = ", ".join(f"{k}={p[k]:.3g}" for k in p if k not in DRIVE_PARAMETERS + TIME_PARAMETERS)
    ax.set_title(f"{dataset.source}: N={N}, kappa={p['kappa']:.4g}" + (f", {shape}" if shape else ""))
    ax.legend(fontsize=7, loc="center right")
    gp.save(fig, path)
