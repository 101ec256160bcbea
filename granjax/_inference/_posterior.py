r"""Posterior calibration: NUTS over the fit's free coordinates, with checked diagnostics.

The target is $\log p(\theta \mid \text{counts}) = -\mathrm{NLL}(\theta) + \log\pi(\theta)$
+ const, with NLL the fit's likelihood (`negative_log_likelihood`, one law per condition)
and θ the fit's unconstrained coordinates (log κ, γ, the law's shape parameters, log A,
sqrt t_off). The priors are independent normals *in those coordinates* (`default_prior`),
weakly informative:

| coordinate | prior | meaning |
|---|---|---|
| log κ | N(log κ₀, 1) | κ₀ where the dots begin to cluster (B ≈ B_bif), a factor e either way |
| γ | N(2, 0.5) | the seed's B ∝ 1/f² |
| α, β (power law) | N(2, 1) | Eggers' law is α = β = 2 |
| a user law's field | N(start, max(\|start\|, 1)) | centred on the law's own value |
| log A | N(0, 2) | the flux rate within e^±4 of 1/s |
| sqrt t_off | N(0, 1.5) | t_off (s) mostly below ~9 s |

Sampling (`sample_posterior`): the chains run in whitened coordinates z, θ = θ̂ + L z, with
θ̂ and L L^T the maximum-likelihood fit's optimum and covariance (so the target is close
to a standard normal and NUTS needs short trajectories), chain after chain on a CPU and
vmapped side by side on an accelerator (`chain_method`, `run_nuts_on_host`: what each
costs), the log density and its gradient compiled once on their own and called back from
the sampler's programs (`_called_back`: otherwise each program compiles the likelihood),
the fit's own compiled program when the posterior runs the fit; a warm-up per chain that
tunes NUTS's step size by dual averaging for a mean acceptance of 0.9 with a unit mass
matrix in z (`mass_matrix="identity"`, `_step_size_warmup`: z is already whitened), or
blackjax's window adaptation, which also estimates a diagonal mass matrix in z
(`mass_matrix="diagonal"`, for a posterior far from the fit's Gaussian), then NUTS in
chunks of steps with progress between them. (0.9, not blackjax's 0.8: on the shipped ring
of 3, 0.8 gave 40 divergent transitions in 4 x 1000 draws, 0.9 none in 4 x 300; the
likelihood is steep where a condition's outcome turns near-deterministic.) Diagnostics (`MIN_ESS_PER_CHAIN`,
`MAX_R_HAT`): split R-hat and the multi-chain effective sample size of every coordinate,
and the divergent transitions; a posterior that fails any of them raises
`PosteriorCheckError` unless `check=False`.

Derived quantities (`derived_draws`): B_bif (`bifurcation_B`), B_sn (the single-peak fold,
`single_peak_fold` at the posterior mean and `locate_fold` from it for each draw; N = 2:
B_bif), f_sn_hz and f_bif_hz from B = κ/f^γ, and B_sn/B_bif. A draw whose solve fails is
counted (`derived_failed`), never reported as a number.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._bifurcation import bifurcation_B, locate_fold, single_peak_fold
from .._model import PowerFlux, equal_walls
from ._fit import (DRIVE_PARAMETERS, SQRT_SCALED, Evaluator, FitResult, Problem, build_problem, fit, host_workers,
                   negative_log_likelihood, run_log_likelihoods, to_internal)


MAX_R_HAT = 1.01  # split R-hat of every coordinate must stay below this
MIN_ESS_PER_CHAIN = 100  # effective draws per chain (Vehtari et al. 2021: 100 per chain, 400 for 4)
DERIVED = ("B_sn", "B_bif", "f_sn_hz", "f_bif_hz", "ratio")


class PosteriorCheckError(RuntimeError):
    """The sampler's diagnostics failed (divergences, R-hat, effective sample size):
    the posterior is not reported. `.posterior` holds the failed run for inspection."""

    def __init__(self, message, posterior=None):
        super().__init__(message)
        self.posterior = posterior


class Prior(eqx.Module):
    """Independent normal priors in the fit's internal coordinates (order `names`)."""

    loc: jax.Array
    scale: jax.Array
    names: tuple[str, ...] = eqx.field(static=True)

    def log_density(self, theta):
        """Σ log N(θ_i; loc_i, scale_i²)."""
        z = (theta - self.loc) / self.scale
        return jnp.sum(-0.5 * z**2 - jnp.log(self.scale) - 0.5 * jnp.log(2 * jnp.pi))


PRIOR_SCALES = {"kappa": 1.0, "gamma": 0.5, "alpha": 1.0, "beta": 1.0, "rate": 2.0, "spin_down": 1.5}
PRIOR_CENTRES = {"gamma": 2.0, "alpha": 2.0, "beta": 2.0, "rate": 0.0, "spin_down": 0.0}


