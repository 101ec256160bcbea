"""Equilibria by Newton's method with implicit gradients, and their stability."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import (TINY_B, UNSTABLE_TOL, as_float64, check_fractions, check_positive_B, classify_eigenvalues, eigvals,
                     implicit_root, is_concrete, newton_system, require_x64)
from .._model import GranularModel, mass_residual, tangent_jacobian


class Equilibrium(eqx.Module):
    """Result of `equilibrium`. Under vmap every field gains a leading batch axis.

    **Fields:** `n` — the state; `converged` — Newton succeeded, the residual is below
    `residual_tol` and the state is on the simplex (never hidden: check it); `residual`
    — max |dn/dt| at `n`; `steps` — Newton iterations taken.
    """

    n: jax.Array
    converged: jax.Array
    residual: jax.Array
    steps: jax.Array


def equilibrium(
    model: GranularModel,
    B,
    n_guess,
    *,
    rtol: float = 1e-13,
    atol: float = 1e-15,
    max_steps: int = 100,
    residual_tol: float = 1e-12,
) -> Equilibrium:
    r"""Solve $dn/dt = 0$ on $\sum n = 1$ by Newton's method, from `n_guess`.

    Newton's steps (`newton_system`: dense Jacobian, LU) stop when every component of
    the step is below `atol + rtol * |n_k|` (converged) or is not finite (a singular
    Jacobian: failed). Differentiable in `B` and in every array leaf of `model` (flux
    parameters, wall factors) by implicit differentiation (`implicit_root`): at a regular
    root, $dn^*/d\theta = -(\partial_n r)^{-1}\partial_\theta r$. Pure; jit and vmap safe;
    never raises on solver failure — failures show as `converged=False` per element.

    **Arguments:** `model`; `B` (scalar > 0); `n_guess` (N,) float64 state to start from
    (on the simplex: finite, every fraction > 0, summing to 1 within 1e-9; a concrete guess that is not is refused); `rtol`, `atol` — Newton's step tolerances; `max_steps`;
    `residual_tol` — largest max|dn/dt| accepted as converged.
    """
    require_x64("equilibrium")
    # A traced B is not checked by a callback here (`settle` polishes with this function
    # inside its own programs): a B <= 0, subnormal or not finite gives converged=False.
    B = check_positive_B("equilibrium", B, traced=False)
    n_guess = as_float64("equilibrium", "n_guess", n_guess)
    N = model.n_boxes
    if n_guess.shape != (N,):
        raise ValueError(f"`equilibrium(n_guess=...)` must have shape ({N},), got {n_guess.shape}.")
    # The same rule as `settle` and `sweep`: a guess is a state on the simplex.
    n_guess = check_fractions("equilibrium", "n_guess", n_guess, N, atol=1e-9, traced=False)
    if is_concrete(n_guess) and np.any(np.asarray(n_guess) <= 0):
        # An empty box is a boundary point where F = F' = 0: Newton's matrix is singular
        # there (and so is the implicit gradient's solve), and no equilibrium lies on it.
        raise ValueError(
            f"`equilibrium(n_guess=...)` needs every fraction > 0, got {np.asarray(n_guess).tolist()}: "
            "an empty box is a singular point of Newton's method; start inside the simplex "
            "(e.g. from `settle(...).final`, or a guess such as [0.9, 0.05, 0.05]).")
    # (The package's one Newton, shared with the folds: optimistix's root_find gave the
    # same roots to rounding and cost ~0.4 s of tracing and compiling in every program
    # that polishes an equilibrium, the sweep's lanes engine among them.)
    args = (model, B)
    n, steps, newton_ok = newton_system(mass_residual, n_guess, args, max_steps=max_steps, rtol=rtol, atol=atol,
                                        with_status=True)
    n = implicit_root(mass_residual, n, args)
    residual = jnp.max(jnp.abs(model.vector_field(n, B)))
    on_simplex = (jnp.min(n) >= -1e-12) & (jnp.abs(jnp.sum(n) - 1.0) < 1e-12)
    B_ok = (B >= TINY_B) & jnp.isfinite(B)
    converged = newton_ok & (residual < residual_tol) & on_simplex & B_ok
    return Equilibrium(n=n, converged=converged, residual=residual, steps=steps)


class Stability(eqx.Module):
    """Linear stability of a state on the simplex.

    **Fields:** `eigenvalues` — the N-1 eigenvalues of the Jacobian restricted to the
    tangent space sum(dn) = 0 (the structural zero of mass conservation is removed),
    sorted by decreasing real part; `n_unstable` — how many have real part > `tol`;
    `stable` — all have negative real part (`classify_eigenvalues`).
    """

    eigenvalues: jax.Array
    n_unstable: jax.Array
    stable: jax.Array


def stability(model: GranularModel, B, n, *, tol: float = UNSTABLE_TOL) -> Stability:
    """Eigenvalues of the tangent-space Jacobian at `n`; see `Stability`. jit/vmap safe.

    A marginal eigenvalue (0 < Re <= tol, e.g. the uniform state at B = 1 up to rounding)
    makes the state neither `stable` nor counted as unstable. A small negative one (a
    deep cluster's nearly empty box) is stable. The same rule gives continuation's
    `Branch.n_unstable`, so the two always agree. A concrete `n` off the simplex or a
    B <= 0 is refused (`ValueError`); traced ones give NaN eigenvalues (not stable).
    """
    require_x64("stability")
    B = check_positive_B("stability", B, traced=False)
    n = check_fractions("stability", "n", n, model.n_boxes, atol=1e-9, traced=False)
    Jt = tangent_jacobian(model, B, n)
    eig = eigvals(Jt)
    eig = eig[jnp.argsort(-eig.real)]
    # A traced state or B that a concrete one would have been refused for (off the
    # simplex, not finite, B <= 0) gets NaN eigenvalues: flagged, never a number.
    state_ok = (jnp.all(jnp.isfinite(n)) & (jnp.min(n) >= -1e-12) & (jnp.abs(jnp.sum(n) - 1.0) <= 1e-9)
                & (jnp.asarray(B) >= TINY_B) & jnp.isfinite(B))
    eig = jnp.where(state_ok, eig, jnp.nan)
    n_unstable, stable = classify_eigenvalues(eig, tol)
    return Stability(eigenvalues=eig, n_unstable=n_unstable, stable=stable)


def stability_label(n_unstable: int, stable: bool, N: int) -> str:
    """'stable', 'saddle (k unstable)', 'unstable' (all N-1 directions) or 'marginal'."""
    n_unstable = int(n_unstable)
    if bool(stable):
        return "stable"
    if n_unstable == 0:
        return "marginal"
    if n_unstable == N - 1 and N > 2:
        return "unstable"
    if N == 2:
        return "unstable"
    return f"saddle ({n_unstable} unstable)"
