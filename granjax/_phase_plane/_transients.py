r"""Transient saddle states: from near-uniform, one box first empties and two fill equally.

For B > 1 on the N = 3 ring the saddles are the states $(1-2n, n, n)$ (and permutations)
with $1/3 < n < 1/2$: two boxes high, one low. Their stable direction lies along the
symmetry line, their unstable one across it (seed, Fig. 3d). A start near the uniform
state is carried towards a saddle along the line and leaves it only at the rate of the
unstable eigenvalue $\lambda_u$, so the time spent near it grows like
$\lambda_u^{-1}\ln(1/\delta)$ for a transverse offset δ — and since the fluxes at
n ≈ 1/2 are ~ $e^{-9B/4}$, at B ≫ 1 the system is frozen there (seed, last paragraphs).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._core import as_float64, check_positive_B, require_x64
from .._dynamics import trajectory
from .._model import GranularModel
from ._lines import triangle_equilibria


def dwell_time(ts, distance, radius):
    """Total time with `distance` < `radius`, from samples at times `ts` (trapezoid rule on
    the indicator, so any spacing, e.g. logarithmic, works). Pure; jit/vmap safe."""
    ts, distance = jnp.asarray(ts), jnp.asarray(distance)
    inside = (distance < radius).astype(ts.dtype)
    return jnp.sum(0.5 * (inside[1:] + inside[:-1]) * jnp.diff(ts))


class SaddleTransient(eqx.Module):
    """Result of `saddle_transient`.

    **Fields:** `ts`, `ys` (T, 3) the trajectory; `saddles` (K, 3) the two-high saddle
    states (`saddle_valid` marks real ones); `distance` (T,) max-norm distance to the
    nearest saddle; `dwell` — time within `radius` of a saddle; `unstable_eigenvalue` λ_u
    of the saddle; `ok` — the ODE solve succeeded.
    """

    ts: jax.Array
    ys: jax.Array
    saddles: jax.Array
    saddle_valid: jax.Array
    distance: jax.Array
    dwell: jax.Array
    unstable_eigenvalue: jax.Array
    ok: jax.Array


def saddle_transient(model: GranularModel, B, n0, ts, *, radius: float = 0.02,
                     rtol: float = 1e-10, atol: float = 1e-13) -> SaddleTransient:
    r"""Integrate from `n0` at `B` (N = 3) and measure the time spent near the saddles.

    The saddles are the Newton-polished equilibria of `triangle_equilibria` with exactly
    one unstable direction and two boxes above 1/3. Pure; jit/vmap safe.

    **Raises:** `ValueError` if N != 3 or B <= 0 (from the callees).
    """
    require_x64("saddle_transient")
    B = check_positive_B("saddle_transient", B)
    ts = as_float64("saddle_transient", "ts", ts)
    eq = triangle_equilibria(model, B)
    two_high = jnp.sum(eq.n > 1.0 / 3.0 + 1e-9, axis=-1) == 2
    valid = eq.valid & (eq.n_unstable == 1) & two_high
    ys, ok = trajectory(model, B, n0, ts, rtol=rtol, atol=atol, max_steps=1_000_000)
    gap = jnp.max(jnp.abs(ys[:, None, :] - eq.n[None, :, :]), axis=-1)
    distance = jnp.min(jnp.where(valid[None, :], gap, jnp.inf), axis=-1)
    lam = jnp.max(jnp.where(valid, eq.eigenvalues[:, 0].real, -jnp.inf))
    return SaddleTransient(ts=ts, ys=ys, saddles=eq.n, saddle_valid=valid, distance=distance,
                           dwell=dwell_time(ts, distance, radius), unstable_eigenvalue=lam, ok=ok)
