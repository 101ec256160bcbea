"""Eager `settle` and `trajectory` calls reuse their compiled programs."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import granjax as gj


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_repeated_eager_calls_compile_nothing_new(count_compiles):
    # Each eager `settle` traced and compiled its loop afresh (a closure per call: 3-4 s
    # a call, and, over a loop of calls, the worker's memory maps until LLVM could not
    # allocate), and `trajectory` its diffrax solve (~2 s). A second call at another B,
    # Python float or array, must reuse the first call's programs, and give what a
    # jitted vmap of the same function gives.
    model = gj.GranularModel(gj.Topology.cyclic(3))
    n0 = np.array([0.34, 1 / 3, 1 / 3 - 0.0067])
    n0 = n0 / n0.sum()
    ts = jnp.linspace(0.0, 50.0, 6)
    # Warm up with a Python float and an array B (an array input's conversion is a tiny
    # one-op program of its own, compiled once).
    for b in (0.9, jnp.asarray(0.92)):
        gj.settle(model, b, n0).final.block_until_ready()
        gj.trajectory(model, b, n0, ts)[0].block_until_ready()
    Bs = (0.95, jnp.asarray(1.2))
    assert count_compiles(lambda: [gj.settle(model, b, n0).final.block_until_ready() for b in Bs]) == 0
    assert count_compiles(lambda: [gj.trajectory(model, b, n0, ts)[0].block_until_ready() for b in Bs]) == 0
    # Uniform below B_bif = 1; at B = 1.2 the cluster of seed eq. (6), F(1 - 2x) = F(x).
    uniform, cluster = (np.asarray(gj.settle(model, b, n0).final) for b in Bs)
    np.testing.assert_allclose(uniform, 1 / 3, atol=1e-10)
    F = lambda n: n**2 * np.exp(-9 * 1.2 * n**2)  # noqa: E731
    x = brentq(lambda n: F(1 - 2 * n) - F(n), 1e-6, 0.2, xtol=1e-16, rtol=1e-14)
    np.testing.assert_allclose(np.sort(cluster), [x, x, 1 - 2 * x], rtol=1e-9)
