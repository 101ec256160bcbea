r"""The uniform state's basin on the N = 3 triangle from its boundary: the separatrices.

For $B_{sn} < B < 1$ the flow on the triangle has four attractors (the uniform state and
the three single-peaked states), three saddles and no source, so every basin boundary
is made of stable manifolds of the saddles. Each saddle has two stable branches; traced
backwards in time from the saddle they leave the triangle through an edge (the edges
are inflowing: an empty box only gains). The uniform basin is the region enclosed by the
six branches and the pieces of edge between the exits of neighbouring saddles (the tips
of the arms that reach the edge midpoints as $B \to 1$). Its area follows from Green's
theorem, $A = \tfrac12\oint (x\,dy - y\,dx)$, accumulated along each branch as one more
component of the reversed ODE, so no lattice and no bisection is involved: the accuracy
is that of the ODE solver and of the linear start $\varepsilon$ off the saddle, and it
stays relative as the basin shrinks to thin arms near $B = 1$.

Below $B_{sn}$ there are no saddles and the uniform basin is the whole triangle; above
$B = 1$ the uniform state is unstable and its basin is empty.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._core import check_positive_B, compiled, require_x64
from .._model import GranularModel, tangent_basis, tangent_jacobian
from ._lines import triangle_equilibria


TRIANGLE_AREA = np.sqrt(3.0) / 4.0  # in the plane of `to_cartesian` (side 1)
_CART = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3.0) / 2.0]])  # n -> (x, y) is n @ _CART


class SeparatrixBasin(eqx.Module):
    """Result of `uniform_basin_separatrices`.

    **Fields:** `fraction` — area of the uniform basin over the triangle's; `ok` — the
    construction held (uniform state unstable, or the only equilibrium, or three saddles
    whose six stable branches all reached an edge, one on each side of its saddle; NaN
    fraction where saddles are missing but other attractors exist); `saddles`
    (3, 3), sorted counter-clockwise around the centre; `exits` (3, 2, 3) — where each
    saddle's clockwise (0) and counter-clockwise (1) branch leaves the triangle;
    `swept` (3, 2) — $\\tfrac12\\int (x\\,dy - y\\,dx)$ from the saddle to the exit,
    about the centre; `gaps` (3,) — the width of each arm's tip on the edge, from saddle
    i's counter-clockwise exit to saddle i+1's clockwise one (in units of a side; slightly
    negative only where the tip is narrower than the solver's error); `paths` (3, 2, S, 3)
    — the accepted ODE steps of each branch from the saddle to the exit (for drawing;
    padded with +inf); `steps` (3, 2) ODE steps used.
    """

    fraction: jax.Array
    ok: jax.Array
    saddles: jax.Array
    exits: jax.Array
    swept: jax.Array
    gaps: jax.Array
    paths: jax.Array
    steps: jax.Array


def _cartesian(n):
    return n @ jnp.asarray(_CART)


def _reversed_field(t, y, args):
    model, B, centre_xy = args
    n = y[:3]
    dn = -model.vector_field(n, B)
    x, v = _cartesian(n) - centre_xy, _cartesian(dn)
    return jnp.concatenate([dn, 0.5 * (x[0] * v[1] - x[1] * v[0])[None]])


def _outside(t, y, args, **kwargs):
    return jnp.min(y[:3])  # crosses zero on leaving the triangle


def _stable_direction(model, n, B):
    """Unit vector (in R^3, sum zero) along the stable eigenvector of a saddle."""
    (a, b), (c, d) = tangent_jacobian(model, B, n)
    half_trace, det = 0.5 * (a + d), a * d - b * c
    lam = half_trace - jnp.sqrt(jnp.maximum(half_trace**2 - det, 0.0))  # the negative one
    # Two formulas for the same eigenvector; take the better conditioned.
    v1, v2 = jnp.stack([b, lam - a]), jnp.stack([lam - d, c])
    v = jnp.where(jnp.linalg.norm(v1) >= jnp.linalg.norm(v2), v1, v2)
    w = jnp.asarray(tangent_basis(3)) @ v
    return w / jnp.linalg.norm(w)


def _perimeter_coordinate(n):
    """Position on the triangle's boundary, counter-clockwise from box 1's corner: edge
    n_3 = 0 is [0, 1), n_1 = 0 is [1, 2), n_2 = 0 is [2, 3)."""
    k = jnp.argmin(n)
    return jnp.select([k == 2, k == 0], [n[1], 1.0 + n[2]], 2.0 + n[0])


def uniform_basin_separatrices(model: GranularModel, B, *, eps: float = 1e-6, rtol: float = 1e-11,
                               atol: float = 1e-13, max_steps: int = 4096) -> SeparatrixBasin:
    r"""Area fraction of the uniform state's basin on the N = 3 triangle by tracing the
    saddles' stable manifolds backwards (see the module docstring).

    **Arguments:** `model` (N = 3, equal wall factors: ring or row); `B` > 0; `eps` — the
    start off each saddle along its stable eigenvector, relative to the saddle's distance
    from the centre (the linear start's error is second order in it); `rtol`, `atol`,
    `max_steps` — the reversed ODE solve (Tsit5, PID steps, root-found exit time).

    **Returns:** `SeparatrixBasin`; read `ok`. Pure; jit/vmap safe.

    Measured (tests/test_basins.py, experiments/fig_basin_size.py): `eps` 100x smaller and
    tolerances 100x tighter move the fraction by < 1e-5 relative from B_sn to B = 0.9999
    (fraction 1e-7 there); starts a little inside/outside the traced branches settle
    forward to the uniform state/a peak; adaptive rays (ring) agree to 3e-4 at
    B = 0.95-0.99, the refined lattice to its own refinement error.

    **Raises:** `ValueError` for N != 3, unequal wall factors or B <= 0.
    """
    require_x64("uniform_basin_separatrices")
    if model.n_boxes != 3:
        raise ValueError("`uniform_basin_separatrices` needs the N=3 model (the triangle), "
                         f"got N={model.n_boxes}.")
    B = check_positive_B("uniform_basin_separatrices", B)
    eq = triangle_equilibria(model, B)  # raises for unequal wall factors
    # Tolerances as arrays: traced, so changing them does not recompile.
    eps, rtol, atol = (jnp.asarray(x, dtype=jnp.float64) for x in (eps, rtol, atol))
    return _separatrices(model, B, eq, eps, rtol, atol, max_steps)


@compiled
def _separatrices(model, B, eq, eps, rtol, atol, max_steps):
    centre = jnp.full(3, 1.0 / 3.0)
    centre_xy = _cartesian(centre)
    is_saddle = eq.valid & (eq.n_unstable == 1)
    n_saddles = jnp.sum(is_saddle)
    (index,) = jnp.nonzero(is_saddle, size=3, fill_value=0)
    saddles = eq.n[index]
    rel = _cartesian(saddles) - centre_xy
    order = jnp.argsort(jnp.arctan2(rel[:, 1], rel[:, 0]))
    saddles, rel = saddles[order], rel[order]
    angle = jnp.arctan2(rel[:, 1], rel[:, 0])
    radius = jnp.linalg.norm(rel, axis=1)
    direction = jax.vmap(lambda n: _stable_direction(model, n, B))(saddles)
    # Both signs of the eigenvector for every saddle: (3, 2, 3) starts.
    step = (eps * radius)[:, None, None] * jnp.stack([direction, -direction], axis=1)
    starts = saddles[:, None, :] + step
    # Swept area of the straight piece from the saddle to the start.
    s_xy, p_xy = rel[:, None, :], _cartesian(starts) - centre_xy
    swept0 = 0.5 * (s_xy[..., 0] * p_xy[..., 1] - s_xy[..., 1] * p_xy[..., 0])

    term = diffrax.ODETerm(_reversed_field)
    event = diffrax.Event(_outside, root_finder=optx.Newton(rtol=1e-12, atol=1e-12))

    def trace(n0):
        sol = diffrax.diffeqsolve(
            term, diffrax.Tsit5(), t0=0.0, t1=jnp.inf, dt0=None,
            y0=jnp.concatenate([n0, jnp.zeros(1)]), args=(model, B, centre_xy),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol), event=event,
            saveat=diffrax.SaveAt(t1=True, steps=True), max_steps=max_steps, throw=False,
        )
        hit = sol.result == diffrax.RESULTS.event_occurred
        ys = sol.ys
        last = jnp.sum(jnp.isfinite(sol.ts)) - 1  # SaveAt(steps) ends with the final point
        return ys[last], ys[:, :3], hit, sol.stats["num_steps"]

    end, paths, hit, steps = jax.vmap(jax.vmap(trace))(starts)
    exits, swept = end[..., :3], swept0 + end[..., 3]
    # Which branch runs counter-clockwise from its saddle (exit angle ahead by < pi).
    e_xy = _cartesian(exits) - centre_xy
    ahead = jnp.mod(jnp.arctan2(e_xy[..., 1], e_xy[..., 0]) - angle[:, None], 2 * jnp.pi) < jnp.pi
    ccw = jnp.argmax(ahead, axis=1)  # index of the ccw branch per saddle
    one_each = jnp.sum(ahead, axis=1) == 1
    rows = jnp.arange(3)
    pick = jnp.stack([1 - ccw, ccw], axis=1)  # (cw, ccw) per saddle
    exits = exits[rows[:, None], pick]
    swept = swept[rows[:, None], pick]
    paths = paths[rows[:, None], pick]
    steps, hit = steps[rows[:, None], pick], hit[rows[:, None], pick]
    # Closed loop: saddle i -> (ccw branch) -> edge -> counter-clockwise along the edge ->
    # (cw branch of saddle i+1, reversed) -> saddle i+1.
    p = jax.vmap(jax.vmap(_perimeter_coordinate))(exits)
    # Signed, in (-1.5, 1.5]: where an arm's tip is narrower than the solver's error the
    # two branches may cross by that error; the overlap is then subtracted, not wrapped.
    gap = jnp.mod(jnp.roll(p[:, 0], -1) - p[:, 1] + 1.5, 3.0) - 1.5
    area = jnp.sum(swept[:, 1] - jnp.roll(swept[:, 0], -1) + gap * TRIANGLE_AREA / 3.0)
    uniform_stable = eq.stable[0]
    three = ((n_saddles == 3) & jnp.all(hit) & jnp.all(one_each) & jnp.all(gap > -1e-8) & (area > 0)
             & (area <= TRIANGLE_AREA))
    fraction = jnp.where(uniform_stable, jnp.where(n_saddles == 0, 1.0, area / TRIANGLE_AREA), 0.0)
    # No saddle is only consistent with the uniform state being the one equilibrium.
    alone = (n_saddles == 0) & (jnp.sum(eq.valid) == 1)
    fraction = jnp.where(uniform_stable & (n_saddles == 0) & ~alone, jnp.nan, fraction)
    ok = ~uniform_stable | alone | three
    return SeparatrixBasin(fraction=fraction, ok=ok, saddles=saddles, exits=exits, swept=swept,
                           gaps=gap, paths=paths, steps=steps)
