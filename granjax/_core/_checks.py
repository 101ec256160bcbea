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


TINY_B = float(np.finfo(np.float64).tiny)  # below it B is subnormal, flushed to 0 by XLA


def check_positive_B(where: str, B, *, traced: bool = True):
    """B must be finite and > 0 (a normal float64, >= 2.2e-308, since XLA flushes subnormal
    numbers to zero): checked on the host when concrete, with `eqx.error_if` when traced
    (unless `traced=False`: a traced check is a host callback, which also keeps XLA's
    persistent cache from storing the program)."""
    B = as_float64(where, "B", B)
    if is_concrete(B):
        flat = np.asarray(B).reshape(-1)
        bad = ~(flat >= TINY_B) | ~np.isfinite(flat)
        if np.any(bad):
            first = float(flat[np.argmax(bad)])
            rule = "finite" if np.isinf(first) else f"at least {TINY_B:.3g}" if 0 < first < TINY_B else ""
            raise ValueError(f"`{where}` needs B > 0{f' ({rule})' if rule else ''}, got B={first!r}.")
        return B
    if not traced:
        return B
    return eqx.error_if(B, ~(B >= TINY_B) | ~jnp.isfinite(B),
                        f"`{where}` needs B > 0 (a traced B was <= 0, subnormal, inf or NaN).")


def check_tolerance(where: str, name: str, value) -> float:
    """A solver tolerance or time limit: a finite number > 0 (host-side)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"`{where}({name}=...)` must be a number, got {value!r}.") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"`{where}({name}=...)` must be finite and > 0, got {value!r}.")
    return v


def check_count(where: str, name: str, value, *, minimum: int = 1) -> int:
    """An integer setting (steps, points, runs) >= `minimum` (host-side)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"`{where}({name}=...)` must be an integer, got {value!r}.")
    if value < minimum:
        raise ValueError(f"`{where}({name}=...)` must be >= {minimum}, got {value}.")
    return int(value)


def check_fractions(where: str, name: str, n, N: int, *, atol: float = 1e-12, traced: bool = True):
    """Check a state of N box fractions: right length, finite, non-negative, summing to 1.

    Nothing is renormalised: a state that does not satisfy the rules is refused. A traced
    state is checked with `eqx.error_if` unless `traced=False` (for functions that solvers
    call inside their own programs on states that are not the user's).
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
    if not traced:
        return n
    bad = jnp.any(n < 0) | jnp.any(jnp.abs(jnp.sum(n, axis=-1) - 1.0) > atol)
    return eqx.error_if(n, bad, f"`{where}({name}=...)` must be non-negative and sum to 1.")
