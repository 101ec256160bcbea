"""Eager `settle` and `trajectory` calls reuse their compiled programs."""

import jax
import jax.numpy as jnp
import numpy as np

import granjax as gj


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
    eager = np.stack([np.asarray(gj.settle(model, b, n0).final) for b in Bs])
    batched = jax.jit(jax.vmap(lambda b: gj.settle(model, b, n0).final))(jnp.asarray([0.95, 1.2]))
    np.testing.assert_allclose(eager, np.asarray(batched), rtol=1e-12, atol=1e-15)
    assert eager[1].max() > 0.9 and np.allclose(eager[0], 1 / 3, atol=1e-10)
