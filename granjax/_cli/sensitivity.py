"""`granjax sensitivity`: B_sn, B_bif, their ratio and gradients in the flux parameters."""

from __future__ import annotations

import numpy as np

from ._common import CLIError, add_model_arguments, emit_json, model_from_arguments


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sensitivity",
        help="fold B_sn of the single-peak branch, B_bif, ratio, and d/d(alpha, beta) of each",
        description="B_sn (the fold where the clustered state is born, refined on the Moore-Spence "
        "system), B_bif (F'(1/N) = 0) and B_sn/B_bif, with exact gradients in the power-flux "
        "exponents alpha and beta by implicit differentiation (Eggers' flux is alpha = beta = 2).",
    )
    add_model_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="draw B_sn/B_bif against beta around the given beta to FILE")
    p.set_defaults(func=run)


def sensitivity_values(model):
    """(payload dict, fold) for a model with a PowerFlux or EggersFlux law."""
    import jax

    import granjax as gj
    from granjax.bifurcation import power_fold_sensitivity

    flux = model.flux
    if isinstance(flux, gj.EggersFlux):
        A, alpha, beta = flux.A, 2.0, 2.0
    elif isinstance(flux, gj.PowerFlux):
        A, alpha, beta = flux.A, flux.alpha, flux.beta
    else:
        raise CLIError(f"sensitivity needs the eggers or power flux, got {type(flux).__name__}")
    topology = model.topology
    power = gj.GranularModel(topology, gj.PowerFlux(A=A, alpha=alpha, beta=beta))
    names = ("B_sn", "B_bif", "ratio")
    about = {"boxes": model.n_boxes, "topology": topology.name,
             "flux": {"alpha": float(alpha), "beta": float(beta), "A": float(A)}}
    try:
        fold = gj.single_peak_fold(power)
    except RuntimeError as err:
        # No fold (the pair's pitchfork is supercritical; some power laws have none) or no
        # B_bif: reported as nulls with the reason, never as numbers.
        B_bif, ok = gj.bifurcation_B(power)
        payload = {
            **about,
            "B_sn": None, "n_sn": None,
            "B_bif": float(B_bif) if bool(ok) else None,
            "ratio": None,
            "gradient": {k: {"alpha": None, "beta": None} for k in names},
            "converged": {"B_sn": False, "B_bif": bool(ok)},
            "fold_residual": None,
            "note": str(err).replace("`single_peak_fold` ", "").replace("`single_peak_fold`: ", ""),
        }
        return payload, None
    # One host copy: indexing the device arrays would be an eager program per index.
    vals, jac, f, ok = jax.device_get(power_fold_sensitivity(power, fold))
    payload = {
        **about,
        "B_sn": float(vals[0]),
        "n_sn": np.asarray(f.n),
        "B_bif": float(vals[1]),
        "ratio": float(vals[2]),
        "gradient": {k: {"alpha": float(jac[i, 0]), "beta": float(jac[i, 1])} for i, k in enumerate(names)},
        "converged": {"B_sn": bool(f.converged), "B_bif": bool(ok)},
        "fold_residual": float(f.residual),
    }
    return payload, fold


def run(args) -> int:
    model = model_from_arguments(args)
    payload, fold = sensitivity_values(model)
    if args.json:
        emit_json(payload)
    elif payload["B_sn"] is None:
        print(f"no fold: {payload['note']}")
        print(f"B_bif = {payload['B_bif']}")
    else:
        print(f"B_sn  = {payload['B_sn']:.15g}   n_sn = {np.round(payload['n_sn'], 15).tolist()}")
        print(f"B_bif = {payload['B_bif']:.15g}")
        print(f"ratio = {payload['ratio']:.15g}")
        for k, g in payload["gradient"].items():
            print(f"d{k}/dalpha = {g['alpha']:.15g}   d{k}/dbeta = {g['beta']:.15g}")
    if args.plot and fold is None:
        raise CLIError(f"no plot: {payload['note']}")
    if args.plot:
        _plot_ratio(model, payload, fold, args.plot)
    if fold is None:  # a model without a fold is an answer, not a failure
        return 0 if payload["converged"]["B_bif"] else 1
    ok = all(payload["converged"].values())
    return 0 if ok else 1


def _plot_ratio(model, payload, fold, path):
    import jax
    import jax.numpy as jnp
    import granjax as gj

    import granjax.plots as gp

    alpha, beta, A = payload["flux"]["alpha"], payload["flux"]["beta"], payload["flux"]["A"]
    top = model.topology
    build = lambda b: gj.GranularModel(top, gj.PowerFlux(A=A, alpha=alpha, beta=b))
    betas = jnp.linspace(max(0.5, beta - 1.0), beta + 1.0, 201)
    folds = jax.jit(lambda v: gj.bifurcation.fold_curve(build, v, fold, beta))(betas)
    B_bif = jax.vmap(lambda b: gj.bifurcation_B(build(b))[0])(betas)
    ratio = np.where(np.asarray(folds.converged), np.asarray(folds.B / B_bif), np.nan)
    fig, ax = gp.figure(figsize=(5.5, 4))
    ax.plot(betas, ratio, "-", label="$B_{sn}/B_{bif}$")
    g = payload["gradient"]["ratio"]["beta"]
    ax.plot([beta - 0.3, beta + 0.3], [payload["ratio"] - 0.3 * g, payload["ratio"] + 0.3 * g], "--",
            label="tangent from the implicit gradient")
    ax.set_xlabel(r"$\beta$")
    ax.set_ylabel(r"$B_{sn}/B_{bif}$")
    ax.set_title(f"N={model.n_boxes}, alpha={alpha:g}")
    ax.legend()
    gp.save(fig, path)
