"""Time integration with diffrax: single trajectories and settling to the attractor.

`settle` integrates one start at one B until the flow is at rest, and then checks that
the rest point really is an attractor: the end state is polished with Newton and its
stability computed. If it is an unstable equilibrium (the flow is slow there, so the
steady-state test can trigger — e.g. the barely unstable uniform state just above
B = 1), the state is pushed a small, documented distance along the most unstable
eigenvector and the integration resumes. So a sweep reports the attractor it ends in,
not a saddle it lingered near.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._core import (as_float64, check_count, check_fractions, check_positive_B, check_tolerance, eig,
                     compiled, refuse_derivatives, require_x64, solve_small)
from ._equilibria import equilibrium, stability
from .._model import GranularModel, mass_residual, tangent_basis, tangent_jacobian


# Per-element outcome codes of `settle` (`Settled.status`).
STATUS_STEADY = 0  # came to rest at a stable equilibrium (Newton-polished)
STATUS_TIME_LIMIT = 1  # t_max reached before the flow came to rest
STATUS_MAX_STEPS = 2  # the ODE solver ran out of steps
STATUS_NOT_AN_ATTRACTOR = 3  # at rest, but not at a stable equilibrium Newton confirms
STATUS_SOLVER_FAILED = 4  # the ODE solver failed (step size collapse, non-finite values)
# The default longest integration time. A cluster's near-empty boxes drain like 1/t
# (F ~ n^2 there, so F' -> 0): a ring of 6 from the uniform state at B = 1.05-2.3 ends
# within 4e-7 of its single cluster at t = 1e7 but comes to rest only at ~1e8. Elements
# that rest sooner stop at their event, so a longer limit costs only the ones still
# moving: several clusters that coarsen over near-empty boxes (a row of 8 at B > 2),
# which take ~1e4 steps per 1e9 time units.
DEFAULT_T_MAX = 1e9

STATUS_NAMES = {
    STATUS_STEADY: "steady",
    STATUS_TIME_LIMIT: "time limit reached",
    STATUS_MAX_STEPS: "max ODE steps reached",
    STATUS_NOT_AN_ATTRACTOR: "rest point not a stable equilibrium",
    STATUS_SOLVER_FAILED: "ODE solver failed",
}


class Settled(eqx.Module):
    """Outcome of `settle` (with a leading batch axis after `sweep`).

    **Fields:** `final` — the attractor (Newton-polished equilibrium when `converged`,
    else the last integrated state); `integrated` — the raw ODE end state; `time` —
    integration time used; `converged` — reached rest at an equilibrium that Newton
    confirms; `stable` — that equilibrium is linearly stable; `status` — see
    `STATUS_NAMES`; `kicks` — escapes from unstable rest points; `steps` — accepted
    plus rejected ODE steps over all rounds.
    """

    final: jax.Array
    integrated: jax.Array
    time: jax.Array
    converged: jax.Array
    stable: jax.Array
    status: jax.Array
    kicks: jax.Array
    steps: jax.Array


def _field(t, y, args):
    model, B = args[0], args[1]
    return model.vector_field(y, B)


def near_rest(model, B, y, f, tol):
    """The rest test of `settle` and `settle_many`: the Newton step to the nearest
    equilibrium, from `y` where dn/dt = `f`, is finite and below `tol` (max-norm).

    It measures the distance to the rest point in state space, whatever the flux scale.
    (A threshold on |dn/dt| either sits below the integrator's noise floor, which is
    ~rtol·|n|·|λ|, or fires at once from a dense cluster where every flux is tiny.)
    Near a fold ghost the Jacobian is nearly singular and the step is large, so slow
    passages are not mistaken for rest; unstable rest points are handled by kicks.
    `f` is passed in because the lanes already hold it (Tsit5's last stage).
    """
    r = jnp.concatenate([f[:-1], jnp.sum(y, keepdims=True) - 1.0])  # mass_residual, from f
    step = solve_small(jax.jacfwd(mass_residual)(y, (model, B)), r)
    return jnp.all(jnp.isfinite(step)) & (jnp.max(jnp.abs(step)) < tol)


def _at_rest(t, y, args, **kwargs):
    # diffrax's event form of `near_rest`.
    model, B, tol = args[0], args[1], args[2]
    return near_rest(model, B, y, model.vector_field(y, B), tol)


def _kick_direction(model: GranularModel, n, B):
    """Real part of the most unstable tangent eigenvector, as a unit vector in R^N."""
    Jt = tangent_jacobian(model, B, n)
    values, vectors = eig(Jt)
    v = vectors[:, jnp.argmax(values.real)].real
    direction = jnp.asarray(tangent_basis(model.n_boxes)) @ v
    # Deterministic sign: the largest component points into the box that gains.
    direction = direction * jnp.sign(direction[jnp.argmax(jnp.abs(direction))])
    return direction / jnp.linalg.norm(direction)


def _conclude_round(model, B, y_end, t_end, t_used, at_rest, time_limit, max_steps_hit, kicks, steps,
                    new_steps, *, t_max, steady_tol, max_kicks, kick_min, kick_max):
    """What `settle` does when one integration round ends (shared with `settle_many`).

    The end state `y_end` (after `t_end` more time; `at_rest`, `time_limit`,
    `max_steps_hit` say why the round ended, none of them: the solver failed) is polished
    by `equilibrium` and classified by `stability`. At an unstable rest point with kicks
    and time left, `retry` is set and `y_next` is the kicked state to integrate from.
    Returns a dict of `retry, y_next, final, converged, stable, status, t_used, kicks, steps`.
    """
    t_used = t_used + t_end
    # At t_max the rest test is the event's, the distance to the equilibrium, but
    # measured by Newton to convergence: a flow slower than t_max that is already within
    # `steady_tol` of its equilibrium is at rest. That is a start at a cluster deep in the
    # clustered regime, whose near-empty boxes fill at rates ~exp(-N^2 B) (1e-10 for a
    # ring of 6 at B = 1.3); Newton diverges from boxes far below their equilibrium
    # value (F ~ n^2 there), so such boxes start it at `steady_tol` instead, from
    # where it descends to the root.
    floor = jnp.maximum(y_end, steady_tol)
    lifted = floor.at[jnp.argmax(y_end)].add(1.0 - jnp.sum(floor))
    lift = time_limit & jnp.any(y_end < steady_tol)
    eq = equilibrium(model, B, jnp.where(lift, lifted, y_end))
    # The polished point must be the rest point we reached, not a far-away root.
    distance = jnp.max(jnp.abs(eq.n - y_end))
    near = distance < 1e-4
    at_rest = at_rest | (time_limit & eq.converged & (distance < steady_tol))
    converged = at_rest & eq.converged & near
    stab = stability(model, B, eq.n)
    stable = converged & stab.stable
    unstable_rest = converged & (stab.n_unstable > 0)
    status = jnp.select(
        [stable, converged | at_rest, time_limit, max_steps_hit],
        [STATUS_STEADY, STATUS_NOT_AN_ATTRACTOR, STATUS_TIME_LIMIT, STATUS_MAX_STEPS],
        default=STATUS_SOLVER_FAILED,
    )
    direction = _kick_direction(model, eq.n, B)
    size = jnp.clip(100 * steady_tol, kick_min, kick_max)
    # Keep the kicked state inside the simplex.
    room = jnp.min(jnp.where(direction < 0, eq.n / jnp.maximum(-direction, 1e-300), jnp.inf))
    size = jnp.minimum(size, 0.5 * room)
    retry = unstable_rest & (kicks < max_kicks) & (t_used < t_max)
    return dict(
        retry=retry,
        y_next=jnp.where(retry, eq.n + size * direction, y_end),
        final=jnp.where(converged, eq.n, y_end),
        converged=converged,
        stable=stable,
        status=status,
        t_used=t_used,
        kicks=kicks + retry,
        steps=steps + new_steps,
    )


_POSITIVE_OPTIONS = ("t_max", "rtol", "atol", "steady_tol", "kick_min", "kick_max")
_COUNT_OPTIONS = {"max_steps": 1, "max_kicks": 0, "service": 1, "patience": 1}


NOT_DIFFERENTIABLE = (
    "{where} is not differentiable (its end state comes from integration, kicks and a "
    "nonsymmetric eigen-decomposition); differentiate `equilibrium(model, B, final)` at the "
    "settled state instead, which has implicit gradients")


def check_settle_options(where: str, options: dict) -> None:
    """Refuse, on the host, settings of `settle` that no solve can honour: tolerances and
    times that are not finite and > 0, step and kick counts below their minimum, and names
    `settle` does not know. Traced values (a vmapped tolerance) are left to the solver."""
    for name, value in options.items():
        if isinstance(value, jax.core.Tracer) or value is None:
            continue
        if name in _POSITIVE_OPTIONS:
            check_tolerance(where, name, value)
        elif name in _COUNT_OPTIONS:
            check_count(where, name, value, minimum=_COUNT_OPTIONS[name])
        else:
            known = ", ".join(_POSITIVE_OPTIONS + tuple(_COUNT_OPTIONS))
            raise TypeError(f"`{where}` got an unknown option {name}={value!r}; settle's options are {known}.")


def settle(
    model: GranularModel,
    B,
    n0,
    *,
    t_max: float = DEFAULT_T_MAX,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    steady_tol: float = 1e-7,
    max_steps: int = 100_000,
    max_kicks: int | None = None,
    kick_min: float = 1e-6,
    kick_max: float = 1e-3,
) -> Settled:
    r"""Integrate $dn/dt$ (Tsit5, adaptive PID steps) from `n0` at `B` to its attractor.

    The solve stops when the Newton step to the nearest equilibrium is below
    `steady_tol` (max-norm, in fractions) or at `t_max`; a state at `t_max` within
    `steady_tol` of the equilibrium Newton converges to counts as at rest too (a deep
    cluster's empty boxes fill far slower than any t_max, but it already sits there). The
    end state is polished by `equilibrium` and tested with `stability`. At an unstable rest point
    the state is moved by δ along the most unstable eigenvector, with
    δ = clip(100·steady_tol, kick_min, kick_max) (so the kicked state is well
    outside the rest test), and integration resumes; at most `max_kicks`
    times (default N: each kick can lose one unstable direction).

    Pure; jit/vmap safe; failures are per-element `status` codes, never exceptions.
    For many elements use `settle_many` (or `sweep`): the same answers, without a vmapped
    loop's wait for its slowest element.
    """
    require_x64("settle")
    check_settle_options("settle", dict(t_max=t_max, rtol=rtol, atol=atol, steady_tol=steady_tol,
                                        max_steps=max_steps, max_kicks=max_kicks, kick_min=kick_min,
                                        kick_max=kick_max))
    B = check_positive_B("settle", B)
    N = model.n_boxes
    n0 = check_fractions("settle", "n0", n0, N, atol=1e-9)
    model, B, n0 = refuse_derivatives((model, B, n0), NOT_DIFFERENTIABLE.format(where="settle"))
    max_kicks = N if max_kicks is None else max_kicks
    options = dict(t_max=float(t_max), rtol=float(rtol), atol=float(atol), steady_tol=float(steady_tol),
                   max_steps=int(max_steps), max_kicks=int(max_kicks), kick_min=float(kick_min),
                   kick_max=float(kick_max))
    return _settle(model, B, jnp.asarray(n0), options)


@compiled  # an eager call would otherwise trace and compile its loop again every time (3-4 s)
def _settle(model, B, n0, options):
    # `options` (Python numbers) are static: one program per model structure and options.
    t_max, rtol, atol, steady_tol = options["t_max"], options["rtol"], options["atol"], options["steady_tol"]
    max_steps, max_kicks = options["max_steps"], options["max_kicks"]
    kick_min, kick_max = options["kick_min"], options["kick_max"]
    term = diffrax.ODETerm(_field)
    solver = diffrax.Tsit5()
    controller = diffrax.PIDController(rtol=rtol, atol=atol)
    event = diffrax.Event(_at_rest)

    def integrate_from(y, t_used):
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0=0.0,
            t1=t_max - t_used,
            dt0=None,
            y0=y,
            args=(model, B, steady_tol),
            stepsize_controller=controller,
            event=event,
            saveat=diffrax.SaveAt(t1=True),
            max_steps=max_steps,
            throw=False,
        )
        return sol.ys[-1], sol.ts[-1], sol.result, sol.stats["num_steps"]

    def body(carry):
        y, t_used, kicks, _, _, _, (_, _, steps) = carry
        y_end, t_end, result, new_steps = integrate_from(y, t_used)
        c = _conclude_round(
            model, B, y_end, t_end, t_used,
            result == diffrax.RESULTS.event_occurred,
            result == diffrax.RESULTS.successful,
            result == diffrax.RESULTS.max_steps_reached,
            kicks, steps, new_steps,
            t_max=t_max, steady_tol=steady_tol, max_kicks=max_kicks, kick_min=kick_min, kick_max=kick_max,
        )
        return (c["y_next"], c["t_used"], c["kicks"], c["retry"], (c["final"], y_end), c["converged"],
                (c["stable"], c["status"], c["steps"]))

    def cond(carry):
        return carry[3]

    zero = jnp.asarray(0.0)
    init = (
        n0,
        zero,
        jnp.asarray(0),
        jnp.asarray(True),
        (n0, n0),
        jnp.asarray(False),
        (jnp.asarray(False), jnp.asarray(STATUS_SOLVER_FAILED), jnp.asarray(0)),
    )
    y, t_used, kicks, _, (final, y_end), converged, (stable, status, steps) = jax.lax.while_loop(
        cond, body, init
    )
    return Settled(
        final=final,
        integrated=y_end,
        time=t_used,
        converged=converged,
        stable=stable,
        status=status,
        kicks=kicks,
        steps=steps,
    )


def _driven_field(t, y, args):
    model, drive = args
    return model.vector_field(y, drive(t) if callable(drive) else drive)


def trajectory(model: GranularModel, B, n0, ts, *, rtol: float = 1e-8, atol: float = 1e-10,
               max_steps: int = 100_000):
    """States at the times `ts` (increasing, from t=0) of the flow from `n0` at `B`.

    Returns `(ys, ok)`: `ys` of shape (len(ts), N) and `ok`, whether diffrax succeeded.
    B may be a callable `B(t)` for a time-dependent drive. Pure; jit/vmap safe.
    """
    require_x64("trajectory")
    N = model.n_boxes
    n0 = check_fractions("trajectory", "n0", n0, N, atol=1e-9)
    ts = as_float64("trajectory", "ts", ts)
    drive = B if callable(B) else check_positive_B("trajectory", B)
    # A module-level field with the drive in `args`: diffrax's compiled solve is then
    # found again on the next call (a closure made here is a new function each call,
    # and each call compiled anew, ~2 s).
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_driven_field),
        diffrax.Tsit5(),
        t0=0.0,
        t1=ts[-1],
        dt0=None,
        y0=jnp.asarray(n0),
        args=(model, drive),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps,
        throw=False,
    )
    return sol.ys, sol.result == diffrax.RESULTS.successful
