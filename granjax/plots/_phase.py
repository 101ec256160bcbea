"""Matplotlib drawings of the phase plane, basins and ramps (the seed's Fig. 3 and its
companions). Each draws on the axes it is given."""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib.colors import ListedColormap

from .._phase_plane import UNIFORM, from_cartesian, to_cartesian


UNIFORM_SHADE = "#b9b9b9"  # the seed's shaded basin of {1/3, 1/3, 1/3}
KITE_SHADE = "#e4ecf6"  # the kites (white in the seed; tinted here so they read as basins)
CORNERS = np.eye(3)


def _marker(n_unstable: int, stable: bool):
    """Closed circle stable, open circle unstable node, open square saddle."""
    if stable:
        return dict(marker="o", mfc="k", mec="k", ms=6)
    if n_unstable == 1:
        return dict(marker="s", mfc="w", mec="k", ms=6)
    return dict(marker="o", mfc="w", mec="k", ms=6)


def plot_line_rate(ax, n, rates, zeros_n, zeros_stable, zeros_unstable, *, label=None, colour="k"):
    """dn/dt of seed eq. (6) against n, with its zeros (closed stable, open unstable,
    square saddle of the full flow)."""
    ax.plot(n, rates, color=colour, lw=1.4, label=label)
    ax.axhline(0.0, color="0.5", lw=0.6)
    for x, s, u in zip(zeros_n, zeros_stable, zeros_unstable):
        ax.plot([x], [0.0], ls="none", zorder=3, **_marker(int(u), bool(s)))
    ax.set_xlim(0.0, 0.5)
    ax.set_xlabel("$n$  ($n_2 = n_3 = n$, $n_1 = 1 - 2n$)")
    ax.set_ylabel("$dn/dt$")


def plot_flow_triangle(ax, field, equilibria, *, basin=None, grid: int = 60, title=None):
    """Triangular flow diagram: basins shaded (if `basin`, a `BasinMap`), streamlines of
    `field(states (M, 3)) -> rates (M, 3)`, symmetry lines dashed, and the equilibria as
    (n (K, 3), stable (K,), n_unstable (K,)) with closed/open circles and open squares."""
    corners = to_cartesian(CORNERS)
    if basin is not None:
        xy = to_cartesian(basin.vertices)
        uniform = (basin.labels[basin.triangles] == UNIFORM).mean(axis=1) > 0.5
        ax.tripcolor(xy[:, 0], xy[:, 1], basin.triangles, facecolors=uniform.astype(float),
                     cmap=ListedColormap([KITE_SHADE, UNIFORM_SHADE]), vmin=0, vmax=1,
                     edgecolors="none", rasterized=True)
        # Outline each attractor's basin (the kite-kite borders are invisible otherwise).
        for label in np.unique(basin.labels):
            ax.tricontour(xy[:, 0], xy[:, 1], basin.triangles, (basin.labels == label).astype(float),
                          levels=[0.5], colors="0.35", linewidths=0.6)
    x, y = np.meshgrid(np.linspace(0, 1, grid), np.linspace(0, np.sqrt(3) / 2, grid))
    n = from_cartesian(np.stack([x, y], -1))
    inside = np.all(n > 1e-9, axis=-1)
    rates = np.full(n.shape, np.nan)
    rates[inside] = np.asarray(field(n[inside]))
    # Rates in the plane: the Cartesian image of the barycentric velocity.
    v = to_cartesian(rates) - to_cartesian(np.zeros(3))
    speed = np.hypot(v[..., 0], v[..., 1])
    u, w = (np.where(inside, c / np.where(speed > 0, speed, 1.0), np.nan) for c in (v[..., 0], v[..., 1]))
    ax.streamplot(x, y, u, w, color="0.25", density=1.1, linewidth=0.6, arrowsize=0.7)
    ax.plot(*np.vstack([corners, corners[:1]]).T, color="k", lw=1.0)
    for k in range(3):
        mid = to_cartesian(np.where(np.arange(3) == k, 0.0, 0.5))
        ax.plot([corners[k, 0], mid[0]], [corners[k, 1], mid[1]], ls="--", color="0.4", lw=0.7)
    states, stable, n_unstable = equilibria
    for s, st, nu in zip(np.asarray(states), np.asarray(stable), np.asarray(n_unstable)):
        ax.plot(*to_cartesian(s), ls="none", zorder=4, **_marker(int(nu), bool(st)))
    for k, text in enumerate(("{1,0,0}", "{0,1,0}", "{0,0,1}")):
        ax.annotate(text, corners[k], textcoords="offset points", fontsize=7,
                    ha=("left", "right", "center")[k], xytext=((0, -10), (0, -10), (0, 5))[k])
    ax.set_aspect("equal")
    ax.set_xlim(-0.08, 1.08)
    ax.set_ylim(-0.08, 0.95)
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)


def plot_separatrices(ax, separatrices, *, colour="C3", lw=0.9):
    """The saddles' stable manifolds bounding the uniform basin (a `SeparatrixBasin`),
    drawn over a flow triangle."""
    for path in np.asarray(separatrices.paths).reshape(-1, *np.asarray(separatrices.paths).shape[-2:]):
        xy = to_cartesian(path[np.all(np.isfinite(path), axis=1)])
        ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=lw, zorder=3)


def plot_ramp_loop(ax, ramps, labels, *, B_bif=1.0, B_sn=None):
    """Hysteresis loop: max n against B, up-leg solid with '>' arrows, down-leg dashed."""
    colours = matplotlib.colormaps["viridis"](np.linspace(0.1, 0.85, max(len(ramps), 1)))
    for r, lab, c in zip(ramps, labels, colours):
        ax.plot(np.asarray(r.B_up), np.asarray(r.n_up).max(-1), color=c, lw=1.3, label=f"{lab} up")
        ax.plot(np.asarray(r.B_down), np.asarray(r.n_down).max(-1), color=c, lw=1.3, ls="--",
                label=f"{lab} down")
    ax.axvline(B_bif, color="0.5", lw=0.7, ls=":")
    if B_sn is not None:
        ax.axvline(B_sn, color="0.5", lw=0.7, ls=":")
        ax.text(B_sn, 1.0, " $B_{sn}$", fontsize=8, va="top")
    ax.text(B_bif, 1.0, " $B_{bif}$", fontsize=8, va="top")
    ax.set_xlabel("B")
    ax.set_ylabel(r"largest fraction $\max_k n_k$")
    ax.legend(fontsize=7, loc="center right")