def default_prior(problem: Problem) -> Prior:
    """The documented weakly informative priors (module docstring) over `problem.free`."""
    power = type(problem.flux) is PowerFlux
    loc, scale = [], []
    for name in problem.free:
        start = float(problem.fixed[problem.names.index(name)])
        own = name in DRIVE_PARAMETERS or name in ("rate", "spin_down") or power
        loc.append(PRIOR_CENTRES.get(name, start) if own and name != "kappa" else start)
        scale.append(PRIOR_SCALES[name] if own else max(abs(start), 1.0))
    return Prior(jnp.asarray(loc), jnp.asarray(scale), tuple(problem.free))


@dataclasses.dataclass(frozen=True)
class Posterior:
    """Draws and checks of `sample_posterior`.

    `theta`: (chains, draws, p) internal coordinates of `free`; `parameters`: name ->
    physical draws (chains × draws, flattened); `derived`: name -> draws of the derived
    quantities (a thinned subset, NaN where a solve failed), `derived_failed`: how many
    failed; `diagnostics`: r_hat and ess per coordinate, r_hat_max, ess_min,
    divergences, step sizes, mean leapfrog steps, each chain's mean acceptance, the mass
    matrix; `passed` and `problems` (why not)."""

    free: tuple
    theta: np.ndarray
    parameters: dict
    derived: dict
    derived_theta: np.ndarray | None  # the thinned draws (internal) the derived ones were computed at
    derived_failed: dict
    derived_notes: tuple
    diagnostics: dict
    passed: bool
    problems: tuple
    prior: Prior
    problem: Problem
    timings: dict

    def summary(self) -> dict:
        """{"parameters": {name: {mean, sd, interval_95}}, "derived": {...}} (JSON-ready)."""
        return {"parameters": {k: summarize(v) for k, v in self.parameters.items()},
                "derived": {k: summarize(v) for k, v in self.derived.items()}}

    def flat_theta(self) -> np.ndarray:
        return self.theta.reshape(-1, self.theta.shape[-1])


def summarize(draws) -> dict:
    """mean, sd and the central 95% interval of the finite draws (None where there are none)."""
    x = np.asarray(draws, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "sd": None, "interval_95": [None, None]}
    lo, hi = np.quantile(x, [0.025, 0.975])
    return {"mean": float(x.mean()), "sd": float(x.std(ddof=1)) if x.size > 1 else 0.0,
            "interval_95": [float(lo), float(hi)]}


def split_r_hat(x) -> np.ndarray:
    """Split R-hat per coordinate of (chains, draws, p): each chain's halves as chains."""
    from blackjax.diagnostics import potential_scale_reduction

    x = np.asarray(x)
    half = x.shape[1] // 2
    halves = np.concatenate([x[:, :half], x[:, half:2 * half]], axis=0)
    return np.atleast_1d(np.asarray(potential_scale_reduction(jnp.asarray(halves), chain_axis=0, sample_axis=1)))


def effective_sample_size(x) -> np.ndarray:
    """Multi-chain effective sample size per coordinate of (chains, draws, p)."""
    from blackjax.diagnostics import effective_sample_size as ess

    return np.atleast_1d(np.asarray(ess(jnp.asarray(np.asarray(x)), chain_axis=0, sample_axis=1)))


def check_diagnostics(r_hat, ess, divergences, chains, names) -> tuple[str, ...]:
    """Why the draws cannot be reported (empty when they pass)."""
    problems = []
    if divergences:
        problems.append(f"{divergences} divergent transition(s): the sampler's step size does not resolve "
                        "the posterior (raise the warm-up, or check the data for runs the model cannot explain)")
    bad = [f"{n} {r:.4f}" for n, r in zip(names, r_hat) if not r < MAX_R_HAT]
    if bad:
        problems.append(f"split R-hat >= {MAX_R_HAT} for {', '.join(bad)}: the chains disagree (more draws "
                        "or warm-up)")
    need = MIN_ESS_PER_CHAIN * chains
    low = [f"{n} {e:.0f}" for n, e in zip(names, ess) if not e >= need]
    if low:
        problems.append(f"effective sample size below {need} ({MIN_ESS_PER_CHAIN} per chain) for "
                        f"{', '.join(low)}: ask for more draws")
    return tuple(problems)


def _whitening(problem, fit_result, prior):
    """(θ̂, L): the fit's optimum and the Cholesky factor of its covariance (internal
    coordinates); a diagonal of a tenth of the prior scales where the covariance is not
    usable (a non-identifiable direction)."""
    theta_hat = np.array([to_internal(n, fit_result.parameters[n]) for n in problem.free])
    cov = np.asarray(fit_result.covariance, dtype=float)
    try:
        if not np.all(np.isfinite(cov)):
            raise np.linalg.LinAlgError("not finite")
        L = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        L = np.diag(0.1 * np.asarray(prior.scale))
    return theta_hat, L


LOG_SPIN_DOWN_SDS = 3.0  # the fit's sqrt(t_off) this many sd from 0: sample ln t_off instead


