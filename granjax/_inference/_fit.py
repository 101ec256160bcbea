r"""Calibration: maximum likelihood fit of the drive map and flux shape to end counts.

Unconstrained coordinates (what the optimiser moves): log κ, γ, the flux law's shape
parameters (α, β for the power family $F = A n^\alpha e^{-N^2 B n^\beta}$, or the scalar
float fields of a user's `AbstractFlux`), log A (the flux rate, 1/s) and sqrt(t_off)
(spin-down time, s). B = κ / f^γ with f in Hz.

One compiled function does all the work: the likelihood's value and forward-mode
gradient, vmapped over a fixed batch of parameter vectors (`Evaluator`). Every stage
feeds it batches of that size, so it compiles once: optax Adam over all starts side by
side (the explorer), then a damped Newton finish on all starts in lockstep
(Levenberg–Marquardt steps; the Hessian from central differences of the exact gradient
at the first iterate, then BFGS updates), the covariance from the difference Hessian at
the optimum, and profile-likelihood intervals for κ and β (quadratic pins re-optimised
by the same Newton, started from the Hessian's conditional optimum). The same program
also returns each run's score, from which the robust (sandwich) covariance
$H^{-1} J H^{-1}$, $J = \frac{n}{n-p}\sum_i s_i s_i^T$, is formed (`robust_covariance`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._core import check_tolerance, compiled, first_crossing, pad_rows, refuse_derivatives, require_x64, round_up
from .._model import AbstractFlux, GranularModel, PowerFlux, Topology, equal_walls
from ._likelihood import log_counts_under, run_law
from ._reaction import Channels


DRIVE_PARAMETERS = ("kappa", "gamma")
TIME_PARAMETERS = ("rate", "spin_down")
LOG_SCALED = {"kappa", "rate"}
# The spin-down time is fitted as its square root: its best value is often 0 (a fast
# stop barely moves the counts), which a logarithm would chase to -infinity forever; in
# sqrt(t_off) that boundary is an ordinary stationary point at 0.
SQRT_SCALED = {"spin_down"}
DEFAULTS = {"kappa": None, "gamma": 2.0, "rate": 1.0, "spin_down": 0.5}
UNITS = {"kappa": "Hz^gamma", "gamma": "", "rate": "1/s", "spin_down": "s"}


def _float_like(field) -> bool:
    # The annotation, a type or (under `from __future__ import annotations`) a string.
    text = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", str(field.type))
    return "float" in text or "Array" in text


def _law_fields(law):
    """(parameters, skipped): the law's scalar float fields (ints too where annotated float
    or Array), except `A`; and its other numeric fields, which cannot be fitted."""
    if not isinstance(law, AbstractFlux):
        raise TypeError(f"fit(flux=...) needs a granjax.AbstractFlux (an equinox Module with __call__(n, B, N)), "
                        f"got {type(law).__name__}")
    names, skipped = [], []
    for field in dataclasses.fields(law):
        if field.name == "A":
            continue
        value = getattr(law, field.name)
        numeric = not isinstance(value, bool) and (isinstance(value, (int, float)) or eqx.is_array(value))
        if not numeric:
            continue  # strings, callables, ...: not parameters
        integer = isinstance(value, int) or (eqx.is_array(value) and not eqx.is_inexact_array(value))
        if field.metadata.get("static", False) or (integer and not _float_like(field)):
            skipped.append(f"{field.name} ({'static' if field.metadata.get('static', False) else 'integer'})")
            continue
        if np.ndim(value) != 0:
            raise ValueError(f"fit(flux={type(law).__name__}(...)): field {field.name!r} has shape "
                             f"{np.shape(value)}; only scalar float fields can be fitted")
        if field.name in DRIVE_PARAMETERS + TIME_PARAMETERS:
            raise ValueError(f"fit(flux={type(law).__name__}(...)): field {field.name!r} clashes with the fit's "
                             f"own parameter of that name; rename it")
        names.append(field.name)
    return tuple(names), tuple(skipped)


def flux_parameter_names(law) -> tuple[str, ...]:
    """The fittable parameters of a flux law: its scalar float fields (and int-valued ones
    annotated float), in declaration order, except `A` (the overall rate, which the fit
    carries as `rate`)."""
    return _law_fields(law)[0]


def unfittable_note(law) -> str:
    """For error messages: the law's numeric fields that are not parameters, if any."""
    skipped = _law_fields(law)[1]
    return (f" ({type(law).__name__}'s fields {', '.join(skipped)} are not fittable: a parameter must be a "
            f"scalar float field)") if skipped else ""


def _unknown_parameter_error(kind, unknown, law, names):
    return ValueError(f"unknown parameter(s) {unknown} in {kind}=...; with flux {type(law).__name__} "
                      f"choose from {', '.join(names)}.{unfittable_note(law)}")


# The fit's parameters with the default law, the power family (`parameter_names(PowerFlux())`).
PARAMETERS = DRIVE_PARAMETERS + ("alpha", "beta") + TIME_PARAMETERS


def parameter_names(law=None) -> tuple[str, ...]:
    """All parameters of a fit with this flux law (default: the power family)."""
    if law is None:
        return PARAMETERS
    return DRIVE_PARAMETERS + flux_parameter_names(law) + TIME_PARAMETERS


def law_with(law, values: dict):
    """`law` with the fields named in `values` set to those values (float64 arrays)."""
    if not values:
        return law
    names = tuple(values)
    return eqx.tree_at(lambda m: tuple(getattr(m, n) for n in names), law,
                       tuple(jnp.asarray(values[n], dtype=jnp.float64) for n in names))


def _shape_law(law):
    """The law at unit rate: a field `A` is set to 1 (the fit's `rate` is the time scale)."""
    if any(f.name == "A" for f in dataclasses.fields(law)):
        return law_with(law, {"A": 1.0})
    return law


def coordinate_name(name) -> str:
    """The fit's coordinate for a parameter: "log kappa", "sqrt spin_down", "beta", ..."""
    return f"log {name}" if name in LOG_SCALED else (f"sqrt {name}" if name in SQRT_SCALED else name)


def to_internal(name, value):
    """A parameter's physical value in the fit's coordinates (log for `LOG_SCALED`, sqrt
    for `SQRT_SCALED`, itself otherwise)."""
    if name in LOG_SCALED:
        return float(np.log(value))
    return float(np.sqrt(value)) if name in SQRT_SCALED else float(value)


