"""Phase-plane layer (N = 3): symmetry lines, triangle equilibria, basins, separatrices, transients."""

from typing import TYPE_CHECKING

from .._core import lazy_exports


EXPORTS = {  # module -> names; granjax.phase_plane re-exports them all
    "._basins": ("UNIFORM", "UNSETTLED", "classify_attractor", "settle_labels", "BasinMap", "basin_map", "RayBasin", "uniform_basin_rays", "basin_fractions_monte_carlo",),
    "._lines": ("line_state", "symmetry_line_rate", "LineZeros", "symmetry_line_zeros", "symmetry_line_fold", "TriangleEquilibria", "triangle_equilibria", "to_cartesian", "from_cartesian",),
    "._separatrix": ("SeparatrixBasin", "uniform_basin_separatrices",),
    "._transients": ("dwell_time", "SaddleTransient", "saddle_transient",),
}

if TYPE_CHECKING:
    from ._basins import (
        UNIFORM as UNIFORM,
        UNSETTLED as UNSETTLED,
        classify_attractor as classify_attractor,
        settle_labels as settle_labels,
        BasinMap as BasinMap,
        basin_map as basin_map,
        RayBasin as RayBasin,
        uniform_basin_rays as uniform_basin_rays,
        basin_fractions_monte_carlo as basin_fractions_monte_carlo,
    )
    from ._lines import (
        line_state as line_state,
        symmetry_line_rate as symmetry_line_rate,
        LineZeros as LineZeros,
        symmetry_line_zeros as symmetry_line_zeros,
        symmetry_line_fold as symmetry_line_fold,
        TriangleEquilibria as TriangleEquilibria,
        triangle_equilibria as triangle_equilibria,
        to_cartesian as to_cartesian,
        from_cartesian as from_cartesian,
    )
    from ._separatrix import (
        SeparatrixBasin as SeparatrixBasin,
        uniform_basin_separatrices as uniform_basin_separatrices,
    )
    from ._transients import (
        dwell_time as dwell_time,
        SaddleTransient as SaddleTransient,
        saddle_transient as saddle_transient,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, EXPORTS)
