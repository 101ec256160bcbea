"""Shared validators. Each message names the call, the rule and the offending value.

Host-side checks (`ValueError` / `TypeError`) run at trace time on static shapes and
on concrete values; conditions on traced values go through `eqx.error_if`, which works
under `jit` and `vmap`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


X64_HINT = (
    "call jax.config.update('jax_enable_x64', True) before creating arrays "
    "(granjax computes in float64)"
)


def is_concrete(x) -> bool:
    """True if `x` holds a value we can inspect on the host (not a tracer)."""
    return not isinstance(x, jax.core.Tracer)


def require_x64(where: str) -> None:
    """Raise if JAX was not switched to 64-bit mode: granjax never works in float32."""
    if not jax.config.jax_enable_x64:
        raise TypeError(f"`{where}` needs float64 but jax_enable_x64 is off; {X64_HINT}.")


def require_float64(where: str, name: str, x) -> None:
    """Raise `TypeError` if the floating array `x` is not float64.

    Python floats and ints are accepted (they become float64 under x64); a float32 or
    float16 array is refused rather than silently up-cast, since its digits are gone.
    """
    require_x64(where)
    dtype = getattr(x, "dtype", None)
    if dtype is None:
        return
    if jnp.issubdtype(dtype, jnp.floating) and dtype != jnp.float64:
        raise TypeError(f"`{where}({name}=...)` has dtype {dtype}; float64 is needed: {X64_HINT}.")


def as_float64(where: str, name: str, x):
    require_float64(where, name, x)
    return jnp.asarray(x, dtype=jnp.float64)


def check_n_boxes(where: str, N) -> int:
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)):
        raise TypeError(f"`{where}` needs an integer number of boxes N, got N={N!r}.")
    if N < 2:
        raise ValueError(f"`{where}` needs N >= 2 boxes, got N={N}.")
    return int(N)


def check_positive_B(where: str, B):
    """B must be > 0: checked on the host when concrete, with `eqx.error_if` when traced."""
    B = as_float64(where, "B", B)
    if is_concrete(B):
        bad = np.asarray(B)
        if np.any(~(bad > 0)):
            first = bad.reshape(-1)[np.argmax(~(bad.reshape(-1) > 0))]
            raise ValueError(f"`{where}` needs B > 0, got B={float(first)!r}.")
        return B
    return eqx.error_if(B, ~(B > 0), f"`{where}` needs B > 0 (a traced B was <= 0 or NaN).")


def check_fractions(where: str, name: str, n, N: int, *, atol: float = 1e-12):
    """Check a state of N box fractions: right length, non-negative, summing to 1.

    Nothing is renormalised: a state that does not satisfy the rules is refused.
    """
    n = as_float64(where, name, n)
    if n.shape[-1:] != (N,):
        raise ValueError(
            f"`{where}({name}=...)` must have length N={N} in its last axis, got shape {n.shape}."
        )
    if is_concrete(n):
        arr = np.asarray(n)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"`{where}({name}=...)` has non-finite entries: {arr.tolist()}.")
        if np.any(arr < 0):
            raise ValueError(
                f"`{where}({name}=...)` has negative fractions: min {float(arr.min())!r} in {arr.tolist()}."
            )
        total = arr.sum(axis=-1)
        if np.any(np.abs(total - 1.0) > atol):
            worst = total.reshape(-1)[np.argmax(np.abs(total - 1.0).reshape(-1))]
            raise ValueError(
                f"`{where}({name}=...)` fractions must sum to 1 (to {atol:g}), got sum {float(worst)!r}; "
                "granjax does not renormalise."
            )
        return n
    bad = jnp.any(n < 0) | jnp.any(jnp.abs(jnp.sum(n, axis=-1) - 1.0) > atol)
    return eqx.error_if(n, bad, f"`{where}({name}=...)` must be non-negative and sum to 1.")
