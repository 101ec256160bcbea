r"""Equilibria on a symmetry line of the N-box model, from the rate along it.

The line of box k is $n(x) = x\,\mathbf 1 + (1 - N x)\,e_k$: box k at $1 - (N-1)x$, every
other box at x. It holds the uniform state ($x = 1/N$), the one-high cluster of box k
(small x) and the index-1 saddle between them, which crosses the uniform state
transcritically where it loses stability and continues on the two-high side
$1/N < x < 1/(N-1)$ (N >= 3; for the pair the crossing is a pitchfork). `line_roots`
finds them from any function `rate(x)` with the sign and the roots of dx/dt on the line
(seed eq. 6 for the ring of 3, $F(1-2x) - F(x)$): the N = 3 phase plane and the
likelihood's reaction lines both call it.

It assumes what every flux law with one hump gives: at most two roots on $(0, 1/N)$
(cluster and saddle), separated by the least rate between them, and at most one on the
two-high side. Every root is polished by one implicit-function Newton step, so it is
differentiable in whatever `rate` closes over.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._core import bisect, bisect_sign_change, golden_minimum, newton_polish


# Bracket halvings of the line's roots: from width <= 1/2 to below a double's resolution
# for roots of order 1e-3 and up (the likelihood's); the phase plane asks for 80, which
# reaches ~1e-25 absolute, for the deep cluster's tiny x at large B.
BISECTIONS = 56
# Within this distance of the uniform state the saddle comes from the transcritical
# normal form (see `line_roots`).
NORMAL_FORM_RANGE = 1e-3
# The rate's dip below zero must exceed this fraction of its size across the line to
# count as a cluster (see `line_roots`): far above rounding (1e-16), far below any dip
# a run could feel (a fold moves by ~1e-12 in B).
ROUNDING = 1e-12


class LineRoots(eqx.Module):
    """Roots of the rate along one symmetry line (see `line_roots`); batch axes under vmap.

    **Fields:** `cluster` — the one-high cluster's x, or where none `exists` the ghost's
    bottleneck (the least rate on (0, 1/N), polished as a root of the rate's slope);
    `saddle_below` — the saddle on (cluster, 1/N) while the uniform state is stable
    along the line, 1/N otherwise; `saddle` — the index-1 saddle on either side of the
    uniform state (N >= 3; for N = 2 `saddle_below`); `exists` — the cluster exists
    (the rate is negative somewhere on (0, 1/N)); `bottleneck` — the cluster exists or its
    ghost is an interior minimum of the rate (False far below the fold, where `cluster` is
    only the end of the interval the rate is least at); `least` — where the rate is least
    on (0, 1/N), between cluster and saddle or at the ghost, polished as a root of the
    rate's slope: smooth in B through the fold, where cluster and saddle meet it (not
    meaningful where there is no `bottleneck`); `rate_scale` — the rate's size on the
    line, the largest |rate| at 1/4, 1/2 and 3/4 of 1/N (no gradient): what "below
    rounding" is measured against.
    """

    cluster: jax.Array
    saddle_below: jax.Array
    saddle: jax.Array
    exists: jax.Array
    bottleneck: jax.Array
    least: jax.Array
    rate_scale: jax.Array


def line_roots(rate, n_boxes: int, uniform_stable, *, bisections: int = BISECTIONS) -> LineRoots:
    r"""The cluster, the saddle and the ghost on the line of one box (see the module).

    **Arguments:** `rate(x)` — a scalar function with the sign and the roots of dx/dt
    on the line, for $0 < x < 1/(N-1)$; `n_boxes` N (static); `uniform_stable` — whether
    the uniform state is stable along the line (below $B_{bif}$), which says on which side
    of it the saddle lies; `bisections` per bracket.

    The least rate on $(0, 1/N)$ (golden section, no gradient) separates the cluster's
    root from the saddle's, each then bisected and polished. On the two-high side the
    saddle is bisected on $(1/N, 1/(N-1))$; within `NORMAL_FORM_RANGE` of the uniform
    state, where the rate ~ $y\,(B - B_{bif})$ sits below rounding and no bracket
    resolves it, it comes from the transcritical normal form $y = -2 r'/r''$ at
    $1/N$, refined by Newton on $r(1/N + y)/y$ (whose root is the saddle, not the
    uniform state). Pure; jit/vmap/grad safe.
    """
    N = n_boxes
    top = 1.0 / N
    # 60 golden-section steps shrink the bracket 0.618^60 ~ 3e-13 times.
    x_min = jax.lax.stop_gradient(golden_minimum(rate, jnp.asarray(1e-14), jnp.asarray(top), 60))
    # A cluster exists where the rate dips below zero by more than its rounding. Below the
    # fold a projected rate (a line the flow does not keep) is least at x -> 0, where it
    # vanishes with the low boxes' mobility (~1e-19 at x ~ 1e-10 against ~1e-2 in
    # between): its computed sign there is noise, and trusting it gave a "cluster" and a
    # "saddle" at x ~ 1e-10 on a row with unequal walls at random B.
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(jnp.stack([rate(jnp.asarray(q * top)) for q in (0.25, 0.5, 0.75)]))))
    exists = rate(x_min) < -ROUNDING * scale
    # The cluster's bracket is oriented by the physics, not by the sign at its left end:
    # the nearly empty boxes fill (rate > 0 as x -> 0+). There the rate falls below the
    # rounding of the terms it is made of (a projected rate on unequal walls: +-1e-22
    # against fluxes of 1e-5), so its computed sign at x ~ 1e-300 is noise; trusting it
    # sent the bisection to x_min and Newton's step on the flat rate to x ~ 1e7.
    x_c = newton_polish(rate, bisect(lambda m: rate(m) > 0, jnp.asarray(1e-300), x_min, bisections))
    x_s = newton_polish(rate, bisect_sign_change(rate, x_min, jnp.asarray(top * (1 - 1e-12)), bisections))
    # Below the fold x_min is the ghost's bottleneck: polished as the root of the rate's
    # slope, so that its derivatives are exact too. Far below the fold (and for the pair
    # below B_bif) the rate has no interior minimum on (0, 1/N): golden section ends at an
    # end of the interval, where a Newton step on the slope leaves it (to -2.5 or 1e11):
    # there is no bottleneck then, and `cluster` is that end.
    ghost = newton_polish(jax.grad(rate), x_min)
    interior = (jax.grad(jax.grad(rate))(x_min) > 0) & (ghost > 0) & (ghost < top)
    bottleneck = exists | interior
    x_c = jnp.where(exists, x_c, jnp.where(interior, ghost, x_min))
    x_s = jnp.where(exists & uniform_stable, x_s, top)
    saddle = x_s
    if N >= 3:
        two_high = newton_polish(rate, bisect_sign_change(rate, jnp.asarray(top * (1 + 1e-12)),
                                                          jnp.asarray((1.0 / (N - 1)) * (1 - 1e-12)), bisections))
        saddle = jnp.where(uniform_stable, x_s, two_high)
        ry = lambda y: rate(top + y)  # noqa: E731
        y = -2 * jax.grad(ry)(0.0) / jax.grad(jax.grad(ry))(0.0)
        near = jnp.abs(y) < NORMAL_FORM_RANGE
        q = lambda y: ry(y) / y  # noqa: E731

        def newton(_, y):
            moving = jnp.abs(y) > 1e-9
            y_safe = jnp.where(moving, y, 1e-9)
            return jnp.where(moving, y_safe - q(y_safe) / jax.grad(q)(y_safe), y)

        # Three steps as a loop, not unrolled: each copy is a second derivative of the
        # rate, a large share of a likelihood program that calls this.
        y = jax.lax.fori_loop(0, 3, newton, y)
        saddle = jnp.where(near, top + y, saddle)
    return LineRoots(cluster=x_c, saddle_below=x_s, saddle=saddle, exists=exists, bottleneck=bottleneck,
                     least=ghost, rate_scale=scale)