class SamplerCoordinates:
    r"""The coordinates φ the chains move in, and θ (the fit's internal coordinates) as a
    function of them.

    φ = θ, except for a square-root coordinate u = sqrt(t_off) whose fit lies more than
    `LOG_SPIN_DOWN_SDS` standard errors from 0: there φ = ln t_off = 2 ln u. In u the
    posterior is skewed (t_off = 2.0 ± 0.76 s at the shipped ring of 3's fit) and, since
    the likelihood depends on u only through u², has a mirror mode at −u; in ln t_off it
    has one mode. On the shipped ring of 3 (2 chains × 160 after 100 warm-up steps) the
    adapted step sizes went from 0.17 and 0.61 in u to 0.27 and 0.31 in ln t_off (which of
    the two, skew or mirror, cost the step size was not separated). The density of φ
    carries the Jacobian, $\ln|du/dφ| = φ/2 + \text{const}$. Where the fit's t_off is
    near 0 the chains stay in u (and the diagnostics fold ±u).

    `centre`, `factor`: the whitening φ = centre + factor z (`phi`; the fit's optimum and
    Cholesky factor carried to φ to first order)."""

    def __init__(self, free, theta_hat, L):
        theta_hat, L = np.asarray(theta_hat, dtype=float), np.asarray(L, dtype=float)
        se = np.sqrt(np.sum(L**2, axis=1))
        self.logged = np.array([name in SQRT_SCALED and abs(theta_hat[i]) > LOG_SPIN_DOWN_SDS * se[i]
                                for i, name in enumerate(free)])
        u_hat = np.where(self.logged, theta_hat, 1.0)  # (1 where not logged: no log of 0)
        self.centre = np.where(self.logged, 2 * np.log(np.abs(u_hat)), theta_hat)
        self.factor = np.where(self.logged, 2 / u_hat, 1.0)[:, None] * L  # dφ/du = 2/u
        self.log_jacobian_gradient = np.where(self.logged, 0.5, 0.0)

    # Each map takes the array module: numpy on the host path (called at every leapfrog
    # step, where jnp would dispatch a device program per operation), jnp where the
    # density is traced (`sample_posterior`'s traced_log_density).
    def phi(self, z, xp=np):
        """φ at whitened positions z (..., p)."""
        return xp.asarray(self.centre) + xp.asarray(z) @ xp.asarray(self.factor).T

    def theta(self, phi, xp=np):
        """(θ, dθ/dφ) at φ (..., p): u = exp(φ/2) > 0 for the logged coordinates."""
        phi = xp.asarray(phi, dtype=float)
        u = xp.exp(xp.where(self.logged, phi, 0.0) / 2)
        return xp.where(self.logged, u, phi), xp.where(self.logged, u / 2, 1.0)

    def log_jacobian(self, phi, xp=np):
        """ln|dθ/dφ| summed over the logged coordinates (up to a constant)."""
        return xp.sum(xp.where(self.logged, xp.asarray(phi) / 2, 0.0), axis=-1)


