r"""The N = 3 phase plane: dn/dt on the symmetry lines (seed eq. 6), its zeros, the fold
on the line, and every equilibrium of the triangle.

On the line where the two boxes other than `peak` hold $n$ each and `peak` holds $1-2n$,
the cyclic 3-box model reduces to (seed eq. 6)

$$\frac{dn}{dt} = F(1-2n) - F(n).$$

The line is invariant exactly when swapping those two boxes maps the wall graph to itself
(any `peak` on the ring; only the middle box of a row). Because a steady state needs the
same flux out of every box, every equilibrium of the triangle has two equal boxes, so the
zeros of eq. (6) on $0 < n < 1/2$, permuted over the three boxes, are *all* equilibria
(for equal wall factors).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import as_float64, check_positive_B, compiled, is_concrete, require_x64
from .._bifurcation import locate_fold
from .._dynamics import equilibrium, line_roots, stability
from .._model import GranularModel, Topology, line_is_invariant


def _require_three_boxes(where: str, model: GranularModel) -> None:
    if model.n_boxes != 3:
        raise ValueError(f"`{where}` needs the N=3 model (the triangle), got N={model.n_boxes}.")


def _others(peak: int) -> tuple[int, int]:
    return tuple(k for k in range(3) if k != peak)  # type: ignore[return-value]


def _check_invariant_line(where: str, model: GranularModel, peak: int) -> None:
    if peak not in (0, 1, 2):
        raise ValueError(f"`{where}(peak=...)` must be a box 0, 1 or 2, got peak={peak!r}.")
    if not line_is_invariant(model.topology, peak):
        i, j = _others(peak)
        raise ValueError(
            f"`{where}(peak={peak})`: the line n_{i + 1} = n_{j + 1} is not invariant for the "
            f"{model.topology.name} topology (swapping boxes {i + 1} and {j + 1} changes its walls); "
            "choose another `peak` (for a row, the middle box peak=1)."
        )


def line_state(n, *, peak: int = 0):
    """The state on the symmetry line: `peak` holds 1 - 2n, the other two boxes n each."""
    n = jnp.asarray(n)
    i, j = _others(peak)
    state = jnp.zeros(n.shape + (3,), dtype=n.dtype)
    return state.at[..., peak].set(1.0 - 2.0 * n).at[..., i].set(n).at[..., j].set(n)


def symmetry_line_rate(model: GranularModel, B, n, *, peak: int = 0):
    r"""dn/dt along the symmetry line (seed eq. 6): $F(1-2n) - F(n)$ for the ring.

    **Arguments:** `model` (N = 3); `n` — array of positions $0 \le n \le 1/2$ (any shape);
    `B` — scalar > 0; `peak` — the box holding $1-2n$.

    **Returns:** dn/dt, the shape of `n`. Pure; jit/vmap/grad safe.

    **Raises:** `ValueError` if N != 3, if the line is not invariant, or B <= 0.
    """
    require_x64("symmetry_line_rate")
    _require_three_boxes("symmetry_line_rate", model)
    _check_invariant_line("symmetry_line_rate", model, peak)
    B = check_positive_B("symmetry_line_rate", B)
    n = as_float64("symmetry_line_rate", "n", n)
    return _line_rate(model, B, n, peak)


def _line_rate(model, B, n, peak):
    # The unchecked core of `symmetry_line_rate`, for this module's programs (their B is
    # checked on entry): a traced check would be a host callback, which neither XLA's
    # persistent cache nor an exported program can store.
    i = _others(peak)[0]
    flat = line_state(n.reshape(-1), peak=peak)
    rates = jax.vmap(lambda y: model.vector_field(y, B)[i])(flat)
    return rates.reshape(n.shape)


class LineZeros(eqx.Module):
    """Zeros of dn/dt on one symmetry line, in a fixed buffer (see `symmetry_line_zeros`).

    **Fields:** `n` (K,) sorted positions, NaN where not `valid`; `valid`; `slope` —
    d(dn/dt)/dn, negative where the zero is stable *along the line*; `state` (K, 3);
    `eigenvalues` (K, 2) of the full 2-D flow; `stable` — stable in the full triangle;
    `n_unstable` — unstable directions in the full triangle.
    """

    n: jax.Array
    valid: jax.Array
    slope: jax.Array
    state: jax.Array
    eigenvalues: jax.Array
    stable: jax.Array
    n_unstable: jax.Array


def symmetry_line_zeros(model: GranularModel, B, *, peak: int = 0, bisections: int = 80) -> LineZeros:
    r"""The zeros of seed eq. (6) on $0 < n < 1/2$, with their stability: the cluster,
    the saddle (on either side of the uniform state) and the uniform state $n = 1/3$.

    Found by `granjax.dynamics.line_roots` (the likelihood's line roots too), whose
    brackets are bisected `bisections` times (80 reach ~1e-25, enough for the peaked
    state's tiny n at large B); which side the saddle lies on follows from the sign of
    the rate's slope at 1/3. A double zero (the fold itself) is reported as no zero, and
    a saddle within 1e-8 of 1/3 (at B_bif) is merged with the uniform state. Assumes a
    flux law with one hump (at most these three zeros; see `line_roots`). Pure; jit/vmap
    safe; a buffer of 3 slots sorted by n.
    """
    require_x64("symmetry_line_zeros")
    _require_three_boxes("symmetry_line_zeros", model)
    _check_invariant_line("symmetry_line_zeros", model, peak)
    B = check_positive_B("symmetry_line_zeros", B)
    # Compiled once per model structure and settings; B stays a traced array.
    return _line_zeros(model, B, peak, bisections)


@compiled
def _line_zeros(model, B, peak, bisections):
    third = 1.0 / 3.0
    rate = lambda x: _line_rate(model, B, x, peak)  # noqa: E731
    uniform_stable = jax.grad(rate)(jnp.asarray(third)) < 0
    roots = line_roots(rate, 3, uniform_stable, bisections=bisections)
    saddle_found = jnp.where(uniform_stable, roots.exists, True)
    # At B = B_bif the saddle sits on n = 1/3 itself: merge a saddle that close with it.
    saddle_found = saddle_found & (jnp.abs(roots.saddle - third) > 1e-8)
    n_all = jnp.stack([roots.cluster, roots.saddle, jnp.asarray(third)])
    valid = jnp.stack([roots.exists, saddle_found, jnp.asarray(True)])
    order = jnp.argsort(jnp.where(valid, n_all, jnp.inf))
    n_all, valid = jnp.where(valid, n_all, jnp.nan)[order], valid[order]
    safe = jnp.where(valid, n_all, third)
    slope = jax.vmap(jax.grad(rate))(safe)
    state = line_state(safe, peak=peak)
    stab = jax.vmap(lambda y: stability(model, B, y))(state)
    return LineZeros(n=n_all, valid=valid, slope=jnp.where(valid, slope, jnp.nan), state=state,
                     eigenvalues=stab.eigenvalues, stable=valid & stab.stable,
                     n_unstable=jnp.where(valid, stab.n_unstable, 0))


def symmetry_line_fold(model: GranularModel, *, n_guess=0.13, B_guess=0.73, peak: int = 0):
    r"""The saddle-node on the symmetry line: $dn/dt = 0$ and $\partial_n(dn/dt) = 0$.

    The fold of the full model (`locate_fold`) from the line state at `n_guess` with the
    line's direction as the null-vector guess; on an invariant line Newton keeps the
    symmetry, so the fold found lies on the line (for the Eggers flux the seed's
    $B_{sn} \approx 0.728$, $n \approx 0.1255$). Returns `(n, B, converged)`, n the
    position on the line. jit safe; differentiable in the model's arrays.
    """
    require_x64("symmetry_line_fold")
    _require_three_boxes("symmetry_line_fold", model)
    _check_invariant_line("symmetry_line_fold", model, peak)
    n_guess = as_float64("symmetry_line_fold", "n_guess", n_guess)
    B_guess = check_positive_B("symmetry_line_fold", B_guess)
    return _line_fold(model, n_guess, B_guess, peak)


@compiled
def _line_fold(model, n_guess, B_guess, peak):
    direction = jnp.ones(3).at[peak].set(-2.0)
    fold = locate_fold(model, B_guess, line_state(n_guess, peak=peak), direction)
    return fold.n[_others(peak)[0]], fold.B, fold.converged


class TriangleEquilibria(eqx.Module):
    """Every equilibrium of the N = 3 triangle (a fixed buffer of 1 + 3 x 3 slots).

    **Fields:** `n` (M, 3) Newton-polished states; `valid`; `residual` max|dn/dt|;
    `eigenvalues` (M, 2); `stable`; `n_unstable` (0 stable, 1 saddle, 2 unstable node).
    """

    n: jax.Array
    valid: jax.Array
    residual: jax.Array
    eigenvalues: jax.Array
    stable: jax.Array
    n_unstable: jax.Array


def triangle_equilibria(model: GranularModel, B) -> TriangleEquilibria:
    """All equilibria of the N = 3 model at `B`: the uniform state plus the non-uniform
    zeros of seed eq. (6) placed on each of the three symmetry lines, Newton-polished with
    `equilibrium` in the model itself and classified by `stability`. Pure; jit/vmap safe.

    Needs equal wall factors (then the equilibrium set is the same for ring and row).
    """
    require_x64("triangle_equilibria")
    _require_three_boxes("triangle_equilibria", model)
    factors = model.topology.wall_factors
    if is_concrete(factors) and not np.allclose(np.asarray(factors), np.asarray(factors)[0]):
        raise ValueError("`triangle_equilibria` needs equal wall factors, got "
                         f"{np.asarray(factors).tolist()}.")
    B = check_positive_B("triangle_equilibria", B)
    return _triangle_equilibria(model, B)


@compiled
def _triangle_equilibria(model, B):
    # Zeros of eq. (6) do not depend on the topology; compute them on the ring, whose
    # lines are all invariant (a row has only one).
    ring = GranularModel(Topology.cyclic(3), model.flux)
    # The unchecked core (B was checked by the caller): a traced check would be a host
    # callback, which neither XLA's cache nor an exported program can store.
    zeros = _line_zeros(ring, B, 0, 80)
    non_uniform = zeros.valid & (jnp.abs(zeros.n - 1.0 / 3.0) > 1e-9)
    guesses = jnp.concatenate([line_state(jnp.where(non_uniform, zeros.n, 0.2), peak=p) for p in range(3)])
    valid = jnp.concatenate([jnp.ones(1, bool), jnp.tile(non_uniform, 3)])
    guesses = jnp.concatenate([model.uniform_state()[None], guesses])
    eq = jax.vmap(lambda y: equilibrium(model, B, y))(guesses)
    stab = jax.vmap(lambda y: stability(model, B, y))(eq.n)
    valid = valid & eq.converged
    return TriangleEquilibria(n=eq.n, valid=valid, residual=eq.residual, eigenvalues=stab.eigenvalues,
                              stable=valid & stab.stable, n_unstable=jnp.where(valid, stab.n_unstable, 0))


def to_cartesian(n):
    """Barycentric (n1, n2, n3) to the plane of the seed's triangles: box 1's corner
    (1, 0, 0) at the lower left (0, 0), box 2's at (1, 0), box 3's at the top."""
    n = np.asarray(n)
    return np.stack([n[..., 1] + 0.5 * n[..., 2], (np.sqrt(3.0) / 2.0) * n[..., 2]], axis=-1)


def from_cartesian(xy):
    """Inverse of `to_cartesian` (the result sums to 1; it may leave the triangle)."""
    xy = np.asarray(xy)
    n3 = xy[..., 1] * 2.0 / np.sqrt(3.0)
    n2 = xy[..., 0] - 0.5 * n3
    return np.stack([1.0 - n2 - n3, n2, n3], axis=-1)
