"""Stochastic layer (finite P): exact jump process, master equation, Langevin SDE, protocols, switching."""

from typing import TYPE_CHECKING

from .._core import lazy_exports


EXPORTS = {  # module -> names; granjax.stochastic re-exports them all
    "._jump": ("hop_rates", "JumpPath", "simulate_jump", "simulate_runs",),
    "._langevin": ("LangevinPath", "simulate_langevin",),
    "._linear_noise": ("noise_matrix", "linear_noise_covariance", "linear_noise_moments", "linear_noise_step",
                       "mean_offset_step",),
    "._master": ("MAX_STATES", "state_space", "MasterEquation", "evolve", "product_form_stationary", "master_stationary",),
    "._protocols": ("STARTS", "start_counts", "constant_schedule", "function_schedule", "ramp_schedule", "spin_down_schedule", "experiment",),
    "._switching": ("is_clustered", "switching_probability", "mean_first_passage_time", "escape_rate", "apparent_transition", "apparent_ratio", "switched_fraction",),
}

if TYPE_CHECKING:
    from ._jump import (
        hop_rates as hop_rates,
        JumpPath as JumpPath,
        simulate_jump as simulate_jump,
        simulate_runs as simulate_runs,
    )
    from ._langevin import (
        LangevinPath as LangevinPath,
        simulate_langevin as simulate_langevin,
    )
    from ._linear_noise import (
        noise_matrix as noise_matrix,
        linear_noise_covariance as linear_noise_covariance,
        linear_noise_moments as linear_noise_moments,
        linear_noise_step as linear_noise_step,
        mean_offset_step as mean_offset_step,
    )
    from ._master import (
        MAX_STATES as MAX_STATES,
        state_space as state_space,
        MasterEquation as MasterEquation,
        evolve as evolve,
        product_form_stationary as product_form_stationary,
        master_stationary as master_stationary,
    )
    from ._protocols import (
        STARTS as STARTS,
        start_counts as start_counts,
        constant_schedule as constant_schedule,
        function_schedule as function_schedule,
        ramp_schedule as ramp_schedule,
        spin_down_schedule as spin_down_schedule,
        experiment as experiment,
    )
    from ._switching import (
        is_clustered as is_clustered,
        switching_probability as switching_probability,
        mean_first_passage_time as mean_first_passage_time,
        escape_rate as escape_rate,
        apparent_transition as apparent_transition,
        apparent_ratio as apparent_ratio,
        switched_fraction as switched_fraction,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, EXPORTS)
