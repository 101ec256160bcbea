"""Seed Fig. 2: the hysteretic bifurcation diagram of the cyclic 3-box system.

Every equilibrium branch of Eggers' flux on the ring of three boxes (continuation plus
branch switching at B_bif = 1), stable solid and unstable dashed, against B and against
the shaking frequency f (B = kappa / f^2, seed eq. 2 with the seed's beads and wall:
an illustration of the frequency axis, not a calibration). Writes
experiments/output/fig2_hysteresis.png and .json.

    python experiments/fig2_hysteresis.py [--quick] [--boxes 3] [--topology cyclic]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402

import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402


OUT = pathlib.Path(__file__).resolve().parent / "output"

# The seed's experiment: 600 glass beads r = 1.25 mm, e = 0.97, wall h = 23 mm, a = 6.5 mm;
# box width taken as the tube radius 27.5 mm (the seed's 3-D tube has no single l).
SEED_SETUP = dict(bead_radius_m=1.25e-3, restitution=0.97, wall_height_m=23.0e-3, amplitude_m=6.5e-3,
                  beads=600, box_width_m=27.5e-3)


def frequency_map(N):
    kappa = float(gj.B_from_experiment(frequency_hz=1.0, n_boxes=N, **SEED_SETUP))  # B f^2
    return gj.FrequencyMap(kappa=kappa, gamma=2.0)


def draw(diagram, fmap, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, use_f in zip(axes, (False, True)):
        for i, fam in enumerate(diagram.families):
            x = np.asarray(fmap.frequency(fam.B)) if use_f else fam.B
            stable = fam.unstable == 0
            for k in range(diagram.N):
                for mask, style in ((stable, "-"), (~stable, "--")):
                    edge = mask | np.r_[mask[1:], False] | np.r_[False, mask[:-1]]
                    ax.plot(x, np.where(edge, fam.n[:, k], np.nan), style, color=colours[i % 10], lw=1.5,
                            label=f"{fam.label} (x{fam.multiplicity})" if (k == 0 and style == "-") else None)
        for f in diagram.folds:
            xf = float(fmap.frequency(f["B"])) if use_f else f["B"]
            ax.plot([xf] * diagram.N, f["n"], "o", mfc="white", color="k")
        for b in diagram.branch_points:
            xb = float(fmap.frequency(b["B"])) if use_f else b["B"]
            ax.plot([xb] * diagram.N, b["n"], "s", color="k", ms=4)
        ax.set_xlabel("shaking frequency f (Hz)" if use_f else "B")
        ax.set_ylabel("$n_k$")
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None, *, name="fig2_hysteresis", default_N=3):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="coarser steps, for a smoke test")
    parser.add_argument("--boxes", type=int, default=default_N)
    parser.add_argument("--topology", default="cyclic")
    args = parser.parse_args(argv)
    model = gj.GranularModel(gj.Topology.from_name(args.topology, args.boxes))
    B_min, B_max = 0.3, 2.0
    settings = gj.ContinuationSettings(max_points=120 if args.quick else 400, ds_max=0.1 if args.quick else 0.03,
                                       B_min=B_min, B_max=B_max)
    diagram = gj.bifurcation_diagram(model, B_min, B_max, settings=settings)
    fmap = frequency_map(args.boxes)
    OUT.mkdir(exist_ok=True)
    title = (f"N={args.boxes} {model.topology.name}, Eggers flux: stable solid, unstable dashed; "
             f"B_sn={diagram.folds[0]['B']:.6f}" if diagram.folds else
             f"N={args.boxes} {model.topology.name}, Eggers flux: stable solid, unstable dashed")
    draw(diagram, fmap, OUT / f"{name}.png", title)
    payload = {
        "boxes": args.boxes, "topology": model.topology.name, "converged": diagram.converged,
        "frequency_map": {"kappa": float(fmap.kappa), "gamma": 2.0, "setup": SEED_SETUP},
        "folds": [{k: f[k] for k in ("B", "n", "family", "multiplicity")} | {"f_hz": float(fmap.frequency(f["B"]))}
                  for f in diagram.folds],
        "branch_points": [{"B": b["B"], "n": b["n"], "f_hz": float(fmap.frequency(b["B"]))} for b in diagram.branch_points],
        "branches": [{"label": f.label, "multiplicity": f.multiplicity, "B": f.B.tolist(),
                      "f_hz": np.asarray(fmap.frequency(f.B)).tolist(), "n": f.n.tolist(),
                      "unstable": f.unstable.astype(int).tolist()} for f in diagram.families],
    }
    (OUT / f"{name}.json").write_text(json.dumps(payload))
    for f in diagram.folds:
        print(f"fold B={f['B']:.15f} (f={float(fmap.frequency(f['B'])):.3f} Hz) n={np.round(f['n'], 12).tolist()}")
    for b in diagram.branch_points:
        print(f"branch point B={b['B']:.15f} n={np.round(b['n'], 12).tolist()}")
    print(f"wrote {OUT / (name + '.png')} and .json")
    return 0 if diagram.converged else 1


if __name__ == "__main__":
    raise SystemExit(main())
