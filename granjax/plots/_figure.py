"""Figures without pyplot: no backend is selected or switched, so importing granjax.plots
never changes how a user's notebook or script shows its own figures."""

from __future__ import annotations

from matplotlib.figure import Figure


def figure(nrows: int = 1, ncols: int = 1, *, figsize=(6.4, 4.2), **subplot_kw):
    """`(Figure, axes)`: a `matplotlib.figure.Figure` (not registered with pyplot) and its
    axes, as `plt.subplots` returns them. Save it with `save`, or display it in a notebook
    by returning the figure."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **subplot_kw)


def save(fig_or_ax, path: str, *, dpi: int = 130) -> None:
    """Write a figure (or the figure of an axes) to `path`; the format follows its suffix."""
    fig = fig_or_ax if isinstance(fig_or_ax, Figure) else fig_or_ax.figure
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
