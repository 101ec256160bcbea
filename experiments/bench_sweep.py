"""Benchmark: N = 3 cyclic sweep over 4096 B values from both starts, to steady state.

Baseline, in the same process: a scipy.integrate.solve_ivp (RK45) loop with the same
tolerances (rtol 1e-8, atol 1e-10) and the same rest test (Newton step < 1e-7, as a
terminal event), on an evenly spaced subset, scaled to the full batch.

Prints compile time and warm time separately, both ratios, and the floor: one batched
right-hand-side evaluation (per chunk) times the stages (6 Tsit5 + 1 rest test) and the
steps of each chunk's slowest element (a vmapped loop runs until its last element is done).

    python experiments/bench_sweep.py [--count 4096] [--subset 48]
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax._sweep import _settle_batch, default_chunk_size  # noqa: E402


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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=4096)
    parser.add_argument("--subset", type=int, default=128)
    parser.add_argument("--chunk-size", type=int, default=None, help="default: granjax.sweep's")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    model = gj.GranularModel(gj.Topology.cyclic(3))
    B = np.linspace(0.5, 1.5, args.count)
    u = np.asarray(gj.initial_state(model, "uniform", key=jax.random.key(0)))
    c = np.asarray(gj.initial_state(model, "clustered"))
    all_B = jnp.asarray(np.concatenate([B, B]))
    n0 = jnp.asarray(np.concatenate([np.repeat(u[None], args.count, 0), np.repeat(c[None], args.count, 0)]))
    options = (("atol", 1e-10), ("rtol", 1e-8))

    chunk = min(args.chunk_size or default_chunk_size(), 2 * args.count)
    t0 = time.perf_counter()
    # Compile once, ahead of time, for the chunk shape every call uses.
    _settle_batch.lower(model, all_B[:chunk], n0[:chunk], options).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = gj.sweep(model, all_B, n0, chunk_size=chunk, rtol=1e-8, atol=1e-10)
    first_run_s = time.perf_counter() - t0
    warm = []
    for _ in range(2):
        t0 = time.perf_counter()
        gj.sweep(model, all_B, n0, chunk_size=chunk, rtol=1e-8, atol=1e-10)
        warm.append(time.perf_counter() - t0)
    warm_s = min(warm)
    ok = np.asarray(out.converged & out.stable)

    # Floor: one batched RHS evaluation x (6 Tsit5 stages + 1 rest test) x max steps.
    rhs = jax.jit(jax.vmap(lambda n, b: model.vector_field(n, b)))
    jax.block_until_ready(rhs(n0, all_B))
    reps = 200
    t0 = time.perf_counter()
    for _ in range(reps):
        y = rhs(n0, all_B)
    jax.block_until_ready(y)
    rhs_s = (time.perf_counter() - t0) / reps
    # Each chunk runs until its slowest element is done: the floor counts that.
    steps = np.asarray(out.steps)
    chunk_max = [steps[i:i + chunk].max() for i in range(0, len(steps), chunk)]
    max_steps = int(steps.max())
    # Per-evaluation cost inside a compiled loop (no dispatch overhead), on one chunk.
    loop_reps = 2000

    @jax.jit
    def rhs_loop(n, b):
        f = jax.vmap(lambda y, c: model.vector_field(y, c))
        return jax.lax.fori_loop(0, loop_reps, lambda i, y: y + 1e-30 * f(y, b), n)

    jax.block_until_ready(rhs_loop(n0[:chunk], all_B[:chunk]))
    t0 = time.perf_counter()
    jax.block_until_ready(rhs_loop(n0[:chunk], all_B[:chunk]))
    rhs_chunk_s = (time.perf_counter() - t0) / loop_reps
    floor_s = rhs_chunk_s * 7 * float(np.sum(chunk_max))

    idx = np.linspace(0, 2 * args.count - 1, args.subset).astype(int)
    t0 = time.perf_counter()
    scipy_final = []
    for i in idx:
        y, _ = scipy_settle(float(all_B[i]), np.asarray(n0[i]), rtol=1e-8, atol=1e-10, steady_tol=1e-7, t_max=1e7)
        scipy_final.append(y)
    scipy_s = (time.perf_counter() - t0) * (2 * args.count) / args.subset
    agree = np.mean(np.abs(np.max(np.asarray(out.final)[idx], 1) - np.max(np.array(scipy_final), 1)) < 1e-3)

    report = {
        "device": str(jax.devices()[0]),
        "elements": 2 * args.count,
        "converged_fraction": float(ok.mean()),
        "compile_s": compile_s,
        "first_run_s": first_run_s,
        "warm_s": warm_s,
        "scipy_loop_s_scaled": scipy_s,
        "scipy_subset": args.subset,
        "speedup_warm": scipy_s / warm_s,
        "speedup_including_compile": scipy_s / (compile_s + warm_s),
        "max_steps": max_steps,
        "mean_steps": float(np.mean(out.steps)),
        "chunk_size": chunk,
        "batched_rhs_s_full_batch": rhs_s,
        "batched_rhs_s_chunk": rhs_chunk_s,
        "floor_s": floor_s,
        "warm_over_floor": warm_s / floor_s,
        "subset_agreement_with_scipy": float(agree),
    }
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k:>28}: {v:.4g}" if isinstance(v, float) else f"{k:>28}: {v}")
        print(f"targets: warm >= 200x scipy loop ({report['speedup_warm']:.0f}x), "
              f">= 10x including compile ({report['speedup_including_compile']:.1f}x)")


if __name__ == "__main__":
    main()
