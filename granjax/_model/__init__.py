"""Model layer: flux laws, wall graphs and their symmetries, the drive (B from the shaker), the model."""

from typing import TYPE_CHECKING

from .._core import lazy_exports


EXPORTS = {  # module -> names; granjax.model re-exports them all
    "._drive": ("STANDARD_GRAVITY", "B_from_experiment", "FrequencyMap",),
    "._flux": ("AbstractFlux", "EggersFlux", "PowerFlux", "flux_derivative",),
    "._model": ("GranularModel", "mass_residual", "tangent_basis", "tangent_jacobian",),
    "._starts": ("STARTS",),
    "._symmetry": ("automorphisms", "subset_orbits", "orbit_states", "equal_walls", "line_is_invariant",),
    "._topology": ("TOPOLOGIES", "Topology",),
}

if TYPE_CHECKING:
    from ._drive import (
        STANDARD_GRAVITY as STANDARD_GRAVITY,
        B_from_experiment as B_from_experiment,
        FrequencyMap as FrequencyMap,
    )
    from ._flux import (
        AbstractFlux as AbstractFlux,
        EggersFlux as EggersFlux,
        PowerFlux as PowerFlux,
        flux_derivative as flux_derivative,
    )
    from ._model import (
        GranularModel as GranularModel,
        mass_residual as mass_residual,
        tangent_basis as tangent_basis,
        tangent_jacobian as tangent_jacobian,
    )
    from ._starts import (
        STARTS as STARTS,
    )
    from ._symmetry import (
        automorphisms as automorphisms,
        subset_orbits as subset_orbits,
        orbit_states as orbit_states,
        equal_walls as equal_walls,
        line_is_invariant as line_is_invariant,
    )
    from ._topology import (
        TOPOLOGIES as TOPOLOGIES,
        Topology as Topology,
    )
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, EXPORTS)