def _to_physical(name, value):
    if name in LOG_SCALED:
        return jnp.exp(value)
    return value**2 if name in SQRT_SCALED else value


def _physical_stderr(name, internal, se):
    """Standard error in physical units from the internal one: the delta method for
    logarithms (value × se); for u = sqrt(t_off) the exact standard deviation of u² for
    Gaussian u, sqrt(4 u² se² + 2 se⁴), which stays honest at the boundary u = 0."""
    if name in LOG_SCALED:
        return float(np.exp(internal)) * se
    if name in SQRT_SCALED:
        return float(np.sqrt(4 * internal**2 * se**2 + 2 * se**4))
    return se


class Problem(eqx.Module):
    """The data as arrays, the flux law (its shape, at unit rate) and which parameters
    are free (static)."""

    frequency_hz: jax.Array
    counts: jax.Array
    clustered: jax.Array
    start_box: jax.Array  # 0-based box of a clustered start, -1 unknown
    shake_time_s: jax.Array
    fixed: jax.Array  # internal values of all parameters (order `names`); free ones are overwritten
    # Runs under the same conditions (frequency, start, shaking time, beads) share the
    # law of their end state (`run_law`), computed once: one representative run per
    # condition, and each run's condition.
    condition_run: jax.Array
    run_condition: jax.Array
    flux: AbstractFlux
    topology: Topology
    channels: Channels
    names: tuple[str, ...] = eqx.field(static=True)
    free: tuple[str, ...] = eqx.field(static=True)
    use_spin_down: bool = eqx.field(static=True)
    langer: bool = eqx.field(static=True, default=True)
    clustered_timing: bool = eqx.field(static=True, default=False)

    @property
    def n_boxes(self) -> int:
        return self.topology.n_boxes

    @property
    def flux_names(self):
        return self.names[len(DRIVE_PARAMETERS):len(self.names) - len(TIME_PARAMETERS)]

    def parameters(self, theta):
        values = dict(zip(self.names, self.fixed))
        for name, v in zip(self.free, theta):
            values[name] = v
        return {name: _to_physical(name, values[name]) for name in self.names}

    def model(self, p):
        """The `GranularModel` (at unit rate) with the flux parameters of `p`."""
        law = law_with(self.flux, {n: p[n] for n in self.flux_names})
        return GranularModel(self.topology, law)


def run_log_likelihoods(theta, problem: Problem):
    """log p(counts_i | θ) of each run i (shape (runs,)); θ as in `negative_log_likelihood`.
    Plain JAX (no custom derivative rule): differentiate it in forward mode
    (`jax.jacfwd`), as the loops inside need."""
    p = problem.parameters(theta)
    model = problem.model(p)
    B = p["kappa"] / problem.frequency_hz ** p["gamma"]
    A_T = p["rate"] * problem.shake_time_s
    A_t_off = p["rate"] * p["spin_down"]
    rep = problem.condition_run
    beads = jnp.sum(problem.counts[rep], axis=1).astype(jnp.float64)
    laws = jax.vmap(
        lambda P, b, c, at: run_law(model, problem.channels, P, b, c, at, A_t_off, p["gamma"],
                                    use_spin_down=problem.use_spin_down, langer=problem.langer,
                                    escape_drain=problem.clustered_timing, kept_lag=problem.clustered_timing,
                                    passage_on_drain=problem.clustered_timing)
    )(beads, B[rep], problem.clustered[rep], A_T[rep])
    per_run = jax.vmap(lambda law, m, k: log_counts_under(law, model, problem.channels, m, k))(
        jax.tree_util.tree_map(lambda x: x[problem.run_condition], laws), problem.counts, problem.start_box)
    return per_run


def _negative_log_likelihood(theta, problem: Problem):
    return -jnp.sum(run_log_likelihoods(theta, problem))


# Few parameters, many loops inside (bisections, RK4 with a data-dependent step count):
# the gradient is computed in forward mode (one JVP per parameter), which compiles far
# faster than reverse mode through those loops and supports their dynamic trip counts.
def negative_log_likelihood(theta, problem: Problem):
    """−Σ log p(counts_i | θ) over the runs (see `granjax.inference`); θ are the free
    coordinates of `problem` (log κ, β, log A and sqrt t_off by default).

    Differentiable in `theta` (reverse mode through forward-mode tangents, which compile
    much faster here). A derivative with respect to the problem (the counts, the
    frequencies or a flux law's fields) is refused with a `ValueError`: to vary a law's
    field, free it (`fit(..., free=...)`) so that it becomes a coordinate of `theta`.
    """
    problem = refuse_derivatives(problem, PROBLEM_NOT_DIFFERENTIABLE)
    return _negative_log_likelihood_theta(theta, problem)


PROBLEM_NOT_DIFFERENTIABLE = (
    "negative_log_likelihood is differentiable in theta only; a derivative with respect to "
    "the problem (data or flux-law fields) was asked for: free the parameter in the fit "
    "instead (fit(..., free=...)).")


@jax.custom_vjp
def _negative_log_likelihood_theta(theta, problem: Problem):
    return _negative_log_likelihood(theta, problem)


def _nll_forward(theta, problem):
    value, gradient = _value_and_forward_gradient(theta, problem)
    return value, (gradient, problem)


def _value_and_forward_gradient(theta, problem):
    values, scores = run_scores(theta, problem)
    return -jnp.sum(values), -jnp.sum(scores, axis=0)


def run_scores(theta, problem: Problem):
    """(log p(counts_i | θ) of each run (runs,), its θ-derivatives s_i (runs, p)): one
    forward-mode JVP per coordinate of θ. The scores sum to minus the gradient of
    `negative_log_likelihood`; their spread over the runs, Σ_i s_i s_iᵀ, is the middle of
    the fit's robust (sandwich) covariance (`robust_covariance`)."""
    basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
    values, tangents = jax.vmap(lambda v: jax.jvp(lambda t: run_log_likelihoods(t, problem),
                                                  (theta,), (v,)), out_axes=(None, 0))(basis)
    return values, tangents.T


def _nll_backward(residual, cotangent):
    # The problem's cotangent is zero because `negative_log_likelihood` refuses (above)
    # every derivative that would need it.
    gradient, problem = residual
    zeros = jax.tree_util.tree_map(
        lambda x: jnp.zeros_like(x) if eqx.is_inexact_array(x) else None, problem)
    return cotangent * gradient, zeros


_negative_log_likelihood_theta.defvjp(_nll_forward, _nll_backward)


