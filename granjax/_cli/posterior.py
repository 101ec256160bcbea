"""`granjax posterior FILE.csv`: NUTS posterior of the fit's parameters and of B_sn, B_bif,
with checked diagnostics, a posterior predictive check, per-run surprise and, with
--compare, PSIS-LOO/WAIC between flux laws."""

from __future__ import annotations

import sys

import numpy as np

from ._common import emit_json, integer, positive, real, seed
from .fit import add_calibration_options, calibration_setup, load_flux_law

# Exit status when the sampler's diagnostics fail: no numbers are reported.
DIAGNOSTICS_FAILED = 3
SURPRISE_SHOWN = 5


def add_sampler_options(p) -> None:
    p.add_argument("--draws", type=integer(low=20, high=100_000), default=1000, help="draws per chain after warm-up")
    p.add_argument("--chains", type=integer(low=1, high=64), default=4, help="chains")
    p.add_argument("--chain-method", choices=("sequential", "vectorized"), default=None,
                   help="chains one after another (the default on a CPU, where a vmapped batch costs about "
                   "the sum of its rows) or vmapped side by side (the default on an accelerator)")
    p.add_argument("--warmup", type=integer(low=0, high=100_000), default=300,
                   help="warm-up steps per chain (the step size, and with --mass-matrix diagonal the mass matrix)")
    p.add_argument("--mass-matrix", choices=("identity", "diagonal"), default="identity",
                   help="identity (default): the chains move in coordinates whitened by the fit's covariance "
                   "and the warm-up tunes the step size alone; diagonal: blackjax's window adaptation also "
                   "estimates a diagonal mass matrix (for a posterior far from the fit's Gaussian; needs a "
                   "longer warm-up)")
    p.add_argument("--target-acceptance", type=real(low=0.5, high=0.99), default=0.9, metavar="A",
                   help="mean acceptance the warm-up tunes the step size for (raise towards 0.95 if "
                   "divergences are reported)")
    p.add_argument("--step-size", type=positive, default=None,
                   help="fix NUTS's step size and skip the adaptation (to check the diagnostics; not for use)")
    p.add_argument("--seed", type=seed, default=0, help="seed of the chains")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "posterior",
        help="Bayesian calibration (NUTS): parameters and B_sn, B_bif with 95%% intervals and diagnostics",
        description="NUTS (blackjax) over the fit's free parameters with weakly informative priors "
        "(granjax.inference._posterior docstring); refuses to report a posterior whose split R-hat, "
        "effective sample size or divergences fail (exit status 3).",
    )
    add_calibration_options(p)
    add_sampler_options(p)
    p.add_argument("--compare", default=None, metavar="LAW,LAW",
                   help="also sample these flux laws (power, eggers, MODULE:NAME, FILE.py:NAME) and compare "
                   "all by PSIS-LOO and WAIC")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE",
                   help="posterior predictive check: data over the posterior band of the branches, to FILE")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def sample(args, dataset, law, free, topology):
    """The checked posterior, or None after printing why it failed."""
    from granjax.inference import PosteriorCheckError, sample_posterior

    try:
        return sample_posterior(dataset, flux=law, topology=topology, free=free,
                                use_spin_down=not args.no_spin_down, default_shake_time_s=args.shake_time,
                                chains=args.chains, draws=args.draws, warmup=args.warmup, seed=args.seed,
                                step_size=args.step_size, target_acceptance=args.target_acceptance,
                                chain_method=args.chain_method, mass_matrix=args.mass_matrix,
                                progress=not args.quiet)
    except PosteriorCheckError as err:
        print(f"granjax {args.action}: error: {err}", file=sys.stderr)
        return None


def surprise(dataset, loo, count=SURPRISE_SHOWN):
    """The runs the model explains worst: −log of their leave-one-out predictive density."""
    score = -np.asarray(loo.pointwise)
    order = np.argsort(-score)[:count]
    names = dataset.runs or tuple(f"row {i + 1}" for i in range(len(dataset)))
    clustered = np.asarray(dataset.start_clustered, dtype=bool)
    return [{"run": names[i], "row": int(i), "frequency_hz": float(np.asarray(dataset.frequency_hz)[i]),
             "start": "clustered" if clustered[i] else "uniform",
             "counts": [int(c) for c in np.asarray(dataset.counts)[i]], "surprise": float(score[i]),
             "pareto_k": float(loo.pareto_k[i])} for i in order]


