r"""Roots, minima and level crossings, in plain JAX (jit/vmap safe):

* scalar bisection and golden-section search in fixed iterations;
* Newton's method on a small square system (`newton_system`);
* the implicit function theorem for a root found without gradients (`newton_polish`
  for scalars, `implicit_root` for systems), which makes it differentiable;
* the first crossing of a level by sampled data (`first_crossing`).

The scalar searches take fixed iteration counts, not tolerances: their callers run
under vmap, where a while-loop would run all lanes as long as the slowest, and the
counts are set by the precision each caller needs (bisection halves its bracket per
step, so 53 steps reach the resolution of a double on a bracket of width ~1; golden
section shrinks it by 0.618 per step). Newton on a system converges quadratically from
the good guesses its callers have, so it stops on a step tolerance instead.
"""

from __future__ import annotations

import math

import equinox as eqx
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
    r"""One Newton step $x_0 - h(x_0)/h'(x_0)$ from a scalar root found without gradients.

    The value is unchanged to rounding (x0 is a root already); the point is the
    derivatives: with x0 and h'(x0) held constant, $dx/dθ = -h_θ/h_x$, the implicit
    function theorem's first derivative, in forward and reverse mode. A double root
    (zero slope) keeps x0.
    """
    x0 = jax.lax.stop_gradient(x0)
    slope = jax.lax.stop_gradient(jax.grad(h)(x0))
    slope = jnp.where(jnp.abs(slope) > 1e-300, slope, 1.0)
    return x0 - h(x0) / slope


def implicit_root(G, y, args):
    r"""`y`, a root of $G(\cdot, \mathrm{args})$ found without gradients, carrying the
    implicit function theorem's derivative in `args`: $dy/d\mathrm{args} = -G_y^{-1}
    G_\mathrm{args}$, forward and reverse mode (a custom JVP, linear in the tangent and so
    transposable).

    The system version of `newton_polish`. Unlike it, the value is y itself and the
    Jacobian is formed only when a derivative is asked for, so that a call that is not
    differentiated compiles and runs no extra linear solve (a fold is refined for many
    parameter values at once this way). A singular $G_y$ gives a non-finite derivative,
    as the root itself is then not differentiable.
    """
    # Arrays go through the custom JVP as arguments (closing over traced values is not
    # allowed); anything else (Python scalars, functions) is a constant of the rule.
    dynamic, static = eqx.partition(args, eqx.is_array)

    @jax.custom_jvp
    def root(y, dynamic):
        return y

    @root.defjvp
    def root_jvp(primals, tangents):
        (y, d), (_, d_dot) = primals, tangents  # y's own tangent: none (found without gradients)
        _, G_dot = jax.jvp(lambda d: G(y, eqx.combine(d, static)), (d,), (d_dot,))
        jacobian = jax.jacfwd(lambda x: G(x, eqx.combine(d, static)))(y)
        return y, -jnp.linalg.solve(jacobian, G_dot)

    return root(jax.lax.stop_gradient(y), dynamic)


def newton_system(G, y0, args, *, max_steps: int, rtol: float, atol: float, with_status: bool = False):
    r"""Newton's method on a small square system $G(y, \mathrm{args}) = 0$ from `y0`.

    Steps $y \leftarrow y - G_y^{-1} G$ (dense Jacobian by forward mode, LU solve) until
    every component of the step is below `atol + rtol * |y_i|` or after `max_steps`; a
    non-finite step (singular Jacobian) stops the iteration where it is. **Returns** y, not
    differentiable (`args` is held constant inside the loop): pass it through
    `implicit_root` for derivatives. Convergence is the caller's to judge, by the
    residual at y. With `with_status=True`, `(y, steps, ok)`: the Newton steps taken and
    whether the last was finite and below the tolerance (Newton's own success).
    """
    dynamic, static = eqx.partition(args, eqx.is_inexact_array)
    args = eqx.combine(jax.lax.stop_gradient(dynamic), static)

    def body(carry):
        y, _, _, k = carry
        step = jnp.linalg.solve(jax.jacfwd(G)(y, args), G(y, args))
        finite = jnp.all(jnp.isfinite(step))
        y_new = jnp.where(finite, y - step, y)
        # Per component, as optimistix's Newton: a nearly empty box (1e-14 in a deep
        # cluster) converges to its own scale, not to the largest component's.
        small = finite & jnp.all(jnp.abs(step) <= atol + rtol * jnp.abs(y_new))
        return y_new, ~finite | small, small, k + 1

    y0 = jax.lax.stop_gradient(y0)
    y, _, ok, steps = jax.lax.while_loop(lambda c: ~c[1] & (c[3] < max_steps), body,
                                         (y0, jnp.array(False), jnp.array(False), jnp.array(0)))
    return (y, steps, ok) if with_status else y


