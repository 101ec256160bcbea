"""Inference layer: bead-count data, the likelihood of end counts, calibration."""

from typing import TYPE_CHECKING

from .._core import lazy_exports


EXPORTS = {  # module -> names; granjax.inference re-exports them all
    "._data": ("STARTS", "REQUIRED_COLUMNS", "OPTIONAL_COLUMNS", "DataError", "CountsDataset", "load_counts", "write_counts",),
    "._fit": ("DRIVE_PARAMETERS", "TIME_PARAMETERS", "flux_parameter_names", "unfittable_note", "parameter_names", "law_with", "negative_log_likelihood", "FitResult", "default_free", "build_problem", "Evaluator", "fit", "fit_topology", "run_log_likelihoods", "run_scores", "robust_covariance", "run_influence", "influential_runs", "run_shifts", "INFLUENCE_NOTE", "to_internal", "coordinate_name",),
    "._comparison": ("K_WARN", "Elpd", "fit_generalized_pareto", "psis_log_weights", "psis_loo", "waic", "compare",),
    "._design": ("TARGETS", "Design", "design_runs", "run_information", "problem_with_runs", "greedy_runs", "cross_fitted_sd",),
    "._posterior": ("MAX_R_HAT", "MIN_ESS_PER_CHAIN", "Prior", "default_prior", "Posterior", "PosteriorCheckError", "sample_posterior", "run_nuts", "split_r_hat", "effective_sample_size", "check_diagnostics", "derived_draws", "pointwise_log_likelihood", "summarize",),
    "._likelihood": ("line_equilibria", "RunLaw", "run_law", "run_log_likelihood", "clustered_start_fullest_box",),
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
        Evaluator as Evaluator,
        fit as fit,
        fit_topology as fit_topology,
        run_log_likelihoods as run_log_likelihoods,
        run_scores as run_scores,
        robust_covariance as robust_covariance,
        run_influence as run_influence,
        influential_runs as influential_runs,
        run_shifts as run_shifts,
        INFLUENCE_NOTE as INFLUENCE_NOTE,
        to_internal as to_internal,
        coordinate_name as coordinate_name,
    )
    from ._comparison import (
        K_WARN as K_WARN,
        Elpd as Elpd,
        fit_generalized_pareto as fit_generalized_pareto,
        psis_log_weights as psis_log_weights,
        psis_loo as psis_loo,
        waic as waic,
        compare as compare,
    )
    from ._design import (
        TARGETS as TARGETS,
        Design as Design,
        design_runs as design_runs,
        run_information as run_information,
        problem_with_runs as problem_with_runs,
        greedy_runs as greedy_runs,
        cross_fitted_sd as cross_fitted_sd,
    )
    from ._posterior import (
        MAX_R_HAT as MAX_R_HAT,
        MIN_ESS_PER_CHAIN as MIN_ESS_PER_CHAIN,
        run_nuts as run_nuts,
        split_r_hat as split_r_hat,
        effective_sample_size as effective_sample_size,
        check_diagnostics as check_diagnostics,
        Prior as Prior,
        default_prior as default_prior,
        Posterior as Posterior,
        PosteriorCheckError as PosteriorCheckError,
        sample_posterior as sample_posterior,
        derived_draws as derived_draws,
        pointwise_log_likelihood as pointwise_log_likelihood,
        summarize as summarize,
    )
    from ._likelihood import (
        line_equilibria as line_equilibria,
        RunLaw as RunLaw,
        run_law as run_law,
        run_log_likelihood as run_log_likelihood,
        clustered_start_fullest_box as clustered_start_fullest_box,
    )
    from ._reaction import (
        ReactionLine as ReactionLine,
        Channels as Channels,
        line_of as line_of,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, EXPORTS)
