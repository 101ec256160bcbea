r"""Pseudo-arclength continuation (PALC) of equilibria in B, in one `lax.while_loop`.

The unknown is $z = (n, B) \in \mathbb{R}^{N+1}$ and the branch is the curve $H(z) = 0$
with $H$ = `mass_residual` (N equations: N-1 rates and $\sum n = 1$). From a point
$z_i$ with unit tangent $\tau_i$ (the null vector of $H_z$), a step of length $ds$ is

$$z^{(0)} = z_i + ds\,\tau_i, \qquad
  \begin{pmatrix} H(z) \\ \tau_i\cdot(z - z^{(0)}) \end{pmatrix} = 0 \quad\text{(Newton)} ,$$

so the corrector moves on a hyperplane orthogonal to the tangent and passes folds
(where $\tau_B = 0$) without trouble. Steps adapt to the Newton iteration count and to
the turning angle of the tangent. Output lengths vary, so results live in fixed buffers
with a `valid` mask (pure; jit and vmap safe).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._core import as_float64, check_positive_B, classify_eigenvalues, compiled, eigvals, require_x64
from .._model import GranularModel, mass_residual, tangent_jacobian


class ContinuationSettings(eqx.Module):
    """Step control and stopping rules of `continuation` (all values, no hidden defaults in the loop).

    **Fields:** `max_points` — buffer length (static); `ds`, `ds_min`, `ds_max` — initial,
    smallest and largest arclength step; `B_min`, `B_max` — the run stops after the
    first point outside [B_min, B_max] (that point is kept, so the range is covered);
    `newton_tol` — corrector tolerance on max|H| and on the step; `newton_max_steps`;
    `max_turn` — largest cosine defect 1 - τᵢ·τᵢ₊₁ accepted for one step (keeps the
    corrector on the same branch near branch points).
    """

    max_points: int = eqx.field(static=True, default=400)
    ds: float = 0.01
    ds_min: float = 1e-8
    ds_max: float = 0.05
    B_min: float = 0.05
    B_max: float = 2.0
    newton_tol: float = 1e-13
    newton_max_steps: int = eqx.field(static=True, default=30)
    max_turn: float = 0.02

    def __check_init__(self):
        if self.max_points < 2:
            raise ValueError(f"`ContinuationSettings(max_points=...)` must be >= 2, got {self.max_points}.")
        for name in ("ds", "ds_min", "ds_max"):
            value = getattr(self, name)
            if isinstance(value, (int, float)) and not value > 0:
                raise ValueError(f"`ContinuationSettings({name}=...)` must be > 0, got {name}={value}.")
        if isinstance(self.B_min, (int, float)) and isinstance(self.B_max, (int, float)):
            if not 0 < self.B_min < self.B_max:
                raise ValueError(
                    "`ContinuationSettings` needs 0 < B_min < B_max, "
                    f"got B_min={self.B_min}, B_max={self.B_max}."
                )


class Branch(eqx.Module):
    """Fixed buffers of one continuation run (leading axis: `max_points`; batch axes under vmap).

    **Fields:** `B` [S]; `n` [S, N]; `tangent` [S, N+1] (unit, oriented along the run);
    `n_unstable` [S] — eigenvalues of the tangent-space Jacobian with Re > `UNSTABLE_TOL`
    (`classify_eigenvalues`, the rule `stability` uses);
    `eigenvalue_near_zero` [S] — the real part of the eigenvalue closest to 0;
    `sigma_min` [S] — the smallest singular value of $H_z$ (zero exactly at branch points,
    the test function detection refines); `residual` [S] — max|dn/dt|; `valid` [S]; `n_valid`;
    `converged` — the start converged and no corrector failed below `ds_min`.
    """

    B: jax.Array
    n: jax.Array
    tangent: jax.Array
    n_unstable: jax.Array
    eigenvalue_near_zero: jax.Array
    sigma_min: jax.Array
    residual: jax.Array
    valid: jax.Array
    n_valid: jax.Array
    converged: jax.Array


def _H(z, model):
    return mass_residual(z[:-1], (model, z[-1]))


def _solve_equilibrated(A, b):
    """Solve A x = b after scaling each row to unit max-norm (the solution is unchanged).

    Deep in the clustered regime the rate rows of H_z are ~1e-11 or smaller while the
    mass row and the arclength row are O(1); without equilibration LU's normwise backward
    error swamps the small rows and the tangent's low-box components become noise.
    """
    scale = jnp.max(jnp.abs(A), axis=1)
    scale = jnp.where(scale > 0, scale, 1.0)
    return jnp.linalg.solve(A / scale[:, None], b / scale)


def _tangent(z, model, previous):
    """Unit null vector of H_z, oriented along `previous`: [H_z; previousᵀ] τ = e_{N+1}."""
    Hz = jax.jacfwd(_H)(z, model)
    A = jnp.concatenate([Hz, previous[None, :]], axis=0)
    rhs = jnp.zeros(z.shape[0]).at[-1].set(1.0)
    t = _solve_equilibrated(A, rhs)
    t = t / jnp.linalg.norm(t)
    return jnp.where(jnp.dot(t, previous) < 0, -t, t)


def correct(model, z_pred, normal, *, tol, max_steps):
    r"""Newton on $[H(z);\ \text{normal}\cdot(z - z_{pred})] = 0$. Returns (z, converged, iterations)."""

    def G(z):
        return jnp.concatenate([_H(z, model), jnp.dot(normal, z - z_pred)[None]])

    def body(carry):
        z, _, k, _ = carry
        g, Gz = G(z), jax.jacfwd(G)(z)
        dz = _solve_equilibrated(Gz, -g)
        # Exactly at a branch point (e.g. the uniform state at B_bif) the matrix is singular
        # and an exact root gives 0/0: no step is the right step there.
        dz = jnp.where(jnp.all(jnp.isfinite(dz)), dz, 0.0)
        z_new = z + dz
        # Relative per component: deep in the clustered regime the low fractions are
        # ~exp(-N^2 B / 2) (1e-12 and below), and an absolute test would accept them
        # with no correct digit (every rate there is below any absolute tolerance).
        small = jnp.all(jnp.abs(dz) <= tol * 100 * jnp.abs(z_new))
        return z_new, small, k + 1, jnp.all(jnp.isfinite(z_new))

    def cond(carry):
        _, small, k, finite = carry
        return (~small) & (k < max_steps) & finite

    z, small, k, finite = jax.lax.while_loop(cond, body, (z_pred, jnp.array(False), 0, jnp.array(True)))
    res = jnp.max(jnp.abs(_H(z, model)))
    ok = small & finite & (res < tol * 10)
    return z, ok, k


def _sigma_min(z, model):
    """Smallest singular value of H_z = [H_n | H_B] at z = (n, B)."""
    return jnp.linalg.svd(jax.jacfwd(_H)(z, model), compute_uv=False)[-1]


def _point_data(model, z):
    n, B = z[:-1], z[-1]
    eig = eigvals(tangent_jacobian(model, B, n)).real
    n_unstable, _ = classify_eigenvalues(eig)
    near_zero = eig[jnp.argmin(jnp.abs(eig))]
    residual = jnp.max(jnp.abs(model.vector_field(n, B)))
    return n_unstable, near_zero, _sigma_min(z, model), residual


def continuation(
    model: GranularModel,
    B0,
    n0,
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    tangent_guess=None,
    direction=1.0,
) -> Branch:
    r"""Follow the equilibrium branch through $(n_0, B_0)$ by pseudo-arclength continuation.

    **Arguments:** `model`; `n0` (N,) near an equilibrium at `B0` (corrected first by
    Newton at fixed B); `settings`; `tangent_guess` (N+1,) — the direction to start in
    (default: along B, signed by `direction`, +1 towards larger B).

    **Returns:** a `Branch`. Every recorded point satisfies max|H| < 10·newton_tol. Pure;
    jit and vmap safe (vmap over `n0`, `B0`, `tangent_guess` or model leaves).
    """
    require_x64("continuation")
    B0 = check_positive_B("continuation", B0)
    n0 = as_float64("continuation", "n0", n0)
    N = model.n_boxes
    if n0.shape != (N,):
        raise ValueError(f"`continuation(n0=...)` must have shape ({N},), got {n0.shape}.")
    if tangent_guess is None:
        tangent_guess = jnp.zeros(N + 1).at[-1].set(direction)
    tangent_guess = as_float64("continuation", "tangent_guess", tangent_guess)
    if tangent_guess.shape != (N + 1,):
        raise ValueError(
            f"`continuation(tangent_guess=...)` must have shape ({N + 1},), got {tangent_guess.shape}."
        )
    # A compiled program: eager, the continuation's loops were traced and compiled again
    # on every call (1.6 s each).
    return _continuation_program(model, n0, B0, settings, tangent_guess)


def _continuation(model, n0, B0, settings, tangent_guess) -> Branch:
    # The unchecked core of `continuation`, for callers that validated on the host: traced
    # checks (`eqx.error_if`) are host callbacks, which keep XLA's persistent cache from
    # storing the compiled program (the command line relies on that cache).
    N = model.n_boxes
    s = settings
    S = s.max_points
    tangent_guess = tangent_guess / jnp.linalg.norm(tangent_guess)

    # Start: correct at fixed B (the hyperplane normal e_B pins B = B0).
    z0 = jnp.concatenate([n0, B0[None]])
    e_B = jnp.zeros(N + 1).at[-1].set(1.0)
    z0, ok0, _ = correct(model, z0, e_B, tol=s.newton_tol, max_steps=s.newton_max_steps)
    t0 = _tangent(z0, model, tangent_guess)

    def record(buffers, i, z, t):
        nu, nz, sg, res = _point_data(model, z)
        Bb, nb, tb, ub, eb, sb, rb = buffers
        return (Bb.at[i].set(z[-1]), nb.at[i].set(z[:-1]), tb.at[i].set(t),
                ub.at[i].set(nu), eb.at[i].set(nz), sb.at[i].set(sg), rb.at[i].set(res))

    buffers = (jnp.full(S, jnp.nan), jnp.full((S, N), jnp.nan), jnp.full((S, N + 1), jnp.nan),
               jnp.zeros(S, dtype=jnp.int64), jnp.full(S, jnp.nan), jnp.full(S, jnp.nan), jnp.full(S, jnp.nan))
    buffers = record(buffers, 0, z0, t0)

    def outside(z):
        return (z[-1] < s.B_min) | (z[-1] > s.B_max) | (jnp.min(z[:-1]) < -1e-12)

    def cond(carry):
        i, _, _, _, _, stop, _, attempts = carry
        return (i < S) & ~stop & (attempts < 4 * S)

    def body(carry):
        i, z, t, ds, buffers, stop, failed, attempts = carry
        z_pred = z + ds * t
        z_new, ok, k = correct(model, z_pred, t, tol=s.newton_tol, max_steps=s.newton_max_steps)
        t_new = _tangent(z_new, model, t)
        ok = ok & (1.0 - jnp.dot(t, t_new) < s.max_turn)
        buffers = jax.lax.cond(ok, lambda b: record(b, i, z_new, t_new), lambda b: b, buffers)
        # Grow after an easy step, shrink after a rejected one (no advance then). Deep in the
        # clustered regime the low fractions vary like exp(-N^2 B / 2), so a linear predictor
        # can be off by a factor of several there and Newton needs a few halving steps
        # (F ~ n^2) before it converges quadratically: allow up to 30, grow up to 5.
        ds_next = jnp.where(ok, jnp.where(k <= 5, jnp.minimum(1.5 * ds, s.ds_max), ds), 0.5 * ds)
        too_small = ds_next < s.ds_min
        stop = (ok & outside(z_new)) | too_small
        return (i + ok.astype(i.dtype), jnp.where(ok, z_new, z), jnp.where(ok, t_new, t), ds_next,
                buffers, stop, failed | too_small, attempts + 1)

    init = (jnp.array(1), z0, t0, jnp.asarray(s.ds, dtype=jnp.float64), buffers,
            ~ok0 | outside(z0), ~ok0, jnp.array(0))
    i, _, _, _, buffers, _, failed, _ = jax.lax.while_loop(cond, body, init)
    Bb, nb, tb, ub, eb, sb, rb = buffers
    valid = jnp.arange(S) < jnp.where(ok0, i, 0)
    return Branch(B=Bb, n=nb, tangent=tb, n_unstable=ub, eigenvalue_near_zero=eb, sigma_min=sb, residual=rb,
                  valid=valid, n_valid=jnp.sum(valid), converged=ok0 & ~failed)


_continuation_program = compiled(_continuation)
