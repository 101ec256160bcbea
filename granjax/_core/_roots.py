r"""Scalar roots and minima in fixed iterations (jit/vmap safe, no data-dependent loops):
bisection, golden-section search and the implicit-function Newton polish.

Fixed iteration counts, not tolerances: every caller runs under vmap, where a
while-loop would run all lanes as long as the slowest, and the counts are set by the
precision each caller needs (bisection halves its bracket per step, so 53 steps reach
the resolution of a double on a bracket of width ~1; golden section shrinks it by
0.618 per step).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

GOLDEN = 0.5 * (math.sqrt(5.0) - 1.0)  # a Python float: no device work at import


def bisect(root_above, lo, hi, iterations: int):
    r"""Midpoint of the bracket after `iterations` halvings of [lo, hi].

    `root_above(m)` says the root lies in [m, hi] (so the bracket keeps its upper half);
    it may be any predicate, e.g. a sign test, or "F'/F > 0" where a non-finite value
    must count as the far side. `lo`, `hi` may be arrays of brackets when the predicate
    is elementwise.
    """

    def body(_, bracket):
        a, b = bracket
        m = 0.5 * (a + b)
        up = root_above(m)
        return jnp.where(up, m, a), jnp.where(up, b, m)

    a, b = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    return 0.5 * (a + b)


def bisect_sign_change(f, lo, hi, iterations: int):
    """Root of f on [lo, hi] where f(lo) and f(hi) differ in sign (either way round):
    `bisect` on "f(m) has the sign of f(lo)". A zero of f at `lo` itself is returned."""
    sign_lo = jnp.sign(f(lo))
    return bisect(lambda m: jnp.sign(f(m)) == sign_lo, lo, hi, iterations)


def newton_polish(h, x0):
    r"""One Newton step $x_0 - h(x_0)/h'(x_0)$ from a root found without gradients.

    The value is unchanged to rounding (x0 is a root already); the point is the
    derivatives: with x0 and h'(x0) held constant, $dx/dθ = -h_θ/h_x$, the implicit
    function theorem's first derivative. A double root (zero slope) keeps x0.
    """
    x0 = jax.lax.stop_gradient(x0)
    slope = jax.lax.stop_gradient(jax.grad(h)(x0))
    slope = jnp.where(jnp.abs(slope) > 1e-300, slope, 1.0)
    return x0 - h(x0) / slope


def _where(flag, x, y):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(flag, u, v), x, y)


def golden_start(point, a, b, guess_of):
    r"""The state of a golden-section search for a minimum of a unimodal f on [a, b].

    `point(s, guess) -> (f(s), aux)`: `aux` is any pytree the caller keeps per interior
    point (for instance a solver's solution there) and `guess` the aux of the interior
    point that stays, handed to the next evaluation as a warm start; the first two
    interior points get `guess_of(s)`. Advance with `golden_steps`, read with
    `golden_best`; the state is a pytree (resumable).
    """
    c, d = b - GOLDEN * (b - a), a + GOLDEN * (b - a)
    fc, aux_c = point(c, guess_of(c))
    fd, aux_d = point(d, guess_of(d))
    return a, b, c, d, fc, fd, aux_c, aux_d


def golden_steps(point, state, iterations: int):
    """`iterations` golden-section steps (one evaluation each) from `state`."""

    def body(_, state):
        a, b, c, d, fc, fd, aux_c, aux_d = state
        left = fc < fd  # the minimum lies in [a, d]: c becomes the new d
        a, b = jnp.where(left, a, c), jnp.where(left, d, b)
        new = jnp.where(left, b - GOLDEN * (b - a), a + GOLDEN * (b - a))
        f_new, aux_new = point(new, _where(left, aux_c, aux_d))
        c, d = jnp.where(left, new, d), jnp.where(left, c, new)
        aux_c, aux_d = _where(left, aux_new, aux_d), _where(left, aux_c, aux_new)
        fc, fd = jnp.where(left, f_new, fd), jnp.where(left, fc, f_new)
        return a, b, c, d, fc, fd, aux_c, aux_d

    return jax.lax.fori_loop(0, iterations, body, state)


def golden_best(state):
    """(s, f(s), aux) of the better interior point of a golden-section state."""
    _, _, c, d, fc, fd, aux_c, aux_d = state
    left = fc < fd
    return jnp.where(left, c, d), jnp.minimum(fc, fd), _where(left, aux_c, aux_d)


def golden_minimum(f, a, b, iterations: int):
    """Where the unimodal f is least on [a, b]: the midpoint of the bracket after
    `iterations` golden-section steps.

    Not differentiable: the point comes from comparisons only, so f is compared, never
    differentiated (stop_gradient): in reverse mode a zero cotangent times an infinite
    derivative of f at a trial point would be NaN. Both interior points are evaluated
    afresh each step (twice the evaluations of `golden_steps`, which reuses one): this
    is the scheme the likelihood's line roots were tested with. Built on `golden_steps`,
    its result moved (by 1e-12, and by 6e-7 at the flat minimum of the pair's pitchfork),
    which shifted the fits' optima within their tolerance and, at runs exactly at
    B = B_bif, made the likelihood's gradient NaN (a degeneracy of the pitchfork that
    this scheme does not hit at the shipped data's start, not one it removes).
    """
    f = lambda s, _f=f: jax.lax.stop_gradient(_f(s))  # noqa: E731

    def body(_, bracket):
        lo, hi = bracket
        c, d = hi - GOLDEN * (hi - lo), lo + GOLDEN * (hi - lo)
        left = f(c) < f(d)
        return jnp.where(left, lo, c), jnp.where(left, d, hi)

    lo, hi = jax.lax.fori_loop(0, iterations, body, (a, b))
    return 0.5 * (lo + hi)
