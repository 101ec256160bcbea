"""granjax.model: flux laws, wall graphs and their symmetries, the drive (B from shaker settings), the model.

A public namespace: every name here is part of granjax's API. Imported lazily."""

from typing import TYPE_CHECKING

from ._core import lazy_exports


_EXPORTS = {
    "._model": ("STANDARD_GRAVITY", "B_from_experiment", "FrequencyMap", "AbstractFlux", "EggersFlux", "PowerFlux", "flux_derivative", "GranularModel", "STARTS", "mass_residual", "tangent_basis", "tangent_jacobian", "automorphisms", "subset_orbits", "orbit_states", "equal_walls", "TOPOLOGIES", "Topology",),
}

if TYPE_CHECKING:
    from ._model import (
        STANDARD_GRAVITY as STANDARD_GRAVITY,
        B_from_experiment as B_from_experiment,
        FrequencyMap as FrequencyMap,
        AbstractFlux as AbstractFlux,
        EggersFlux as EggersFlux,
        PowerFlux as PowerFlux,
        flux_derivative as flux_derivative,
        GranularModel as GranularModel,
        STARTS as STARTS,
        mass_residual as mass_residual,
        tangent_basis as tangent_basis,
        tangent_jacobian as tangent_jacobian,
        automorphisms as automorphisms,
        subset_orbits as subset_orbits,
        orbit_states as orbit_states,
        equal_walls as equal_walls,
        TOPOLOGIES as TOPOLOGIES,
        Topology as Topology,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, _EXPORTS)
