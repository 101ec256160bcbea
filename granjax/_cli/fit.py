"""`granjax fit FILE.csv`: calibrate kappa (B = kappa / f^gamma), the flux shape and the
time scales to measured end counts, with uncertainties."""

from __future__ import annotations

import numpy as np

from ._common import CLIError, emit_json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="calibrate the model to a CSV of bead counts (see data/README.md)",
        description="Maximum-likelihood fit of B = kappa/f^gamma, the flux exponent beta, the flux "
        "rate A and the spin-down time to end counts from uniform (dots) and clustered (crosses) starts.",
    )
    p.add_argument("file", help="CSV with frequency_hz, start, count_1..count_N (data/README.md)")
    p.add_argument("--free", default="kappa,beta,rate,spin_down",
                   help="comma-separated parameters to fit, from kappa,gamma,beta,alpha,rate,spin_down")
    p.add_argument("--no-spin-down", action="store_true", help="model counting without the spin-down bias")
    p.add_argument("--starts", type=int, default=6, help="optimiser starts (run side by side)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    p.add_argument("--shake-time", type=float, default=60.0,
                   help="shaking time (s) for rows without shake_time_s")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="data over the fitted diagram, to FILE (PNG)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    import granjax as gj
    from granjax._fit import PARAMETERS, fit
    from granjax._likelihood import LineModel, line_equilibria

    free = tuple(s.strip() for s in args.free.split(",") if s.strip())
    bad = [f for f in free if f not in PARAMETERS]
    if bad:
        raise CLIError(f"--free has unknown parameter(s) {bad}; choose from {', '.join(PARAMETERS)}")
    if args.starts < 1:
        raise CLIError(f"--starts must be >= 1, got {args.starts}")
    dataset = gj.load_counts(args.file)
    result = fit(dataset, free=free, use_spin_down=not args.no_spin_down, starts=args.starts,
                 seed=args.seed, progress=not args.quiet, default_shake_time_s=args.shake_time)
    p = result.parameters
    line = LineModel(N=dataset.n_boxes, alpha=np.float64(p["alpha"]), beta=np.float64(p["beta"]))
    topology = gj.Topology.from_name(dataset.topology or "cyclic", dataset.n_boxes)
    model = gj.GranularModel(topology, gj.PowerFlux(alpha=p["alpha"], beta=p["beta"]))
    B_bif = float(gj.bifurcation_B(model)[0])
    # N = 2 has a pitchfork (no fold): the two transitions coincide.
    B_sn = float(gj.single_peak_fold(model).B) if dataset.n_boxes >= 3 else B_bif
    f_of = lambda B: (p["kappa"] / B) ** (1 / p["gamma"])  # noqa: E731
    payload = {
        "file": args.file,
        "n_boxes": dataset.n_boxes,
        "runs": len(dataset),
        "parameters": {name: {"value": p[name], "stderr": result.stderr.get(name)} for name in result.free},
        "fixed": {name: p[name] for name in PARAMETERS if name not in result.free},
        "B_sn": B_sn,
        "B_bif": B_bif,
        "f_sn_hz": f_of(B_sn),
        "f_bif_hz": f_of(B_bif),
        "loss": result.loss,
        "converged": result.converged,
        "non_identifiable": list(result.non_identifiable),
        "profile_intervals_95": {k: list(v) for k, v in result.profile_intervals.items()},
        "start_losses": list(result.starts_losses),
        "gradient_norm": result.gradient_norm,
        "spin_down_model": not args.no_spin_down,
    }
    if args.plot:
        _plot(args.plot, dataset, p, line, B_sn, B_bif, line_equilibria)
    if args.json:
        emit_json(payload)
    else:
        for name, entry in payload["parameters"].items():
            print(f"{name:>10} = {entry['value']:.6g} ± {entry['stderr']:.2g}")
        print(f"B_sn = {B_sn:.6g} (f = {payload['f_sn_hz']:.4g} Hz), B_bif = {B_bif:.6g} "
              f"(f = {payload['f_bif_hz']:.4g} Hz), loss = {result.loss:.6g}, converged = {result.converged}")
    return 0


def _plot(path, dataset, p, line, B_sn, B_bif, line_equilibria):
    import jax.numpy as jnp

    import granjax.plots as gp

    plt = gp.plt
    N = dataset.n_boxes
    fig, ax = plt.subplots(figsize=(6.6, 4.4))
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
    ax.axvspan(min(f_sn, f_bif), max(f_sn, f_bif), color="0.9", zorder=0, label="hysteresis band (fit)")
    ax.set_xlabel("shaking frequency f (Hz)")
    ax.set_ylabel("largest box fraction")
    ax.set_title(f"{dataset.source}: N={N}, kappa={p['kappa']:.4g}, beta={p['beta']:.3g}")
    ax.legend(fontsize=7, loc="center right")
    gp.save(fig, path)
