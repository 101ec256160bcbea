r"""Finite-P dynamics: the exact jump process (Gillespie) and binomial tau-leaping.

P beads sit in N boxes with integer counts $m_k$. Over each wall $w = (i, j)$ one bead
jumps from box i to box j at rate $u_w(m_i) = P\,F(m_i/P;\,c_w B, N)$ (and from j to i at
$u_w(m_j)$); the flux law already holds A. The mean of $m/P$ then follows the core ODE
$dn_k/dt = \sum_w F(n_j) - F(n_k)$ up to $O(1/P)$ corrections. Each wall gives two
directed *hops*; hop h moves a bead from `src[h]` to `dst[h]`.

Time is cut into segments $(t_{s-1}, t_s]$ with a constant B on each. Inside a segment the
Gillespie algorithm is exact. At a segment end the pending event is discarded and the
waiting time redrawn, which is exact because exponential waiting times are memoryless;
the counts at the segment ends are the fixed-shape output.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import as_float64, compiled, is_concrete, require_x64


def hop_rates(model, B, counts, P):
    r"""Rate of every directed hop, $P\,F(m_{src}/P;\,c_w B, N)$ (0 from an empty box). Shape (H,)."""
    src, _, _ = model.topology.hops
    rate = P * model.hop_fluxes(counts / P, B)
    return jnp.where(counts[..., src] > 0, rate, 0.0)


def check_counts(where: str, counts, N: int):
    """Integer counts, shape (N,), non-negative, total >= 1. Returns an int64 array."""
    arr = jnp.asarray(counts)
    if not jnp.issubdtype(arr.dtype, jnp.integer):
        raise TypeError(f"`{where}(counts0=...)` must hold integers, got dtype {arr.dtype}.")
    if arr.shape != (N,):
        raise ValueError(f"`{where}(counts0=...)` must have shape ({N},), got {arr.shape}.")
    if is_concrete(arr):
        a = np.asarray(arr)
        if np.any(a < 0):
            raise ValueError(f"`{where}(counts0=...)` has negative counts: {a.tolist()}.")
        if a.sum() < 1:
            raise ValueError(f"`{where}` needs P >= 1 beads, got counts0={a.tolist()} (P={a.sum()}).")
    return arr.astype(jnp.int64)


def check_model_rates(where: str, model, B, P: int):
    """Refuse a flux law that gives negative (or NaN) rates, checked on all m = 0..P at B."""
    if not (is_concrete(B) and all(is_concrete(x) for x in jax.tree_util.tree_leaves(model))):
        return
    B = np.atleast_1d(np.asarray(B, dtype=np.float64))
    m = np.arange(int(P) + 1, dtype=np.float64)
    Bs = np.unique(B[np.isfinite(B)])[:64]
    for b in Bs:
        rates = np.asarray(P * model.flux(jnp.asarray(m / P), float(b), model.n_boxes))
        if np.any(~(rates >= 0)):
            k = int(np.argmax(~(rates >= 0)))
            raise ValueError(
                f"`{where}` needs non-negative jump rates, but the flux law gives rate "
                f"{rates[k]!r} at m={k}, B={b!r} (is the flux's A negative?)."
            )


class JumpPath(eqx.Module):
    """Output of `simulate_jump`. Under vmap every field gains a leading batch axis.

    **Fields:** `ts` (K,) record times; `counts` (K, N) integer counts at those times;
    `events` — number of jumps (exact) or leaps (tau) taken.
    """

    ts: jax.Array
    counts: jax.Array
    events: jax.Array


def _gillespie_segment(model, P, tables, carry, t_end, B):
    src, dst, wall, delta = tables

    def cond(c):
        return c[0] < t_end

    def body(c):
        t, m, key, ev, draws = c
        # One key per draw, folded from the run's key and the event number: cheaper under
        # vmap than splitting a carried key, and still reproducible.
        u = jax.random.uniform(jax.random.fold_in(key, draws), (2,), minval=jnp.finfo(jnp.float64).tiny)
        rates = hop_rates(model, B, m, P)
        cum = jnp.cumsum(rates)
        R = cum[-1]
        t_new = t - jnp.log(u[0]) / R  # R = 0 gives t_new = inf: nothing moves any more
        jump = t_new < t_end
        h = jnp.minimum(jnp.sum(cum < u[1] * R), len(src) - 1)
        m = jnp.where(jump, m + delta[h], m)
        return (jnp.where(jump, t_new, t_end), m, key, ev + jump.astype(ev.dtype), draws + 1)

    return jax.lax.while_loop(cond, body, carry)


_INVERSION_TERMS = 64


def _binomial(key, n, p):
    """Binomial(n, p) draws (as floats), cheap under vmap.

    With q = min(p, 1 - p): when n q <= 16 the draw is exact, by inverting the CDF over
    64 terms (the tail beyond 64 has probability < 1e-15 for a mean <= 16). Otherwise it
    is the normal approximation, rounded and clipped to [0, n]; its error is O(1/sqrt(nq))
    in the skewness, below the tau-leap error it serves. `jax.random.binomial` is exact
    but uses rejection loops that cost ~10x more per leap under vmap.
    """
    k_u, k_z = jax.random.split(key)
    flip = p > 0.5
    q = jnp.clip(jnp.where(flip, 1.0 - p, p), 0.0, 0.5)
    mean = n * q
    u = jax.random.uniform(k_u, jnp.shape(n))
    z = jax.random.normal(k_z, jnp.shape(n))
    # Inversion: pmf(k+1) = pmf(k) (n-k)/(k+1) q/(1-q), starting at (1-q)^n.
    ratio = q / (1.0 - q)
    pmf = jnp.exp(n * jnp.log1p(-q))

    def term(k, acc):
        count, pmf, cdf = acc
        count = count + (cdf < u)
        pmf = pmf * jnp.maximum(n - k, 0.0) / (k + 1) * ratio
        return count, pmf, cdf + pmf

    count, _, _ = jax.lax.fori_loop(0, _INVERSION_TERMS, term, (jnp.zeros_like(n), pmf, pmf), unroll=8)
    count = jnp.minimum(count, n)
    normal = jnp.clip(jnp.round(mean + jnp.sqrt(mean * (1.0 - q)) * z), 0.0, n)
    draw = jnp.where(mean <= 16.0, count, normal)
    draw = jnp.where(q > 0, draw, 0.0)
    return jnp.where(flip, n - draw, draw)


def _tau_segment(model, P, tables, carry, t_end, B, epsilon):
    src, dst, wall, delta = tables
    N = model.n_boxes
    H = len(src)
    # Hops grouped by source box, for the sequential-binomial multinomial split.
    order = [np.flatnonzero(src == k) for k in range(N)]
    depth = max(len(o) for o in order)
    slot = np.full((N, depth), H, dtype=np.int64)  # H = padding: a zero-rate dummy hop
    for k, o in enumerate(order):
        slot[k, : len(o)] = o

    def cond(c):
        return c[0] < t_end

    def body(c):
        t, m, key, ev, draws = c
        sub = jax.random.fold_in(key, draws)
        rates = hop_rates(model, B, m, P)
        out = jax.ops.segment_sum(rates, src, N)
        inn = jax.ops.segment_sum(rates, dst, N)
        mu, var = inn - out, inn + out
        # Cao-Gillespie-Petzold (2006) step: the expected change of each box count, and
        # its standard deviation, stay below max(epsilon m_k, 1) per leap.
        g = jnp.maximum(epsilon * m, 1.0)
        tau = jnp.minimum(
            jnp.min(jnp.where(mu != 0, g / jnp.abs(mu), jnp.inf)),
            jnp.min(jnp.where(var > 0, g**2 / var, jnp.inf)),
        )
        # And no box loses more than max(2 epsilon m_k, 1) beads per leap on average: near a
        # stable state the drift vanishes and the two bounds above allow leaps far longer
        # than the relaxation time, which shrinks the stationary variance (measured: -10 %
        # at P = 6000 without this bound); with it the bias is O(epsilon).
        tau = jnp.minimum(tau, jnp.min(jnp.where(out > 0, jnp.maximum(2 * epsilon * m, 1.0) / out, jnp.inf)))
        tau = jnp.minimum(tau, t_end - t)
        # Each bead of box k leaves in tau with probability 1 - exp(-out_k tau / m_k) and
        # picks hop h with probability rate_h / out_k: a multinomial, drawn as sequential
        # binomials so counts stay non-negative and are conserved exactly.
        leave = -jnp.expm1(-jnp.where(m > 0, out / jnp.maximum(m, 1), 0.0) * tau)
        rates_pad = jnp.concatenate([rates, jnp.zeros(1)])
        left = m.astype(jnp.float64)
        before = jnp.zeros(N)  # rate of the hops of box k already drawn
        moved = jnp.zeros(H + 1)
        keys = jax.random.split(sub, depth)
        for d in range(depth):
            r = rates_pad[slot[:, d]]
            # P(hop h | not one of the earlier hops) = leave r_h / (out - leave * before).
            denom = out - leave * before
            p = jnp.clip(jnp.where(denom > 0, leave * r / jnp.where(denom > 0, denom, 1.0), 0.0), 0.0, 1.0)
            k_moved = _binomial(keys[d], left, p)
            moved = moved.at[slot[:, d]].add(k_moved)
            left = left - k_moved
            before = before + r
        moved = moved[:H]
        dm = jax.ops.segment_sum(moved, dst, N) - jax.ops.segment_sum(moved, src, N)
        return (t + tau, m + dm.astype(m.dtype), key, ev + 1, draws + 1)

    return jax.lax.while_loop(cond, body, carry)


def _segments(ts, B, where):
    ts = as_float64(where, "ts", ts)
    if ts.ndim != 1 or ts.shape[0] < 1:
        raise ValueError(f"`{where}(ts=...)` must be a 1-D array of record times, got shape {ts.shape}.")
    if is_concrete(ts):
        a = np.asarray(ts)
        if np.any(~np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"`{where}(ts=...)` needs finite times T >= 0, got {a.tolist()}.")
        if np.any(np.diff(a) < 0):
            raise ValueError(f"`{where}(ts=...)` must be sorted increasingly, got {a.tolist()}.")
    B = as_float64(where, "B", B)
    if B.ndim == 0:
        B = jnp.broadcast_to(B, ts.shape)
    if B.shape != ts.shape:
        raise ValueError(
            f"`{where}(B=...)` must be a scalar or one value per segment (shape {ts.shape}), got {B.shape}."
        )
    if is_concrete(B) and np.any(~(np.asarray(B) > 0)):
        raise ValueError(f"`{where}` needs B > 0 on every segment, got B={np.asarray(B).tolist()}.")
    return ts, B


def simulate_jump(model, B, counts0, ts, *, key, method: str = "exact", epsilon: float = 0.01):
    r"""One run of the P-bead jump process, recording the counts at the times `ts`.

    B is constant on each segment $(t_{s-1}, t_s]$ (with $t_{-1} = 0$): pass a scalar, or
    one value per record time for a piecewise-constant drive B(t).

    `method="exact"` is Gillespie's direct method: waiting time $-\ln u_1 / R$ with
    $R = \sum_h u_h$, hop h chosen with probability $u_h / R$. `method="tau"` is binomial
    tau-leaping (Cao, Gillespie and Petzold 2006 step choice): each leap keeps the expected
    change of every box count, and its standard deviation, below $\max(\epsilon m_k, 1)$,
    and the mean number of beads leaving each box below $\max(2\epsilon m_k, 1)$,
    so the rates (which depend on $m_k$ only) change by $O(\epsilon)$ per leap; beads
    leave each box as a multinomial, so counts stay non-negative integers summing to P.
    Its bias is $O(\epsilon)$ on distributions (tested against the master equation).
    Measured at P = 600, N = 3, B = 0.9, T = 120 (1,000 runs): P(clustered) exact 0.805,
    tau 0.802 at epsilon = 0.01 (3,000 leaps/run against 11,400 events) but 0.702 at
    epsilon = 0.03 (570 leaps): switching is a rare-event quantity, so keep epsilon <= 0.01
    for it.
    At P ~ 600 the exact method is about as fast; tau pays off at larger P.

    Pure; jit and vmap safe (vmap over `key` for many runs, over `B` for a sweep).

    **Arguments:** `model` — a `GranularModel`; `counts0` (N,) integers, P = their sum;
    `ts` (K,) sorted times >= 0; `B` scalar or (K,); `key` — a `jax.random` key;
    `method` — `"exact"` or `"tau"`; `epsilon` — tau-leaping accuracy (0 < epsilon < 1).

    **Returns:** a `JumpPath` (counts (K, N) int64).
    """
    require_x64("simulate_jump")
    where = "simulate_jump"
    if method not in ("exact", "tau"):
        raise ValueError(f"`simulate_jump(method=...)` must be 'exact' or 'tau', got {method!r}.")
    if not (0 < epsilon < 1):
        raise ValueError(f"`simulate_jump(epsilon=...)` must be in (0, 1), got {epsilon!r}.")
    N = model.n_boxes
    m0 = check_counts(where, counts0, N)
    ts, B = _segments(ts, B, where)
    if is_concrete(m0):
        check_model_rates(where, model, B, int(np.asarray(m0).sum()))
    return _jump_program(model, m0, ts, B, key, method, float(epsilon))


@compiled  # eager, the scan below (a closure per call) was traced and compiled on every call
def _jump_program(model, m0, ts, B, key, method, epsilon):
    N = model.n_boxes
    P = jnp.sum(m0).astype(jnp.float64)
    src, dst, wall = model.topology.hops
    delta = np.zeros((len(src), N), dtype=np.int64)
    delta[np.arange(len(src)), src] -= 1
    delta[np.arange(len(src)), dst] += 1
    tables = (src, dst, wall, jnp.asarray(delta))

    def step(carry, seg):
        t_end, B_s = seg
        if method == "exact":
            carry = _gillespie_segment(model, P, tables, carry, t_end, B_s)
        else:
            carry = _tau_segment(model, P, tables, carry, t_end, B_s, epsilon)
        return carry, carry[1]

    carry0 = (jnp.zeros(()), m0, key, jnp.zeros((), jnp.int64), jnp.zeros((), jnp.int64))
    carry, counts = jax.lax.scan(step, carry0, (ts, B))
    return JumpPath(ts=ts, counts=counts, events=carry[3])


def simulate_runs(model, B, counts0, ts, *, key, runs: int, method: str = "exact", epsilon: float = 0.01):
    """`runs` independent runs of `simulate_jump` (keys from `jax.random.split(key, runs)`).

    Returns a `JumpPath` with a leading axis of length `runs` (counts (runs, K, N)).
    """
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise ValueError(f"`simulate_runs(runs=...)` must be an integer >= 1, got runs={runs!r}.")
    keys = jax.random.split(key, int(runs))
    # Validate on the host (concrete values), then run one cached compiled kernel: repeated
    # calls with the same model structure and shapes do not recompile.
    N = model.n_boxes
    m0 = check_counts("simulate_runs", counts0, N)
    ts, B = _segments(ts, B, "simulate_runs")
    if is_concrete(m0):
        check_model_rates("simulate_runs", model, B, int(np.asarray(m0).sum()))
    return _runs_kernel(model, m0, ts, B, keys, method, float(epsilon))


@compiled
def _runs_kernel(model, counts0, ts, B, keys, method, epsilon):
    return jax.vmap(lambda k: simulate_jump(model, B, counts0, ts, key=k, method=method, epsilon=epsilon))(keys)
