r"""Folds and branch points on a continued branch: detection, refinement, classification.

With $H(n, B)$ = `mass_residual` and $H_z = [H_n \mid H_B]$ (N x (N+1)):

* a **fold** (saddle-node) is a singular point of $H_n$ at which the branch turns back in B:
  $H_n$ has a one-dimensional kernel and $H_B \notin \operatorname{range} H_n$, so
  $H_z$ keeps full rank N and the branch is a smooth curve with $\tau_B = 0$;
* a **branch point** is where $H_z$ itself loses rank ($\sigma_{\min}(H_z) = 0$): two or
  more branches cross there (the N = 2 pitchfork, the N = 3 transcritical point at B = 1
  where $J = 0$ entirely).

The rank of $H_z$ is what separates them, so a fold is never reported as a branch point
or the other way round, whatever the test function that flagged the interval. Folds are
polished by Newton on the Moore–Spence system (`locate_fold`, the one fold refinement:
detection, `single_peak_fold`, `fold_curve`, the sensitivities and the N = 3 phase
plane's `symmetry_line_fold` all call it), differentiable by implicit differentiation; branch points by golden-section minimisation of $\sigma_{\min}(H_z)$
along the branch (it vanishes there like $|s - s^*|$, so no derivative is needed).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._core import (as_float64, check_positive_B, compiled, golden_best, golden_start, golden_steps, implicit_root,
                     newton_system, require_x64)
from ._continuation import Branch, _H, _sigma_min, _solve_equilibrated, correct
from .._model import GranularModel, mass_residual


class Fold(eqx.Module):
    """A fold (saddle-node) from `locate_fold`. Batch axes appear under vmap.

    **Fields:** `B`; `n` (N,) the fold state; `v` (N,) the null vector (J v = 0,
    sum v = 0); `converged` — Newton succeeded and the extended residual is below 1e-12;
    `residual` — max |extended residual|.
    """

    B: jax.Array
    n: jax.Array
    v: jax.Array
    converged: jax.Array
    residual: jax.Array


def _fold_residual(y, args):
    r"""Moore–Spence system in $y = (n, B, v)$, 2N+1 equations:
    $H(n, B) = 0$, $(J v)_{1..N-1} = 0$, $\sum v = 0$, $\ell\cdot v = 1$.

    One row of $J v$ is redundant ($\mathbf 1^T J = 0$ by mass conservation) and is
    replaced by $\sum v = 0$, which keeps v in the tangent space of the simplex. The
    system is square and nonsingular at a generic fold, as the implicit function theorem
    needs (`implicit_root`).
    """
    model, ell = args
    N = model.n_boxes
    n, B, v = y[:N], y[N], y[N + 1:]
    Jv = jax.jvp(lambda x: model.vector_field(x, B), (n,), (v,))[1]
    return jnp.concatenate([
        mass_residual(n, (model, B)),
        Jv[:-1],
        jnp.sum(v, keepdims=True),
        jnp.dot(ell, v)[None] - 1.0,
    ])


def locate_fold(model: GranularModel, B_guess, n_guess, v_guess, *, max_steps: int = 50,
                rtol: float = 1e-14, atol: float = 1e-15) -> Fold:
    r"""Refine a fold by Newton on the Moore–Spence system (see `_fold_residual`).

    Differentiable (forward and reverse mode) in every array leaf of `model`, e.g. the
    flux parameters, by the implicit function theorem
    $dy^*/d\theta = -(\partial_y G)^{-1}\partial_\theta G$ (`implicit_root`). The
    guesses come from a branch (`Branch.tangent[:N]` near the fold is a good `v_guess`).
    Newton stops when each step component is below `atol + rtol * |y_i|` or after `max_steps`.
    Pure; jit/vmap safe; failures show as `converged=False`.
    """
    require_x64("locate_fold")
    n_guess = as_float64("locate_fold", "n_guess", n_guess)
    B_guess = check_positive_B("locate_fold", B_guess)
    v_guess = as_float64("locate_fold", "v_guess", v_guess)
    N = model.n_boxes
    for name, x in (("n_guess", n_guess), ("v_guess", v_guess)):
        if x.shape != (N,):
            raise ValueError(f"`locate_fold({name}=...)` must have shape ({N},), got {x.shape}.")
    # A compiled program: eager, Newton's loop would be traced and compiled again each call.
    return _locate_fold_program(model, n_guess, B_guess, v_guess, (int(max_steps), float(rtol), float(atol)))


def _locate_fold(model, n_guess, B_guess, v_guess, *, max_steps=50, rtol=1e-14, atol=1e-15) -> Fold:
    # Unchecked core of `locate_fold`, for detection and the sensitivity programs, whose
    # inputs are checked on entry (a traced check would be a host callback: see
    # `_continuation._continuation`).
    N = model.n_boxes
    v0 = v_guess - jnp.mean(v_guess)
    # The normalisation row is fixed data, not a function of the parameters.
    ell = jax.lax.stop_gradient(v0 / jnp.dot(v0, v0))
    args = (model, ell)
    y0 = jnp.concatenate([n_guess, B_guess[None], v0 / jnp.dot(ell, v0)])
    y = newton_system(_fold_residual, y0, args, max_steps=max_steps, rtol=rtol, atol=atol)
    y = implicit_root(_fold_residual, y, args)
    residual = jnp.max(jnp.abs(_fold_residual(y, args)))
    converged = jnp.all(jnp.isfinite(y)) & (residual < 1e-12)
    return Fold(B=y[N], n=y[:N], v=y[N + 1:], converged=converged, residual=residual)


@compiled
def _locate_fold_program(model, n_guess, B_guess, v_guess, options):
    max_steps, rtol, atol = options  # static
    return _locate_fold(model, n_guess, B_guess, v_guess, max_steps=max_steps, rtol=rtol, atol=atol)


def sigma_min(model: GranularModel, B, n):
    """Smallest singular value of H_z = [H_n | H_B]: zero exactly at branch points."""
    return _sigma_min(jnp.concatenate([n, jnp.asarray(B)[None]]), model)


class SpecialPoints(eqx.Module):
    """Refined special points of one branch, in `max_points`-free fixed buffers of size K.

    **Fields:** `kind` [K] — 0 none, 1 fold, 2 branch point; `B` [K]; `n` [K, N];
    `v` [K, N] (fold null vector; zeros otherwise); `sigma` [K] — σ_min(H_z) at the point;
    `converged` [K]; `index` [K] — the first branch point of the bracket the candidate came from.
    """

    kind: jax.Array
    B: jax.Array
    n: jax.Array
    v: jax.Array
    sigma: jax.Array
    converged: jax.Array
    index: jax.Array


def _minimise_sigma(model, z_a, t_a, s_hi, guess_of, *, tol, max_steps):
    """(start, resume) of a golden-section search of σ_min(H_z) over the branch points z(s) on the hyperplanes
    t_aᵀ(z - z_a) = s, s in [0, s_hi].

    Near a branch point the corrector's Jacobian is nearly singular, so each new point
    starts from the previous inner point (as close as the shrinking bracket), not from
    the coarse interpolation: that keeps Newton in its quadratic range down to |s - s*|
    of a few ulps.
    """

    def point(s, guess):
        guess = guess + (s - jnp.dot(t_a, guess - z_a)) * t_a
        z, _, _ = correct(model, guess, t_a, tol=tol, max_steps=max_steps)
        return sigma_min(model, z[-1], z[:-1]), z

    def start():
        return golden_start(point, 0.0 * s_hi, s_hi, guess_of)

    def resume(state, n):
        # Returns (best z, best σ, state to resume from): a coarse search first, refined
        # further only where the extended-system polish cannot take over.
        state = golden_steps(point, state, n)
        _, sigma, z = golden_best(state)
        return z, sigma, state

    return start, resume


def _branch_point_residual(y, model):
    r"""Extended system of a simple branch point in $y = (z, \varphi, \mu)$, 2N+2 equations:
    $H(z) + \mu\,\varphi = 0$, $H_z(z)^T\varphi = 0$, $\varphi\cdot\varphi = 1$.

    The unfolding parameter $\mu$ makes it square; at a branch point $\mu = 0$ and
    $\varphi$ is the left null vector of $H_z$. The Jacobian is nonsingular at a simple
    branch point whose algebraic bifurcation equation has two distinct roots (transcritical,
    and symmetry-breaking pitchforks: there the quadratic form is purely off-diagonal), so
    Newton converges quadratically where the corrector along the branch (singular exactly
    at the point) cannot; not at the multiple point of the uniform state with equal walls.
    """
    N = model.n_boxes
    z, phi, mu = y[: N + 1], y[N + 1: 2 * N + 1], y[-1]
    h, pullback = jax.vjp(lambda x: _H(x, model), z)
    return jnp.concatenate([h + mu * phi, pullback(phi)[0], (jnp.dot(phi, phi) - 1.0)[None]])


def _polish_branch_point(model, z, *, max_steps=8):
    """Newton on `_branch_point_residual` from a point near a branch point (host-free).

    Returns (z, ok): ok when Newton's last step is at rounding level and μ ≈ 0; otherwise
    the caller keeps its own estimate.
    """
    N = model.n_boxes
    _, _, Vt = jnp.linalg.svd(jax.jacfwd(_H)(z, model).T)
    y0 = jnp.concatenate([z, Vt[-1], jnp.zeros(1)])

    def body(carry):
        y, _, k = carry
        dy = _solve_equilibrated(jax.jacfwd(_branch_point_residual)(y, model), -_branch_point_residual(y, model))
        dy = jnp.where(jnp.all(jnp.isfinite(dy)), dy, 0.0)
        return y + dy, jnp.max(jnp.abs(dy[: N + 1])) <= 1e-14 * jnp.max(jnp.abs(y[: N + 1])), k + 1

    y, small, _ = jax.lax.while_loop(lambda c: ~c[1] & (c[2] < max_steps), body,
                                     (y0, jnp.array(False), 0))
    r = _branch_point_residual(y, model)
    ok = (small & jnp.all(jnp.isfinite(y)) & (jnp.max(jnp.abs(r)) < 1e-12) & (jnp.abs(y[-1]) < 1e-12)
          & (jnp.max(jnp.abs(y[: N + 1] - z)) < 1e-4))
    return jnp.where(ok, y[: N + 1], z), ok


def detect_special_points(model: GranularModel, branch: Branch, *, max_points: int = 8,
                          bp_tol: float = 1e-6, newton_tol: float = 1e-13,
                          iterations: int = 64, coarse_iterations: int = 24) -> SpecialPoints:
    r"""Flag, refine and classify the folds and branch points of one `Branch`.

    Flags (vectorised over the buffers): a sign change of $\tau_B$ (possible fold) or a
    change in the number of unstable directions over one step — bracketed by that step
    alone, so that special points in consecutive steps are refined separately — and a
    local minimum of $\sigma_{\min}(H_z)$ below half its neighbours' (possible branch
    point, also when several eigenvalues cross at once and no count or sign changes),
    bracketed by the two neighbouring steps. Each bracket is searched by golden section on
    $\sigma_{\min}$ (`coarse_iterations`); where σ is small there, the point is polished on
    the branch-point extended system (`_branch_point_residual`), or, where that fails (a
    multiple point), the search goes on to `iterations`. The point is a branch point if
    $\sigma_{\min}(H_z) <$ `bp_tol` times the branch's largest $\sigma_{\min}$, else a
    fold if $\tau_B$ changed sign in the bracket (then polished on the Moore–Spence
    system), else dropped.
    Pure; jit/vmap safe; at most `max_points` candidates per branch.
    """
    N = model.n_boxes
    S = branch.B.shape[0]
    valid = branch.valid
    sig = jnp.where(valid, branch.sigma_min, jnp.inf)
    tB = branch.tangent[:, -1]
    pair = valid[:-1] & valid[1:]
    turn = pair & (jnp.sign(tB[:-1]) != jnp.sign(tB[1:]))
    count = pair & (branch.n_unstable[:-1] != branch.n_unstable[1:])
    interior = valid[:-2] & valid[1:-1] & valid[2:]
    # A local minimum next to a step whose count changed is that step's branch point.
    local_min = interior & (sig[1:-1] < 0.5 * jnp.minimum(sig[:-2], sig[2:])) & ~count[:-1] & ~count[1:]
    # Candidates: steps (k, k+1) with an event, then local minima at i (bracket i-1 .. i+1).
    flags = jnp.concatenate([turn | count, local_min])
    first = jnp.concatenate([jnp.arange(S - 1), jnp.arange(S - 2)])
    last = jnp.concatenate([jnp.arange(1, S), jnp.arange(2, S)])
    pick = jnp.nonzero(flags, size=max_points, fill_value=0)[0]
    used = jnp.arange(max_points) < jnp.sum(flags)
    sig_scale = jnp.max(jnp.where(valid, sig, 0.0))
    zs = jnp.concatenate([branch.n, branch.B[:, None]], axis=1)

    def refine(a, b):
        m = (a + b) // 2
        z_a, z_m, z_b = zs[a], zs[m], zs[b]
        t_a = branch.tangent[a]
        s_m, s_b = jnp.dot(t_a, z_m - z_a), jnp.dot(t_a, z_b - z_a)

        def guess_of(s):
            # Piecewise-linear interpolation of the recorded points, then onto the hyperplane.
            w1 = jnp.clip(s / jnp.where(s_m > 0, s_m, 1.0), 0.0, 1.0)
            w2 = jnp.clip((s - s_m) / (s_b - s_m), 0.0, 1.0)
            g = jnp.where(s <= s_m, z_a + w1 * (z_m - z_a), z_m + w2 * (z_b - z_m))
            return g + (s - jnp.dot(t_a, g - z_a)) * t_a

        start, resume = _minimise_sigma(model, z_a, t_a, s_b, guess_of, tol=newton_tol, max_steps=12)
        z_g, sig_g, carry = resume(start(), coarse_iterations)

        def fine(_):
            z_p, ok = _polish_branch_point(model, z_g)
            # A multiple point (the uniform state with equal walls) defeats the polish: there
            # the golden section goes on to `iterations` in all (|s - s*| ~ 0.618^iterations).
            z_r, sig_r, _ = jax.lax.cond(ok, lambda c: (z_p, sigma_min(model, z_p[-1], z_p[:-1]), c),
                                         lambda c: resume(c, iterations - coarse_iterations), carry)
            return z_r, sig_r

        # After the coarse search σ is below ~1e-4 of the bracket's scale at a branch point
        # and O(σ_max) at a fold: the threshold only decides whether to refine further.
        # The scale is the bracket's own (its ends' σ) where that is below the branch's
        # largest. Deep in the clustered regime every low-box rate, and with them σ, falls
        # like exp(-N²B/2) until σ is rounding noise (~1e-16 of the largest entry of H_z):
        # a dip of that noise is no branch point, and where the bracket's σ is within 1e-9
        # of the branch's largest none can be resolved.
        ends = jnp.maximum(sig[a], sig[b])
        scale = jnp.minimum(sig_scale, ends)
        z_bp, sig_bp = jax.lax.cond(sig_g < 1e-3 * scale, fine, lambda _: (z_g, sig_g), None)
        is_bp = (sig_bp < bp_tol * scale) & (ends > 1e-9 * sig_scale)
        window_turn = turn[a] | turn[jnp.minimum(b - 1, S - 2)]
        k = jnp.argmin(jnp.abs(jnp.array([tB[a], tB[m], tB[b]])))
        z_f = jnp.stack([z_a, z_m, z_b])[k]
        t_f = jnp.stack([t_a, branch.tangent[m], branch.tangent[b]])[k]

        def as_bp(_):
            return z_bp, jnp.zeros(N), sig_bp, jnp.array(True)

        def as_fold(_):
            fold = _locate_fold(model, z_f[:-1], z_f[-1], t_f[:-1], max_steps=30)
            z = jnp.concatenate([fold.n, fold.B[None]])
            sigma = sigma_min(model, fold.B, fold.n)
            return z, fold.v, sigma, fold.converged & (sigma >= bp_tol * sig_scale)

        z, v, sigma, conv = jax.lax.cond(is_bp, as_bp, as_fold, None)
        kind = jnp.where(is_bp, 2, jnp.where(window_turn, 1, 0))
        return kind, z[-1], z[:-1], v, sigma, conv & (kind > 0), a

    def refine_or_skip(args):
        j, use = args
        # Sequential map + cond: unused slots cost nothing (a vmap would run them all).
        skip = lambda a: (jnp.array(0), jnp.asarray(jnp.nan), jnp.full(N, jnp.nan), jnp.zeros(N),
                          jnp.asarray(jnp.nan), jnp.array(False), first[a])
        return jax.lax.cond(use, lambda a: refine(first[a], last[a]), skip, j)

    out = jax.lax.map(refine_or_skip, (pick, used))
    return SpecialPoints(*out)
