"""Benchmark: N = 3 cyclic sweep over 4096 B values from both starts, to steady state.

Timed, in one process:
- first, before anything else is compiled: `granjax.sweep` of `--count` B from the uniform
  start, its first call (trace, compile and run) and warm, against the scipy loop on
  those starts (issue 15's in-process targets);
- `granjax.sweep` (persistent lanes, `granjax/_lanes.py`): compile time of its one chunk
  shape, warm time (best of `--repeats`, range printed), lane utilisation;
- the baseline it replaced: a vmapped `settle` over chunks of 256 (jit of vmap of the
  public `settle`), which runs each chunk until its slowest element is done (compile and
  warm);
- a scipy.integrate.solve_ivp (RK45) loop with the same tolerances (rtol 1e-8, atol 1e-10)
  and the same rest test (Newton step < 1e-7, as a terminal event), on an evenly spaced
  subset, scaled to the full batch.

Floors: one batched right-hand-side evaluation, timed inside a compiled loop at the
batch width the solver uses, times 7 (6 Tsit5 stages + 1 rest test) times the number of
batched steps needed. For lanes that is ceil(sum(steps) / lanes) (perfect packing); for the
baseline, the sum over chunks of each chunk's slowest element (what a vmapped loop must run).
Utilisation = lane-steps that advanced an element / (loop iterations x lanes). CPU (process)
times are printed next to wall times: on a shared machine they are the steadier measure.

    python experiments/bench_sweep.py [--count 4096] [--subset 128] [--lanes L] [--repeats 3]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax.dynamics import default_chunk_size, default_lanes, settle, settle_many  # noqa: E402


BASELINE_CHUNK = 256


def scipy_settle(B, n0, *, rtol, atol, steady_tol, t_max):
    from scipy.integrate import solve_ivp

    N = len(n0)

    def F(n):
        return n**2 * np.exp(-(N**2) * B * n**2)

    def dF(n):
        return 2 * n * np.exp(-(N**2) * B * n**2) * (1 - (N**2) * B * n**2)

    L = np.array([[2.0, -1.0, -1.0], [-1.0, 2.0, -1.0], [-1.0, -1.0, 2.0]])

    def rhs(t, n):
        return -L @ F(n)

    def rest(t, n):
        J = -L * dF(n)[None, :]
        Jr = np.vstack([J[:-1], np.ones(N)])
        r = np.concatenate([rhs(t, n)[:-1], [n.sum() - 1]])
        try:
            step = np.linalg.solve(Jr, r)
        except np.linalg.LinAlgError:
            return 1.0
        return np.max(np.abs(step)) - steady_tol

    rest.terminal = True
    sol = solve_ivp(rhs, (0.0, t_max), n0, method="RK45", rtol=rtol, atol=atol, events=rest)
    return sol.y[:, -1], sol.nfev


def rhs_eval_seconds(model, n0, B, width, reps=2000):
    """One batched vector-field evaluation at `width` elements, inside a compiled loop."""

    @jax.jit
    def rhs_loop(n, b):
        f = jax.vmap(lambda y, c: model.vector_field(y, c))
        return jax.lax.fori_loop(0, reps, lambda i, y: y + 1e-30 * f(y, b), n)

    jax.block_until_ready(rhs_loop(n0[:width], B[:width]))
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(rhs_loop(n0[:width], B[:width]))
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def pad_to(x, rows):
    """`x` with its last row repeated up to `rows` rows (one compiled shape per chunk)."""
    return x if x.shape[0] == rows else jnp.concatenate([x, jnp.repeat(x[-1:], rows - x.shape[0], axis=0)])


def settle_batch(model, tolerances):
    """The pre-lanes engine: `settle` vmapped over one chunk, compiled."""
    return jax.jit(jax.vmap(lambda b, y: settle(model, b, y, **tolerances)))


def baseline_sweep(batch, B, n0):
    """The pre-lanes sweep: vmapped settle over padded chunks of BASELINE_CHUNK."""
    pieces = []
    M = B.shape[0]
    for start in range(0, M, BASELINE_CHUNK):
        stop = min(start + BASELINE_CHUNK, M)
        out = batch(pad_to(B[start:stop], BASELINE_CHUNK), pad_to(n0[start:stop], BASELINE_CHUNK))
        pieces.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[: stop - start], out))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *pieces)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=4096)
    parser.add_argument("--subset", type=int, default=128)
    parser.add_argument("--lanes", type=int, default=None, help="default: granjax.sweep's")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-baseline", action="store_true", help="skip the vmapped-settle baseline")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    model = gj.GranularModel(gj.Topology.cyclic(3))
    B = np.linspace(0.5, 1.5, args.count)
    u = np.asarray(gj.initial_state(model, "uniform", key=jax.random.key(0)))
    # --- the first call, before anything else in this process is compiled (issue 15:
    # `gj.sweep` of `count` B from the uniform start, trace + compile + run) ---
    uniform_starts = np.repeat(u[None], args.count, 0)
    t0 = time.perf_counter()
    gj.sweep(model, B, uniform_starts)
    first_call_s = time.perf_counter() - t0
    first_call_warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        gj.sweep(model, B, uniform_starts)
        first_call_warm.append(time.perf_counter() - t0)
    c = np.asarray(gj.initial_state(model, "clustered"))
    M = 2 * args.count
    all_B = jnp.asarray(np.concatenate([B, B]))
    n0 = jnp.asarray(np.concatenate([np.repeat(u[None], args.count, 0), np.repeat(c[None], args.count, 0)]))
    tolerances = dict(rtol=1e-8, atol=1e-10)

    # --- persistent lanes (granjax.sweep) ---
    chunk = min(default_chunk_size(), M)
    lanes = min(args.lanes or default_lanes(), chunk)
    count = jnp.asarray(chunk)
    t0 = time.perf_counter()
    # Compile once, ahead of time, for the chunk shape every call of the sweep uses: the
    # engine `sweep` runs per chunk (`settle_many` on a fixed shape, `count` real rows).
    chunk_program = jax.jit(lambda b, y, k: settle_many(model, b, y, count=k, lanes=lanes, with_stats=True,
                                                        **tolerances))
    compiled = chunk_program.lower(all_B[:chunk], n0[:chunk], count).compile()
    compile_s = time.perf_counter() - t0
    # The engine's counters, summed over the sweep's chunks (same compiled call).
    stats = {}
    for start in range(0, M, chunk):
        real = min(chunk, M - start)
        _, st = compiled(pad_to(all_B[start:start + chunk], chunk), pad_to(n0[start:start + chunk], chunk),
                         jnp.asarray(real))
        for k, v in st.items():
            stats[k] = stats.get(k, 0) + int(v) if k != "lanes" else int(v)
    t0 = time.perf_counter()
    out = gj.sweep(model, all_B, n0, lanes=lanes, **tolerances)
    first_run_s = time.perf_counter() - t0
    warm, warm_cpu = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        gj.sweep(model, all_B, n0, lanes=lanes, **tolerances)
        warm.append(time.perf_counter() - t0)
        warm_cpu.append(time.process_time() - c0)
    warm_s = min(warm)
    ok = np.asarray(out.converged & out.stable)
    steps = np.asarray(out.steps)
    utilisation = stats["busy"] / (stats["iterations"] * stats["lanes"])

    rhs_lanes_s = rhs_eval_seconds(model, n0, all_B, lanes)
    packed = sum(np.ceil(steps[i:i + chunk].sum() / lanes) for i in range(0, M, chunk))
    floor_s = rhs_lanes_s * 7 * packed

    report = {
        "device": str(jax.devices()[0]),
        "first_call_s": first_call_s,
        "first_call_warm_s": min(first_call_warm),
        "elements": M,
        "converged_fraction": float(ok.mean()),
        "lanes": lanes,
        "chunk_size": chunk,
        "compile_s": compile_s,
        "first_run_s": first_run_s,
        "warm_s": warm_s,
        "warm_s_range": [min(warm), max(warm)],
        "warm_cpu_s": min(warm_cpu),
        "max_steps": int(steps.max()),
        "mean_steps": float(steps.mean()),
        "loop_iterations": stats["iterations"],
        "lane_steps": stats["busy"],
        "services": stats["services"],
        "lane_utilisation": utilisation,
        "batched_rhs_s_lanes": rhs_lanes_s,
        "floor_s": floor_s,
        "warm_over_floor": warm_s / floor_s,
    }

    # --- baseline: vmapped settle over chunks of 256 ---
    if not args.no_baseline:
        t0 = time.perf_counter()
        batch = settle_batch(model, tolerances)
        batch.lower(all_B[:BASELINE_CHUNK], n0[:BASELINE_CHUNK]).compile()
        base_compile_s = time.perf_counter() - t0
        base = baseline_sweep(batch, all_B, n0)
        base_warm, base_cpu = [], []
        for _ in range(max(1, args.repeats - 1)):
            t0, c0 = time.perf_counter(), time.process_time()
            baseline_sweep(batch, all_B, n0)
            base_warm.append(time.perf_counter() - t0)
            base_cpu.append(time.process_time() - c0)
        bsteps = np.asarray(base.steps)
        chunk_max = [bsteps[i:i + BASELINE_CHUNK].max() for i in range(0, M, BASELINE_CHUNK)]
        rhs_chunk_s = rhs_eval_seconds(model, n0, all_B, BASELINE_CHUNK)
        base_floor = rhs_chunk_s * 7 * float(np.sum(chunk_max))
        report.update({
            "baseline_compile_s": base_compile_s,
            "baseline_warm_s": min(base_warm),
            "baseline_warm_s_range": [min(base_warm), max(base_warm)],
            "baseline_warm_cpu_s": min(base_cpu),
            "baseline_floor_s": base_floor,
            "baseline_utilisation": float(bsteps.sum() / (BASELINE_CHUNK * np.sum(chunk_max))),
            "lanes_speedup_over_baseline_warm": min(base_warm) / warm_s,
            "agreement_max_abs_final": float(np.max(np.abs(np.asarray(out.final) - base.final))),
            "agreement_status": bool(np.all(np.asarray(out.status) == base.status)),
            "agreement_stable": bool(np.all(np.asarray(out.stable) == base.stable)),
        })

    # --- scipy loop on a subset, scaled ---
    idx = np.linspace(0, M - 1, args.subset).astype(int)
    t0 = time.perf_counter()
    scipy_final = []
    for i in idx:
        y, _ = scipy_settle(float(all_B[i]), np.asarray(n0[i]), rtol=1e-8, atol=1e-10, steady_tol=1e-7, t_max=1e7)
        scipy_final.append(y)
    scipy_s = (time.perf_counter() - t0) * M / args.subset
    agree = np.mean(np.abs(np.max(np.asarray(out.final)[idx], 1) - np.max(np.array(scipy_final), 1)) < 1e-3)
    report.update({
        "scipy_loop_s_scaled": scipy_s,
        "scipy_subset": args.subset,
        "speedup_warm": scipy_s / warm_s,
        "speedup_including_compile": scipy_s / (compile_s + warm_s),
        "subset_agreement_with_scipy": float(agree),
    })
    # The same scipy loop on the uniform starts alone, for the first call's comparison.
    uniform_idx = np.linspace(0, args.count - 1, args.subset // 2).astype(int)
    t0 = time.perf_counter()
    for i in uniform_idx:
        scipy_settle(float(B[i]), u, rtol=1e-8, atol=1e-10, steady_tol=1e-7, t_max=1e7)
    scipy_uniform_s = (time.perf_counter() - t0) * args.count / len(uniform_idx)
    report.update({"scipy_uniform_loop_s_scaled": scipy_uniform_s,
                   "first_call_warm_speedup": scipy_uniform_s / min(first_call_warm)})
    if "baseline_warm_s" in report:
        report["baseline_speedup_warm"] = scipy_s / report["baseline_warm_s"]
        report["baseline_speedup_including_compile"] = scipy_s / (report["baseline_compile_s"] + report["baseline_warm_s"])

    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            if isinstance(v, float):
                print(f"{k:>36}: {v:.4g}")
            elif isinstance(v, list):
                print(f"{k:>36}: {v[0]:.4g} .. {v[1]:.4g}")
            else:
                print(f"{k:>36}: {v}")
        print(f"targets: warm >= 200x scipy loop ({report['speedup_warm']:.0f}x), "
              f">= 10x including compile ({report['speedup_including_compile']:.1f}x)")
        print(f"issue 15: first call of gj.sweep ({args.count} B, uniform start) {first_call_s:.2f} s (target < 2 s), "
              f"warm {report['first_call_warm_s']:.3f} s = {report['first_call_warm_speedup']:.0f}x the scipy loop "
              f"({scipy_uniform_s:.1f} s; target >= 100x)")


if __name__ == "__main__":
    main()
