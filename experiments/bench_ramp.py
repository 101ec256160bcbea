"""Benchmark: how fast the ramp's switching values approach B_bif = 1 and B_sn as the rate
slows (cyclic N = 3), with compile and warm run times measured separately.

For each rate the ramp 0.5 -> 1.5 -> 0.5 is run once vmapped over all rates (one compile)
and the offsets up - 1 and B_sn - down are fitted to C * rate^p on log-log axes. Slow
passage theory suggests p ~ 1/2 (times a log of the imperfection) at the transcritical
crossing and p = 2/3 at the fold. Also the imperfection's effect at one rate.
Writes output/bench_ramp.json. Usage: python experiments/bench_ramp.py [--quick]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402


OUT = pathlib.Path(__file__).parent / "output"


def timed(f, *a):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*a))
    return out, time.perf_counter() - t0


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer, faster rates")
    args = parser.parse_args()
    OUT.mkdir(exist_ok=True)
    model = gj.GranularModel(gj.Topology.cyclic(3))
    B_sn = float(gj.phase_plane.symmetry_line_fold(model)[1])
    exps = np.arange(-3.0, -5.01, -0.5) if args.quick else np.arange(-3.0, -7.01, -0.5)
    rates = jnp.asarray(10.0 ** exps)
    points = 40001  # dB = 2.5e-5 between saved points: below the slowest offsets

    @eqx.filter_jit
    def loop(m, r, sigma):
        return jax.vmap(lambda x: gj.ramp(m, 0.5, 1.5, x, perturbation=sigma, points=points,
                                          max_steps=20_000_000))(r)

    _, first = timed(loop, model, rates, jnp.asarray(1e-10))
    out, warm = timed(loop, model, rates, jnp.asarray(1e-10))
    up, down = np.asarray(out.up_switch_B), np.asarray(out.down_switch_B)
    d_up, d_down = up - 1.0, B_sn - down
    fit_up = np.polyfit(np.log10(rates), np.log10(d_up), 1)
    fit_down = np.polyfit(np.log10(rates), np.log10(d_down), 1)
    print(f"B_sn (fold of seed eq. 6, Newton) = {B_sn:.15f}; ramp 0.5 -> 1.5 -> 0.5, imperfection 1e-10, "
          f"{points} saved points per leg (dB = {1.0 / (points - 1):.1e})")
    print(f"{'rate':>9} {'up_switch_B':>12} {'up - 1':>10} {'down_switch_B':>14} {'B_sn - down':>12}")
    for r, u, du, d, dd in zip(np.asarray(rates), up, d_up, down, d_down):
        print(f"{r:9.1e} {u:12.6f} {du:10.3e} {d:14.6f} {dd:12.3e}")
    local_up = np.diff(np.log10(d_up)) / np.diff(np.log10(rates))
    local_down = np.diff(np.log10(d_down)) / np.diff(np.log10(rates))
    print("local exponents up:   " + " ".join(f"{x:.3f}" for x in local_up))
    print("local exponents down: " + " ".join(f"{x:.3f}" for x in local_down))
    print(f"fit up - 1 = {10 ** fit_up[1]:.3g} * rate^{fit_up[0]:.3f};  B_sn - down = "
          f"{10 ** fit_down[1]:.3g} * rate^{fit_down[0]:.3f}")
    print(f"time: first call (compile + run) {first:.2f} s, warm run {warm:.2f} s, "
          f"compile ~ {first - warm:.2f} s, for {len(rates)} rates vmapped")
    sigmas = jnp.asarray([1e-6, 1e-8, 1e-10, 1e-12, 1e-14])
    one = eqx.filter_jit(lambda m, s: jax.vmap(lambda x: gj.ramp(m, 0.5, 1.5, 1e-4, perturbation=x,
                                                                 points=points))(s))
    (sig, sig_first) = timed(one, model, sigmas)
    print("imperfection at rate 1e-4: " + ", ".join(
        f"sigma={s:.0e}: up {u:.5f} down {d:.5f}" for s, u, d in
        zip(np.asarray(sigmas), np.asarray(sig.up_switch_B), np.asarray(sig.down_switch_B))))
    report = {
        "B_sn": B_sn, "rates": np.asarray(rates).tolist(), "up_switch_B": up.tolist(),
        "down_switch_B": down.tolist(), "up_minus_1": d_up.tolist(), "B_sn_minus_down": d_down.tolist(),
        "fit_up": {"exponent": fit_up[0], "prefactor": 10 ** fit_up[1]},
        "fit_down": {"exponent": fit_down[0], "prefactor": 10 ** fit_down[1]},
        "local_exponent_up": local_up.tolist(), "local_exponent_down": local_down.tolist(),
        "points_per_leg": points, "ok": np.asarray(out.ok).tolist(), "seconds_first_call": first, "seconds_warm": warm,
        "imperfection": {"rate": 1e-4, "sigma": np.asarray(sigmas).tolist(),
                         "up_switch_B": np.asarray(sig.up_switch_B).tolist(),
                         "down_switch_B": np.asarray(sig.down_switch_B).tolist(), "seconds": sig_first},
        "device": str(jax.devices()[0]),
    }
    (OUT / "bench_ramp.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {OUT / 'bench_ramp.json'}")


if __name__ == "__main__":
    main()
