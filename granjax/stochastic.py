"""granjax.stochastic: finite P — the exact jump process, master equation, Langevin SDE, shaking protocols, switching.

A public namespace: every name here is part of granjax's API. Imported lazily."""

from typing import TYPE_CHECKING

from ._core import lazy_exports


_EXPORTS = {
    "._stochastic": ("hop_rates", "JumpPath", "simulate_jump", "simulate_runs", "LangevinPath", "simulate_langevin", "MAX_STATES", "state_space", "MasterEquation", "evolve", "product_form_stationary", "master_stationary", "STARTS", "start_counts", "constant_schedule", "function_schedule", "ramp_schedule", "spin_down_schedule", "experiment", "is_clustered", "switching_probability", "mean_first_passage_time", "escape_rate", "apparent_transition", "apparent_ratio", "switched_fraction",),
}

if TYPE_CHECKING:
    from ._stochastic import (
        hop_rates as hop_rates,
        JumpPath as JumpPath,
        simulate_jump as simulate_jump,
        simulate_runs as simulate_runs,
        LangevinPath as LangevinPath,
        simulate_langevin as simulate_langevin,
        MAX_STATES as MAX_STATES,
        state_space as state_space,
        MasterEquation as MasterEquation,
        evolve as evolve,
        product_form_stationary as product_form_stationary,
        master_stationary as master_stationary,
        STARTS as STARTS,
        start_counts as start_counts,
        constant_schedule as constant_schedule,
        function_schedule as function_schedule,
        ramp_schedule as ramp_schedule,
        spin_down_schedule as spin_down_schedule,
        experiment as experiment,
        is_clustered as is_clustered,
        switching_probability as switching_probability,
        mean_first_passage_time as mean_first_passage_time,
        escape_rate as escape_rate,
        apparent_transition as apparent_transition,
        apparent_ratio as apparent_ratio,
        switched_fraction as switched_fraction,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, _EXPORTS)
