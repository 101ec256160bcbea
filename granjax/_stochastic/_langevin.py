r"""The chemical Langevin equation: the large-P diffusion approximation of the jump process.

Each directed hop h (bead from `src[h]` to `dst[h]` at rate $u_h = P F_h$) becomes drift plus
independent Gaussian noise in the fractions $n = m/P$ (Itô):

$$dn = f(n, B)\,dt + \frac{1}{\sqrt{P}}\sum_h (e_{dst(h)} - e_{src(h)})\sqrt{F_h(n)}\,dW_h ,$$

with $f$ the core ODE. The noise is tangent to the simplex, so $\sum n = 1$ holds exactly;
fluxes vanish for $n \le 0$ so the noise switches off at an empty box (the SDE can still
step slightly below 0 in one Euler step; that is the approximation's, not a bug). Solved
with diffrax's Euler–Maruyama at a fixed step.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import as_float64, check_fractions, is_concrete, require_x64
from ._linear_noise import hop_changes


class LangevinPath(eqx.Module):
    """Output of `simulate_langevin`: `ts` (K,), fractions `n` (K, N), and `on_simplex`
    (K,): whether each saved state has every fraction in [0, 1].

    The chemical Langevin equation is the many-beads approximation of the jump process: a
    box holding only a few beads can be carried below 0 by one Euler–Maruyama step (its
    noise does not vanish fast enough there). Such states are flagged, never hidden or
    clipped; use the exact jump process (`simulate_jump`) where boxes are nearly empty.
    Mass is conserved exactly on every path.
    """

    ts: jax.Array
    n: jax.Array
    on_simplex: jax.Array


def _terms(model, P):
    E = hop_changes(model)

    def drift(t, n, B):
        return model.vector_field(n, B)

    def diffusion(t, n, B):
        F = model.hop_fluxes(n, B)
        return E * jnp.sqrt(jnp.maximum(F, 0.0) / P)[None, :]

    return drift, diffusion, E.shape[1]


def simulate_langevin(model, B, n0, ts, P, *, key, dt: float = 0.01):
    r"""One run of the chemical Langevin SDE from fractions `n0`, saved at the times `ts`.

    **Arguments:** `model`; `n0` (N,) fractions on the simplex; `ts` (K,) sorted times
    >= 0; `B` scalar > 0 (may be traced); `P` beads (> 0; sets the noise $1/\sqrt{P}$);
    `key`; `dt` — the fixed Euler–Maruyama step (strong order 1/2, weak order 1).

    Pure; jit and vmap safe (vmap over `key` for many runs).
    """
    require_x64("simulate_langevin")
    N = model.n_boxes
    n0 = check_fractions("simulate_langevin", "n0", n0, N)
    ts = as_float64("simulate_langevin", "ts", ts)
    if is_concrete(ts) and (np.any(np.asarray(ts) < 0) or np.any(np.diff(np.asarray(ts)) < 0)):
        raise ValueError(f"`simulate_langevin(ts=...)` needs sorted times T >= 0, got {np.asarray(ts).tolist()}.")
    if not is_concrete(P) or not P > 0:
        raise ValueError(f"`simulate_langevin` needs a concrete P > 0 beads, got P={P!r}.")
    if not dt > 0:
        raise ValueError(f"`simulate_langevin(dt=...)` must be > 0, got dt={dt!r}.")
    B = as_float64("simulate_langevin", "B", B)
    ts_max = float(np.max(np.asarray(ts))) if is_concrete(ts) else None
    if ts_max is None:
        raise ValueError("`simulate_langevin(ts=...)` must be concrete (it fixes the step count).")
    n_steps = int(np.ceil(ts_max / dt)) + 16
    return _solve(model, n0, ts, B, float(P), key, float(dt), n_steps)


@eqx.filter_jit
def _solve(model, n0, ts, B, P, key, dt, n_steps):
    drift, diffusion, H = _terms(model, P)
    # Fixed steps with no adjoint: the unsafe (non-resumable) Brownian path is exact here
    # and much cheaper than a virtual Brownian tree.
    bm = diffrax.UnsafeBrownianPath(shape=(H,), key=key)
    terms = diffrax.MultiTerm(diffrax.ODETerm(drift), diffrax.ControlTerm(diffusion, bm))
    sol = diffrax.diffeqsolve(
        terms,
        diffrax.Euler(),
        t0=0.0,
        t1=ts[-1],
        dt0=dt,
        y0=n0,
        args=B,
        saveat=diffrax.SaveAt(ts=ts),
        max_steps=n_steps,
        adjoint=diffrax.ForwardMode(),  # the unsafe path cannot be replayed backwards
        throw=False,
    )
    on_simplex = jnp.all((sol.ys >= 0.0) & (sol.ys <= 1.0), axis=-1)
    return LangevinPath(ts=ts, n=sol.ys, on_simplex=on_simplex)
