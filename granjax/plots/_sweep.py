"""The seed's dots and crosses in silico: largest box fraction against B."""

from __future__ import annotations

import numpy as np

from ._figure import figure


START_MARKERS = {"uniform": ("o", "tab:blue", "start uniform (dots)"),
                 "clustered": ("x", "tab:red", "start clustered (crosses)")}


def plot_sweep(B, final, start, converged, *, ax=None, title=None):
    """Largest box fraction against B, one marker style per start (the seed's dots and
    crosses in silico). Elements that did not converge are drawn hollow grey. Returns the axes."""
    if ax is None:
        _, ax = figure()
    B, final, start, converged = (np.asarray(x) for x in (B, final, start, converged))
    peak = final.max(axis=-1)
    for name in dict.fromkeys(start.tolist()):
        marker, colour, label = START_MARKERS.get(name, ("s", "k", f"start {name}"))
        sel = (start == name) & converged
        ax.plot(B[sel], peak[sel], marker, color=colour, ms=3, ls="none", label=label)
    bad = ~converged
    if bad.any():
        ax.plot(B[bad], peak[bad], "s", mfc="none", color="grey", ms=4, ls="none",
                label=f"not converged ({int(bad.sum())})")
    N = final.shape[-1]
    ax.set_xlabel("B")
    ax.set_ylabel(r"largest fraction $\max_k n_k$")
    ax.set_ylim(1.0 / N - 0.05, 1.02)
    ax.legend(loc="lower right", fontsize=8)
    if title:
        ax.set_title(title)
    return ax
