r"""Basins of attraction: which attractor each start ends in, and how much of the simplex
each attractor owns.

Every start is settled by `sweep` (the persistent-lane engine, padded to fixed-size
chunks so one compilation serves a whole map) and labelled by where it ends: `UNIFORM` (0) within `tol` of
$n_k = 1/N$, else $1 + \arg\max_k n_k$ (the box holding the peak), or `UNSETTLED` (-1)
when it did not reach a stable equilibrium. Three estimators of the area:

- `basin_map` (N = 3): a triangular lattice refined adaptively where a cell's corners
  disagree; the area of the still-mixed cells bounds the error.
- `uniform_basin_rays` (N = 3): bisection for the basin boundary along rays from the
  uniform point, for a basin that is star-shaped around it (checked on every ray).
- `basin_fractions_monte_carlo` (any N): starts drawn uniformly on the simplex.

The drivers here are host-side loops over compiled batches (like `sweep`); the labelling
is the pure part.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._core import check_positive_B, compiled, pad_rows, require_x64, round_up
from .._model import GranularModel
from ._lines import from_cartesian, to_cartesian
from .._dynamics import default_chunk_size, sweep


UNIFORM = 0
UNSETTLED = -1


# Starts per compiled call in the basin drivers: they settle many small batches (one per
# bisection pass or refinement level), each padded to a whole chunk, so 2 lanes' worth
# (256 on a CPU) rather than the sweep's 32.
BASIN_LANES_PER_CALL = 2


def classify_attractor(final, settled, *, tol: float = 1e-3):
    """Label end states: 0 uniform, 1 + (box of the peak) otherwise, -1 where not `settled`.

    `final` (..., N), `settled` (...) bool. Pure; jit/vmap safe.
    """
    final = jnp.asarray(final)
    N = final.shape[-1]
    uniform = jnp.max(jnp.abs(final - 1.0 / N), axis=-1) < tol
    label = jnp.where(uniform, UNIFORM, 1 + jnp.argmax(final, axis=-1))
    return jnp.where(jnp.asarray(settled), label, UNSETTLED)


def settle_labels(model: GranularModel, B, starts, *, chunk_size: int | None = None, tol: float = 1e-3,
                  **settle_options) -> np.ndarray:
    """Settle each start (M, N) at one `B` and return its label (M,).

    The batch is padded to a multiple of `chunk_size` (default `default_chunk_size(BASIN_LANES_PER_CALL)`, 256 on a CPU), so
    calls with different M reuse one compilation.
    """
    chunk_size = chunk_size or default_chunk_size(BASIN_LANES_PER_CALL)
    starts = np.asarray(starts, dtype=np.float64)
    M = starts.shape[0]
    if M == 0:
        return np.zeros(0, dtype=int)
    padded = pad_rows(starts, round_up(M, chunk_size))
    out = sweep(model, np.full(padded.shape[0], float(B)), padded, chunk_size=chunk_size,
                **settle_options)
    labels = _classify(out.final, out.converged & out.stable, tol)
    return np.asarray(labels)[:M]


@compiled  # one small program instead of a dozen eager operations per call
def _classify(final, settled, tol):
    return classify_attractor(final, settled, tol=tol)


def _check(where: str, model: GranularModel, B) -> float:
    require_x64(where)
    if model.n_boxes != 3:
        raise ValueError(f"`{where}` needs the N=3 model (the triangle), got N={model.n_boxes}.")
    return float(check_positive_B(where, B))


@dataclasses.dataclass(frozen=True)
class BasinMap:
    """Result of `basin_map` (host-side numpy).

    **Fields:** `B`; `scale` S — vertices are integer (a, b) with n = (S-a-b, a, b)/S;
    `vertices` (P, 3) barycentric; `labels` (P,); `triangles` (T, 3) vertex indices of the
    final cells; `cell_area` (T,) as fractions of the triangle; `fractions` {label: area
    fraction} (corners share their cell's area equally); `unresolved` — area fraction of
    cells whose corners still disagree (it bounds the error of every fraction as long as
    no piece of a basin is thinner than a finest cell — near B = 1 the uniform basin's
    thin arms along the symmetry lines are not, and the bound is only indicative); `starts` —
    starts integrated; `unsettled` — of them, how many did not reach an attractor.
    """

    B: float
    scale: int
    vertices: np.ndarray
    labels: np.ndarray
    triangles: np.ndarray
    cell_area: np.ndarray
    fractions: dict
    unresolved: float
    starts: int
    unsettled: int


MAX_LATTICE = 2**26  # label entries of the finest lattice (int64: 512 MiB)
MAX_STARTS = 1_000_000  # starts settled at the base level


def basin_map(model: GranularModel, B, *, resolution: int = 48, refine: int = 3, tol: float = 1e-3,
              chunk_size: int | None = None, max_lattice: int = MAX_LATTICE, max_starts: int = MAX_STARTS,
              **settle_options) -> BasinMap:
    r"""Basins of the N = 3 triangle at `B` on an adaptively refined triangular lattice.

    A lattice of `resolution` cells per side is settled; each cell whose three corners
    end in different attractors is split in four (edge midpoints), `refine` times, and
    only the new corners are settled (one padded, vmapped batch per level). The boundary
    is then resolved to 1/(resolution·2^refine) of a side. The area of the cells still
    mixed at the finest level is `unresolved`.

    Bounded work: the finest lattice has (resolution·2^refine + 1)^2 label entries, at
    most `max_lattice`, and the base level settles (resolution + 1)(resolution + 2)/2
    starts, at most `max_starts`; both are refused before anything is allocated.

    **Raises:** `ValueError` for N != 3 or B <= 0, or resolution < 1, refine < 0, or a
    lattice beyond `max_lattice` / `max_starts`.
    """
    B = _check("basin_map", model, B)
    if resolution < 1 or refine < 0:
        raise ValueError(f"`basin_map` needs resolution >= 1 and refine >= 0, got "
                         f"resolution={resolution}, refine={refine}.")
    h = 2**refine
    S = resolution * h
    if (S + 1) ** 2 > max_lattice:
        raise ValueError(
            f"`basin_map(resolution={resolution}, refine={refine})` needs a finest lattice of "
            f"{(S + 1) ** 2:,} entries ({8 * (S + 1) ** 2 / 2**30:.3g} GiB), more than "
            f"max_lattice={max_lattice:,}; lower resolution or refine, or raise max_lattice.")
    base = (resolution + 1) * (resolution + 2) // 2
    if base > max_starts:
        raise ValueError(
            f"`basin_map(resolution={resolution})` would settle {base:,} starts at its base level, "
            f"more than max_starts={max_starts:,}; lower resolution, or raise max_starts.")
    labels = np.full((S + 1) * (S + 1), -2, dtype=np.int64)  # -2: not yet settled

    def key(ab):
        return ab[..., 0] * (S + 1) + ab[..., 1]

    def settle_missing(tri):
        keys = np.unique(key(tri.reshape(-1, 2)))
        keys = keys[labels[keys] == -2]
        a, b = keys // (S + 1), keys % (S + 1)
        starts = np.stack([S - a - b, a, b], axis=-1) / S
        labels[keys] = settle_labels(model, B, starts, chunk_size=chunk_size, tol=tol, **settle_options)
        return len(keys)

    a, b = np.meshgrid(np.arange(0, S + 1, h), np.arange(0, S + 1, h), indexing="ij")
    a, b = a.ravel(), b.ravel()
    up_ok, down_ok = a + b + h <= S, a + b + 2 * h <= S
    up = np.stack([np.stack([a, b], -1), np.stack([a + h, b], -1), np.stack([a, b + h], -1)], 1)[up_ok]
    down = np.stack([np.stack([a + h, b], -1), np.stack([a, b + h], -1),
                     np.stack([a + h, b + h], -1)], 1)[down_ok]
    cells, side = np.concatenate([up, down]), np.full(up_ok.sum() + down_ok.sum(), h)
    final_cells, final_side, n_starts = [], [], 0
    for level in range(refine + 1):
        n_starts += settle_missing(cells)
        lab = labels[key(cells)]
        mixed = (lab[:, 0] != lab[:, 1]) | (lab[:, 1] != lab[:, 2])
        if level == refine:
            final_cells.append(cells)
            final_side.append(side)
            break
        final_cells.append(cells[~mixed])
        final_side.append(side[~mixed])
        p0, p1, p2 = cells[mixed, 0], cells[mixed, 1], cells[mixed, 2]
        m01, m12, m02 = (p0 + p1) // 2, (p1 + p2) // 2, (p0 + p2) // 2
        cells = np.concatenate([np.stack(t, 1) for t in
                                ((p0, m01, m02), (m01, p1, m12), (m02, m12, p2), (m01, m12, m02))])
        side = np.tile(side[mixed] // 2, 4)
    cells, side = np.concatenate(final_cells), np.concatenate(final_side)
    area = (side / S) ** 2.0
    corner = labels[key(cells)]
    mixed = (corner[:, 0] != corner[:, 1]) | (corner[:, 1] != corner[:, 2])
    fractions = {int(lab): float(np.sum(area[:, None] * (corner == lab)) / 3.0)
                 for lab in np.unique(corner)}
    used = np.unique(key(cells.reshape(-1, 2)))
    index = np.full(labels.shape, -1)
    index[used] = np.arange(len(used))
    ua, ub = used // (S + 1), used % (S + 1)
    return BasinMap(B=B, scale=S, vertices=np.stack([S - ua - ub, ua, ub], -1) / S,
                    labels=labels[used], triangles=index[key(cells)], cell_area=area,
                    fractions=fractions, unresolved=float(area[mixed].sum()), starts=n_starts,
                    unsettled=int(np.sum(labels[used] == UNSETTLED)))


@dataclasses.dataclass(frozen=True)
class RayBasin:
    """Result of `uniform_basin_rays`: `angles` (sorted), boundary `radius` and `edge`
    distance per ray (in the plane of `to_cartesian`); `fraction` — area of the polygon
    through the boundary points over that of the polygon through the edge points at the
    same angles (so the whole triangle gives exactly 1); `fraction_levels` — the fraction
    after each refinement pass (the last is `fraction`; their last change is the
    refinement error estimate); `star_violations` — rays on which the uniform label is
    not one unbroken piece from the centre among the samples (0 means the star-shape
    assumption held on every ray)."""

    angles: np.ndarray
    radius: np.ndarray
    edge: np.ndarray
    fraction: float
    fraction_levels: tuple
    star_violations: int


def _polygon_area(theta, r):
    """Area of the polygon through (r_i cos θ_i, r_i sin θ_i), θ sorted over one turn."""
    dtheta = np.diff(np.concatenate([theta, theta[:1] + 2.0 * np.pi]))
    return 0.5 * float(np.sum(r * np.roll(r, -1) * np.sin(dtheta)))


def uniform_basin_rays(model: GranularModel, B, *, rays: int = 60, samples: int = 16,
                       sections: int = 7, steps: int = 6, refine: int = 16, max_chord: float = 0.01,
                       area_tol: float = 1e-5,
                       tol: float = 1e-3, chunk_size: int | None = None, **settle_options) -> RayBasin:
    r"""Area fraction of the uniform state's basin by bisection along rays from $n_k = 1/3$.

    Each ray is first sampled at `samples` points out to the triangle's edge (the star-
    shape check, and the bracket of the first exit); each of `steps` passes then settles
    `sections` equally spaced points inside every ray's bracket (all rays in one batch)
    and keeps the sub-interval of the exit, shrinking it (sections + 1)-fold per pass.
    The area is that of the polygon through the boundary points. `refine` passes then
    add a ray halfway (in angle) between neighbours whose boundary points are more than
    `max_chord` apart, on both sides of every local maximum of the radius, and on both
    sides of a vertex where the polygon turns so sharply that the triangle it makes with
    its neighbours exceeds `area_tol` of the area: near B = 1 the basin is thin arms along the symmetry lines, the
    boundary radius jumps from the centre's scale to the edge within a tiny angle, and
    uniform angles would miss most of the arms' area.
    """
    B = _check("uniform_basin_rays", model, B)
    centre = np.full(3, 1.0 / 3.0)
    frac = np.arange(1, sections + 1) / (sections + 1)

    def points(t, d):
        n = np.clip(centre + t[..., None] * d, 0.0, None)
        return n / n.sum(axis=-1, keepdims=True)

    def settle_inside(n):
        lab = settle_labels(model, B, n.reshape(-1, 3), chunk_size=chunk_size, tol=tol, **settle_options)
        return lab.reshape(n.shape[:-1]) == UNIFORM

    def boundary(theta):
        direction = from_cartesian(to_cartesian(centre) + np.stack([np.cos(theta), np.sin(theta)], -1)) - centre
        with np.errstate(divide="ignore"):
            reach = np.where(direction < 0, centre / -direction, np.inf)
        edge = reach.min(axis=1)
        m = len(theta)
        t = edge[:, None] * np.arange(1, samples + 1) / samples
        inside = settle_inside(points(t, direction[:, None, :]))
        first_out = np.where(inside.all(1), samples, np.argmin(inside, axis=1))
        violations = int(np.sum(np.any(inside & (np.arange(samples) > first_out[:, None]), axis=1)))
        t_pad = np.concatenate([np.zeros((m, 1)), t], axis=1)
        lo, hi = t_pad[np.arange(m), first_out], t_pad[np.arange(m), np.minimum(first_out + 1, samples)]
        open_ray = first_out < samples
        for _ in range(steps):
            lo_o, hi_o = lo[open_ray], hi[open_ray]
            probe = lo_o[:, None] + (hi_o - lo_o)[:, None] * frac
            inside_p = settle_inside(points(probe, direction[open_ray][:, None, :]))
            # The exit lies after the last probe still inside the basin (star-shaped ray).
            last_in = np.where(inside_p.any(1), sections - 1 - np.argmax(inside_p[:, ::-1], axis=1), -1)
            grid = np.concatenate([lo_o[:, None], probe, hi_o[:, None]], axis=1)
            rows = np.arange(len(lo_o))
            lo[open_ray], hi[open_ray] = grid[rows, last_in + 1], grid[rows, last_in + 2]
        # `direction` is a unit step in the Cartesian plane, so t is already a length there.
        return np.where(open_ray, 0.5 * (lo + hi), edge), edge, violations

    theta = (np.arange(rays) + 0.5) * 2.0 * np.pi / rays
    radius, edge, violations = boundary(theta)
    levels = [_polygon_area(theta, radius) / _polygon_area(theta, edge)]
    for _ in range(refine):
        xy = radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)
        chord = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
        # Also both sides of every local maximum of r: an arm that fell between two rays
        # shows only as a slightly raised radius on the nearest one.
        peak = (radius >= np.roll(radius, 1)) & (radius >= np.roll(radius, -1)) & (radius < edge)
        # And both sides of every sharp turn of the polygon: the area of the triangle of a
        # vertex and its two neighbours measures how much the chords cut off there
        # (the concave corners where an arm leaves the central lobe).
        prev, nxt = np.roll(xy, 1, axis=0), np.roll(xy, -1, axis=0)
        a, b = xy - prev, nxt - xy
        turn = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
        bent = turn > area_tol * _polygon_area(theta, radius)
        width = np.mod(np.roll(theta, -1) - theta, 2.0 * np.pi)
        flag = peak | bent
        split = np.flatnonzero(((chord > max_chord) | flag | np.roll(flag, -1)) & (width > 1e-9))
        if len(split) == 0:
            break
        nxt = np.roll(theta, -1)[split] + np.where(split == len(theta) - 1, 2.0 * np.pi, 0.0)
        new_theta = np.mod(0.5 * (theta[split] + nxt), 2.0 * np.pi)
        new_radius, new_edge, new_violations = boundary(new_theta)
        violations += new_violations
        theta = np.concatenate([theta, new_theta])
        order = np.argsort(theta)
        theta = theta[order]
        radius = np.concatenate([radius, new_radius])[order]
        edge = np.concatenate([edge, new_edge])[order]
        levels.append(_polygon_area(theta, radius) / _polygon_area(theta, edge))
    return RayBasin(angles=theta, radius=radius, edge=edge, fraction=levels[-1],
                    fraction_levels=tuple(levels), star_violations=violations)


def basin_fractions_monte_carlo(model: GranularModel, B, *, samples: int, key, tol: float = 1e-3,
                                chunk_size: int | None = None, **settle_options):
    """Basin fractions on the (N-1)-simplex from `samples` starts drawn uniformly
    (Dirichlet(1, ..., 1)) with `key`. Returns `(fractions, stderr)`: dicts {label: value},
    stderr = sqrt(p(1-p)/samples), the binomial standard error."""
    require_x64("basin_fractions_monte_carlo")
    B = float(check_positive_B("basin_fractions_monte_carlo", B))
    if samples < 1:
        raise ValueError(f"`basin_fractions_monte_carlo` needs samples >= 1, got samples={samples}.")
    starts = jax.random.dirichlet(key, jnp.ones(model.n_boxes), (samples,))
    lab = settle_labels(model, B, np.asarray(starts), chunk_size=chunk_size, tol=tol, **settle_options)
    values, counts = np.unique(lab, return_counts=True)
    fractions = {int(v): c / samples for v, c in zip(values, counts)}
    stderr = {v: float(np.sqrt(p * (1 - p) / samples)) for v, p in fractions.items()}
    return fractions, stderr
