"""`granjax flow`: the N = 3 triangle at one B — equilibria, stability, basins (seed Fig. 3)."""

from __future__ import annotations

import numpy as np

from ._common import CLIError, check_B, limit_error, add_model_arguments, emit_json, integer, model_from_arguments, parse_number


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "flow",
        help="triangular flow diagram of the 3-box model: equilibria and basins of attraction",
        description="Find every equilibrium of the N=3 model at one B (zeros of seed eq. 6 on "
        "the symmetry lines, Newton-polished), classify them by their eigenvalues, and settle a "
        "refined triangular lattice of starts to measure each attractor's basin area. The uniform "
        "state's basin is also measured from its boundary, the saddles' stable manifolds traced "
        "backwards (accurate to ~1e-6 relative even where the basin is thin arms, near B = 1).",
    )
    add_model_arguments(p)
    p.add_argument("--B", required=True, help="the shaking parameter B (> 0)")
    p.add_argument("--resolution", type=integer(low=1), default=48, help="lattice cells per side")
    p.add_argument("--refine", type=integer(low=0, high=40), default=3, help="refinement levels at basin boundaries")
    p.add_argument("--max-lattice", type=integer(low=1), default=None,
                   help="largest finest lattice, in label entries (default 2^26); raise it to allow a finer map")
    p.add_argument("--max-starts", type=integer(low=1), default=None,
                   help="most starts settled at the base level (default 1,000,000)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="draw dn/dt on the line and the triangle to FILE (PNG)")
    p.set_defaults(func=run)


def _attractor_name(label: int) -> str:
    return {0: "uniform", -1: "unsettled"}.get(label, f"peak_box_{label}")


def run(args) -> int:
    import jax
    import jax.numpy as jnp

    import granjax as gj
    from granjax.phase_plane import basin_map
    from granjax.phase_plane import symmetry_line_zeros, triangle_equilibria
    from granjax.phase_plane import uniform_basin_separatrices

    B = float(check_B(parse_number(args.B, "--B"), "--B")[0])
    if args.boxes != 3:
        raise CLIError(f"flow diagrams need --boxes 3 (the triangle), got --boxes {args.boxes}")
    model = model_from_arguments(args)
    # The basin map first: its size limits are checked before any other work.
    limits = {k: v for k, v in (("max_lattice", args.max_lattice), ("max_starts", args.max_starts)) if v}
    try:
        basins = basin_map(model, B, resolution=args.resolution, refine=args.refine, **limits)
    except ValueError as err:
        raise limit_error(err, {"max_lattice": "--max-lattice", "max_starts": "--max-starts"}) from None
    # One transfer to host numpy: indexing device arrays entry by entry is an eager
    # program (compiled, on a new machine) per index.
    eq = jax.device_get(triangle_equilibria(model, B))
    valid = np.asarray(eq.valid)
    equilibria = []
    for k in np.flatnonzero(valid):
        eig = np.asarray(eq.eigenvalues[k])
        equilibria.append({
            "n": np.asarray(eq.n[k]),
            "stability": gj.dynamics.stability_label(int(eq.n_unstable[k]), bool(eq.stable[k]), 3),
            "stable": bool(eq.stable[k]),
            "n_unstable": int(eq.n_unstable[k]),
            "eigenvalues": eig.real,
            "eigenvalues_imag_max": float(np.max(np.abs(eig.imag))),
            "residual": float(eq.residual[k]),  # max|dn/dt| at the polished state
        })
    separatrices = uniform_basin_separatrices(model, B)
    uniform_by_separatrices = float(separatrices.fraction) if bool(separatrices.ok) else None
    if args.json:
        emit_json({
            "boxes": 3,
            "topology": model.topology.name,
            "B": B,
            "equilibria": equilibria,
            "basin_fraction": {_attractor_name(k): v for k, v in sorted(basins.fractions.items())},
            "basin_unresolved_area": basins.unresolved,
            # The uniform basin from its boundary (null where the construction did not hold).
            "uniform_basin_fraction_separatrices": uniform_by_separatrices,
            "lattice_scale": basins.scale,
            "starts_settled": basins.starts,
        })
    else:
        for e in equilibria:
            print(f"n = {np.round(e['n'], 6).tolist()}  {e['stability']}  residual {e['residual']:.1e}")
        for k, v in sorted(basins.fractions.items()):
            print(f"basin {_attractor_name(k)}: {v:.5f}")
        print(f"(cells still mixed at the finest level: {basins.unresolved:.2e} of the area)")
        if uniform_by_separatrices is not None:
            print(f"basin uniform from the separatrices: {uniform_by_separatrices:.7f}")
    if args.plot:
        import granjax.plots as pp

        fig, (a1, a2) = pp.figure(1, 2, figsize=(9.0, 3.8))
        line_model = model if model.topology.name == "cyclic" else gj.GranularModel(
            gj.Topology.cyclic(3), model.flux)
        n = np.linspace(0.0, 0.5, 400)
        rates = np.asarray(gj.phase_plane.symmetry_line_rate(line_model, B, jnp.asarray(n)))
        z = symmetry_line_zeros(line_model, B)
        ok = np.asarray(z.valid)
        pp.plot_line_rate(a1, n, rates, np.asarray(z.n)[ok], np.asarray(z.stable)[ok],
                          np.asarray(z.n_unstable)[ok])
        a1.set_title(f"seed eq. (6), B = {B:g}", fontsize=9)
        field = jax.jit(jax.vmap(lambda y: model.vector_field(y, B)))
        pp.plot_flow_triangle(a2, field, (np.asarray(eq.n)[valid], np.asarray(eq.stable)[valid],
                                          np.asarray(eq.n_unstable)[valid]), basin=basins,
                              title=f"{model.topology.name}, uniform basin "
                                    f"{basins.fractions.get(0, 0.0):.4f}")
        if uniform_by_separatrices is not None and 0.0 < uniform_by_separatrices < 1.0:
            pp.plot_separatrices(a2, separatrices)
        pp.save(fig, args.plot)
    return 0