def sample_posterior(dataset, *, flux=None, topology=None, free=None, fixed=None, use_spin_down=True,
                     default_shake_time_s=60.0, chains: int = 4, draws: int = 1000, warmup: int = 300,
                     seed: int = 0, prior: Prior | None = None, step_size: float | None = None,
                     fit_result: FitResult | None = None, derived_draws_max: int = 400,
                     max_tree_depth: int = 8, chunk: int = 50, target_acceptance: float = 0.9,
                     chain_method: str | None = None, mass_matrix: str = "identity", progress: bool = True,
                     check: bool = True) -> Posterior:
    """NUTS posterior of the fit's free parameters (see the module docstring).

    The data, law, topology and free parameters are as in `fit`; `fit_result` (a `fit` of
    the same problem) saves the maximum-likelihood fit that places the chains. `step_size`
    fixes NUTS's step size (no adaptation; identity mass matrix in the whitened
    coordinates) — for checks of the diagnostics, not for use. `mass_matrix`: "identity"
    (the step size alone is tuned; the default, the coordinates being whitened by the
    fit's covariance) or "diagonal" (`run_nuts_on_host`). `derived_draws_max`: the
    derived quantities are computed on that many evenly thinned draws. `chain_method`:
    "sequential" or "vectorized" (`run_nuts_on_host`; default by backend). **Raises**
    `PosteriorCheckError` when the diagnostics fail (unless `check=False`)."""
    for name, value, low in (("chains", chains, 1), ("draws", draws, 4), ("warmup", warmup, 0), ("chunk", chunk, 1)):
        if int(value) != value or value < low:
            raise ValueError(f"sample_posterior({name}={value!r}): need an integer >= {low}")
    chain_method = resolve_chain_method(chain_method, "sample_posterior")
    check_mass_matrix(mass_matrix, "sample_posterior")
    vectorized = chain_method == "vectorized"
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)
    problem = build_problem(dataset, free=free, fixed=fixed, use_spin_down=use_spin_down,
                            default_shake_time_s=default_shake_time_s, flux=flux, topology=topology)
    prior = default_prior(problem) if prior is None else prior
    if tuple(prior.names) != tuple(problem.free):
        raise ValueError(f"the prior is over {prior.names}, the free parameters are {problem.free}")
    timings = {}
    t0 = time.perf_counter()
    if fit_result is None:
        say("granjax posterior: maximum-likelihood fit to place the chains")
        # The fit's compiled likelihood is then the chains' too (`Evaluator` below),
        # compiled once for both: vectorized, one start per chain (a program of the
        # chains' batch); sequential, one start per CPU core (at least 2, at most one per
        # chain), which the fit's Evaluator runs as programs of one row on its threads,
        # the program each chain calls. No profile intervals: only the optimum and its
        # covariance place the chains.
        starts = chains if vectorized else max(2, min(chains, host_workers()))
        fit_result = fit(dataset, flux=flux, topology=topology, free=problem.free, fixed=fixed,
                         use_spin_down=use_spin_down, default_shake_time_s=default_shake_time_s, starts=starts,
                         profile=(), progress=progress)
    timings["fit_s"] = time.perf_counter() - t0
    theta_hat, L = _whitening(problem, fit_result, prior)
    coordinates = SamplerCoordinates(problem.free, theta_hat, L)
    p = len(problem.free)
    # One program of the chains' batch, or of one chain's position, on the calling thread.
    negative_log_likelihoods = Evaluator(problem, batch=chains if vectorized else 1, workers=1)
    prior_value_and_grad = jax.jit(jax.vmap(jax.value_and_grad(prior.log_density)))

    def log_density(z):
        """Host side, (k, p) -> values and gradients in the whitened z (k = 1: one chain)."""
        phi = coordinates.phi(z)
        theta, dtheta = coordinates.theta(phi)
        nll, nll_grad = negative_log_likelihoods(theta)
        log_prior, prior_grad = (np.asarray(a) for a in prior_value_and_grad(theta))
        value = log_prior - nll + coordinates.log_jacobian(phi)
        gradient = ((prior_grad - nll_grad) * dtheta + coordinates.log_jacobian_gradient) @ coordinates.factor
        bad = ~(np.isfinite(value) & np.all(np.isfinite(gradient), axis=1))
        return np.where(bad, -np.inf, value), np.where(bad[:, None], 0.0, gradient)

    def traced_log_density(z):
        """The same density as a JAX function of one z (p,): for `callbacks_deadlock` hosts."""
        phi = coordinates.phi(z, jnp)
        theta = coordinates.theta(phi, jnp)[0]
        value = prior.log_density(theta) - negative_log_likelihood(theta, problem) + coordinates.log_jacobian(phi, jnp)
        return jnp.where(jnp.isfinite(value), value, -jnp.inf)

    z, run_info = run_nuts_on_host(log_density, p, chains=chains, draws=draws, warmup=warmup, seed=seed,
                                   step_size=step_size, max_tree_depth=max_tree_depth, chunk=chunk,
                                   target_acceptance=target_acceptance, chain_method=chain_method,
                                   mass_matrix=mass_matrix, say=say, traced_log_density=traced_log_density)
    timings.update(run_info.pop("timings"))
    theta = coordinates.theta(coordinates.phi(z))[0]
    divergences = run_info["divergences"]
    # Where the chains were when a transition diverged (internal coordinates): the place to
    # look for a kink or a cliff in the likelihood.
    divergent_at = theta[run_info["divergent"]]
    # Diagnostics on coordinates that are one-to-one with the physical parameters: the
    # likelihood depends on sqrt(t_off) = u only through u², so its chains may sit at +u
    # or -u (both correct), which R-hat on u would call disagreement. (Chains that moved in
    # ln t_off, `SamplerCoordinates`, have u > 0 already.)
    folded = theta.copy()
    for i, name in enumerate(problem.free):
        if name in SQRT_SCALED:
            folded[..., i] = np.abs(folded[..., i])
    r_hat, ess = split_r_hat(folded), effective_sample_size(folded)
    problems = check_diagnostics(r_hat, ess, divergences, chains, problem.free)
    diagnostics = {
        "r_hat": dict(zip(problem.free, map(float, r_hat))), "ess": dict(zip(problem.free, map(float, ess))),
        "r_hat_max": float(np.max(r_hat)), "ess_min": float(np.min(ess)), "divergences": divergences,
        "step_size": run_info["step_size"], "mean_leapfrog_steps": run_info["mean_leapfrog_steps"],
        "mean_acceptance": run_info["mean_acceptance"],
        "chains": chains, "draws": draws, "warmup": warmup if step_size is None else 0,
        "mass_matrix": run_info["mass_matrix"],
        "chain_method": chain_method, "log_density": run_info["log_density"],
        "divergent_at": divergent_at,
    }
    flat = theta.reshape(-1, p)
    physical = jax.vmap(problem.parameters)(jnp.asarray(flat))
    parameters = {n: np.asarray(physical[n]) for n in problem.free}
    t0 = time.perf_counter()
    derived_theta = _thin(flat, derived_draws_max)
    derived, failed, notes = ({}, {}, ()) if problems and check else derived_draws(problem, derived_theta)
    timings["derived_s"] = time.perf_counter() - t0
    posterior = Posterior(free=problem.free, theta=theta, parameters=parameters, derived=derived, derived_theta=derived_theta,
                          derived_failed=failed, derived_notes=notes, diagnostics=diagnostics,
                          passed=not problems, problems=problems, prior=prior, problem=problem, timings=timings)
    if problems and check:
        raise PosteriorCheckError("the posterior failed its checks: " + "; ".join(problems), posterior)
    return posterior


