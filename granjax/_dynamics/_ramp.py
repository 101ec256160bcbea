r"""Quasi-static ramps of B: the hysteresis loop of the seed's Fig. 2, traced in time.

B is raised linearly from `B_low` to `B_high` at `rate` and lowered back at the same rate,
while the state follows

$$\frac{dn_k}{dt} = f_k(n, B(t)) + \sigma N n_k \Big(v_k - \sum_j n_j v_j\Big) ,$$

with $f$ the model's vector field and a small imperfection along a fixed zero-sum unit
vector $v$. The imperfection sums to zero (mass is conserved), equals $\sigma v$ at the
uniform state, and vanishes in an empty box, so no setting of σ can push a fraction
below 0 (a plain constant $\sigma v$ does, in the clustered regime where the empty boxes'
inflow is tiny). Without it the exactly uniform state
is an equilibrium for every B and is never left; a *constant* forcing (rather than a
one-off kick) keeps the distance from the uniform state at ~σ/|λ| during the stable part
of the ramp, so the memory of the stable phase (the slow-passage delay, which does not
vanish as the rate goes to zero for a one-off kick) is bounded. It moves the switching
points themselves only by O(σ^{1/2}) at B = 1 (imperfect transcritical crossing on each
symmetry line) and O(σ) at the fold.

Switching values: the B at which the largest fraction $\max_k n_k$ first crosses
`threshold` (by linear interpolation between saved points), going up and going down.
As the rate goes to zero they tend to $B_{bif} = 1$ and $B_{sn}$ (seed: 0.728).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import as_float64, check_fractions, check_positive_B, is_concrete, require_x64
from .._core import first_crossing as core_first_crossing
from .._model import GranularModel


def default_direction(N: int) -> np.ndarray:
    """A fixed, generic zero-sum unit vector: v_k ∝ cos(2πk/N + 0.3) (sums to 0 for N >= 2),
    on no symmetry line of the ring."""
    v = np.cos(2 * np.pi * np.arange(N) / N + 0.3)
    v = v - v.mean()
    return v / np.linalg.norm(v)


def default_ramp_threshold(N: int) -> float:
    """The default switching threshold on max n: a quarter of the way from 1/N to 1."""
    return 1.0 / N + (1.0 - 1.0 / N) / 4.0


class Ramp(eqx.Module):
    """Result of `ramp`; under vmap each field gains a leading axis.

    **Fields:** `B_up`, `B_down` (P,) — the drive at the saved points of each leg;
    `n_up`, `n_down` (P, N) — the states there; `up_switch_B`, `down_switch_B` — where
    max n crosses `threshold` (NaN if it never does on that leg); `ok` — both ODE solves
    succeeded.
    """

    B_up: jax.Array
    n_up: jax.Array
    B_down: jax.Array
    n_down: jax.Array
    up_switch_B: jax.Array
    down_switch_B: jax.Array
    ok: jax.Array


def _ramp_field(t, y, args):
    model, B_start, slope, forcing = args
    # The replicator form of the constant imperfection (module docstring): zero-sum, equal
    # to `forcing` at n = 1/N, zero for an empty box.
    imperfection = y.shape[-1] * y * (forcing - jnp.dot(y, forcing))
    return model.vector_field(y, B_start + slope * t) + imperfection


def first_crossing(B, order, threshold, *, upward: bool):
    """B where `order` first crosses `threshold` (upward or downward), linearly
    interpolated between samples; NaN if it never does (a leg that starts past the
    threshold has not crossed it). Pure; jit/vmap safe."""
    if upward:
        return core_first_crossing(B, order, threshold)
    return core_first_crossing(B, -jnp.asarray(order), -jnp.asarray(threshold))


def ramp(model: GranularModel, B_low, B_high, rate, *, perturbation=1e-10, direction=None,
         n0=None, points: int = 4001, threshold=None, rtol: float = 1e-9, atol: float = 1e-12,
         max_steps: int = 2_000_000) -> Ramp:
    r"""Raise B from `B_low` to `B_high` at `rate` (dB/dt) and lower it back; see the module.

    **Arguments:** `model`; `B_low` < `B_high` (> 0); `rate` > 0; `perturbation` σ >= 0;
    `direction` v (zero-sum, normalised here; default `default_direction(N)`); `n0` — the
    start (default the exactly uniform state); `points` — saved points per leg (the
    switching values are interpolated between them: ΔB = (B_high - B_low)/(points - 1));
    `threshold` on max n (default $1/N + (1 - 1/N)/4$, 0.5 for N = 3); ODE `rtol`, `atol`,
    `max_steps` (each leg takes ~ (B_high - B_low)/rate / 10 steps: raise it for slow ramps).
    A leg on which max n never crosses `threshold` (too fast a ramp, too narrow a range)
    gives NaN for its switching value, never a number.

    **Returns:** `Ramp`. Pure; jit/vmap safe (e.g. vmap over `rate`).

    **Raises:** `ValueError` naming the value for B_low <= 0, B_high <= B_low, rate <= 0,
    σ < 0, a threshold outside (1/N, 1), or a direction of the wrong length or with
    non-zero sum.
    """
    require_x64("ramp")
    N = model.n_boxes
    B_low = check_positive_B("ramp", B_low)
    B_high = as_float64("ramp", "B_high", B_high)
    rate = as_float64("ramp", "rate", rate)
    sigma = as_float64("ramp", "perturbation", perturbation)
    if is_concrete(B_high) and is_concrete(B_low) and not float(B_high) > float(B_low):
        raise ValueError(f"`ramp` needs B_high > B_low, got B_low={float(B_low)!r}, B_high={float(B_high)!r}.")
    if is_concrete(rate) and not float(rate) > 0:
        raise ValueError(f"`ramp` needs rate > 0, got rate={float(rate)!r}.")
    if is_concrete(sigma) and not float(sigma) >= 0:
        raise ValueError(f"`ramp` needs perturbation >= 0, got perturbation={float(sigma)!r}.")
    rate = eqx.error_if(rate, ~(rate > 0), "`ramp` needs rate > 0 (a traced rate was <= 0).")
    v = jnp.asarray(default_direction(N)) if direction is None else as_float64("ramp", "direction", direction)
    if v.shape != (N,):
        raise ValueError(f"`ramp(direction=...)` must have shape ({N},), got {v.shape}.")
    if is_concrete(v) and abs(float(jnp.sum(v))) > 1e-12 * max(1.0, float(jnp.max(jnp.abs(v)))):
        raise ValueError(f"`ramp(direction=...)` must sum to 0 (mass conservation), got sum {float(jnp.sum(v))!r}.")
    v = v / jnp.linalg.norm(v)
    y0 = model.uniform_state() if n0 is None else check_fractions("ramp", "n0", n0, N, atol=1e-9)
    threshold = default_ramp_threshold(N) if threshold is None else threshold
    if is_concrete(threshold) and not (1.0 / N < float(threshold) < 1.0):
        # max n is >= 1/N on the simplex and reaches 1 only in the limit: outside (1/N, 1)
        # the crossing could never be found.
        raise ValueError(f"`ramp(threshold=...)` must lie strictly between 1/N = {1.0 / N:.4g} and 1, "
                         f"got {float(threshold)!r}.")
    duration = (B_high - B_low) / rate
    ts = jnp.linspace(0.0, 1.0, points) * duration

    def leg(y_start, B_start, slope):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(_ramp_field), diffrax.Tsit5(), t0=0.0, t1=duration, dt0=None,
            y0=y_start, args=(model, B_start, slope, sigma * v), saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
            max_steps=max_steps, throw=False)
        return sol.ys, sol.result == diffrax.RESULTS.successful

    n_up, ok_up = leg(y0, B_low, rate)
    n_down, ok_down = leg(n_up[-1], B_high, -rate)
    B_up = B_low + rate * ts
    B_down = B_high - rate * ts
    up = first_crossing(B_up, jnp.max(n_up, axis=-1), threshold, upward=True)
    down = first_crossing(B_down, jnp.max(n_down, axis=-1), threshold, upward=False)
    return Ramp(B_up=B_up, n_up=n_up, B_down=B_down, n_down=n_down, up_switch_B=up,
                down_switch_B=down, ok=ok_up & ok_down)
