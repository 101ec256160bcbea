"""Inference layer: bead-count data, the likelihood of end counts, calibration."""

from typing import TYPE_CHECKING

from .._core import lazy_exports


EXPORTS = {  # module -> names; granjax.inference re-exports them all
    "._data": ("STARTS", "REQUIRED_COLUMNS", "OPTIONAL_COLUMNS", "DataError", "CountsDataset", "load_counts", "write_counts",),
    "._fit": ("DRIVE_PARAMETERS", "TIME_PARAMETERS", "flux_parameter_names", "unfittable_note", "parameter_names", "law_with", "negative_log_likelihood", "FitResult", "default_free", "build_problem", "fit", "fit_topology",),
    "._likelihood": ("line_equilibria", "run_log_likelihood",),
    "._reaction": ("ReactionLine", "Channels", "line_of",),
}

if TYPE_CHECKING:
    from ._data import (
        STARTS as STARTS,
        REQUIRED_COLUMNS as REQUIRED_COLUMNS,
        OPTIONAL_COLUMNS as OPTIONAL_COLUMNS,
        DataError as DataError,
        CountsDataset as CountsDataset,
        load_counts as load_counts,
        write_counts as write_counts,
    )
    from ._fit import (
        DRIVE_PARAMETERS as DRIVE_PARAMETERS,
        TIME_PARAMETERS as TIME_PARAMETERS,
        flux_parameter_names as flux_parameter_names,
        unfittable_note as unfittable_note,
        parameter_names as parameter_names,
        law_with as law_with,
        negative_log_likelihood as negative_log_likelihood,
        FitResult as FitResult,
        default_free as default_free,
        build_problem as build_problem,
        fit as fit,
        fit_topology as fit_topology,
    )
    from ._likelihood import (
        line_equilibria as line_equilibria,
        run_log_likelihood as run_log_likelihood,
    )
    from ._reaction import (
        ReactionLine as ReactionLine,
        Channels as Channels,
        line_of as line_of,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, EXPORTS)