def run(args) -> int:
    from granjax.inference import pointwise_log_likelihood, psis_loo, waic

    dataset, law, free, topology = calibration_setup(args)
    others = []
    if args.compare:
        for spec in (s.strip() for s in args.compare.split(",") if s.strip()):
            others.append((spec, load_flux_law(spec, [])))
    post = sample(args, dataset, law, free, topology)
    if post is None:
        return DIAGNOSTICS_FAILED
    ll = pointwise_log_likelihood(post)
    loo, w = psis_loo(ll), waic(ll)
    summary = post.summary()
    d = post.diagnostics
    payload = {
        "file": args.file, "n_boxes": dataset.n_boxes, "topology": topology.name, "runs": len(dataset),
        "flux": {"law": args.flux, "class": type(law).__name__}, "free": list(post.free),
        "parameters": summary["parameters"], "derived": summary["derived"],
        "derived_failed_draws": post.derived_failed, "derived_notes": list(post.derived_notes),
        "diagnostics": {"r_hat_max": d["r_hat_max"], "ess_min": d["ess_min"], "divergences": d["divergences"],
                        "r_hat": d["r_hat"], "ess": d["ess"], "step_size": d["step_size"],
                        "mean_leapfrog_steps": d["mean_leapfrog_steps"], "mean_acceptance": d["mean_acceptance"],
                        "chains": d["chains"], "draws": d["draws"], "warmup": d["warmup"],
                        "mass_matrix": d["mass_matrix"]},
        "priors": {n: {"coordinate": _coordinate(n), "normal_loc": float(m), "normal_scale": float(s)}
                   for n, m, s in zip(post.prior.names, np.asarray(post.prior.loc), np.asarray(post.prior.scale))},
        "loo": loo.as_dict(), "waic": w.as_dict(),
        "surprise": surprise(dataset, loo),
        "timings_s": post.timings,
    }
    if others:
        from granjax.inference import compare, default_free

        estimates = {args.flux: loo}
        waics = {args.flux: w}
        for spec, other in others:
            if not args.quiet:
                print(f"granjax posterior: sampling the comparison law {spec}", file=sys.stderr)
            other_post = sample(args, dataset, other, default_free(other), topology)
            if other_post is None:
                return DIAGNOSTICS_FAILED
            other_ll = pointwise_log_likelihood(other_post)
            estimates[spec], waics[spec] = psis_loo(other_ll), waic(other_ll)
        payload["comparison"] = {"psis_loo": compare(estimates), "waic": compare(waics)}
    if args.json:
        emit_json(payload)
    else:
        _print(payload)
    if args.plot:
        _plot(args.plot, dataset, post, payload["surprise"])
    return 0


def _coordinate(name):
    from granjax.inference import coordinate_name

    return coordinate_name(name)


def _print(payload):
    for group in ("parameters", "derived"):
        for name, s in payload[group].items():
            if s["mean"] is None:
                print(f"{name:>10} = null")
                continue
            lo, hi = s["interval_95"]
            print(f"{name:>10} = {s['mean']:.6g} ± {s['sd']:.2g}   95% [{lo:.6g}, {hi:.6g}]")
    d = payload["diagnostics"]
    print(f"R-hat max {d['r_hat_max']:.4f}, ESS min {d['ess_min']:.0f}, divergences {d['divergences']}; "
          f"PSIS-LOO elpd {payload['loo']['elpd']:.2f} ± {payload['loo']['se']:.2f}")
    print("worst explained runs: " + ", ".join(f"{r['run']} ({r['frequency_hz']:.4g} Hz, {r['start']}, "
                                                f"{r['surprise']:.1f})" for r in payload["surprise"]))
    for row in payload.get("comparison", {}).get("psis_loo", []):
        print(f"  {row['model']:>12}: elpd_loo {row['elpd']:.2f} ± {row['se']:.2f}, "
              f"difference {row['elpd_diff']:.2f} ± {row['se_diff']:.2f}")


