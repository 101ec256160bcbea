r"""Settling many elements with persistent lanes: a fixed set of integrator slots that refill.

A vmapped `settle` is one `while_loop` over the whole batch, so it runs until its slowest
element is done and every other element idles from the moment it finishes. In the seed
sweep the step counts are very uneven (mean ~62; up to ~2700 from the cluster within
~1e-4 of the fold B_sn ~ 0.728, where the flow crawls past the fold's ghost), so most of a
chunk's work is idling (utilisation 0.43 for vmapped chunks of 256). Here L lanes each step their own
element; when an element's round ends (at rest, time limit, step limit, failure) the
lane is *serviced*: the round is concluded exactly as `settle` concludes it (Newton
polish, stability, kick along the most unstable eigenvector and resume, or write the
result) and a finished lane loads the next pending element. The loop ends when every
element is written. The number of loop iterations is then about

$$\frac{1}{L}\sum_i \text{steps}_i + \text{tail}
\qquad\text{instead of}\qquad \sum_{\text{chunks}} \max_{i\in\text{chunk}} \text{steps}_i .$$

**The step.** Tsit5 with diffrax's own Butcher tableau (`diffrax.Tsit5.tableau`, FSAL),
written out stage by stage so that XLA fuses it, and diffrax's `PIDController` for the
step size (`init` picks the first step, `adapt_step_size` accepts or rejects), with the
same bookkeeping as `diffrax.diffeqsolve` (NaN errors count as infinite, steps end
exactly on `t1`, `max_steps` counts accepted plus rejected steps). The rest test is
`settle`'s — the Newton step to the nearest equilibrium below `steady_tol` — with the
small linear solve written out too (Gaussian elimination with partial pivoting; a
batched LAPACK call per step costs more than the rest of the step on a CPU). So each
element follows the same steps as in `settle`, up to rounding.

**Servicing.** Concluding a round costs a Newton solve and two small eigenproblems, so
it is not done for every lane on every step: finished lanes wait until `service` of
them are waiting, or `patience` steps have passed since the last service with some
waiting, or nothing is left running; then up to `service` of them are gathered, concluded
and refilled in one batched call (`lax.cond`, so the Newton solve only runs on those
iterations). Waiting lanes are a small, bounded loss of utilisation.

**Cost.** Each round's first iteration only tests rest at t = 0 (as diffeqsolve does
before its first step), which costs one lane-iteration per round. What remains idle is the
tail: once nothing is pending, lanes run empty while the last slow elements finish
(seed sweep, 128 lanes: utilisation ~0.69, against 0.43 for the vmapped chunks).

Pure; jit-able; vmap-able (a vmapped call turns the `lax.cond` into a select and loses the
savings, but gives the same answer). Nothing assumes a CPU.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp

from .._core import check_fractions, check_positive_B, refuse_derivatives, require_x64
from ._integrate import (DEFAULT_T_MAX, NOT_DIFFERENTIABLE, STATUS_SOLVER_FAILED, Settled, _conclude_round, _field,
                         check_settle_options, near_rest)
from .._model import GranularModel


# Lane phases (`outcome`): FRESH and RUNNING step; the positive ones wait for service.
_EMPTY = -2
_FRESH = -1  # a new round: its first iteration only tests rest at t = 0
_RUNNING = 0
_AT_REST = 1
_TIME_LIMIT = 2
_MAX_STEPS = 3
_FAILED = 4
_LOAD = 5  # an unused lane at the start: the first service gives it an element

_TABLEAU = diffrax.Tsit5.tableau
_ERROR_ORDER = diffrax.Tsit5().error_order(diffrax.ODETerm(_field))


def default_lanes() -> int:
    """Lanes per device: 128 on CPUs, 16384 on accelerators.

    On a CPU a step costs a fixed overhead plus a part proportional to the lanes
    (experiments/bench_sweep.py measures both), so idle lanes cost nearly in full and few
    lanes keep the tail (the last, slowest elements) cheap; 128 beat 64 and 256 on the
    seed sweep. On a GPU a step costs about the same for any batch up to many thousands."""
    return 128 if jax.default_backend() == "cpu" else 16384


def _tsit5_step(model, B, dt, y0, f0):
    """One Tsit5 step from (y0, f0 = f(y0)): (y1, error estimate, f(y1))."""
    ks = [f0]
    for a in _TABLEAU.a_lower[:-1]:
        yi = y0 + dt * sum(float(a_j) * k for a_j, k in zip(a, ks))
        ks.append(model.vector_field(yi, B))
    # Tsit5 is FSAL: the last stage is evaluated at y1 itself.
    y1 = y0 + dt * sum(float(b_j) * k for b_j, k in zip(_TABLEAU.b_sol, ks) if b_j != 0)
    ks.append(model.vector_field(y1, B))
    error = dt * sum(float(e_j) * k for e_j, k in zip(_TABLEAU.b_error, ks))
    return y1, error, ks[-1]


def _prev_ulps(t, n):
    """t moved n representable floats down (n times nextafter(., -inf)), for t > 0: the
    positive float64s are ordered like their bit patterns."""
    bits = jax.lax.bitcast_convert_type(t, jnp.int64)
    return jnp.where(t > n * 5e-324, jax.lax.bitcast_convert_type(bits - n, jnp.float64), t)


def _round_init(model, B, y0, t_used, controller, t_max, steady_tol):
    """Start one integration round at t = 0 towards t1 = t_max - t_used, as diffeqsolve does.

    (diffeqsolve also tests a boolean event at t0 and stops with no step if it holds; here
    that test is the lane's first iteration, `_FRESH`, so that one compiled rest test serves.)
    """
    term = diffrax.ODETerm(_field)
    args = (model, B, steady_tol)
    t1 = t_max - t_used
    tnext, (inv, prev, _) = controller.init(term, 0.0, t1, y0, None, args, diffrax.Tsit5().func, _ERROR_ORDER)
    tnext = jnp.minimum(tnext, t1)
    outcome = jnp.where(0.0 < t1, _FRESH, _TIME_LIMIT)
    return dict(y=y0, f=model.vector_field(y0, B), tprev=jnp.zeros(()), tnext=tnext, t1=t1,
                t1_floor=_prev_ulps(t1, 100), inv=inv, prev=prev, round_steps=jnp.zeros((), jnp.int64),
                outcome=outcome.astype(jnp.int64))


def _advance(model, B, lane, controller, steady_tol, max_steps):
    """One step of one lane (accepted or rejected), with diffeqsolve's bookkeeping; a
    `_FRESH` lane only tests whether it is at rest already (the step is discarded)."""
    y, tprev, tnext, t1 = lane["y"], lane["tprev"], lane["tnext"], lane["t1"]
    fresh = lane["outcome"] == _FRESH
    y1, error, f1 = _tsit5_step(model, B, tnext - tprev, y, lane["f"])
    error = jnp.where(jnp.isnan(error), jnp.inf, error)
    keep, tprev_new, tnext_new, _, (inv, prev, _), result = controller.adapt_step_size(
        tprev, tnext, y, y1, None, error, _ERROR_ORDER, (lane["inv"], lane["prev"], False))
    tprev_new = jnp.minimum(tprev_new, t1)
    # diffrax's _clip_to_end: steps within 100 ULP of t1 end on t1.
    clip = tnext_new > lane["t1_floor"]
    tnext_new = jnp.where(clip, jnp.where(keep, t1, tprev_new + 0.5 * (t1 - tprev_new)), tnext_new)
    y_new = jnp.where(keep, y1, y)
    f_new = jnp.where(keep, f1, lane["f"])
    steps = lane["round_steps"] + 1
    rest = (keep | fresh) & near_rest(model, B, jnp.where(fresh, y, y_new), jnp.where(fresh, lane["f"], f_new),
                                      steady_tol)
    failed = result != diffrax.RESULTS.successful
    outcome = jnp.select(
        [rest, failed, tprev_new >= t1, steps >= max_steps],
        [_AT_REST, _FAILED, _TIME_LIMIT, _MAX_STEPS],
        default=_RUNNING,
    )
    new = dict(y=y_new, f=f_new, tprev=tprev_new, tnext=tnext_new, t1=t1, t1_floor=lane["t1_floor"],
               inv=inv, prev=prev, round_steps=steps, outcome=outcome)
    first = dict(lane, outcome=jnp.where(rest, _AT_REST, _RUNNING))
    return jax.tree_util.tree_map(
        lambda a, f, b: jnp.where(lane["outcome"] == _RUNNING, a, jnp.where(fresh, f, b)).astype(b.dtype),
        new, first, lane)


def settle_many(
    model: GranularModel,
    B,
    n0,
    *,
    count=None,
    lanes: int | None = None,
    service: int | None = None,
    patience: int = 32,
    t_max: float = DEFAULT_T_MAX,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    steady_tol: float = 1e-7,
    max_steps: int = 100_000,
    max_kicks: int | None = None,
    kick_min: float = 1e-6,
    kick_max: float = 1e-3,
    with_stats: bool = False,
) -> Settled:
    r"""`settle` every pair (B[i], n0[i]) with `lanes` persistent lanes (see the module doc).

    **Arguments:** `B` (M,) and `n0` (M, N) float64; `count` — only the first `count`
    elements are settled (may be traced, so one compiled shape serves any count <= M; the
    rest of the output is unspecified); `lanes` — integrator slots (default
    `default_lanes()`, at most M); `service` — most lanes concluded per service (default
    max(1, lanes // 4)); `patience` — most steps a finished lane waits for service while
    others run. The other options are `settle`'s, with the same meaning and defaults.

    **Returns:** `Settled` with a leading axis M, element i in row i whatever the order in
    which elements finish; the same answers as `jax.vmap(settle)` up to rounding. With
    `with_stats=True`, `(Settled, stats)`: `stats` counts loop `iterations`, `stepping`
    (iterations with a lane running), `busy` (lane-steps that advanced an element; equals
    `sum(steps)`) and `services`; lane utilisation is busy / (iterations · lanes).

    Pure; jit/vmap safe; failures are per-element `status` codes, never exceptions.
    """
    require_x64("settle_many")
    check_settle_options("settle_many", dict(t_max=t_max, rtol=rtol, atol=atol, steady_tol=steady_tol,
                                             max_steps=max_steps, max_kicks=max_kicks, kick_min=kick_min,
                                             kick_max=kick_max))
    N = model.n_boxes
    B = check_positive_B("settle_many", jnp.asarray(B))
    n0 = check_fractions("settle_many", "n0", n0, N, atol=1e-9)
    model, B, n0 = refuse_derivatives((model, B, n0), NOT_DIFFERENTIABLE.format(where="settle_many"))
    M = B.shape[0]
    if B.ndim != 1 or n0.shape != (M, N):
        raise ValueError(f"`settle_many` needs B of shape (M,) and n0 of shape (M, {N}), got {B.shape} and {n0.shape}.")
    count = M if count is None else count
    out, stats = _settle_groups(
        model, B[None], n0[None], jnp.asarray(count, jnp.int64)[None], lanes=lanes, service=service,
        patience=patience, t_max=t_max, rtol=rtol, atol=atol, steady_tol=steady_tol, max_steps=max_steps,
        max_kicks=max_kicks, kick_min=kick_min, kick_max=kick_max)
    out = jax.tree_util.tree_map(lambda x: x[0], out)
    return (out, stats) if with_stats else out


def _settle_groups(model, B, n0, count, *, lanes=None, service=None, patience=32, t_max=DEFAULT_T_MAX, rtol=1e-8,
                   atol=1e-10, steady_tol=1e-7, max_steps=100_000, max_kicks=None, kick_min=1e-6, kick_max=1e-3,
                   constrain=lambda x: x):
    """The engine on G independent groups (one per device in a sharded sweep): B (G, m),
    n0 (G, m, N), count (G,). Each group has its own lanes and queue; the groups share one
    loop and one `lax.cond` per service (a group with nothing waiting passes), so with the
    group axis sharded nothing crosses devices but a few scalar reductions per step.
    `constrain` pins the sharding of the carry (identity on one device)."""
    G, M, N = n0.shape
    L = min(lanes or default_lanes(), M)
    D = min(service or max(1, L // 4), L)
    count = jnp.minimum(count, M)
    max_kicks = N if max_kicks is None else max_kicks
    controller = diffrax.PIDController(rtol=rtol, atol=atol)
    conclude_options = dict(t_max=t_max, steady_tol=steady_tol, max_kicks=max_kicks, kick_min=kick_min,
                            kick_max=kick_max)
    per_lane = jax.vmap
    if G == 1:
        # One group: no batch axis, so the `lax.cond`s inside a service stay conditionals.
        def per_group(f):
            def one(*args):
                out = f(*jax.tree_util.tree_map(lambda x: x[0], args))
                return jax.tree_util.tree_map(lambda x: x[None], out)
            return one
    else:
        per_group = jax.vmap

    def init_rounds(Bs, ys, t_used):
        return per_lane(lambda b, y, t: _round_init(model, b, y, t, controller, t_max, steady_tol))(Bs, ys, t_used)

    def init_group(B, n0):
        # Unused lanes, filled by the first services (one compiled round start serves all).
        lane = jax.eval_shape(lambda: init_rounds(B[:L], n0[:L], jnp.zeros(L)))
        lane = {k: jnp.zeros(v.shape, v.dtype) for k, v in lane.items()}
        lane.update(y=n0[:L], outcome=jnp.full(L, _LOAD, jnp.int64), elem=jnp.full(L, M, jnp.int64), B=B[:L],
                    t_used=jnp.zeros(L), kicks=jnp.zeros(L, jnp.int64), steps=jnp.zeros(L, jnp.int64))
        return lane

    lane = per_group(init_group)(B, n0)
    out = Settled(
        final=jnp.zeros((G, M, N)), integrated=jnp.zeros((G, M, N)), time=jnp.zeros((G, M)),
        converged=jnp.zeros((G, M), bool), stable=jnp.zeros((G, M), bool),
        status=jnp.full((G, M), STATUS_SOLVER_FAILED, jnp.int64), kicks=jnp.zeros((G, M), jnp.int64),
        steps=jnp.zeros((G, M), jnp.int64),
    )
    next_elem = jnp.zeros((G,), jnp.int64)
    since = jnp.zeros((G,), jnp.int64)
    lane, out, next_elem, since = constrain((lane, out, next_elem, since))
    stats = dict(iterations=jnp.zeros((), jnp.int64), stepping=jnp.zeros((), jnp.int64),
                 busy=jnp.zeros((), jnp.int64), services=jnp.zeros((), jnp.int64),
                 lanes=jnp.asarray(G * L, jnp.int64))

    def serve_group(lane, out, next_elem, since, due, B, n0, count):
        waiting = (lane["outcome"] > _RUNNING) & due
        (idx,) = jnp.nonzero(waiting, size=D, fill_value=L)
        valid = idx < L
        g = jax.tree_util.tree_map(lambda x: x[jnp.minimum(idx, L - 1)], lane)
        o = g["outcome"]
        c = per_lane(lambda b, y, t, tu, rest, tl, ms, k, s, rs: _conclude_round(
            model, b, y, t, tu, rest, tl, ms, k, s, rs, **conclude_options))(
            g["B"], g["y"], g["tprev"], g["t_used"], o == _AT_REST, o == _TIME_LIMIT, o == _MAX_STEPS,
            g["kicks"], g["steps"], g["round_steps"])
        load = o == _LOAD
        retry = c["retry"] & valid & ~load
        done = valid & ~retry
        target = jnp.where(done & ~load, g["elem"], M)
        values = dict(final=c["final"], integrated=g["y"], time=c["t_used"], converged=c["converged"],
                      stable=c["stable"], status=c["status"], kicks=c["kicks"], steps=c["steps"])
        out = Settled(**{k: getattr(out, k).at[target].set(v.astype(getattr(out, k).dtype), mode="drop")
                         for k, v in values.items()})
        # Finished lanes take the next pending elements, in order.
        new_elem = jnp.where(done, next_elem + jnp.cumsum(done) - 1, g["elem"]).astype(jnp.int64)
        next_elem = next_elem + jnp.sum(done)
        e = jnp.minimum(new_elem, M - 1)
        y_start = jnp.where(retry[:, None], c["y_next"], n0[e])
        B_start = jnp.where(retry, g["B"], B[e])
        t_used = jnp.where(retry, c["t_used"], 0.0)
        fresh = init_rounds(B_start, y_start, t_used)
        fresh["outcome"] = jnp.where(new_elem < count, fresh["outcome"], _EMPTY)
        fresh.update(elem=new_elem, B=B_start, t_used=t_used,
                     kicks=jnp.where(retry, c["kicks"], 0), steps=jnp.where(retry, c["steps"], 0))
        lane = jax.tree_util.tree_map(lambda x, v: x.at[idx].set(v.astype(x.dtype), mode="drop"), lane, fresh)
        return lane, out, next_elem, jnp.where(due, 0, since)

    def serve(carry):
        lane, out, next_elem, since, due, stats = carry
        lane, out, next_elem, since = per_group(serve_group)(lane, out, next_elem, since, due, B, n0, count)
        return lane, out, next_elem, since, due, dict(stats, services=stats["services"] + 1)

    def body(carry):
        lane, out, next_elem, since, stats = carry
        running = lane["outcome"] == _RUNNING  # (a _FRESH lane does not advance its element)
        stepped = per_group(per_lane(lambda b, ln: _advance(model, b, ln, controller, steady_tol, max_steps)))(
            lane["B"], {k: lane[k] for k in _STEP_KEYS})
        lane = dict(lane, **stepped)
        stats = dict(stats, iterations=stats["iterations"] + 1, stepping=stats["stepping"] + jnp.any(running),
                     busy=stats["busy"] + jnp.sum(running))
        n_wait = jnp.sum(lane["outcome"] > _RUNNING, axis=1)
        n_run = jnp.sum((lane["outcome"] == _RUNNING) | (lane["outcome"] == _FRESH), axis=1)
        since = since + 1
        due = (n_wait >= D) | ((n_wait > 0) & ((since >= patience) | (n_run == 0)))
        carry = (lane, out, next_elem, since, due, stats)
        lane, out, next_elem, since, _, stats = jax.lax.cond(jnp.any(due), serve, lambda c: c, carry)
        return constrain((lane, out, next_elem, since)) + (stats,)

    def cond(carry):
        return jnp.any(carry[0]["outcome"] != _EMPTY)

    lane, out, _, _, stats = jax.lax.while_loop(cond, body, (lane, out, next_elem, since, stats))
    return out, stats


_STEP_KEYS = ("y", "f", "tprev", "tnext", "t1", "t1_floor", "inv", "prev", "round_steps", "outcome")
