"""B_sn / B_bif against the flux exponent beta, with its exact gradient.

For the power flux F = n^alpha exp(-N^2 B n^beta) on the ring of N boxes: B_sn (the fold
of the single-peak family) from one vmapped, compiled `fold_curve` call over a grid of
beta; B_bif = alpha N^(beta-2) / beta; and d(B_sn/B_bif)/dbeta by implicit
differentiation at every grid point (vmap of grad). The ratio does not depend on alpha
(both B's are proportional to it). The JSON also records the largest difference between
the implicit gradient and a centred finite difference of the curve itself.
Writes experiments/output/fig_ratio_beta.png and .json.

    python experiments/fig_ratio_beta.py [--quick] [--boxes 3 4 5]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402


OUT = pathlib.Path(__file__).resolve().parent / "output"


def ratio_curve(N, betas, alpha=2.0):
    top = gj.Topology.cyclic(N)
    build = lambda b: gj.GranularModel(top, gj.PowerFlux(alpha=alpha, beta=b))
    start = gj.single_peak_fold(build(2.0))

    @jax.jit
    def curve(betas):
        folds = gj.bifurcation.fold_curve(build, betas, start, 2.0)

        def ratio(b, n, B, v):
            m = build(b)
            return gj.locate_fold(m, B, n, v).B / gj.bifurcation_B(m)[0]

        value = jax.vmap(ratio)(betas, folds.n, folds.B, folds.v)
        slope = jax.vmap(jax.grad(ratio))(betas, folds.n, folds.B, folds.v)
        return folds, value, slope

    return curve(jnp.asarray(betas))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--boxes", type=int, nargs="+", default=[3, 4, 5])
    args = parser.parse_args(argv)
    boxes = args.boxes[:1] if args.quick else args.boxes
    betas = np.linspace(1.0, 4.0, 61 if args.quick else 601)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    payload = {"alpha": 2.0, "beta": betas.tolist(), "curves": []}
    for N in boxes:
        folds, ratio, slope = ratio_curve(N, betas)
        ok = np.asarray(folds.converged)
        ratio, slope = np.where(ok, np.asarray(ratio), np.nan), np.where(ok, np.asarray(slope), np.nan)
        fd = np.gradient(ratio, betas)
        inner = slice(2, -2)
        fd_err = float(np.nanmax(np.abs(fd[inner] - slope[inner])))
        ax.plot(betas, ratio, label=f"N={N}")
        ax2.plot(betas, slope, label=f"N={N} implicit")
        ax2.plot(betas[::20], fd[::20], "k.", ms=3)
        payload["curves"].append({"N": N, "converged": ok.tolist(), "B_sn": np.asarray(folds.B).tolist(),
                                  "ratio": ratio.tolist(), "dratio_dbeta": slope.tolist(),
                                  "max_abs_implicit_minus_finite_difference": fd_err})
        i2 = int(np.argmin(np.abs(betas - 2.0)))
        print(f"N={N}: ratio(beta=2) = {ratio[i2]:.12f}, d/dbeta = {slope[i2]:.12f}, "
              f"{ok.sum()}/{len(ok)} converged, |implicit - FD| <= {fd_err:.1e}")
    ax.axhline(0.88, color="grey", ls=":", lw=1)
    ax.text(1.05, 0.885, "seed experiment ~0.88 (upper bound)", fontsize=7, color="grey")
    ax.set_xlabel(r"$\beta$")
    ax.set_ylabel(r"$B_{sn}/B_{bif}$")
    ax.legend()
    ax2.set_xlabel(r"$\beta$")
    ax2.set_ylabel(r"$d(B_{sn}/B_{bif})/d\beta$ (dots: finite differences)")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    OUT.mkdir(exist_ok=True)
    fig.savefig(OUT / "fig_ratio_beta.png", dpi=130)
    (OUT / "fig_ratio_beta.json").write_text(json.dumps(payload))
    print(f"wrote {OUT / 'fig_ratio_beta.png'} and .json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
