"""granjax: the flux model of vibrated granular gas in N connected compartments, in JAX.

granjax computes in float64 and never switches JAX's precision itself: call
``jax.config.update("jax_enable_x64", True)`` before creating arrays. Entry points
check it and raise a `TypeError` naming the argument otherwise.

The top level holds the model, the flux laws, the topology, the B maps, the main verbs
and their result types, and load/fit. Everything else is in a namespace:
`granjax.model`, `granjax.dynamics`, `granjax.bifurcation`, `granjax.phase_plane` (N = 3),
`granjax.stochastic` (finite P), `granjax.inference` and `granjax.plots` (matplotlib).

Public API conventions: a function of a state at a load parameter takes
`(model, B, n, ...)` in that order; settings are keyword-only.

Names are imported on first use (PEP 562), so that ``import granjax`` and each
command-line action load only the libraries they use.
"""

from importlib.metadata import PackageNotFoundError, version as _version
from typing import TYPE_CHECKING

from ._core import lazy_exports


try:
    __version__ = _version("granjax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

_EXPORTS = {
    "._model": ("GranularModel", "Topology", "AbstractFlux", "EggersFlux", "PowerFlux", "FrequencyMap", "B_from_experiment",),
    "._dynamics": ("equilibrium", "Equilibrium", "stability", "Stability", "settle", "Settled", "trajectory", "sweep", "initial_state", "ramp", "Ramp",),
    "._bifurcation": ("continuation", "ContinuationSettings", "Branch", "bifurcation_diagram", "Diagram", "locate_fold", "Fold", "bifurcation_B", "single_peak_fold",),
    "._stochastic": ("simulate_runs",),
    "._inference": ("load_counts", "CountsDataset", "DataError", "fit", "FitResult",),
    ".model": ("model",),
    ".dynamics": ("dynamics",),
    ".bifurcation": ("bifurcation",),
    ".phase_plane": ("phase_plane",),
    ".stochastic": ("stochastic",),
    ".inference": ("inference",),
    ".plots": ("plots",),
}

if TYPE_CHECKING:
    from ._model import (
        GranularModel as GranularModel,
        Topology as Topology,
        AbstractFlux as AbstractFlux,
        EggersFlux as EggersFlux,
        PowerFlux as PowerFlux,
        FrequencyMap as FrequencyMap,
        B_from_experiment as B_from_experiment,
    )
    from ._dynamics import (
        equilibrium as equilibrium,
        Equilibrium as Equilibrium,
        stability as stability,
        Stability as Stability,
        settle as settle,
        Settled as Settled,
        trajectory as trajectory,
        sweep as sweep,
        initial_state as initial_state,
        ramp as ramp,
        Ramp as Ramp,
    )
    from ._bifurcation import (
        continuation as continuation,
        ContinuationSettings as ContinuationSettings,
        Branch as Branch,
        bifurcation_diagram as bifurcation_diagram,
        Diagram as Diagram,
        locate_fold as locate_fold,
        Fold as Fold,
        bifurcation_B as bifurcation_B,
        single_peak_fold as single_peak_fold,
    )
    from ._stochastic import (
        simulate_runs as simulate_runs,
    )
    from ._inference import (
        load_counts as load_counts,
        CountsDataset as CountsDataset,
        DataError as DataError,
        fit as fit,
        FitResult as FitResult,
    )
    from . import model as model, dynamics as dynamics, bifurcation as bifurcation, phase_plane as phase_plane, stochastic as stochastic, inference as inference, plots as plots
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, _EXPORTS)