PPC_DRAWS = 100


def _plot(path, dataset, post, worst):
    import jax
    import jax.numpy as jnp

    import granjax as gj
    import granjax.plots as gp
    from granjax.inference import line_equilibria, line_of

    problem = post.problem
    N = dataset.n_boxes
    f = np.asarray(dataset.frequency_hz)
    peak = np.asarray(dataset.largest_fraction)
    clustered = np.asarray(dataset.start_clustered, dtype=bool)
    f_grid = np.linspace(f.min() * 0.9, f.max() * 1.1, 160)
    flat = post.flat_theta()
    thetas = flat[np.linspace(0, flat.shape[0] - 1, min(PPC_DRAWS, flat.shape[0])).round().astype(int)]

    def branches(theta):
        p = problem.parameters(theta)
        model = gj.GranularModel(problem.topology, problem.model(p).flux)
        line = line_of(model)
        B = p["kappa"] / jnp.asarray(f_grid) ** p["gamma"]
        c, s, ok = jax.vmap(lambda b: line_equilibria(line, b))(B)
        high = lambda x: 1 - (N - 1) * x  # noqa: E731
        below = B < line.B_bif()
        return (jnp.where(ok, high(c), jnp.nan), jnp.where(ok & below, high(s), jnp.nan),
                jnp.where(below, 1.0 / N, jnp.nan))

    stable, saddle, uniform = (np.asarray(a) for a in jax.jit(jax.vmap(branches))(jnp.asarray(thetas)))
    import warnings

    # Columns where no draw has the branch are NaN by design: numpy's all-NaN warnings
    # are not news to the user.
    warnings.filterwarnings("ignore", message="All-NaN slice encountered", category=RuntimeWarning)
    fig, ax = gp.figure(figsize=(6.8, 4.6))
    for curves, colour, label in ((stable, "k", "stable cluster"), (saddle, "tab:orange", "saddle (unstable)"),
                                  (uniform, "tab:green", "uniform (stable)")):
        with np.errstate(all="ignore"):
            ok = np.sum(np.isfinite(curves), axis=0) >= max(2, curves.shape[0] // 2)
            lo = np.where(ok, np.nanquantile(np.where(np.isfinite(curves), curves, np.nan), 0.025, axis=0), np.nan)
            hi = np.where(ok, np.nanquantile(np.where(np.isfinite(curves), curves, np.nan), 0.975, axis=0), np.nan)
            mid = np.where(ok, np.nanmedian(curves, axis=0), np.nan)
        ax.fill_between(f_grid, lo, hi, color=colour, alpha=0.25, lw=0)
        ax.plot(f_grid, mid, color=colour, lw=1, label=f"{label}: posterior median, 95% band")
    # Predicted spread of the counts: the binomial-like width of a box at the cluster
    # (product form, sd ~ sqrt(n(1-n)/P) is the scale) around the stable branch.
    P = float(np.median(np.asarray(dataset.counts).sum(axis=1)))
    with np.errstate(all="ignore"):
        med = np.nanmedian(stable, axis=0)
        spread = 2 * np.sqrt(np.maximum(med * (1 - med), 0) / P)
    ax.fill_between(f_grid, med - spread, med + spread, color="k", alpha=0.08, lw=0,
                    label="±2 sd of a box's count at the cluster (1/sqrt P scale)")
    ax.plot(f[~clustered], peak[~clustered], "o", color="tab:blue", ms=4, label="start uniform (dots)")
    ax.plot(f[clustered], peak[clustered], "x", color="tab:red", ms=5, label="start clustered (crosses)")
    for r in worst[:3]:
        ax.plot(r["frequency_hz"], peak[r["row"]], "o", mfc="none", mec="m", ms=11)
        ax.annotate(f"{r['run']} ({r['surprise']:.0f})", (r["frequency_hz"], peak[r["row"]]), fontsize=6,
                    color="m", xytext=(4, 4), textcoords="offset points")
    ax.set_xlabel("shaking frequency f (Hz)")
    ax.set_ylabel("largest box fraction")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{dataset.source}: posterior predictive check (circled: worst explained runs)", fontsize=9)
    ax.legend(fontsize=6, loc="center right")
    gp.save(fig, path)
