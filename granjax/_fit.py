"""Calibration: maximum likelihood fit of the drive map and flux shape to end counts.

Unconstrained coordinates (what the optimiser moves): log κ, γ, β, α, log A (the flux
rate, 1/s), log t_off (spin-down time, s). B = κ / f^γ with f in Hz. Fits run with
optax L-BFGS (zoom line search) from several starts; uncertainties come from the
Hessian of the negative log-likelihood, by central differences of its exact (autodiff)
gradient, and profile-likelihood intervals for κ and β.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._checks import require_x64
from ._likelihood import LineModel, run_log_likelihood


PARAMETERS = ("kappa", "gamma", "beta", "alpha", "rate", "spin_down")
LOG_SCALED = {"kappa", "rate", "spin_down"}
DEFAULTS = {"kappa": None, "gamma": 2.0, "beta": 2.0, "alpha": 2.0, "rate": 1.0, "spin_down": 0.5}
UNITS = {"kappa": "Hz^gamma", "gamma": "", "beta": "", "alpha": "", "rate": "1/s", "spin_down": "s"}


def _to_internal(name, value):
    return float(np.log(value)) if name in LOG_SCALED else float(value)


def _to_physical(name, value):
    return jnp.exp(value) if name in LOG_SCALED else value


class Problem(eqx.Module):
    """The data as arrays plus which parameters are free (static)."""

    frequency_hz: jax.Array
    counts: jax.Array
    clustered: jax.Array
    shake_time_s: jax.Array
    fixed: jax.Array  # internal values of all parameters; free ones are overwritten
    # Quadratic pins (weight, target) on the free coordinates: profiles reuse the same
    # compiled optimiser by pinning one coordinate instead of removing it.
    pin_weight: jax.Array
    pin_target: jax.Array
    free: tuple[str, ...] = eqx.field(static=True)
    n_boxes: int = eqx.field(static=True)
    use_spin_down: bool = eqx.field(static=True)

    def parameters(self, theta):
        values = dict(zip(PARAMETERS, self.fixed))
        for name, v in zip(self.free, theta):
            values[name] = v
        return {name: _to_physical(name, values[name]) for name in PARAMETERS}


def _negative_log_likelihood(theta, problem: Problem):
    p = problem.parameters(theta)
    line = LineModel(N=problem.n_boxes, alpha=p["alpha"], beta=p["beta"])
    B = p["kappa"] / problem.frequency_hz ** p["gamma"]
    A_T = p["rate"] * problem.shake_time_s
    A_t_off = p["rate"] * p["spin_down"]
    per_run = jax.vmap(
        lambda m, b, c, at: run_log_likelihood(line, m, b, c, at, A_t_off, p["gamma"],
                                               use_spin_down=problem.use_spin_down)
    )(problem.counts, B, problem.clustered, A_T)
    pins = 0.5 * jnp.sum(problem.pin_weight * (theta - problem.pin_target) ** 2)
    return -jnp.sum(per_run) + pins


# Few parameters, many loops inside (bisections, RK4 with a data-dependent step count):
# the gradient is computed in forward mode (one JVP per parameter), which compiles far
# faster than reverse mode through those loops and supports their dynamic trip counts.
@jax.custom_vjp
def negative_log_likelihood(theta, problem: Problem):
    """−Σ log p(counts_i | θ) over the runs (see `granjax._likelihood`); θ are the free
    coordinates of `problem` (log κ, β, log A, log t_off by default)."""
    return _negative_log_likelihood(theta, problem)


def _nll_forward(theta, problem):
    value, gradient = _value_and_forward_gradient(theta, problem)
    return value, (gradient, problem)


def _value_and_forward_gradient(theta, problem):
    basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
    value, tangents = jax.vmap(lambda v: jax.jvp(lambda t: _negative_log_likelihood(t, problem),
                                                 (theta,), (v,)), out_axes=(None, 0))(basis)
    return value, tangents


def _nll_backward(residual, cotangent):
    gradient, problem = residual
    zeros = jax.tree_util.tree_map(
        lambda x: jnp.zeros_like(x) if eqx.is_inexact_array(x) else None, problem)
    return cotangent * gradient, zeros


negative_log_likelihood.defvjp(_nll_forward, _nll_backward)


class FitResult(eqx.Module):
    parameters: dict
    stderr: dict
    covariance: np.ndarray
    free: tuple
    loss: float
    converged: bool
    non_identifiable: tuple
    starts_losses: tuple
    profile_intervals: dict
    iterations: int
    gradient_norm: float


def build_problem(dataset, *, free=("kappa", "beta", "rate", "spin_down"), fixed=None,
                  use_spin_down=True, default_shake_time_s=60.0) -> Problem:
    require_x64("fit")
    unknown = [f for f in free if f not in PARAMETERS]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} in free=...; choose from {', '.join(PARAMETERS)}.")
    if not use_spin_down and "spin_down" in free:
        free = tuple(f for f in free if f != "spin_down")
    if dataset.n_boxes not in (2, 3):
        raise ValueError(f"`fit` supports N = 2 (pair) and N = 3 (ring) datasets; got N={dataset.n_boxes}.")
    if dataset.topology not in (None, "cyclic", "pair"):
        raise ValueError(f"`fit` needs the pair or the 3-ring; the dataset has topology {dataset.topology!r}.")
    values = dict(DEFAULTS)
    values.update(fixed or {})
    if values["kappa"] is None:
        values["kappa"] = guess_kappa(dataset, values["gamma"])
    shake = np.asarray(dataset.shake_time_s, dtype=float)
    shake = np.where(np.isnan(shake), default_shake_time_s, shake)
    return Problem(
        frequency_hz=jnp.asarray(dataset.frequency_hz, dtype=jnp.float64),
        counts=jnp.asarray(dataset.counts),
        clustered=jnp.asarray(dataset.start_clustered, dtype=bool),
        shake_time_s=jnp.asarray(shake),
        fixed=jnp.asarray([_to_internal(k, values[k]) for k in PARAMETERS]),
        pin_weight=jnp.zeros(len(free)),
        pin_target=jnp.zeros(len(free)),
        free=tuple(free),
        n_boxes=dataset.n_boxes,
        use_spin_down=use_spin_down,
    )


def guess_kappa(dataset, gamma):
    """κ from the frequency where runs from the uniform start begin to cluster (B ≈ 1)."""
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
    return float(f_switch**gamma)


_value_and_grad = jax.jit(jax.value_and_grad(negative_log_likelihood))
# One compiled evaluation serves every start: vmapped over a batch of parameter vectors.
_batched_value_and_grad = jax.jit(jax.vmap(jax.value_and_grad(negative_log_likelihood), in_axes=(0, None)))


def _adam(thetas, problem, *, steps, learning_rate, progress=None):
    """optax Adam on all starts side by side (the explorer: robust far from the optimum)."""
    optimiser = optax.adam(learning_rate)
    update = jax.jit(jax.vmap(optimiser.update))
    thetas = jnp.asarray(thetas)
    state = jax.vmap(optimiser.init)(thetas)
    best = np.full(thetas.shape[0], np.inf)
    best_thetas = np.asarray(thetas).copy()
    for k in range(steps):
        values, grads = _batched_value_and_grad(thetas, problem)
        values = np.asarray(values)
        improved = values < best
        best = np.where(improved, values, best)
        best_thetas[improved] = np.asarray(thetas)[improved]
        # A start that wandered into a non-finite region stops moving.
        grads = jnp.where(jnp.isfinite(values)[:, None], jnp.nan_to_num(grads), 0.0)
        updates, state = update(grads, state)
        thetas = optax.apply_updates(thetas, updates)
        if progress and (k + 1) % 25 == 0:
            progress(k + 1, best)
    return best_thetas, best


def _newton(theta, problem, *, iterations=30, tol=1e-9):
    """Damped (Levenberg-Marquardt) Newton finish with the exact gradient and the
    difference Hessian; returns (theta, value, max |gradient|, iterations used)."""
    theta = np.asarray(theta, dtype=float)
    value, grad = (np.asarray(x) for x in _value_and_grad(jnp.asarray(theta), problem))
    damping = 1e-3
    for it in range(iterations):
        if np.max(np.abs(grad)) < tol * max(1.0, abs(float(value))):
            return theta, float(value), float(np.max(np.abs(grad))), it
        H = hessian_by_differences(theta, problem)
        for _ in range(20):
            scale = np.abs(np.diag(H)) + 1e-12
            step = -np.linalg.solve(H + damping * np.diag(scale), grad)
            trial = theta + step
            t_value, t_grad = (np.asarray(x) for x in _value_and_grad(jnp.asarray(trial), problem))
            if np.isfinite(t_value) and t_value <= value:
                theta, value, grad = trial, t_value, t_grad
                damping = max(damping / 10, 1e-12)
                break
            damping *= 10
        else:
            break
    return theta, float(value), float(np.max(np.abs(grad))), iterations


def hessian_by_differences(theta, problem, *, rel_step=1e-4):
    """Hessian as central differences of the exact gradient (the root polish inside the
    likelihood is exact to first order only, so second-order autodiff would be biased)."""
    theta = np.asarray(theta, dtype=float)
    p = len(theta)
    H = np.zeros((p, p))
    for j in range(p):
        h = rel_step * max(1.0, abs(theta[j]))
        e = np.zeros(p)
        e[j] = h
        g_plus = np.asarray(_value_and_grad(jnp.asarray(theta + e), problem)[1])
        g_minus = np.asarray(_value_and_grad(jnp.asarray(theta - e), problem)[1])
        H[:, j] = (g_plus - g_minus) / (2 * h)
    return 0.5 * (H + H.T)


def fit(dataset, *, free=("kappa", "beta", "rate", "spin_down"), fixed=None, use_spin_down=True,
        starts=6, adam_steps=150, learning_rate=0.05, seed=0, profile=("kappa", "beta"),
        progress=True, default_shake_time_s=60.0) -> FitResult:
    """Maximum-likelihood calibration of a `CountsDataset`; see the module docstring."""
    problem = build_problem(dataset, free=free, fixed=fixed, use_spin_down=use_spin_down,
                            default_shake_time_s=default_shake_time_s)
    free = problem.free
    rng = np.random.default_rng(seed)
    center = np.asarray(problem.fixed)[[PARAMETERS.index(f) for f in free]]
    spread = {"kappa": 0.3, "gamma": 0.2, "beta": 0.3, "alpha": 0.3, "rate": 1.5, "spin_down": 1.0}
    t_start = time.perf_counter()
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)
    thetas0 = np.stack([center + (0 if s == 0 else rng.normal(size=len(free)) * [spread[f] for f in free])
                        for s in range(starts)])
    explored, _ = _adam(thetas0, problem, steps=adam_steps, learning_rate=learning_rate,
                        progress=lambda k, v: say(f"granjax fit: Adam step {k}/{adam_steps}, best loss "
                                                  f"{np.nanmin(v):.6g} over {starts} starts "
                                                  f"({time.perf_counter() - t_start:.1f} s)"))
    results = []
    for s_index, theta0 in enumerate(explored):
        theta, value, gnorm, used = _newton(theta0, problem)
        say(f"granjax fit: start {s_index + 1}/{starts} Newton finish: loss {value:.6g}, "
            f"max|grad| {gnorm:.2g} after {used} iterations ({time.perf_counter() - t_start:.1f} s)")
        results.append((value, theta, gnorm))
    finite = [r for r in results if np.isfinite(r[0])]
    if not finite:
        raise RuntimeError("every fit start gave a non-finite loss; check the data and the fixed parameters")
    value, theta, gnorm = min(finite, key=lambda r: r[0])
    H = hessian_by_differences(theta, problem)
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
    phys = problem.parameters(jnp.asarray(theta))
    parameters = {k: float(v) for k, v in phys.items()}
    stderr = {}
    for i, name in enumerate(free):
        se = float(np.sqrt(covariance[i, i])) if np.isfinite(covariance[i, i]) and covariance[i, i] > 0 else float("nan")
        stderr[name] = parameters[name] * se if name in LOG_SCALED else se
    wanted = [free.index(n) for n in profile
              if n in free and n not in non_identifiable and np.isfinite(stderr[n])]
    intervals = profile_intervals(problem, theta, value, wanted, covariance) if wanted else {}
    say(f"granjax fit: done ({time.perf_counter() - t_start:.1f} s)")
    converged = bool(gnorm < 1e-3 * max(1.0, abs(value)))
    return FitResult(parameters=parameters, stderr=stderr, covariance=covariance, free=free,
                     loss=value, converged=converged, non_identifiable=tuple(non_identifiable),
                     starts_losses=tuple(r[0] for r in results), profile_intervals=intervals,
                     iterations=adam_steps, gradient_norm=gnorm)


def profile_intervals(problem, theta_hat, loss_hat, indices, covariance, *,
                      level=3.841458820694124, points=5):
    """95% profile-likelihood intervals of the free coordinates `indices` (physical units):
    where 2 [min over the others of NLL − NLL_min] = 3.84. Each trial value pins its
    coordinate with a stiff quadratic (so the compiled likelihood is reused) and the
    others are re-optimised by the Newton finish; the crossing is interpolated linearly. An interval
    reaching past 3 standard errors is reported open (NaN) on that side."""
    theta_hat = np.asarray(theta_hat, dtype=float)
    rows, weights, targets = [], [], []
    grid = np.concatenate([-np.linspace(0.5, 3.0, points)[::-1], np.linspace(0.5, 3.0, points)])
    for index in indices:
        se = float(np.sqrt(covariance[index, index]))
        for g in grid:
            w = np.zeros(len(theta_hat))
            w[index] = 1e8 / se**2
            t = theta_hat.copy()
            t[index] += g * se
            rows.append((index, g * se))
            weights.append(w)
            targets.append(t)
    values = []
    for w, t in zip(weights, targets):
        pinned = dataclasses.replace(problem, pin_weight=jnp.asarray(w), pin_target=jnp.asarray(t))
        theta_p, _, _, _ = _newton(t, pinned, iterations=15)
        values.append(float(_value_and_grad(jnp.asarray(theta_p), problem)[0]))
    values = 2 * (np.asarray(values) - loss_hat)

    def crossing(offs, vals):
        prev_o, prev_v = 0.0, 0.0
        for o, v in zip(offs, vals):
            if v >= level:
                return prev_o + (level - prev_v) * (o - prev_o) / (v - prev_v)
            prev_o, prev_v = o, v
        return np.nan

    out = {}
    for index in indices:
        sel = [k for k, (i, _) in enumerate(rows) if i == index]
        offs = np.array([rows[k][1] for k in sel])
        vals = values[sel]
        lo = crossing(offs[offs < 0][::-1], vals[offs < 0][::-1])
        hi = crossing(offs[offs > 0], vals[offs > 0])
        name = problem.free[index]
        out[name] = (float(_to_physical(name, theta_hat[index] + lo)),
                     float(_to_physical(name, theta_hat[index] + hi)))
    return out
