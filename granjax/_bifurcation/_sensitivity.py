r"""B_sn, B_bif and their ratio as differentiable functions of the flux parameters.

* $B_{bif}$: the uniform state $n = 1/N$ loses stability where $F'(1/N; B) = 0$ (equal
  walls: $J = -F'(1/N)\,L$ there). It is found as the root in B of the elasticity
  $e(B) = n F'(n; B)/F(n; B)$ at $n = 1/N$, which is linear in B for the power family
  ($e = \alpha - N^2 B \beta N^{-\beta}$, so $B_{bif} = \alpha N^{\beta-2}/\beta$).
* $B_{sn}$: the fold of the single-peak family (one box high), where the clustered
  state is born; `locate_fold` refines it and differentiates it implicitly. (For
  N = 3 it is the only fold; for larger N other families have folds too, reported by
  `bifurcation_diagram`.)

`fold_curve` solves the fold for many parameter values in one compiled call: a scan
over a few anchor values (each warm-started from the last) and then one vmapped
Newton solve per value from its nearest anchor.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._detection import Fold, _locate_fold, detect_special_points, locate_fold
from .._core import compiled, require_x64
from ._continuation import ContinuationSettings, _continuation, correct
from .._model import equal_walls, GranularModel


def _elasticity(B, model):
    N = model.n_boxes
    x = jnp.asarray(1.0 / N)
    F, dF = jax.jvp(lambda t: model.flux(t, B, N), (x,), (jnp.ones_like(x),))
    return x * dF / F


def bifurcation_B(model: GranularModel):
    r"""$B_{bif}$, where the uniform state loses stability: the root of $F'(1/N; B) = 0$,
    divided by the (equal) wall factor.

    The root is the flux law's own `uniform_instability_B` (closed forms for the power
    and Eggers families; bisection in ln B with an implicit-function Newton step for any
    other law), the one implementation the likelihood uses too. **Returns:**
    `(B_bif, converged)`, converged where the root is finite and the elasticity
    $nF'/F$ there is below 1e-12. Differentiable in the flux parameters; jit/vmap safe.
    **Raises:** `ValueError` for unequal walls (the uniform state then destabilises
    through one wall first; not covered here).
    """
    require_x64("bifurcation_B")
    f = model.topology.wall_factors
    if not isinstance(f, jax.core.Tracer) and not equal_walls(model.topology):
        raise ValueError(
            f"`bifurcation_B` needs equal wall factors, got {np.asarray(f).tolist()}."
        )
    return _bifurcation_B(model)


@compiled
def _bifurcation_B(model):
    B = model.flux.uniform_instability_B(model.n_boxes)
    safe = jnp.where(jnp.isfinite(B), B, 1.0)
    converged = jnp.isfinite(B) & (jnp.abs(_elasticity(safe, model)) < 1e-12)
    # Per-wall factors multiply B, so with equal factors c the root is B/c.
    return B / model.topology.wall_factors[0], converged


def single_peak_fold(model: GranularModel, *, settings: ContinuationSettings | None = None,
                     eps: float = 1e-3) -> Fold:
    r"""Find the fold of the single-peak family (box 1 high) from scratch (host-side).

    With equal walls the family lies on the line $n(x)$ (box 1 at $1 - (N-1)x$, the
    others at x): a steady state has the same F in every box, so each point of the family
    is where $F(1 - (N-1)x; B) = F(x; B)$, on any wall graph. Its B as a function of x,
    $B^*(x)$, runs from $B_{bif}$ at the branch point ($x \to 1/N$) and its first extremum
    going down in x is the fold the continuation from the branch point meets first
    (`_line_fold_guess`: $B^*$ on a geometric grid of x, each a Newton solve in ln B
    warm-started from its neighbour). `locate_fold` then refines it on the full model's
    Moore–Spence system, so the result is the full model's fold to Newton's tolerance.

    With `settings` (a `ContinuationSettings`) the family is instead continued from the
    branch point (switching onto the two-level direction, `eps` off the branch point)
    and its first fold refined: the general path, which the default is tested against.
    **Raises:** `RuntimeError` if no fold is found.
    """
    require_x64("single_peak_fold")
    B_bif, ok = bifurcation_B(model)
    if not bool(ok):
        raise RuntimeError("`single_peak_fold`: no B_bif found (F'(1/N; B) = 0 did not converge).")
    B_bif = float(B_bif)
    if settings is None:
        fold = _line_fold(model, jnp.asarray(B_bif, dtype=jnp.float64))
        where = f"on the line of one high box (x from 1/N down to {LINE_FOLD_SPAN:g}/N)"
    else:
        fold = _first_fold(model, jnp.asarray(B_bif, dtype=jnp.float64), settings, eps)
        where = f"for B in [{float(settings.B_min):g}, {float(settings.B_max):g}]"
    if not bool(fold.converged):
        raise RuntimeError(f"`single_peak_fold` found no fold on the single-peak branch {where}.")
    return fold


LINE_FOLD_NODES = 512  # geometric grid of x over (LINE_FOLD_SPAN/N, 1/N): steps of 2.7% in x
LINE_FOLD_SPAN = 1e-6
LINE_FOLD_NEWTON = 12  # Newton steps in ln B per node (one suffices for the power family,
# where ln F(hi) - ln F(x) is linear in B)


def _line_fold_guess(model, B_bif):
    """(x, B, found) at the first extremum of B*(x) down the single-peak line (see
    `single_peak_fold`); the Newton solves are warm-started along the grid."""
    N = model.n_boxes
    c = model.topology.wall_factors[0]  # equal walls: every wall sees c B
    x = (1.0 / N) * jnp.geomspace(1 - 1e-3, LINE_FOLD_SPAN, LINE_FOLD_NODES)

    def gap(log_B, xi):
        # ln F(high) - ln F(low): zero on the family (and trivially at x = 1/N).
        F = model.flux(jnp.stack([1 - (N - 1) * xi, xi]), c * jnp.exp(log_B), N)
        return jnp.log(F[0]) - jnp.log(F[1])

    def solve(log_B, xi):
        for _ in range(LINE_FOLD_NEWTON):
            value, slope = jax.value_and_grad(gap)(log_B, xi)
            log_B = log_B - value / jnp.where(slope != 0, slope, 1.0)
        good = jnp.isfinite(log_B) & (jnp.abs(gap(log_B, xi)) < 1e-9)
        return log_B, good

    def step(log_B, xi):
        new, good = solve(log_B, xi)
        # A failed node keeps its neighbour's guess, so the walk goes on from a sane B.
        return jnp.where(good, new, log_B), (new, good)

    _, (log_B, good) = jax.lax.scan(step, jnp.log(B_bif), x)
    B = jnp.exp(log_B)
    rise = jnp.diff(B)
    # The first turn of B*(x) from its direction at the branch point, among good nodes.
    turn = (jnp.sign(rise[1:]) != jnp.sign(rise[0])) & good[1:-1] & good[2:] & good[:-2]
    k = jnp.argmax(turn) + 1
    return x[k], B[k], jnp.any(turn) & jnp.all(good | (jnp.arange(LINE_FOLD_NODES) > k))


@compiled
def _line_fold(model, B_bif):
    x, B, found = _line_fold_guess(model, B_bif)
    N = model.n_boxes
    n = jnp.full(N, x).at[0].set(1 - (N - 1) * x)
    v = jnp.full(N, -1.0).at[0].set(N - 1.0)
    fold = _locate_fold(model, n, B, v / jnp.linalg.norm(v))
    return eqx.tree_at(lambda f: f.converged, fold, fold.converged & found)


@compiled
def _first_fold(model, B_bif, settings, eps):
    N = model.n_boxes
    v = jnp.full(N, -1.0 / (N - 1)).at[0].set(1.0)
    v = v / jnp.linalg.norm(v)
    normal = jnp.concatenate([v, jnp.zeros(1)])
    z_bp = jnp.concatenate([jnp.full(N, 1.0 / N), B_bif[None]])
    z, ok0, _ = correct(model, z_bp + eps * normal, normal, tol=1e-13, max_steps=30)
    branch = _continuation(model, z[:-1], z[-1], settings, normal)
    sp = detect_special_points(model, branch)
    k = jnp.argmax(sp.kind == 1)
    fold = _locate_fold(model, sp.n[k], sp.B[k], jnp.where(sp.kind[k] == 1, sp.v[k], 1.0))
    ok = fold.converged & (sp.kind[k] == 1) & branch.converged & ok0
    return Fold(B=fold.B, n=fold.n, v=fold.v, converged=ok, residual=fold.residual)


def fold_curve(build, values, start: Fold, value_start, *, n_anchors: int = 32) -> Fold:
    r"""Folds for every parameter value in `values`, in one traceable computation.

    **Arguments:** `build(value) -> GranularModel` (pure, e.g.
    `lambda b: GranularModel(top, PowerFlux(beta=b))`); `values` (M,); `start` — a
    converged fold at `value_start` (e.g. from `single_peak_fold`); `n_anchors` — anchors
    per side, continued from `value_start` to min(values) and to max(values).

    **Returns:** a batched `Fold` (leading axis M), with `converged` per value.
    Differentiable in `values` (each element by implicit differentiation).
    """
    values = jnp.asarray(values, float)
    value_start = jnp.asarray(value_start, float)

    def chain(end):
        anchors = jnp.linspace(value_start, end, n_anchors)

        def step(carry, a):
            n, B, v = carry
            f = locate_fold(build(a), B, n, v)
            keep = f.converged
            new = (jnp.where(keep, f.n, n), jnp.where(keep, f.B, B), jnp.where(keep, f.v, v))
            return new, (anchors, new)

        _, (_, (n, B, v)) = jax.lax.scan(step, (start.n, start.B, start.v), anchors)
        return anchors, n, B, v

    lo = chain(jnp.min(values))
    hi = chain(jnp.max(values))
    anchors = jnp.concatenate([lo[0], hi[0]])
    n_a, B_a, v_a = (jnp.concatenate([lo[i], hi[i]]) for i in (1, 2, 3))
    nearest = jnp.argmin(jnp.abs(values[:, None] - jax.lax.stop_gradient(anchors)[None, :]), axis=1)
    guess = jax.lax.stop_gradient((n_a[nearest], B_a[nearest], v_a[nearest]))
    return jax.vmap(lambda val, n, B, v: locate_fold(build(val), B, n, v))(values, *guess)


@compiled
def power_fold_sensitivity(model: GranularModel, fold: Fold):
    r"""$(B_{sn}, B_{bif}, B_{sn}/B_{bif})$ and their Jacobian in the power-flux exponents.

    For a `PowerFlux` model ($F = A n^\alpha e^{-N^2 B n^\beta}$) and a fold of it
    (e.g. from `single_peak_fold`, used as the Newton guess): returns
    `(values[3], jacobian[3, 2], fold, B_bif_converged)`, the Jacobian columns being
    d/d alpha and d/d beta: forward mode through `locate_fold` (implicit
    differentiation of the Moore–Spence system) and `bifurcation_B` (the power law's
    closed form).
    """
    guess = jax.lax.stop_gradient((fold.n, fold.B, fold.v))

    def values(p):
        m = eqx.tree_at(lambda m: (m.flux.alpha, m.flux.beta), model, (p[0], p[1]))
        f = _locate_fold(m, *guess)
        B_bif, ok = _bifurcation_B(m)
        out = jnp.stack([f.B, B_bif, f.B / B_bif])
        return out, (out, f, ok)

    p = jnp.stack([model.flux.alpha, model.flux.beta])
    jacobian, (out, f, ok) = jax.jacfwd(values, has_aux=True)(p)
    return out, jacobian, f, ok
