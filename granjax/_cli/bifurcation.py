"""`granjax bifurcation`: every equilibrium branch, fold and branch point in a B range."""

from __future__ import annotations

import numpy as np

from ._common import CLIError, check_B, add_model_arguments, emit_json, integer, model_from_arguments, parse_range, positive


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bifurcation",
        help="continue every equilibrium branch in B; folds, branch points, stability",
        description="Pseudo-arclength continuation of the uniform branch, branch switching at its "
        "branch points onto every emanating branch, and seeds from clustered states; folds "
        "(refined on the Moore-Spence system) and branch points (rank loss of [H_n | H_B]). "
        "Families related by a symmetry of the wall graph are reported once, with multiplicity.",
    )
    add_model_arguments(p)
    p.add_argument("--B-range", default="0.05:2.0", help="START:STOP of the continuation in B")
    p.add_argument("--max-points", type=integer(low=10, high=100_000), default=400, help="buffer length per continuation run")
    p.add_argument("--ds-max", type=positive, default=0.05, help="largest arclength step")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE", help="draw the diagram (stable solid, unstable dashed) to FILE")
    p.set_defaults(func=run)


def diagram_payload(diagram, B_range) -> dict:
    return {
        "boxes": diagram.N,
        "topology": diagram.topology,
        "B_range": list(B_range),
        "converged": diagram.converged,
        "folds": [{"B": f["B"], "n": f["n"], "family": f["family"], "multiplicity": f["multiplicity"]}
                  for f in diagram.folds],
        "branch_points": [{"B": b["B"], "n": b["n"]} for b in diagram.branch_points],
        "branches": [{"label": f.label, "high_boxes": [k + 1 for k in f.high], "multiplicity": f.multiplicity,
                      "origin": f.origin, "B": f.B, "n": f.n, "unstable": f.unstable.astype(int)}
                     for f in diagram.families],
    }


def plot_diagram(diagram, path: str, *, title: str = "") -> None:
    """Every box fraction against B for each family: stable solid, unstable dashed."""
    import granjax.plots as gp

    fig, ax = gp.figure(figsize=(6, 4.2))
    colours = [f"C{k}" for k in range(10)]
    for i, fam in enumerate(diagram.families):
        c = colours[i % len(colours)]
        stable = fam.unstable == 0
        for k in range(diagram.N):
            for mask, style in ((stable, "-"), (~stable, "--")):
                y = np.where(mask, fam.n[:, k], np.nan)
                # Join the ends of each run so a change of stability leaves no gap.
                edge = mask | np.r_[mask[1:], False] | np.r_[False, mask[:-1]]
                y = np.where(edge, fam.n[:, k], np.nan)
                ax.plot(fam.B, y, style, color=c, lw=1.4,
                        label=f"{fam.label} (x{fam.multiplicity})" if k == 0 and style == "-" else None)
    for f in diagram.folds:
        ax.plot([f["B"]] * diagram.N, f["n"], "o", mfc="white", color="k", ms=5)
    for b in diagram.branch_points:
        ax.plot([b["B"]] * diagram.N, b["n"], "s", color="k", ms=4)
    ax.set_xlabel("B")
    ax.set_ylabel("box fractions $n_k$")
    ax.set_title(title or f"N={diagram.N} {diagram.topology}: stable solid, unstable dashed")
    ax.legend(fontsize=7, loc="best")
    gp.save(fig, path)


def run(args) -> int:
    import granjax as gj

    B = parse_range(args.B_range, "--B-range", default_count=2)
    if len(B) < 2:
        raise CLIError(f"--B-range expects START:STOP, got {args.B_range!r}")
    B_min, B_max = float(B[0]), float(B[-1])
    check_B(B, "--B-range")
    model = model_from_arguments(args)
    settings = gj.ContinuationSettings(max_points=args.max_points, ds_max=args.ds_max, B_min=B_min, B_max=B_max)
    diagram = gj.bifurcation_diagram(model, B_min, B_max, settings=settings)
    if args.json:
        emit_json(diagram_payload(diagram, (B_min, B_max)))
    else:
        print(f"N={diagram.N} {diagram.topology}, B in [{B_min:g}, {B_max:g}]"
              + ("" if diagram.converged else "  (SOME RUNS DID NOT CONVERGE)"))
        for f in diagram.folds:
            print(f"fold          B={f['B']:.15g}  n={np.round(f['n'], 12).tolist()}  "
                  f"family={f['family']} x{f['multiplicity']}")
        for b in diagram.branch_points:
            print(f"branch point  B={b['B']:.15g}  n={np.round(b['n'], 12).tolist()}")
        for fam in diagram.families:
            print(f"branch {fam.label:<14} x{fam.multiplicity:<3} {len(fam.B)} points, "
                  f"B in [{fam.B.min():.4g}, {fam.B.max():.4g}], unstable directions {sorted(set(fam.unstable.tolist()))}")
    if args.plot:
        plot_diagram(diagram, args.plot)
    return 0 if diagram.converged else 1
