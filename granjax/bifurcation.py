"""granjax.bifurcation: continuation, folds and branch points, complete diagrams, sensitivities of B_sn and B_bif.

A public namespace: every name here is part of granjax's API. Imported lazily."""

from typing import TYPE_CHECKING

from ._core import lazy_exports


_EXPORTS = {
    "._bifurcation": ("ContinuationSettings", "Branch", "continuation", "correct", "Fold", "locate_fold", "sigma_min", "SpecialPoints", "detect_special_points", "Family", "Diagram", "bifurcation_diagram", "bifurcation_B", "single_peak_fold", "fold_curve", "power_fold_sensitivity",),
}

if TYPE_CHECKING:
    from ._bifurcation import (
        ContinuationSettings as ContinuationSettings,
        Branch as Branch,
        continuation as continuation,
        correct as correct,
        Fold as Fold,
        locate_fold as locate_fold,
        sigma_min as sigma_min,
        SpecialPoints as SpecialPoints,
        detect_special_points as detect_special_points,
        Family as Family,
        Diagram as Diagram,
        bifurcation_diagram as bifurcation_diagram,
        bifurcation_B as bifurcation_B,
        single_peak_fold as single_peak_fold,
        fold_curve as fold_curve,
        power_fold_sensitivity as power_fold_sensitivity,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, _EXPORTS)