CHAIN_METHODS = ("sequential", "vectorized")


def resolve_chain_method(chain_method: str | None, caller: str) -> str:
    """`chain_method`, checked; None: "sequential" on a CPU, "vectorized" on an
    accelerator (see `run_nuts_on_host`)."""
    if chain_method is None:
        return "sequential" if jax.default_backend() == "cpu" else "vectorized"
    if chain_method not in CHAIN_METHODS:
        raise ValueError(f"{caller}(chain_method={chain_method!r}): use one of {', '.join(CHAIN_METHODS)}")
    return chain_method


def run_nuts(log_density, dimension, *, chains=4, draws=1000, warmup=300, seed=0, step_size=None,
             max_tree_depth=8, chunk=50, target_acceptance=0.9, chain_method=None, mass_matrix="diagonal",
             say=lambda msg: None):
    """NUTS on `log_density` (a function of a (dimension,) array), `chains` chains, each
    started from N(0, 0.5²): blackjax's window adaptation (`warmup` steps; step size for a
    mean acceptance of `target_acceptance`, and a diagonal mass matrix, per chain), with
    `mass_matrix="identity"` the step size alone (`_step_size_warmup`), or, with
    `step_size`, that step size and a unit mass matrix; then `draws` steps in jitted
    chunks of `chunk`, with progress lines through `say`; the chains one after another or
    vmapped side by side (`chain_method`, see `run_nuts_on_host`). Returns ((chains,
    draws, dimension) positions, info) with info's divergences, step sizes, mean leapfrog
    steps, each chain's mean acceptance, the mass matrix used ("identity" without a
    warm-up) and timings."""
    batched = jax.jit(jax.vmap(jax.value_and_grad(log_density)))

    def on_host(z):
        value, gradient = batched(jnp.asarray(z))
        return np.asarray(value), np.asarray(gradient)

    return run_nuts_on_host(on_host, dimension, chains=chains, draws=draws, warmup=warmup, seed=seed,
                            step_size=step_size, max_tree_depth=max_tree_depth, chunk=chunk,
                            target_acceptance=target_acceptance, chain_method=chain_method,
                            mass_matrix=mass_matrix, say=say, traced_log_density=log_density)


def callbacks_deadlock() -> bool:
    """Whether a sampler program that calls the likelihood's program back from the host
    would hang: on a CPU with a single usable core.

    Why: XLA's CPU runtime runs a program's independent operations on a pool of one thread
    per usable core, and a host callback runs on one of them. The likelihood's program,
    called from inside the callback, needs a pool thread of its own for its operations;
    with one core the only one is the callback's, which waits for it (seen under `taskset
    -c 1`: the sampler's warm-up stopped using CPU, py-spy showing the callback thread
    blocked in the likelihood's execution; the same with asynchronous dispatch off). Two
    chains on two host threads on 2 cores hang the same way, so chains never run on host
    threads."""
    return jax.default_backend() == "cpu" and host_workers() < 2


