"""Dynamics layer: equilibria and their stability (also on a symmetry line), integration to the
attractor, sweeps, ramps."""

from typing import TYPE_CHECKING

from .._core import lazy_exports


EXPORTS = {  # module -> names; granjax.dynamics re-exports them all
    "._equilibria": ("Equilibrium", "equilibrium", "Stability", "stability", "stability_label",),
    "._integrate": ("DEFAULT_T_MAX", "STATUS_NAMES", "Settled", "settle", "trajectory",),
    "._lanes": ("default_lanes", "settle_many",),
    "._line_roots": ("LineRoots", "line_roots",),
    "._ramp": ("Ramp", "first_crossing", "ramp", "default_direction", "default_ramp_threshold",),
    "._sweep": ("STARTS", "initial_state", "default_chunk_size", "sweep", "largest_fraction",),
}

if TYPE_CHECKING:
    from ._equilibria import (
        Equilibrium as Equilibrium,
        equilibrium as equilibrium,
        Stability as Stability,
        stability as stability,
        stability_label as stability_label,
    )
    from ._integrate import (
        DEFAULT_T_MAX as DEFAULT_T_MAX,
        STATUS_NAMES as STATUS_NAMES,
        Settled as Settled,
        settle as settle,
        trajectory as trajectory,
    )
    from ._lanes import (
        default_lanes as default_lanes,
        settle_many as settle_many,
    )
    from ._line_roots import (
        LineRoots as LineRoots,
        line_roots as line_roots,
    )
    from ._ramp import (
        Ramp as Ramp,
        first_crossing as first_crossing,
        ramp as ramp,
        default_direction as default_direction,
        default_ramp_threshold as default_ramp_threshold,
    )
    from ._sweep import (
        STARTS as STARTS,
        initial_state as initial_state,
        default_chunk_size as default_chunk_size,
        sweep as sweep,
        largest_fraction as largest_fraction,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, EXPORTS)
