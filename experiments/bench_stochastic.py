"""Benchmark: 1,000 exact Gillespie runs, P = 600, N = 3 (ring), A = 1/s, T = 120 s.

Target (issue 5): under 10 s on 2 cores. Prints compile and warm times separately, the
number of events per run, and the ratio against a straightforward numpy Gillespie loop
(one event per Python iteration) timed in this process on a few runs.
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse
import json
import os
import time

import jax.numpy as jnp
import numpy as np

import granjax as gj
from granjax.stochastic import simulate_runs


def numpy_gillespie(rng, counts, B, T, walls, P, N):
    """The baseline: direct method, one Python iteration per event."""
    m = np.array(counts, dtype=np.int64)
    src = np.array([i for i, j in walls] + [j for i, j in walls])
    dst = np.array([j for i, j in walls] + [i for i, j in walls])
    t, events = 0.0, 0
    while True:
        n = m[src] / P
        rates = P * n**2 * np.exp(-(N**2) * B * n**2)
        R = rates.sum()
        t += rng.exponential(1.0 / R)
        if t >= T:
            return m, events
        h = np.searchsorted(np.cumsum(rates), rng.random() * R)
        m[src[h]] -= 1
        m[dst[h]] += 1
        events += 1


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="100 runs, T = 30 s")
    parser.add_argument("--B", type=float, default=0.8)
    args = parser.parse_args()
    runs, T = (100, 30.0) if args.quick else (1000, 120.0)
    P, N, B = 600, 3, args.B
    model = gj.GranularModel(gj.Topology.cyclic(N), gj.EggersFlux(A=1.0))
    m0 = jnp.array([200, 200, 200])
    ts = jnp.array([T])
    print(f"device: {jax.devices()[0].device_kind} ({os.cpu_count()} CPUs visible); P={P} N={N} B={B} T={T} s runs={runs}")

    results = {}
    for method in ("exact", "tau"):
        t0 = time.perf_counter()
        out = simulate_runs(model, B, m0, ts, key=jax.random.PRNGKey(0), runs=runs, method=method)
        out.counts.block_until_ready()
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = simulate_runs(model, B, m0, ts, key=jax.random.PRNGKey(1), runs=runs, method=method)
        out.counts.block_until_ready()
        warm = time.perf_counter() - t0
        ev = np.asarray(out.events)
        results[method] = dict(compile_s=first - warm, warm_s=warm, events_mean=float(ev.mean()),
                               events_max=int(ev.max()))
        print(f"{method:5s}: first call {first:.2f} s (compile ~{first - warm:.2f} s), warm {warm:.2f} s; "
              f"{'events' if method == 'exact' else 'leaps'}/run mean {ev.mean():.0f}, max {ev.max()}")

    rng = np.random.default_rng(0)
    n_base = 3
    t0 = time.perf_counter()
    base_events = 0
    for _ in range(n_base):
        _, e = numpy_gillespie(rng, [200, 200, 200], B, T, model.topology.walls, P, N)
        base_events += e
    base = (time.perf_counter() - t0) / n_base
    ratio = base * runs / results["exact"]["warm_s"]
    per_event_jax = results["exact"]["warm_s"] / (runs * results["exact"]["events_mean"])
    per_event_np = base * n_base / base_events
    print(f"numpy loop: {base:.2f} s per run ({base_events / n_base:.0f} events) -> {base * runs:.0f} s for {runs} runs")
    print(f"speed-up of granjax exact over the numpy loop: {ratio:.0f}x "
          f"({per_event_np * 1e9:.0f} ns vs {per_event_jax * 1e9:.0f} ns per event)")
    target = 10.0 if not args.quick else None
    if target:
        print(f"target: {runs} exact runs in < {target:.0f} s -> {'MET' if results['exact']['warm_s'] < target else 'NOT MET'}"
              f" ({results['exact']['warm_s']:.2f} s warm)")
    # Where tau-leaping pays off: leaps hold ~epsilon * m_k beads, so only at large P.
    big = {}
    P_big, T_big, runs_big = (6000, 3.0, 20) if args.quick else (6000, 12.0, 100)
    c_big = jnp.array([P_big // 3] * 3)
    for method, eps in (("exact", 0.01), ("tau", 0.01), ("tau", 0.03)):
        simulate_runs(model, B, c_big, jnp.array([T_big]), key=jax.random.PRNGKey(0), runs=runs_big,
                      method=method, epsilon=eps).counts.block_until_ready()
        t0 = time.perf_counter()
        out = simulate_runs(model, B, c_big, jnp.array([T_big]), key=jax.random.PRNGKey(1), runs=runs_big,
                            method=method, epsilon=eps)
        out.counts.block_until_ready()
        big[f"{method}_{eps}"] = dict(warm_s=time.perf_counter() - t0, steps=float(np.asarray(out.events).mean()))
        print(f"P={P_big}, T={T_big:g} s, {runs_big} runs, {method} (epsilon {eps}): warm {big[f'{method}_{eps}']['warm_s']:.2f} s, "
              f"{big[f'{method}_{eps}']['steps']:.0f} {'events' if method == 'exact' else 'leaps'}/run")
    print(f"tau (epsilon 0.01) speed-up over exact at P={P_big}: {big['exact_0.01']['warm_s'] / big['tau_0.01']['warm_s']:.1f}x; "
          f"at P={P}: {results['exact']['warm_s'] / results['tau']['warm_s']:.2f}x")
    os.makedirs("experiments/output", exist_ok=True)
    with open("experiments/output/bench_stochastic.json", "w") as fh:
        json.dump(dict(P=P, N=N, B=B, T=T, runs=runs, **{k: v for k, v in results.items()},
                       numpy_seconds_per_run=base, speedup_vs_numpy=ratio, large_P=big), fh, indent=1)


if __name__ == "__main__":
    main()
