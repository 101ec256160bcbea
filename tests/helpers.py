"""Reference helpers for tests: finite differences and independent 1-D solves."""

import jax.numpy as jnp
import numpy as np


def central_difference(f, x, *, rel_step=1e-5):
    """Central finite difference of a scalar-to-array function f at scalar x."""
    h = rel_step * max(1.0, abs(float(x)))
    return (np.asarray(f(x + h)) - np.asarray(f(x - h))) / (2 * h)


def eggers_np(n, B, N, A=1.0):
    n = np.asarray(n, dtype=float)
    return A * n**2 * np.exp(-(N**2) * B * n**2)


def random_simplex(rng, N, size=None):
    return rng.dirichlet(np.ones(N), size=size)


def to_jnp(x):
    return jnp.asarray(np.asarray(x, dtype=np.float64))