class FitResult(eqx.Module):
    parameters: dict
    stderr: dict  # from the likelihood's curvature (the inverse Hessian)
    covariance: np.ndarray  # internal coordinates of `free`; NaN for non-identifiable parameters
    robust_stderr: dict  # from `robust_covariance` (sandwich): honest where the model is not
    robust_covariance: np.ndarray  # internal coordinates, as `covariance`
    run_influence: np.ndarray  # (runs,) `run_influence`: each run's one-step Cook's distance
    run_shifts: np.ndarray  # (runs, free) `run_shifts`: each parameter's shift, in its standard errors
    free: tuple
    loss: float
    converged: bool
    non_identifiable: tuple
    starts_losses: tuple
    starts_at_optimum: int  # starts that ended within STARTS_AGREE of the best loss
    profile_intervals: dict
    interval_notes: dict  # name -> why an interval is open or missing
    notes: tuple  # what else the fit found worth saying (non-finite curvature, ...)
    iterations: int
    gradient_norm: float
    starts_parameters: tuple  # each start's end point (internal coordinates of `free`)
    flux: AbstractFlux  # the fitted law (its `A`, if it has one, set to the fitted rate)


def default_free(law=None) -> tuple[str, ...]:
    """What `fit` frees by default: κ, the law's shape parameters, the rate and the
    spin-down; for the power family β only (α is tied to κ: equilibria depend on B/α)."""
    shape = ("beta",) if law is None or type(law) is PowerFlux else flux_parameter_names(law)
    return ("kappa",) + shape + TIME_PARAMETERS


def _check_law(law, N, values, shape_names):
    """The law at the start values must have a clustering transition and finite fluxes."""
    where = f"fit(flux={type(law).__name__}(...))"
    law_at = law_with(law, {n: values[n] for n in shape_names})
    n = jnp.linspace(1e-3, 1.0, 64)
    for B in (0.5, 1.0, 2.0):
        F = np.asarray(law_at(n, B, N))
        bad = ~(np.isfinite(F) & (F > 0))
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{where}: F(n={float(n[i]):.3g}, B={B}, N={N}) = {F[i]!r}; a flux law must be "
                             f"finite and positive for 0 < n <= 1")
    B_bif = float(law_at.uniform_instability_B(N))
    if not (np.isfinite(B_bif) and B_bif > 0):
        raise ValueError(f"{where}: at the start values {dict((n, values[n]) for n in shape_names)} F'(1/N) "
                         f"does not change sign for B in [e^-20, e^5] (N={N}): the law has no clustering "
                         f"transition to calibrate")
    return B_bif


FIT_BOXES = range(2, 9)
FIT_TOPOLOGIES = ("pair", "cyclic", "row")


def fit_topology(dataset, topology=None) -> Topology:
    """The wall graph a fit of `dataset` runs on: `topology` (a `Topology`, or a name
    ``pair``/``cyclic``/``row``) or the dataset's ``topology`` column (the ring when
    neither is given; for N = 2 ring, row and pair are one wall). Rings and rows of
    N = 2..8, any wall factors, are supported; a column that contradicts the argument
    is an error."""
    N = dataset.n_boxes
    if N not in FIT_BOXES:
        raise ValueError(f"`fit` supports rings and rows of N = 2..8 boxes; the dataset {dataset.source} has "
                         f"N={N} count columns.")
    name = topology.name if isinstance(topology, Topology) else topology
    if name is not None and name not in FIT_TOPOLOGIES:
        raise ValueError(f"`fit` supports the topologies {', '.join(FIT_TOPOLOGIES)} (rings and rows); got "
                         f"{name!r}.")
    same = (lambda a, b: a == b or (N == 2 and {a, b} <= set(FIT_TOPOLOGIES)))  # noqa: E731
    if name is not None and dataset.topology is not None and not same(name, dataset.topology):
        raise ValueError(f"the dataset {dataset.source} says topology {dataset.topology!r} in its `topology` "
                         f"column, but the fit was asked for {name!r}; drop one of the two.")
    if isinstance(topology, Topology):
        if topology.n_boxes != N:
            raise ValueError(f"the topology has N={topology.n_boxes} boxes but the dataset {dataset.source} has "
                             f"N={N} count columns.")
        return topology
    return Topology.from_name(name or dataset.topology or "cyclic", N)


def build_problem(dataset, *, free=None, fixed=None, use_spin_down=True, default_shake_time_s=60.0,
                  flux=None, topology=None, langer=True, clustered_timing=False) -> Problem:
    """The data of `dataset` as arrays, with the flux law `flux` (default `PowerFlux()`;
    any `AbstractFlux`, whose scalar float fields become parameters, their values the
    start point), the wall graph (`fit_topology`) and the free parameters (default
    `default_free(flux)`). `langer=False` uses the line model's escape rates (no N-1
    dimensional Langer prefactor), for comparison; `clustered_timing=True` reads clustered
    starts with their timing (`run_log_likelihood`'s `escape_drain`, `kept_lag` and
    `passage_on_drain`)."""
    default_shake_time_s = check_tolerance("build_problem", "default_shake_time_s", default_shake_time_s)
    require_x64("fit")
    law = _shape_law(PowerFlux() if flux is None else flux)
    shape_names = flux_parameter_names(law)
    names = DRIVE_PARAMETERS + shape_names + TIME_PARAMETERS
    free = default_free(law) if free is None else tuple(free)
    unknown = [f for f in free if f not in names]
    if unknown:
        raise _unknown_parameter_error("free", unknown, law, names)
    unknown = [f for f in (fixed or {}) if f not in names]
    if unknown:
        raise _unknown_parameter_error("fixed", unknown, law, names)
    if not use_spin_down and "spin_down" in free:
        free = tuple(f for f in free if f != "spin_down")
    topology = fit_topology(dataset, topology)
    values = dict(DEFAULTS)
    values.update({n: float(getattr(law, n)) for n in shape_names})
    values.update(fixed or {})
    B_bif = _check_law(law, dataset.n_boxes, values, shape_names)
    if not equal_walls(topology):
        # The highest wall (largest factor on B) makes the uniform state unstable first
        # (exactly so on a row: a tree's Laplacian has the signs of its wall weights).
        B_bif = B_bif / float(np.max(np.asarray(topology.wall_factors)))
    if values["kappa"] is None:
        values["kappa"] = guess_kappa(dataset, values["gamma"], B_bif)
    shake = np.asarray(dataset.shake_time_s, dtype=float)
    shake = np.where(np.isnan(shake), default_shake_time_s, shake)
    condition_run, run_condition = run_conditions(dataset.frequency_hz, dataset.start_clustered, shake,
                                                  dataset.counts)
    return Problem(
        frequency_hz=jnp.asarray(dataset.frequency_hz, dtype=jnp.float64),
        counts=jnp.asarray(dataset.counts),
        clustered=jnp.asarray(dataset.start_clustered, dtype=bool),
        start_box=jnp.asarray(dataset.start_box, dtype=jnp.int64),
        shake_time_s=jnp.asarray(shake),
        fixed=jnp.asarray([to_internal(k, values[k]) for k in names]),
        condition_run=jnp.asarray(condition_run),
        run_condition=jnp.asarray(run_condition),
        flux=law,
        topology=topology,
        channels=Channels.of(topology),
        names=names,
        free=free,
        use_spin_down=use_spin_down,
        langer=langer,
        clustered_timing=clustered_timing,
    )


