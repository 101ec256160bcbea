"""Benchmark: the N = 3 bifurcation diagram, the fold, its gradient, and 10,000 folds over beta.

Baseline, in the same process: JaxCont (optional: `pip install jaxcont`) on the same N = 3
fold and its gradient, in reduced coordinates u = (n1, n2), n3 = 1 - n1 - n2 (its fold
system needs a nonsingular f_u, which the mass-conserving N-box field does not have).
Accuracy is measured against mpmath (50 digits) for B_sn and against mpmath centred
differences (h = 1e-15) for dB_sn/d(alpha, beta). Compile ("cold": first call, including
tracing and compilation) and warm (median of repeated calls after block_until_ready)
times are reported separately; ratios are JaxCont / granjax.

    python experiments/bench_bifurcation.py [--quick] [--repeats 200]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import mpmath as mp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402


OUT = pathlib.Path(__file__).resolve().parent / "output"


def mp_reference(alpha=2.0, beta=2.0):
    mp.mp.dps = 50

    def fold(a, b):
        def eqs(x, B):
            y = 1 - 2 * x
            h = lambda t: a * mp.log(t) - 9 * B * t**b
            dh = lambda t: a / t - 9 * B * b * t ** (b - 1)
            return [h(x) - h(y), dh(x) + 2 * dh(y)]

        return mp.findroot(eqs, (mp.mpf("0.125"), mp.mpf("0.728") * a / 2))

    x, B = fold(mp.mpf(alpha), mp.mpf(beta))
    h = mp.mpf("1e-15")
    da = (fold(alpha + h, beta)[1] - fold(alpha - h, beta)[1]) / (2 * h)
    db = (fold(alpha, beta + h)[1] - fold(alpha, beta - h)[1]) / (2 * h)
    return float(B), float(x), np.array([float(da), float(db)])


def timed(f, *args, repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    cold = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return out, cold, statistics.median(times)


def bench_granjax(repeats, n_beta):
    top = gj.Topology.cyclic(3)
    eggers = gj.GranularModel(top)
    out = {}
    t0 = time.perf_counter()
    diagram = gj.bifurcation_diagram(eggers, 0.05, 2.0)
    out["diagram_cold_s"] = time.perf_counter() - t0
    warm = []
    for _ in range(2):  # warm-up: the first calls after compiling still touch lazy caches
        gj.bifurcation_diagram(eggers, 0.05, 2.0)
    for _ in range(max(20, repeats // 4)):
        t0 = time.perf_counter()
        gj.bifurcation_diagram(eggers, 0.05, 2.0)
        warm.append(time.perf_counter() - t0)
    out["diagram_warm_s"] = statistics.median(warm)
    out["diagram_warm_min_s"] = min(warm)
    out["diagram_folds"] = [f["B"] for f in diagram.folds]
    out["diagram_branch_points"] = [b["B"] for b in diagram.branch_points]
    f0 = diagram.folds[0]
    build = lambda p: gj.GranularModel(top, gj.PowerFlux(alpha=p[0], beta=p[1]))
    guess = (jnp.asarray(f0["B"]), jnp.asarray(f0["n"]), jnp.asarray(f0["v"]))
    fold = jax.jit(lambda p: gj.locate_fold(build(p), *guess))
    grad = jax.jit(jax.grad(lambda p: gj.locate_fold(build(p), *guess).B))
    p = jnp.array([2.0, 2.0])
    res, out["fold_cold_s"], out["fold_warm_s"] = timed(fold, p, repeats=repeats)
    g, out["grad_cold_s"], out["grad_warm_s"] = timed(grad, p, repeats=repeats)
    out["B_sn"], out["n_low"], out["gradient"] = float(res.B), float(res.n.min()), np.asarray(g)
    start = jax.tree_util.tree_map(lambda x: x, res)
    curve_build = lambda b: gj.GranularModel(top, gj.PowerFlux(alpha=2.0, beta=b))
    curve = jax.jit(lambda v: gj.bifurcation.fold_curve(curve_build, v, start, 2.0))
    betas = jnp.linspace(1.0, 4.0, n_beta)
    folds, out["curve_cold_s"], out["curve_warm_s"] = timed(curve, betas, repeats=max(3, repeats // 50))
    out["curve_converged"] = int(jnp.sum(folds.converged))
    out["curve_size"] = n_beta
    return out


def bench_jaxcont(repeats):
    try:
        import jaxcont
    except Exception as err:  # optional dependency
        return {"available": False, "reason": f"{type(err).__name__}: {err}"}
    out = {"available": True, "version": getattr(jaxcont, "__version__", "?")}

    def f(u, B, args):
        # Reduced coordinates: n = (u1, u2, 1 - u1 - u2); the rates of boxes 1 and 2 (seed eq. 5).
        alpha, beta = args[0], args[1]
        n = jnp.array([u[0], u[1], 1.0 - u[0] - u[1]])
        F = n**alpha * jnp.exp(-9.0 * B * n**beta)
        return jnp.array([-2 * F[0] + F[1] + F[2], -2 * F[1] + F[0] + F[2]])

    u0 = jnp.array([0.7489977946765229, 0.1255011026617386])
    p = jnp.array([2.0, 2.0])
    try:
        fold = jax.jit(lambda a: jaxcont.fold_point(f, u0, 0.728, a, tol=1e-12)[:2])
        grad = jax.jit(jax.grad(lambda a: jaxcont.fold_parameter(f, u0, 0.728, a, tol=1e-12)))
        (u, B), out["fold_cold_s"], out["fold_warm_s"] = timed(fold, p, repeats=repeats)
        g, out["grad_cold_s"], out["grad_warm_s"] = timed(grad, p, repeats=repeats)
        out["B_sn"], out["n_low"], out["gradient"] = float(B), float(u[1]), np.asarray(g)
    except Exception as err:
        out["error"] = f"{type(err).__name__}: {err}"
    try:
        # Forward mode: JaxCont's hand-written custom_vjp has no JVP rule.
        jax.jacfwd(lambda a: jaxcont.fold_parameter(f, u0, 0.728, a, tol=1e-12))(p)
        out["forward_mode"] = True
    except Exception as err:
        out["forward_mode"] = f"fails: {type(err).__name__}"
    return out


def _wall(cmd, env):
    t = time.perf_counter()
    done = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {done.stderr[-500:]}")
    return time.perf_counter() - t


def bench_cli(repeats):
    """Wall time of `granjax bifurcation --boxes 3 --json` as a new process, start-up included.

    First call with an empty cache directory (traces, compiles, stores the exported
    programs), then `repeats` calls that load them. Baselines in the same run: a bare
    interpreter, and `import jax` with float64 switched on (what any jax command pays).
    """
    cache = tempfile.mkdtemp(prefix="granjax-bench-cache-")
    env = dict(os.environ, GRANJAX_CACHE_DIR=cache)
    exe = shutil.which("granjax") or str(pathlib.Path(sys.executable).with_name("granjax"))
    cmd = [exe, "bifurcation", "--boxes", "3", "--json"]
    try:
        first = _wall(cmd, env)
        warm = [_wall(cmd, env) for _ in range(repeats)]
        bare = [_wall([sys.executable, "-c", "pass"], env) for _ in range(repeats)]
        jax_only = [_wall([sys.executable, "-c", "import jax; jax.config.update('jax_enable_x64', True)"], env)
                    for _ in range(repeats)]
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    return {"cli_first_s": first, "cli_cached_min_s": min(warm), "cli_cached_median_s": statistics.median(warm),
            "cli_cached_max_s": max(warm), "python_bare_median_s": statistics.median(bare),
            "import_jax_median_s": statistics.median(jax_only)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--n-beta", type=int, default=10_000)
    parser.add_argument("--cli-repeats", type=int, default=7, help="cached command-line calls to time")
    args = parser.parse_args(argv)
    repeats = 20 if args.quick else args.repeats
    n_beta = 1000 if args.quick else args.n_beta
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    B_ref, x_ref, g_ref = mp_reference()
    ours = bench_granjax(repeats, n_beta)
    theirs = bench_jaxcont(repeats)
    cli = bench_cli(3 if args.quick else args.cli_repeats)

    def acc(r):
        return {"B_sn_abs_err": abs(r["B_sn"] - B_ref), "n_low_abs_err": abs(r["n_low"] - x_ref),
                "grad_rel_err": float(np.max(np.abs(r["gradient"] - g_ref) / np.abs(g_ref)))}

    report = {"reference": {"B_sn": B_ref, "n_low": x_ref, "gradient": g_ref.tolist()},
              "granjax": ours | acc(ours), "jaxcont": theirs, "command_line": cli}
    if theirs.get("available") and "B_sn" in theirs:
        report["jaxcont"] |= acc(theirs)
    print(f"granjax diagram (all branches, folds, branch points): cold {ours['diagram_cold_s']:.2f} s, "
          f"warm median {ours['diagram_warm_s'] * 1e3:.2f} ms, min {ours['diagram_warm_min_s'] * 1e3:.2f} ms "
          f"(target < 10 ms)")
    print(f"  folds {ours['diagram_folds']}, branch points {ours['diagram_branch_points']}")
    for who, r in (("granjax", report["granjax"]), ("jaxcont", report["jaxcont"])):
        if "B_sn" not in r:
            print(f"{who}: unavailable ({r.get('reason') or r.get('error')})")
            continue
        print(f"{who}: B_sn err {r['B_sn_abs_err']:.1e}, n err {r['n_low_abs_err']:.1e}, grad rel err "
              f"{r['grad_rel_err']:.1e} | fold cold {r['fold_cold_s']:.2f} s warm {r['fold_warm_s'] * 1e6:.1f} us"
              f" | grad cold {r['grad_cold_s']:.2f} s warm {r['grad_warm_s'] * 1e6:.1f} us")
    if "B_sn" in report["jaxcont"]:
        j, g = report["jaxcont"], report["granjax"]
        print(f"ratios jaxcont/granjax: fold warm {j['fold_warm_s'] / g['fold_warm_s']:.2f}x, "
              f"grad warm {j['grad_warm_s'] / g['grad_warm_s']:.2f}x, grad cold {j['grad_cold_s'] / g['grad_cold_s']:.2f}x; "
              f"jaxcont forward mode: {j['forward_mode']}")
    print(f"granjax grad warm {ours['grad_warm_s'] * 1e3:.4f} ms (target < 0.1 ms)")
    print(f"granjax {n_beta} folds over beta in one call: cold {ours['curve_cold_s']:.2f} s, warm "
          f"{ours['curve_warm_s']:.3f} s (target < 1 s for 10,000), {ours['curve_converged']}/{n_beta} converged")
    print(f"granjax bifurcation --boxes 3 --json, new process: first call (empty cache) {cli['cli_first_s']:.2f} s; "
          f"cached min {cli['cli_cached_min_s']:.2f} s, median {cli['cli_cached_median_s']:.2f} s, "
          f"max {cli['cli_cached_max_s']:.2f} s (target < 3 s)")
    print(f"  baselines: bare python {cli['python_bare_median_s']:.2f} s, import jax {cli['import_jax_median_s']:.2f} s; "
          f"cached median / import jax = {cli['cli_cached_median_s'] / cli['import_jax_median_s']:.2f}x")
    OUT.mkdir(exist_ok=True)
    (OUT / "bench_bifurcation.json").write_text(json.dumps(report, default=lambda x: np.asarray(x).tolist()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