def first_crossing(x, y, level):
    r"""Where the sampled curve y(x) first rises through `level`: $x_{i-1} + w (x_i -
    x_{i-1})$, $w = (\mathrm{level} - y_{i-1})/(y_i - y_{i-1})$, for the first i with
    $y_{i-1} < \mathrm{level} \le y_i$; NaN if there is none (a curve that starts at
    or above the level has not crossed it there). For a falling crossing pass -y and
    -level. `x`, `y` of shape (K,); pure, jit/vmap safe (NumPy arrays welcome).
    """
    x, y = jnp.asarray(x), jnp.asarray(y)
    if y.shape[0] < 2:  # one sample (or none) crosses nothing
        return jnp.full((), jnp.nan, dtype=jnp.result_type(x, float))
    rises = (y[:-1] < level) & (y[1:] >= level)
    i = jnp.argmax(rises)  # the crossing lies between samples i and i + 1
    y0, y1 = y[i], y[i + 1]
    w = (level - y0) / jnp.where(y1 == y0, 1.0, y1 - y0)
    return jnp.where(jnp.any(rises), x[i] + w * (x[i + 1] - x[i]), jnp.nan)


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


def golden_steps(point, state, iterations: int, *, fresh: bool = False):
    """`iterations` golden-section steps from `state`: one evaluation each, the interior
    point that stays reused; with `fresh`, both interior points evaluated again from the
    bracket each step (two evaluations; see `golden_minimum`)."""

    def body(_, state):
        a, b, c, d, fc, fd, aux_c, aux_d = state
        if fresh:
            c, d = b - GOLDEN * (b - a), a + GOLDEN * (b - a)
            (fc, aux_c), (fd, aux_d) = point(c, aux_c), point(d, aux_d)
        left = fc < fd  # the minimum lies in [a, d]: c becomes the new d
        a, b = jnp.where(left, a, c), jnp.where(left, d, b)
        if fresh:
            return a, b, c, d, fc, fd, aux_c, aux_d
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
    `iterations` golden-section steps that evaluate both interior points afresh
    (`golden_steps(fresh=True)`).

    Not differentiable: the point comes from comparisons only, so f is compared, never
    differentiated (stop_gradient): in reverse mode a zero cotangent times an infinite
    derivative of f at a trial point would be NaN. Fresh evaluations (twice the work of
    reusing one) are the scheme the likelihood's line roots were tested with: with
    reuse the interior points drift from the bracket by rounding, the result moved (by
    1e-12, and by 6e-7 at the flat minimum of the pair's pitchfork), which shifted the
    fits' optima within their tolerance and, at runs exactly at B = B_bif, made the
    likelihood's gradient NaN (a degeneracy of the pitchfork that this scheme does not
    hit at the shipped data's start, not one it removes).
    """
    f = lambda s, _f=f: jax.lax.stop_gradient(_f(s))  # noqa: E731
    a, b = jnp.asarray(a), jnp.asarray(b)
    unset = jnp.full((), jnp.inf, dtype=jnp.result_type(a, b, float))  # replaced at the first step
    state = (a, b, a, b, unset, unset, (), ())
    a, b, *_ = golden_steps(lambda s, _: (f(s), ()), state, iterations, fresh=True)
    return 0.5 * (a + b)
