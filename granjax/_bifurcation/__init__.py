"""Bifurcation layer: continuation, fold and branch-point detection, diagrams, sensitivities."""

from typing import TYPE_CHECKING

from .._core import lazy_exports


EXPORTS = {  # module -> names; granjax.bifurcation re-exports them all
    "._continuation": ("ContinuationSettings", "Branch", "continuation", "correct",),
    "._detection": ("Fold", "locate_fold", "sigma_min", "SpecialPoints", "detect_special_points",),
    "._diagram": ("Family", "Diagram", "bifurcation_diagram",),
    "._sensitivity": ("bifurcation_B", "single_peak_fold", "fold_curve", "power_fold_sensitivity",),
}

if TYPE_CHECKING:
    from ._continuation import (
        ContinuationSettings as ContinuationSettings,
        Branch as Branch,
        continuation as continuation,
        correct as correct,
    )
    from ._detection import (
        Fold as Fold,
        locate_fold as locate_fold,
        sigma_min as sigma_min,
        SpecialPoints as SpecialPoints,
        detect_special_points as detect_special_points,
    )
    from ._diagram import (
        Family as Family,
        Diagram as Diagram,
        bifurcation_diagram as bifurcation_diagram,
    )
    from ._sensitivity import (
        bifurcation_B as bifurcation_B,
        single_peak_fold as single_peak_fold,
        fold_curve as fold_curve,
        power_fold_sensitivity as power_fold_sensitivity,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, EXPORTS)