def run_conditions(frequency_hz, start_clustered, shake_time_s, counts):
    """(one run per distinct condition, each run's condition): runs agree in a condition
    when their frequency, start, shaking time and bead total are equal."""
    keys = np.stack([np.asarray(frequency_hz, dtype=float), np.asarray(start_clustered, dtype=float),
                     np.asarray(shake_time_s, dtype=float), np.asarray(counts).sum(axis=1).astype(float)], axis=1)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return first.astype(np.int64), inverse.reshape(-1).astype(np.int64)


def guess_kappa(dataset, gamma, B_bif=1.0):
    """κ from the frequency where runs from the uniform start begin to cluster (B ≈ B_bif)."""
    f = np.asarray(dataset.frequency_hz)
    N = dataset.n_boxes
    peak = np.asarray(dataset.counts).max(axis=1) / np.asarray(dataset.counts).sum(axis=1)
    clustered = peak > (1 / N + 1) / 2
    uniform_start = ~np.asarray(dataset.start_clustered, dtype=bool)
    sel = uniform_start if uniform_start.any() else np.ones_like(uniform_start)
    if clustered[sel].any() and (~clustered[sel]).any():
        f_switch = 0.5 * (f[sel][clustered[sel]].max() + f[sel][~clustered[sel]].min())
    else:
        f_switch = float(np.median(f))
    return float(B_bif * f_switch**gamma)


# One compiled program per problem structure and batch (`compiled`: the command line may
# store it as an exported program, so that a repeated `granjax fit` skips tracing it).
@compiled
def _batched_value_and_grad(thetas, problem: Problem):
    """(values (k,), gradients (k, p)) of `negative_log_likelihood` at the rows of `thetas`,
    and each run's score s_i = ∂ log p(counts_i)/∂θ (k, runs, p; `run_scores`: the gradient
    is minus their sum, so the scores cost one more output, not another program)."""
    values, scores = jax.vmap(run_scores, in_axes=(0, None))(thetas, problem)
    return -jnp.sum(values, axis=1), -jnp.sum(scores, axis=1), scores