def run_nuts_on_host(value_and_grad, dimension, *, chains=4, draws=1000, warmup=300, seed=0, step_size=None,
                     max_tree_depth=8, chunk=50, target_acceptance=0.9, chain_method=None, mass_matrix="diagonal",
                     say=lambda msg: None, traced_log_density=None):
    """`run_nuts` with the log density given as a host function: `value_and_grad`, numpy
    (k, dimension) positions -> ((k,) log densities, (k, dimension) gradients), called
    back from the sampler's programs (`_called_back`), k = 1 (sequential) or `chains`
    (vectorized).

    `chain_method` (as NumPyro's): "vectorized" runs the chains side by side, one vmapped
    warm-up program and one vmapped chunk program; "sequential" runs each chain through
    the same two programs unbatched, one chain after another. Default (`resolve_chain_method`):
    sequential on a CPU, vectorized on an accelerator. Why: NUTS's trees differ in length
    from chain to chain and draw to draw and a vmapped tree runs until the longest chain's
    is done, which pays where a batch costs about one row (an accelerator), not where it
    costs about the sum of its rows (XLA on a CPU). Measured on the shipped ring of 3 (2
    cores, 4 chains at fixed step sizes 0.29, 0.81, 0.51, 0.24, the adapted ones, 30
    draws each): 1120 leapfrog steps in all against 434 lockstep steps of the 4 vmapped
    chains (1.55x the work); vectorized 51-55 s, sequential 38-41 s. (Not the chains on
    host threads: each chain's program waits inside its callback for the likelihood's
    program, and two such waits hold the XLA CPU threads the likelihood needs: it
    deadlocked, with asynchronous dispatch on or off.) Every chain's random streams are
    split from `seed` by chain in both methods, so they give the same chains up to
    rounding.

    `mass_matrix`: "diagonal" (blackjax's window adaptation of the step size and a
    diagonal mass matrix) or "identity" (a unit mass matrix and the step size tuned by
    dual averaging over the whole warm-up, `_step_size_warmup`: for coordinates already
    whitened).

    `traced_log_density`: the same log density as a JAX function of one position. Where
    calling back would hang (`callbacks_deadlock`: a CPU with one usable core) it is
    compiled into the sampler's programs instead (each then compiles the likelihood: a
    slower start, the same chains up to rounding); without it such a host gets a
    `RuntimeError` saying so, not a hang."""
    import blackjax
    from blackjax.adaptation.base import get_filter_adapt_info_fn

    chain_method = resolve_chain_method(chain_method, "run_nuts")
    check_mass_matrix(mass_matrix, "run_nuts")
    vectorized = chain_method == "vectorized"
    p = int(dimension)
    timings = {}
    key = jax.random.key(seed)
    key, k_init, k_warm = jax.random.split(key, 3)
    z0 = 0.5 * jax.random.normal(k_init, (chains, p))
    warm_keys = jax.random.split(k_warm, chains)
    chain_keys = jax.random.split(key, chains)
    if callbacks_deadlock():
        if traced_log_density is None:
            raise RuntimeError(
                f"NUTS through a host log density needs at least 2 usable CPU cores, this process has "
                f"{host_workers()} (XLA's CPU runtime would deadlock in the callback): run on more cores, or "
                "give `traced_log_density`")
        say(f"granjax posterior: one usable CPU core, so the likelihood is compiled into the sampler's "
            f"programs (slower to start); {chains} chains, {chain_method}")
        log_density = traced_log_density  # (compiled with the warm-up's and the sampling's programs)
        density_mode = "traced"
    else:
        say(f"granjax posterior: the log density and its gradient (compiles first); {chains} chains, "
            f"{chain_method}")
        t0 = time.perf_counter()
        value_and_grad(np.asarray(z0 if vectorized else z0[:1]))
        timings["compile_log_density_s"] = time.perf_counter() - t0  # (and one evaluation)
        log_density = _called_back(value_and_grad)
        density_mode = "called back"

    def per_chain(fn, *args):
        """fn over the chains (leading axis of args): one vmapped call, or chain by chain
        (outputs stacked)."""
        if vectorized:
            return jax.block_until_ready(fn(*args))
        # One chain's program at a time, waited for: under asynchronous dispatch the next
        # would start at once, and two programs that each wait inside a callback for the
        # likelihood's program hold the CPU threads it needs (a deadlock, seen in tests).
        outs = [jax.block_until_ready(fn(*(jax.tree.map(lambda a: a[c], x) for x in args))) for c in range(chains)]
        return jax.tree.map(lambda *a: jnp.stack(a), *outs)

    def program(fn, *args):
        """fn compiled ahead of time (so that compiling is timed on its own), for the
        chains' batch or for one chain."""
        fn = jax.vmap(fn) if vectorized else fn
        example = args if vectorized else tuple(jax.tree.map(lambda a: a[0], x) for x in args)
        return jax.jit(fn).lower(*example).compile()

    t0 = time.perf_counter()
    adapted = step_size is None and warmup > 0
    if adapted:
        say(f"granjax posterior: warm-up, {warmup} adaptation steps x {chains} chains, {mass_matrix} mass matrix "
            "(compiles first)")
        if mass_matrix == "diagonal":
            adapt = blackjax.window_adaptation(blackjax.nuts, log_density, is_mass_matrix_diagonal=True,
                                               initial_step_size=0.5, target_acceptance_rate=target_acceptance,
                                               adaptation_info_fn=get_filter_adapt_info_fn(),
                                               max_num_doublings=max_tree_depth)

            def warm_one(k, z):
                result = adapt.run(k, z, num_steps=warmup)[0]
                return result.state, result.parameters["step_size"], result.parameters["inverse_mass_matrix"]
        else:
            warm_one = _step_size_warmup(log_density, p, warmup, target_acceptance, max_tree_depth)

        t1 = time.perf_counter()
        warm = program(warm_one, warm_keys, z0)
        timings["compile_warmup_s"] = time.perf_counter() - t1
        states, step_sizes, inverse_mass = per_chain(warm, warm_keys, z0)
    else:
        init = program(lambda z: blackjax.nuts(log_density, step_size=1.0, inverse_mass_matrix=jnp.ones(p)).init(z), z0)
        states = per_chain(init, z0)
        step_sizes = jnp.full((chains,), 1.0 if step_size is None else float(step_size))
        inverse_mass = jnp.ones((chains, p))
    jax.block_until_ready(states)
    timings["warmup_s"] = time.perf_counter() - t0 - timings.get("compile_warmup_s", 0.0)
    say(f"granjax posterior: warm-up done ({timings['warmup_s']:.1f} s); step sizes "
        f"{', '.join(f'{float(s):.3g}' for s in step_sizes)}")

    def run_chunk(state, keys, eps, imm):
        kernel = blackjax.nuts(log_density, step_size=eps, inverse_mass_matrix=imm, max_num_doublings=max_tree_depth)

        def body(state, k):
            new, info = kernel.step(k, state)
            return new, (new.position, info.is_divergent, info.num_integration_steps, info.acceptance_rate)

        return jax.lax.scan(body, state, keys)

    # Chunks of equal length that add up to `draws` (to within one per chunk): a last,
    # partial chunk of the full length would sample up to chunk - 1 draws for nothing.
    chunk = -(-draws // -(-draws // chunk))
    split = jax.vmap(lambda k: jax.random.split(k, 2))
    chunk_keys = jax.vmap(lambda k: jax.random.split(k, chunk))
    t0 = time.perf_counter()
    compiled = program(run_chunk, states, chunk_keys(chain_keys), step_sizes, inverse_mass)
    timings["compile_sampling_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    positions, divergent, steps, acceptance = [], [], [], []
    done = 0
    while done < draws:
        pair = split(chain_keys)
        chain_keys, sub = pair[:, 0], pair[:, 1]
        states, (z, div, n_steps, accept) = per_chain(compiled, states, chunk_keys(sub), step_sizes, inverse_mass)
        take = min(chunk, draws - done)
        positions.append(np.asarray(z)[:, :take])
        divergent.append(np.asarray(div)[:, :take])
        steps.append(np.asarray(n_steps)[:, :take])
        acceptance.append(np.asarray(accept)[:, :take])
        done += take
        say(f"granjax posterior: {done}/{draws} draws x {chains} chains, "
            f"{int(np.sum(np.concatenate(divergent, axis=1)))} divergent ({time.perf_counter() - t0:.1f} s)")
    timings["sampling_s"] = time.perf_counter() - t0
    z = np.concatenate(positions, axis=1)  # (chains, draws, p)
    divergent = np.concatenate(divergent, axis=1)  # (chains, draws)
    return z, {"divergences": int(np.sum(divergent)), "divergent": divergent,
               "step_size": [float(s) for s in step_sizes], "chain_method": chain_method,
               "mass_matrix": mass_matrix if adapted else "identity",
               "log_density": density_mode,
               "mean_leapfrog_steps": float(np.mean(np.concatenate(steps, axis=1))),
               # per chain: what the warm-up tuned the step size for (`target_acceptance`)
               "mean_acceptance": np.mean(np.concatenate(acceptance, axis=1), axis=1).tolist(), "timings": timings}


MASS_MATRICES = ("diagonal", "identity")


def check_mass_matrix(mass_matrix: str, caller: str) -> str:
    """`mass_matrix`, checked (`run_nuts_on_host`)."""
    if mass_matrix not in MASS_MATRICES:
        raise ValueError(f"{caller}(mass_matrix={mass_matrix!r}): use one of {', '.join(MASS_MATRICES)}")
    return mass_matrix


def _step_size_warmup(log_density, dimension, warmup, target_acceptance, max_tree_depth, initial_step_size=0.5):
    """The warm-up of one chain with a unit mass matrix: NUTS steps whose step size is
    tuned by dual averaging (Hoffman & Gelman 2014, sect. 3.2.1; blackjax's
    `dual_averaging_adaptation`) to a mean acceptance of `target_acceptance` over all
    `warmup` steps; returns (k, z0) -> (state, step size, unit inverse mass matrix).

    Why not the window adaptation where the coordinates are already whitened: its
    diagonal mass matrix is estimated in a slow window of a few dozen correlated draws
    and its step size re-tuned in a last fast window of a few steps (80 warm-up steps:
    about 60 and 8), which left one of two chains of the shipped ring of 3 at a step size
    of 0.09 against 0.57 for the other (about six times as many leapfrog steps per draw).
    A standard normal target needs no mass matrix, and the step size alone settles in a
    few dozen steps."""
    import blackjax
    from blackjax.adaptation.step_size import dual_averaging_adaptation

    unit = jnp.ones(dimension)
    da_init, da_update, da_final = dual_averaging_adaptation(target_acceptance)

    def warm_one(k, z):
        state = blackjax.nuts(log_density, step_size=initial_step_size, inverse_mass_matrix=unit).init(z)

        def body(carry, key):
            state, da = carry
            kernel = blackjax.nuts(log_density, step_size=jnp.exp(da.log_step_size), inverse_mass_matrix=unit,
                                   max_num_doublings=max_tree_depth)
            state, info = kernel.step(key, state)
            return (state, da_update(da, info.acceptance_rate)), None

        (state, da), _ = jax.lax.scan(body, (state, da_init(initial_step_size)), jax.random.split(k, warmup))
        return state, da_final(da), unit

    return warm_one


def _called_back(value_and_grad):
    """A JAX log density (with its gradient by a custom VJP) that calls the host function
    `value_and_grad` (numpy (k, p) -> (k,) values, (k, p) gradients).

    Inlined, the likelihood would be compiled into the warm-up's program and again into
    the sampling's (73 s and 58 s on the shipped ring of 3, 2 cores, against 34 s for the
    batched value and gradient on its own); through `jax.pure_callback` each sampler
    program holds only the call, and the likelihood's one program (the fit's) serves both.
    Under a vmap the callback receives the whole batch (`vmap_method="broadcast_all"`)."""

    def on_host(z):
        z = np.asarray(z)
        value, gradient = value_and_grad(z.reshape(-1, z.shape[-1]))
        return (np.asarray(value, dtype=z.dtype).reshape(z.shape[:-1]),
                np.asarray(gradient, dtype=z.dtype).reshape(z.shape))

    def value_and_gradient(z):
        shapes = (jax.ShapeDtypeStruct(z.shape[:-1], z.dtype), jax.ShapeDtypeStruct(z.shape, z.dtype))
        return jax.pure_callback(on_host, shapes, z, vmap_method="broadcast_all")

    @jax.custom_vjp
    def called_back(z):
        return value_and_gradient(z)[0]

    def backward(gradient, cotangent):
        return (cotangent[..., None] * gradient,)

    # The forward pass's residual is the gradient the callback already returned.
    called_back.defvjp(value_and_gradient, backward)
    return called_back


def _thin(flat, count):
    if flat.shape[0] <= count:
        return flat
    return flat[np.linspace(0, flat.shape[0] - 1, count).round().astype(int)]


def derived_draws(problem: Problem, thetas) -> tuple[dict, dict, tuple]:
    """(draws, failures, notes) of B_sn, B_bif, f_sn_hz, f_bif_hz and B_sn/B_bif at the
    rows of `thetas` (internal coordinates of `problem.free`); NaN where a solve failed."""
    thetas = jnp.asarray(np.atleast_2d(np.asarray(thetas, dtype=float)))
    S = thetas.shape[0]
    nan = np.full(S, np.nan)
    if not equal_walls(problem.topology):
        note = "unequal walls: B_sn and B_bif are not computed (bifurcation_B needs equal walls)"
        return {k: nan for k in DERIVED}, {k: S for k in DERIVED}, (note,)
    physical = jax.vmap(problem.parameters)(thetas)
    model_of = lambda th: problem.model(problem.parameters(th))  # noqa: E731
    B_bif, ok_bif = jax.jit(jax.vmap(lambda th: bifurcation_B(model_of(th))))(thetas)
    B_bif = np.where(np.asarray(ok_bif), np.asarray(B_bif), np.nan)
    notes = []
    if problem.n_boxes == 2:
        B_sn = B_bif.copy()  # the pair's pitchfork: one transition
    else:
        try:
            reference = single_peak_fold(model_of(jnp.mean(thetas, axis=0)))
            if not bool(reference.converged):
                raise RuntimeError("the reference fold did not converge")
            folds = jax.jit(jax.vmap(lambda th: locate_fold(model_of(th), reference.B, reference.n, reference.v)))(thetas)
            B_sn = np.where(np.asarray(folds.converged), np.asarray(folds.B), np.nan)
        except (RuntimeError, ValueError) as err:
            notes.append(f"no single-peak fold at the posterior mean ({err}); B_sn not computed")
            B_sn = nan.copy()
    kappa, gamma = np.asarray(physical["kappa"]), np.asarray(physical["gamma"])
    with np.errstate(all="ignore"):
        out = {"B_sn": B_sn, "B_bif": B_bif, "f_sn_hz": (kappa / B_sn) ** (1 / gamma),
               "f_bif_hz": (kappa / B_bif) ** (1 / gamma), "ratio": B_sn / B_bif}
    failed = {k: int(np.sum(~np.isfinite(v))) for k, v in out.items()}
    return out, failed, tuple(notes)


# One jitted function for every call: a jax.jit made inside the function would be a new
# cache entry, and compile again, each time (once per law compared, per dataset checked).
_run_log_likelihoods_of_draws = jax.jit(jax.vmap(run_log_likelihoods, in_axes=(0, None)))


def pointwise_log_likelihood(posterior: Posterior, *, draws_max: int = 400) -> np.ndarray:
    """(draws, runs) log p(counts_i | θ_s) on evenly thinned posterior draws (for LOO,
    WAIC and the per-run surprise)."""
    thetas = _thin(posterior.flat_theta(), draws_max)
    return np.asarray(_run_log_likelihoods_of_draws(jnp.asarray(thetas), posterior.problem))
