"""`refuse_derivatives`: make a function's non-differentiable inputs say so when differentiated.

JAX would otherwise fail deep inside (a nonsymmetric eigenvector has no JVP rule) or, behind
a custom VJP, silently return zero. Each array leaf passes through an identity whose JVP
rule raises a `ValueError` naming the function, unless its tangent is a symbolic zero
(the leaf is not being differentiated), so the guard costs nothing otherwise.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax


@functools.lru_cache(maxsize=None)
def _guard(message: str):
    @jax.custom_jvp
    def identity(x):
        return x

    def rule(primals, tangents):
        (x,), (t,) = primals, tangents
        if not isinstance(t, jax.custom_derivatives.SymbolicZero):
            raise ValueError(message)
        return x, t

    identity.defjvp(rule, symbolic_zeros=True)
    return identity


def refuse_derivatives(tree, message: str):
    """`tree` unchanged, but differentiating through any of its inexact array leaves raises
    `ValueError(message)`. Works under jit and vmap."""
    guard = _guard(message)
    return jax.tree_util.tree_map(lambda x: guard(x) if eqx.is_inexact_array(x) else x, tree)
