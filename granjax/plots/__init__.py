"""Matplotlib drawings of granjax results (public namespace `granjax.plots`).

`import granjax` never imports this module or matplotlib. Nothing here selects a backend
or uses pyplot: `figure()` makes a `matplotlib.figure.Figure`, the `plot_*` functions draw
on the axes they are given, and `save` writes a file.
"""

from ._figure import figure as figure, save as save
from ._phase import (
    plot_flow_triangle as plot_flow_triangle,
    plot_line_rate as plot_line_rate,
    plot_ramp_loop as plot_ramp_loop,
    plot_separatrices as plot_separatrices,
)
from ._sweep import START_MARKERS as START_MARKERS, plot_sweep as plot_sweep


__all__ = ["START_MARKERS", "figure", "plot_flow_triangle", "plot_line_rate", "plot_ramp_loop",
           "plot_separatrices", "plot_sweep", "save"]
