r"""Seed equilibria for `bifurcation_diagram`: branches that no branch point connects to.

With unequal walls the pitchforks of the equal-wall diagram unfold, and many branches
become disconnected from the uniform state (pairs of folds, isolas). They are found by
Newton at fixed B from two-level guesses: for a subset S of k boxes high at y and the
others low at x, $k y + (N - k) x = 1$ and (equal walls, mean wall factor) $F(x) = F(y)$.
The roots of $\log F(x) - \log F(y(x))$ are bracketed on a logarithmic grid in x (the
low fraction of a deep cluster is ~exp(-N²B/2)) and bisected, so the guess sits on the
equal-wall branch, which the unequal-wall one deforms (Newton from there takes a few
steps, where a fixed clustered guess with the low boxes at 1e-3 took tens).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._continuation import correct
from .._core import bisect_sign_change, compiled


_GRID = 480          # points of the log-x grid
_LOG_X_MIN = -80.0   # x down to e^-80 ~ 2e-35 (F ~ x^alpha stays representable for alpha <= 8)
_ROOTS = 3           # two-level roots kept per subset and B


def _two_level_roots(model, k, B):
    """Up to `_ROOTS` low fractions x in (0, 1/N) of the two-level equation; NaN where none."""
    N = model.n_boxes
    B_eff = B * jnp.mean(model.topology.wall_factors)

    def g(log_x):
        x = jnp.exp(log_x)
        y = (1.0 - (N - k) * x) / k
        return jnp.log(model.flux(x, B_eff, N)) - jnp.log(model.flux(y, B_eff, N))

    top = jnp.log(1.0 / N) - 1e-3  # x = 1/N (the uniform state) is always a root: stay below it
    L = jnp.linspace(_LOG_X_MIN, top, _GRID)
    G = g(L)
    change = jnp.sign(G[:-1]) * jnp.sign(G[1:]) < 0
    idx = jnp.nonzero(change, size=_ROOTS, fill_value=0)[0]
    ok = jnp.arange(_ROOTS) < jnp.sum(change)

    # 32 halvings of a grid cell in ln x: seeds for Newton, not roots.
    root = lambda i: jnp.exp(bisect_sign_change(g, L[i], L[i + 1], 32))  # noqa: E731
    return jnp.where(ok, jax.vmap(root)(idx), jnp.nan)


@compiled
def seed_equilibria(model, masks, Bs):
    """Newton at each B in `Bs` (nB,) from the guesses of every subset in `masks` (M, N;
    1 on the high boxes). Returns (n [nB, M·R, N], ok [nB, M·R])."""
    N = model.n_boxes
    sizes = jnp.sum(masks, axis=1)
    e_B = jnp.zeros(N + 1).at[-1].set(1.0)

    def at(B):
        x = jax.vmap(lambda k: _two_level_roots(model, k, B))(sizes)  # (M, R)
        y = (1.0 - (N - sizes[:, None]) * x) / sizes[:, None]
        level = masks[:, None, :] * y[..., None] + (1 - masks[:, None, :]) * x[..., None]  # (M, R, N)
        guesses = level.reshape(-1, N)
        usable = jnp.all(jnp.isfinite(guesses), axis=1)
        guesses = jnp.where(usable[:, None], guesses, 1.0 / N)

        def one(g):
            z, ok, _ = correct(model, jnp.concatenate([g, B[None]]), e_B, tol=1e-13, max_steps=50)
            return z[:-1], ok & (jnp.min(z[:-1]) >= -1e-12)

        n, ok = jax.vmap(one)(guesses)
        return n, ok & usable

    return jax.vmap(at)(Bs)
