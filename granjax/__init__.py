"""granjax: the flux model of vibrated granular gas in N connected compartments, in JAX.

granjax computes in float64 and never switches JAX's precision itself: call
``jax.config.update("jax_enable_x64", True)`` before creating arrays. Entry points
check it and raise a `TypeError` naming the argument otherwise.
"""

from importlib.metadata import PackageNotFoundError, version as _version

from ._drive import B_from_experiment as B_from_experiment, FrequencyMap as FrequencyMap
from ._equilibria import (
    Equilibrium as Equilibrium,
    Stability as Stability,
    equilibrium as equilibrium,
    stability as stability,
    stability_label as stability_label,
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
from ._topology import Topology as Topology


try:
    __version__ = _version("granjax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

from ._integrate import (
    STATUS_NAMES as STATUS_NAMES,
    Settled as Settled,
    settle as settle,
    trajectory as trajectory,
)
from ._lanes import default_lanes as default_lanes, settle_many as settle_many
from ._sweep import (
    STARTS as STARTS,
    default_chunk_size as default_chunk_size,
    initial_state as initial_state,
    largest_fraction as largest_fraction,
    sweep as sweep,
)

# Phase plane, basins, ramps and transients (issue 4).
from ._basins import (
    BasinMap as BasinMap,
    RayBasin as RayBasin,
    basin_fractions_monte_carlo as basin_fractions_monte_carlo,
    basin_map as basin_map,
    classify_attractor as classify_attractor,
    uniform_basin_rays as uniform_basin_rays,
)
from ._separatrix import (
    SeparatrixBasin as SeparatrixBasin,
    uniform_basin_separatrices as uniform_basin_separatrices,
)
from ._phase_plane import (
    LineZeros as LineZeros,
    TriangleEquilibria as TriangleEquilibria,
    line_state as line_state,
    symmetry_line_fold as symmetry_line_fold,
    symmetry_line_rate as symmetry_line_rate,
    symmetry_line_zeros as symmetry_line_zeros,
    triangle_equilibria as triangle_equilibria,
)
from ._ramp import Ramp as Ramp, first_crossing as first_crossing, ramp as ramp
from ._transients import (
    SaddleTransient as SaddleTransient,
    dwell_time as dwell_time,
    saddle_transient as saddle_transient,
)
from ._bifurcations import (
    Fold as Fold,
    SpecialPoints as SpecialPoints,
    detect_special_points as detect_special_points,
    locate_fold as locate_fold,
    sigma_min as sigma_min,
)
from ._continuation import (
    Branch as Branch,
    ContinuationSettings as ContinuationSettings,
    continuation as continuation,
)
from ._diagram import Diagram as Diagram, Family as Family, bifurcation_diagram as bifurcation_diagram
from ._sensitivity import (
    bifurcation_B as bifurcation_B,
    fold_curve as fold_curve,
    single_peak_fold as single_peak_fold,
)
from ._symmetry import automorphisms as automorphisms, subset_orbits as subset_orbits

# Measured bead counts: CSV loader, validator and jit-friendly dataset (calibration data layer).
from ._data import (
    CountsDataset as CountsDataset,
    DataError as DataError,
    load_counts as load_counts,
    write_counts as write_counts,
)

# Finite-P stochastic dynamics (issue 5): exact jump process, master equation, Langevin SDE,
# experimental protocols and switching statistics.
from ._jump import JumpPath as JumpPath, hop_rates as hop_rates, simulate_jump as simulate_jump, simulate_runs as simulate_runs
from ._langevin import LangevinPath as LangevinPath, simulate_langevin as simulate_langevin
from ._master import (
    MasterEquation as MasterEquation,
    evolve as evolve,
    master_stationary as master_stationary,
    product_form_stationary as product_form_stationary,
    state_space as state_space,
)
from ._protocols import (
    experiment as experiment,
    function_schedule as function_schedule,
    ramp_schedule as ramp_schedule,
    spin_down_schedule as spin_down_schedule,
    start_counts as start_counts,
)
from ._switching import (
    apparent_ratio as apparent_ratio,
    apparent_transition as apparent_transition,
    escape_rate as escape_rate,
    is_clustered as is_clustered,
    mean_first_passage_time as mean_first_passage_time,
    switched_fraction as switched_fraction,
    switching_probability as switching_probability,
)

from ._fit import FitResult as FitResult, fit as fit, negative_log_likelihood as negative_log_likelihood
