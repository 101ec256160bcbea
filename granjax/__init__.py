"""granjax: the flux model of vibrated granular gas in N connected compartments, in JAX.

granjax computes in float64 and never switches JAX's precision itself: call
``jax.config.update("jax_enable_x64", True)`` before creating arrays. Entry points
check it and raise a `TypeError` naming the argument otherwise.

The public names below are imported on first use (PEP 562), so that ``import granjax``
and each command-line action load only the modules they need (diffrax, optax and
scipy are not imported by, e.g., ``granjax bifurcation``).
"""

import importlib as _importlib
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("granjax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

# module -> the public names it provides.
_EXPORTS = {
    "_drive": ("B_from_experiment", "FrequencyMap"),
    "_equilibria": ("Equilibrium", "Stability", "equilibrium", "stability", "stability_label"),
    "_flux": ("AbstractFlux", "EggersFlux", "PowerFlux", "flux_derivative"),
    "_model": ("GranularModel", "mass_residual", "tangent_basis", "tangent_jacobian"),
    "_topology": ("Topology",),
    "_integrate": ("STATUS_NAMES", "Settled", "settle", "trajectory"),
    "_lanes": ("default_lanes", "settle_many"),
    "_sweep": ("STARTS", "default_chunk_size", "initial_state", "largest_fraction", "sweep"),
    "_basins": (
        "BasinMap", "RayBasin", "basin_fractions_monte_carlo", "basin_map",
        "classify_attractor", "uniform_basin_rays",
    ),
    "_separatrix": ("SeparatrixBasin", "uniform_basin_separatrices"),
    "_phase_plane": (
        "LineZeros", "TriangleEquilibria", "line_state", "symmetry_line_fold",
        "symmetry_line_rate", "symmetry_line_zeros", "triangle_equilibria",
    ),
    "_ramp": ("Ramp", "first_crossing", "ramp"),
    "_transients": ("SaddleTransient", "dwell_time", "saddle_transient"),
    "_bifurcations": ("Fold", "SpecialPoints", "detect_special_points", "locate_fold", "sigma_min"),
    "_continuation": ("Branch", "ContinuationSettings", "continuation"),
    "_diagram": ("Diagram", "Family", "bifurcation_diagram"),
    "_sensitivity": ("bifurcation_B", "fold_curve", "single_peak_fold"),
    "_symmetry": ("automorphisms", "subset_orbits"),
    "_data": ("CountsDataset", "DataError", "load_counts", "write_counts"),
    "_jump": ("JumpPath", "hop_rates", "simulate_jump", "simulate_runs"),
    "_langevin": ("LangevinPath", "simulate_langevin"),
    "_master": (
        "MasterEquation", "evolve", "master_stationary", "product_form_stationary",
        "state_space",
    ),
    "_protocols": (
        "experiment", "function_schedule", "ramp_schedule", "spin_down_schedule",
        "start_counts",
    ),
    "_switching": (
        "apparent_ratio", "apparent_transition", "escape_rate", "is_clustered",
        "mean_first_passage_time", "switched_fraction", "switching_probability",
    ),
    "_fit": ("FitResult", "fit", "negative_log_likelihood"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'granjax' has no attribute {name!r}")
    value = getattr(_importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
