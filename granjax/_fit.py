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


def negative_log_likelihood(theta, problem: Problem):
    """−Σ log p(counts_i | θ) over the runs (see `granjax._likelihood`)."""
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


def _lbfgs_run(theta, problem, steps):
    solver = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(negative_log_likelihood)

    def body(carry, _):
        theta, state = carry
        value, grad = value_and_grad(theta, problem, state=state)
        updates, state = solver.update(grad, state, theta, value=value, grad=grad,
                                       value_fn=negative_log_likelihood, problem=problem)
        theta = optax.apply_updates(theta, updates)
        return (theta, state), value

    (theta, _), history = jax.lax.scan(body, (theta, solver.init(theta)), None, length=steps)
    return theta, history[-1]


# All starts run side by side in one compiled call (vmap), so one compilation serves
# every start, round and profile point.
@functools.partial(jax.jit, static_argnames=("steps",))
def _lbfgs_batch(thetas, problem, steps):
    return jax.vmap(lambda t: _lbfgs_run(t, problem, steps))(thetas)


_value_and_grad = jax.jit(jax.value_and_grad(negative_log_likelihood))


def _minimise(thetas0, problem, *, rounds, steps, progress=None):
    thetas = jnp.asarray(thetas0)
    for r in range(rounds):
        thetas, last = _lbfgs_batch(thetas, problem, steps)
        if progress:
            progress(r + 1, np.asarray(last))
    return np.asarray(thetas)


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
        starts=4, rounds=4, steps=40, seed=0, profile=("kappa", "beta"), progress=True,
        default_shake_time_s=60.0) -> FitResult:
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
    thetas = _minimise(
        thetas0, problem, rounds=rounds, steps=steps,
        progress=lambda r, v: say(f"granjax fit: round {r}/{rounds}, best loss {np.nanmin(v):.6g} over "
                                  f"{starts} starts ({time.perf_counter() - t_start:.1f} s)"))
    losses = []
    for theta in thetas:
        value, grad = _value_and_grad(jnp.asarray(theta), problem)
        losses.append((float(value), float(jnp.max(jnp.abs(grad)))))
    results = [(v, th, g) for (v, g), th in zip(losses, thetas)]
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
    covariance = np.full_like(H, np.nan) if weak.any() else np.linalg.inv(H)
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
    converged = bool(gnorm < 1e-3 * max(1.0, abs(value)) and not weak.any())
    return FitResult(parameters=parameters, stderr=stderr, covariance=covariance, free=free,
                     loss=value, converged=converged, non_identifiable=tuple(non_identifiable),
                     starts_losses=tuple(r[0] for r in results), profile_intervals=intervals,
                     iterations=rounds * steps, gradient_norm=gnorm)


@functools.partial(jax.jit, static_argnames=("steps",))
def _lbfgs_pinned(thetas, weights, targets, problem, steps):
    def one(theta, weight, target):
        pinned = dataclasses.replace(problem, pin_weight=weight, pin_target=target)
        theta, _ = _lbfgs_run(theta, pinned, steps)
        unpinned = dataclasses.replace(problem, pin_weight=jnp.zeros_like(weight))
        return theta, negative_log_likelihood(theta, unpinned)

    return jax.vmap(one)(thetas, weights, targets)


def profile_intervals(problem, theta_hat, loss_hat, indices, covariance, *,
                      level=3.841458820694124, points=6, steps=60):
    """95% profile-likelihood intervals of the free coordinates `indices` (physical units):
    where 2 [min over the others of NLL − NLL_min] = 3.84. Each trial value pins its
    coordinate with a stiff quadratic; all trial values of all parameters are optimised
    side by side in one compiled call; the crossing is interpolated linearly. An interval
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
    thetas, values = _lbfgs_pinned(jnp.asarray(np.stack(targets)), jnp.asarray(np.stack(weights)),
                                   jnp.asarray(np.stack(targets)), problem, steps)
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