def host_workers() -> int:
    """The CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


class Evaluator:
    """Value and gradient of the negative log-likelihood for many parameter vectors,
    through one compiled function of a fixed batch size (padded), so that every stage of
    the fit reuses a single compilation. Counts the batched calls it makes.

    A batch of `batch` rows runs as `workers` programs of ceil(batch / workers) rows side
    by side, one host thread each (default: one per CPU core, `host_workers`, on a CPU; 1
    on an accelerator, where a batch costs about one row). Why: XLA
    runs one program of these small operations on one core, whatever its batch (on 2
    cores the shipped ring of 3's 4 rows take 52 ms as one program and 32 ms as two of 2
    rows on two threads); JAX releases the GIL while a program runs. Rows are independent
    lanes, so the split does not change what is computed. The first call runs its first
    program alone, so that compiling happens once, on the caller's thread."""

    def __init__(self, problem: Problem, batch: int, workers: int | None = None):
        self.problem = problem
        if workers is None:
            workers = host_workers() if jax.default_backend() == "cpu" else 1
        workers = int(workers)
        if workers < 1:
            raise ValueError(f"Evaluator(workers={workers}): need at least 1")
        self.workers = min(workers, int(batch))
        self.batch = -(-int(batch) // self.workers)  # rows per program
        self.calls = 0
        self._pool = None

    def _one(self, rows):
        return tuple(np.asarray(a) for a in _batched_value_and_grad(jnp.asarray(rows), self.problem))

    def __call__(self, thetas):
        """(values (k,), gradients (k, p)) at the rows of `thetas`."""
        values, grads, _ = self.with_run_scores(thetas)
        return values, grads

    def with_run_scores(self, thetas):
        """(values, gradients, each run's scores s_i = ∂ log p(counts_i)/∂θ (k, runs, p),
        which sum to minus the gradient) at the rows of `thetas`."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        k = thetas.shape[0]
        rows = round_up(k, self.batch)
        padded = pad_rows(thetas, rows)
        pieces = [padded[i:i + self.batch] for i in range(0, rows, self.batch)]
        if self.workers == 1 or len(pieces) == 1:
            results = [self._one(piece) for piece in pieces]
        else:
            # The very first program alone, on this thread: it compiles, once.
            results = [] if self.calls else [self._one(pieces.pop(0))]
            if self._pool is None:
                self._pool = concurrent.futures.ThreadPoolExecutor(self.workers, thread_name_prefix="granjax-fit")
            results += list(self._pool.map(self._one, pieces))
        self.calls += len(results)
        return tuple(np.concatenate([r[i] for r in results])[:k] for i in range(3))


def _with_pins(evaluate, pins):
    """Add quadratic pins 0.5 Σ w (θ − t)² (rows of (w, t), one per parameter vector)."""
    if pins is None:
        return evaluate
    weight, target = pins

    def pinned(thetas):
        values, grads = evaluate(thetas)
        d = np.asarray(thetas) - target
        return values + 0.5 * np.sum(weight * d**2, axis=1), grads + weight * d

    return pinned


def _adam(evaluate, thetas, *, steps, learning_rate, progress=None):
    """optax Adam on all starts side by side (the explorer: robust far from the optimum).
    Returns the best point each start visited and its loss."""
    optimiser = optax.adam(learning_rate)
    thetas = jnp.asarray(thetas)
    state = jax.vmap(optimiser.init)(thetas)
    update = jax.jit(jax.vmap(optimiser.update))
    best = np.full(thetas.shape[0], np.inf)
    best_thetas = np.asarray(thetas).copy()
    for k in range(steps):
        values, grads = evaluate(np.asarray(thetas))
        improved = values < best
        best = np.where(improved, values, best)
        best_thetas[improved] = np.asarray(thetas)[improved]
        # A start that wandered into a non-finite region stops moving.
        grads = np.where(np.isfinite(values)[:, None], np.nan_to_num(grads), 0.0)
        updates, state = update(jnp.asarray(grads), state)
        thetas = optax.apply_updates(thetas, updates)
        if progress and (k + 1) % 10 == 0:
            progress(k + 1, best)
    return best_thetas, best


KAPPA_SCAN = np.linspace(-0.6, 0.6, 31)  # log-kappa offsets: 4% steps, B within x1.8


def _scan_coordinate(evaluate, thetas, index, offsets=KAPPA_SCAN):
    """Move each start's coordinate `index` to the best of a grid of offsets around it,
    the others held. κ places every transition on the frequency axis, and between the
    discrete frequencies of the data the likelihood in κ has local optima: a grid finds
    the right basin where a gradient method would stop at the nearest one."""
    thetas = np.asarray(thetas, dtype=float)
    values = []
    for d in offsets:
        t = thetas.copy()
        t[:, index] += d
        values.append(evaluate(t)[0])
    values = np.where(np.isfinite(values), values, np.inf)
    out = thetas.copy()
    out[:, index] += np.asarray(offsets)[np.argmin(values, axis=0)]
    return out


def hessian_by_differences(evaluate, thetas, *, rel_step=1e-4):
    """Hessians (one per row of `thetas`) as central differences of the exact gradient, all
    2p shifted points in one batch. (The root polish inside the likelihood is exact to
    first order only, so second-order autodiff would be biased.)"""
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    k, p = thetas.shape
    steps = rel_step * np.maximum(1.0, np.abs(thetas))  # (k, p)
    shifted = []
    for j in range(p):
        for sign in (1.0, -1.0):
            t = thetas.copy()
            t[:, j] += sign * steps[:, j]
            shifted.append(t)
    _, grads = evaluate(np.concatenate(shifted))
    grads = grads.reshape(p, 2, k, p)
    H = np.transpose((grads[:, 0] - grads[:, 1]) / (2 * steps.T[:, :, None]), (1, 2, 0))  # (k, p, p)
    return 0.5 * (H + np.transpose(H, (0, 2, 1)))


def _converged(values, grads, tol):
    return np.max(np.abs(grads), axis=1) < tol * np.maximum(1.0, np.abs(values))


REFRESH_HESSIAN = 4  # iterations between difference Hessians (BFGS updates in between)


def _newton(evaluate, thetas, *, hessians=None, iterations=40, tol=1e-9, progress=None):
    """Damped Newton (Levenberg–Marquardt) on all rows of `thetas` in lockstep. The
    Hessian is the difference Hessian (every REFRESH_HESSIAN iterations; or `hessians`,
    then never refreshed), updated by BFGS from the exact gradients in between (skipped
    where the curvature condition fails), and made positive definite by its eigenvalues'
    magnitudes before each damped step.
    Returns (thetas, values, max |gradient| per row, iterations used)."""
    theta = np.atleast_2d(np.asarray(thetas, dtype=float)).copy()
    k, p = theta.shape
    value, grad = evaluate(theta)
    H = hessian_by_differences(evaluate, theta) if hessians is None else np.array(hessians, dtype=float)
    damping = np.full(k, 1e-3)
    rejected = np.zeros(k, dtype=int)
    done = _converged(value, grad, tol) | ~np.isfinite(value)
    used = 0
    for used in range(1, iterations + 1):
        if done.all():
            used -= 1
            break
        if hessians is None and used % REFRESH_HESSIAN == 0:
            H = np.where(done[:, None, None], H, hessian_by_differences(evaluate, theta))
        # Saddle-free: the Hessian with its eigenvalues' magnitudes (floored), so that a
        # step never heads uphill along a direction of negative curvature.
        # A start whose difference Hessian is not finite (a shifted point left the region
        # where the likelihood is finite) steps along the scaled gradient this time.
        H = np.where(np.all(np.isfinite(H), axis=(1, 2))[:, None, None], H,
                     np.eye(p) * np.maximum(np.abs(value), 1.0)[:, None, None])
        lam, V = np.linalg.eigh(H)
        mag = np.maximum(np.abs(lam), 1e-10 * np.maximum(np.abs(lam).max(axis=1, keepdims=True), 1e-300))
        H_pd = np.einsum("kij,kj,klj->kil", V, mag, V)
        scale = np.abs(np.diagonal(H_pd, axis1=1, axis2=2)) + 1e-12
        A = H_pd + damping[:, None, None] * scale[:, :, None] * np.eye(p)
        with np.errstate(all="ignore"):
            try:
                step = -np.linalg.solve(A, grad[:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                step = -grad / scale
        step = np.where(done[:, None] | ~np.isfinite(step), 0.0, step)
        trial = theta + step
        t_value, t_grad = evaluate(trial)
        accept = ~done & np.isfinite(t_value) & (t_value <= value)
        # BFGS: H+ = H - H s s^T H / (s^T H s) + y y^T / (y^T s), where y^T s > 0.
        s_vec, y_vec = step, t_grad - grad
        ys = np.sum(y_vec * s_vec, axis=1)
        Hs = np.einsum("kij,kj->ki", H, s_vec)
        sHs = np.sum(s_vec * Hs, axis=1)
        good = accept & (ys > 1e-12 * np.linalg.norm(s_vec, axis=1) * np.linalg.norm(y_vec, axis=1)) & (sHs > 0)
        with np.errstate(all="ignore"):
            update = (-np.einsum("ki,kj->kij", Hs, Hs) / sHs[:, None, None]
                      + np.einsum("ki,kj->kij", y_vec, y_vec) / ys[:, None, None])
        H = np.where(good[:, None, None], H + np.nan_to_num(update), H)
        theta = np.where(accept[:, None], trial, theta)
        value = np.where(accept, t_value, value)
        grad = np.where(accept[:, None], t_grad, grad)
        damping = np.where(accept, np.maximum(damping / 10, 1e-12), np.where(done, damping, damping * 10))
        rejected = np.where(accept, 0, rejected + ~done)
        # Converged; or at a minimum to rounding (small gradient, steps keep failing); or
        # no decrease even with the tiny steps of a huge damping (stuck): stop that row.
        done = (done | _converged(value, grad, tol) | (damping > 1e10)
                | ((rejected >= 4) & _converged(value, grad, 1e3 * tol)))
        if progress:
            progress(used, value)
    return theta, value, np.max(np.abs(grad), axis=1), used


# Memory of the batched likelihood and its forward-mode gradient, per run and per start
# (measured: 100,000 runs x 6 starts asked XLA for 89 GB).
BYTES_PER_RUN_AND_START = 150_000
MAX_FIT_BYTES = 8 * 2**30


def fit(dataset, *, flux=None, topology=None, free=None, fixed=None, use_spin_down=True,
        starts=6, adam_steps=40, learning_rate=0.05, seed=0, profile=None,
        progress=True, default_shake_time_s=60.0, initial=None,
        max_bytes: int = MAX_FIT_BYTES, langer: bool = True, clustered_timing: bool = False) -> FitResult:
    """Maximum-likelihood calibration of a `CountsDataset`; see the module docstring.

    `topology`: the wall graph (`fit_topology`: a `Topology`, with any wall factors, or
    a name; default the dataset's column, else the ring). `flux`: the flux law, `PowerFlux()` by default, or a user's `AbstractFlux` whose
    scalar float fields (other than `A`) are its shape parameters, their values the start
    point. `free`: the parameters to fit (default `default_free(flux)`); the others are
    held at `fixed` or their defaults. `profile`: the free parameters that get profile
    intervals (default κ and the law's free shape parameters; () for standard errors only,
    much faster on a large geometry; a name that is not free is refused).

    Starts: the defaults (κ guessed from where uniform starts begin to cluster) and
    `starts - 1` random points around them, or the rows of `initial` (internal
    coordinates of the free parameters: logarithms for `LOG_SCALED`, square roots for
    `SQRT_SCALED`). Bounded memory: a fit that would need more than `max_bytes` (8 GiB
    by default; the batched likelihood takes ~150 kB per run and start) is refused before
    anything is allocated."""
    problem = build_problem(dataset, free=free, fixed=fixed, use_spin_down=use_spin_down,
                            default_shake_time_s=default_shake_time_s, flux=flux, topology=topology,
                            langer=langer, clustered_timing=clustered_timing)
    free = problem.free
    need = BYTES_PER_RUN_AND_START * len(dataset) * starts
    if need > max_bytes:
        raise ValueError(
            f"`fit` of {len(dataset):,} runs with {starts} starts would need about {need / 2**30:.3g} GiB "
            f"(~{BYTES_PER_RUN_AND_START // 1000} kB per run and start), more than max_bytes = "
            f"{max_bytes / 2**30:.3g} GiB; fit a subset, use fewer starts, or raise max_bytes.")
    if len(dataset) < len(free):
        raise ValueError(f"`fit` has {len(dataset)} run(s) for {len(free)} free parameters {list(free)}: "
                         "measure more runs, or fix some parameters (free=...)")
    if profile is None:  # (those of them that are free)
        profile = ("kappa",) + problem.flux_names
    else:
        profile = (profile,) if isinstance(profile, str) else tuple(profile)
        unknown = [n for n in profile if n not in free]
        if unknown:
            raise ValueError(f"`fit(profile=...)`: {unknown} are not among the free parameters {list(free)}; "
                             "profile free parameters only (profile=() for standard errors only)")
    rng = np.random.default_rng(seed)
    center = np.asarray(problem.fixed)[[problem.names.index(f) for f in free]]
    # Random starts: kappa is scanned on a grid anyway; the flux rate within a factor ~2;
    # a user's shape parameter within ~15% of its start value.
    spread = {"kappa": 0.3, "gamma": 0.2, "beta": 0.3, "alpha": 0.3, "rate": 0.7, "spin_down": 0.4}
    spread_of = [spread.get(f, 0.15 * max(abs(c), 0.1)) for f, c in zip(free, center)]
    if initial is not None:
        thetas0 = np.atleast_2d(np.asarray(initial, dtype=float))
        if thetas0.shape[1] != len(free):
            raise ValueError(f"initial has {thetas0.shape[1]} columns; the free parameters are {free}")
        starts = thetas0.shape[0]
    else:
        thetas0 = np.stack([center + (0 if s == 0 else rng.normal(size=len(free)) * spread_of)
                            for s in range(starts)])
    t_start = time.perf_counter()
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)
    evaluate = Evaluator(problem, batch=starts)
    if "kappa" in free:
        thetas0 = _scan_coordinate(evaluate, thetas0, free.index("kappa"))
        say(f"granjax fit: kappa scanned for {starts} starts ({time.perf_counter() - t_start:.1f} s)")
    explored, _ = _adam(evaluate, thetas0, steps=adam_steps, learning_rate=learning_rate,
                        progress=lambda k, v: say(f"granjax fit: Adam step {k}/{adam_steps}, best loss "
                                                  f"{np.nanmin(v):.6g} over {starts} starts "
                                                  f"({time.perf_counter() - t_start:.1f} s)"))
    thetas, values, gnorms, used = _newton(
        evaluate, explored,
        progress=lambda it, v: say(f"granjax fit: Newton iteration {it}, losses "
                                   f"{', '.join(f'{x:.6g}' for x in v)} ({time.perf_counter() - t_start:.1f} s)"))
    finite = np.isfinite(values)
    if not finite.any():
        raise RuntimeError("every fit start gave a non-finite loss; check the data and the fixed parameters")
    best = int(np.nanargmin(np.where(finite, values, np.inf)))
    theta, value, gnorm = thetas[best], float(values[best]), float(gnorms[best])
    H = hessian_by_differences(evaluate, theta)[0]
    notes = []
    not_finite = ~np.all(np.isfinite(H), axis=1)
    if not_finite.any():
        # The likelihood is not finite a step away from the optimum along these coordinates
        # (the data leave them free, e.g. a direction that only rescales B): they get no
        # curvature, so they are reported as what the data cannot pin down, not as a crash.
        names = [free[i] for i in np.flatnonzero(not_finite)]
        notes.append(f"the likelihood is not finite a small step from the optimum along {names}; "
                     "they are reported as non-identifiable")
        H = np.where(not_finite[:, None] | not_finite[None, :], 0.0, H)
    eigenvalues, eigenvectors = np.linalg.eigh(H)
    scale = max(abs(eigenvalues).max(), 1e-300)
    weak = eigenvalues < 1e-9 * scale
    non_identifiable = sorted({free[i] for k in np.flatnonzero(weak)
                               for i in np.flatnonzero(np.abs(eigenvectors[:, k]) > 0.3)})
    # Covariance over the parameters the data do pin down; the others get NaN, not numbers.
    keep = np.array([f not in non_identifiable for f in free])
    covariance = np.full_like(H, np.nan)
    if keep.any():
        covariance[np.ix_(keep, keep)] = np.linalg.inv(H[np.ix_(keep, keep)])
    _, _, scores = evaluate.with_run_scores(theta)
    robust = robust_covariance(covariance, scores[0])
    phys = problem.parameters(jnp.asarray(theta))
    parameters = {k: float(v) for k, v in phys.items()}

    def physical_stderrs(cov):
        return {name: _physical_stderr(name, float(theta[i]), float(np.sqrt(cov[i, i]))
                                       if np.isfinite(cov[i, i]) and cov[i, i] > 0 else float("nan"))
                for i, name in enumerate(free)}

    stderr, robust_stderr = physical_stderrs(covariance), physical_stderrs(robust)
    wide = {name: robust_stderr[name] / stderr[name] for name in free
            if np.isfinite(robust_stderr[name] / stderr[name]) and robust_stderr[name] > ROBUST_NOTE_RATIO * stderr[name]}
    if wide:
        notes.append(
            "the runs' scores scatter more than the likelihood's curvature says (robust over curvature standard "
            f"error: {', '.join(f'{n} {r:.2g}x' for n, r in wide.items())}): the model misses something these runs "
            "show, or a few runs carry these parameters; robust_stderr is the safer uncertainty")
    influence = run_influence(covariance, scores[0])
    shifts = run_shifts(covariance, scores[0])
    leaning = influential_runs(influence)
    if leaning.size:

        def moves(i):
            return ", ".join(f"{name} {shifts[i, j]:+.2g}" for j, name in enumerate(free) if np.isfinite(shifts[i, j]))

        notes.append(
            "the fit leans on single runs: dropping "
            + "; ".join(f"{_run_label(dataset, i)} would move it by up to {np.sqrt(influence[i]):.2g} standard "
                        f"errors ({moves(i)})" for i in leaning[:5])
            + (f" (and {leaning.size - 5} more)" if leaning.size > 5 else "")
            + " (to first order: run_influence, run_shifts): check those runs")
    wanted = [free.index(n) for n in profile
              if n in free and n not in non_identifiable and np.isfinite(stderr[n])]
    intervals = profile_intervals(evaluate, free, theta, value, wanted, H, covariance) if wanted else {}
    interval_notes = explain_intervals(intervals, non_identifiable)
    say(f"granjax fit: done ({time.perf_counter() - t_start:.1f} s, {evaluate.calls} batched evaluations "
        f"of {evaluate.batch} on {evaluate.workers} thread(s))")
    converged = bool(gnorm < 1e-3 * max(1.0, abs(value)))
    at_optimum = int(np.sum(np.isfinite(values) & (values - value < STARTS_AGREE)))
    if at_optimum < len(values):
        # Not an error (the best start is what is reported), but worth knowing: the
        # likelihood has other local optima, and a single start could have missed this one.
        others = sorted(float(v - value) for v in values if np.isfinite(v) and not v - value < STARTS_AGREE)
        lost = int(np.sum(~np.isfinite(values)))
        say(f"granjax fit: {at_optimum} of {len(values)} starts reached the best optimum"
            + (f"; {len(others)} stopped {', '.join(f'{d:.3g}' for d in others)} loss units higher (local optima)"
               if others else "") + (f"; {lost} ended at a non-finite loss" if lost else ""))
    law = problem.model(phys).flux
    if any(f.name == "A" for f in dataclasses.fields(law)):
        law = law_with(law, {"A": parameters["rate"]})
    return FitResult(parameters=parameters, stderr=stderr, covariance=covariance, robust_stderr=robust_stderr,
                     robust_covariance=robust, run_influence=influence, run_shifts=shifts, free=free, flux=law,
                     loss=value, converged=converged, non_identifiable=tuple(non_identifiable),
                     starts_losses=tuple(float(v) for v in values), starts_at_optimum=at_optimum,
                     profile_intervals=intervals, interval_notes=interval_notes, notes=tuple(notes),
                     iterations=adam_steps + used, gradient_norm=gnorm,
                     starts_parameters=tuple(tuple(float(x) for x in t) for t in thetas))


# A robust standard error this many times the curvature's is worth a note: below it the
# two agree within the noise of a sandwich from 60-90 runs (on data simulated by the exact
# process, row of 3, 10 seeds: 0.8-1.5).
ROBUST_NOTE_RATIO = 1.5


def robust_covariance(covariance, scores):
    r"""The sandwich (Huber-White) covariance $H^{-1} J H^{-1}$, $J = \frac{n}{n-p}
    \sum_i s_i s_i^T$ over the n runs' scores $s_i$ (`run_scores` at the optimum; p the
    parameters the data pin down, the rows of `covariance` that are not NaN). It holds
    where the likelihood is not the data's law: the curvature's $H^{-1}$ assumes it is,
    so where the runs scatter more than the model says, the sandwich is the wider one.
    With a few runs carrying a parameter it is itself noisy (its J rests on those runs)."""
    keep, C, S = _pinned(covariance, scores)
    n, p = S.shape
    out = np.full((keep.size, keep.size), np.nan)
    if p == 0 or n <= p:
        return out
    out[np.ix_(keep, keep)] = C @ (S.T @ S * (n / (n - p))) @ C
    return out


def _pinned(covariance, scores):
    """(which parameters the data pin down (the finite diagonal of `covariance`), the
    covariance over them, the runs' scores over them) as float arrays."""
    covariance = np.asarray(covariance, dtype=float)
    keep = np.isfinite(np.diagonal(covariance))
    return keep, covariance[np.ix_(keep, keep)], np.asarray(scores, dtype=float)[:, keep]


# A run whose removal would move the estimate by more than this many standard errors (to
# first order: sqrt of its Cook's distance) is named in the fit's notes and the CLI's JSON.
INFLUENCE_NOTE = 1.0


def run_influence(covariance, scores):
    r"""Each run's one-step Cook's distance $D_i = s_i^T H^{-1} s_i$ (shape (runs,)): to
    first order, dropping run i moves the estimate by $\delta_i = -H^{-1} s_i$, and $D_i =
    \delta_i^T H \delta_i$ is that shift squared in the curvature's own metric, so
    $\sqrt{D_i}$ is the largest shift, in standard errors, of any combination of the
    parameters (each parameter's own shift, `run_shifts`, is at most that, and with
    correlated parameters can be much less). The $D_i$ sum to tr$(H^{-1} \sum_i s_i s_i^T)$,
    about the number of parameters p, so each run carries p/n on average: a run with $D_i
    \gtrsim 1$ carries a whole parameter's worth of the fit, and with few runs (n of order
    p) that is the rule, not a warning. Over the parameters the data pin down (the rows of
    `covariance` that are not NaN); NaN where there are none. (The exact leave-one-out shift
    is larger, by $1/(1 - h_i)$ in a linear model, $h_i$ the run's leverage: a run that
    alone pins a parameter has a small score and a small $D_i$.)"""
    keep, C, S = _pinned(covariance, scores)
    if not keep.any():
        return np.full(S.shape[0], np.nan)
    return np.einsum("ij,jk,ik->i", S, C, S)


def influential_runs(influence):
    """Indices of the runs whose `run_influence` exceeds `INFLUENCE_NOTE`² (removing one
    would move the estimate by more than that many standard errors), the largest first;
    NaN influence is never listed."""
    influence = np.asarray(influence, dtype=float)
    above = np.flatnonzero(influence > INFLUENCE_NOTE**2)
    return above[np.argsort(-influence[above], kind="stable")]


def run_shifts(covariance, scores):
    r"""(runs, p): to first order, how far dropping run i moves each parameter, in that
    parameter's standard errors, $(-H^{-1} s_i)_j / \sqrt{(H^{-1})_{jj}}$ (internal
    coordinates: log κ, sqrt t_off, ...; NaN columns for the parameters the data do not
    pin down)."""
    keep, C, S = _pinned(covariance, scores)
    out = np.full((S.shape[0], keep.size), np.nan)
    if keep.any():
        out[:, keep] = -(S @ C) / np.sqrt(np.diagonal(C))
    return out


def _run_label(dataset, i):
    """Run i as a person finds it: its line in the file (or its index), frequency, start."""
    where = f"line {dataset.lines[i]} of {dataset.source}" if dataset.lines is not None else f"run {i + 1}"
    return f"{where} ({float(dataset.frequency_hz[i]):.4g} Hz, {dataset.start[i]} start)"


def explain_intervals(intervals: dict, non_identifiable) -> dict:
    """name -> why its 95% profile interval has an open (NaN, reported null) end, or why
    it has none; parameters with a closed interval are not listed."""
    notes = {}
    for name, (lo, hi) in intervals.items():
        open_sides = [side for side, end in (("lower", lo), ("upper", hi)) if not np.isfinite(end)]
        if open_sides:
            notes[name] = (
                f"open {' and '.join(open_sides)} end: the profile stayed below the 95% level out to "
                f"{PROFILE_OFFSETS[-1]:g} standard errors (the likelihood is flat there); reported null")
    for name in non_identifiable:
        notes.setdefault(name, "no interval: the data do not pin this parameter down")
    return notes


STARTS_AGREE = 1e-3  # loss units: starts closer than this to the best ended at the same optimum
PROFILE_OFFSETS = (1.0, 2.0, 3.0)  # standard errors either side of the optimum


def profile_intervals(evaluate, free, theta_hat, loss_hat, indices, hessian, covariance, *,
                      level=3.841458820694124):
    """95% profile-likelihood intervals of the free coordinates `indices` (physical units):
    where 2 [min over the others of NLL − NLL_min] = 3.84. At each trial value (1, 2 and 3
    standard errors either side) the coordinate is held by a stiff quadratic pin and the
    others are re-optimised by the lockstep Newton, all trial values together, starting from
    the Hessian's conditional optimum. The crossing is interpolated in the signed root
    ±sqrt(2 ΔNLL), which is linear in the coordinate for a quadratic profile. An interval
    reaching past 3 standard errors is reported open (NaN) on that side."""
    theta_hat = np.asarray(theta_hat, dtype=float)
    p = len(theta_hat)
    rows, weights, targets = [], [], []
    for index in indices:
        se = float(np.sqrt(covariance[index, index]))
        others = [j for j in range(p) if j != index]
        for sign in (-1.0, 1.0):
            for g in PROFILE_OFFSETS:
                delta = sign * g * se
                t = theta_hat.copy()
                t[index] += delta
                if others:  # conditional optimum of the quadratic model (a starting guess;
                    # least squares where a flat direction makes H_oo singular)
                    H_oo = hessian[np.ix_(others, others)]
                    t[others] -= np.linalg.lstsq(H_oo, hessian[others, index] * delta, rcond=1e-10)[0]
                w = np.zeros(p)
                w[index] = 1e8 / se**2
                rows.append((index, delta))
                weights.append(w)
                targets.append(t)
    weights, targets = np.array(weights), np.array(targets)
    pinned = _with_pins(evaluate, (weights, targets))
    H0 = np.array([hessian + np.diag(w) for w in weights])
    theta_p, _, _, _ = _newton(pinned, targets, hessians=H0, iterations=12)
    values, _ = evaluate(theta_p)
    root = np.sqrt(np.maximum(2 * (values - loss_hat), 0.0))
    target_root = np.sqrt(level)

    def crossing(offs, roots):
        # The signed root of the likelihood ratio rises from 0 at the optimum (offset 0).
        return float(first_crossing(np.concatenate([[0.0], offs]), np.concatenate([[0.0], roots]),
                                    target_root))

    out = {}
    for index in indices:
        sel = [k for k, (i, _) in enumerate(rows) if i == index]
        offs = np.array([rows[k][1] for k in sel])
        r = root[sel]
        neg, pos = offs < 0, offs > 0
        order_neg = np.argsort(-offs[neg])  # nearest first
        order_pos = np.argsort(offs[pos])
        lo = crossing(offs[neg][order_neg], r[neg][order_neg])
        hi = crossing(offs[pos][order_pos], r[pos][order_pos])
        name = free[index]
        out[name] = (float(_to_physical(name, theta_hat[index] + lo)),
                     float(_to_physical(name, theta_hat[index] + hi)))
    return out
