"""The hysteresis loop by quasi-static ramps: B raised from 0.5 to 1.5 and lowered back at
three rates (cyclic N = 3, constant imperfection 1e-10), with the switching values.

Writes output/fig_ramp_loop.png and .json. Usage: python experiments/fig_ramp_loop.py [--quick]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import granjax as gj  # noqa: E402
import granjax.plots as pp  # noqa: E402


OUT = pathlib.Path(__file__).parent / "output"


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="two fast rates")
    args = parser.parse_args()
    OUT.mkdir(exist_ok=True)
    model = gj.GranularModel(gj.Topology.cyclic(3))
    B_sn = float(gj.phase_plane.symmetry_line_fold(model)[1])
    rates = (1e-3, 1e-4) if args.quick else (1e-3, 1e-4, 1e-5)
    run = eqx.filter_jit(lambda m, r: gj.ramp(m, 0.5, 1.5, r, points=4001))
    ramps = [run(model, jnp.asarray(r)) for r in rates]
    report = {"B_sn": B_sn, "B_bif": 1.0, "perturbation": 1e-10, "ramps": []}
    for r, out in zip(rates, ramps):
        up, down = float(out.up_switch_B), float(out.down_switch_B)
        report["ramps"].append({"rate": r, "up_switch_B": up, "down_switch_B": down, "ok": bool(out.ok)})
        print(f"rate {r:.0e}: up switch B = {up:.5f} (B - 1 = {up - 1:.2e}), down switch B = {down:.5f} "
              f"(B_sn - B = {B_sn - down:.2e})")
    fig, ax = pp.figure(figsize=(6.6, 4.4))
    pp.plot_ramp_loop(ax, ramps, [f"dB/dt={r:.0e}" for r in rates], B_sn=B_sn)
    ax.set_title("quasi-static ramps 0.5 -> 1.5 -> 0.5 (cyclic N = 3)", fontsize=9)
    pp.save(fig, OUT / "fig_ramp_loop.png")
    (OUT / "fig_ramp_loop.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {OUT / 'fig_ramp_loop.png'} and .json")


if __name__ == "__main__":
    main()
