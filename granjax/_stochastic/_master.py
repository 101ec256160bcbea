r"""The master equation of the P-bead jump process, solved exactly for small systems.

States are the compositions $m$ of P into N boxes ($\binom{P+N-1}{N-1}$ of them: 2001 for
N = 2, P = 2000; 11,476 for N = 3, P = 150). The generator is kept sparse as index arrays:
for every state s and hop h, `incoming[s, h]` is the state a bead came from when it
arrived in s by hop h (−1 if impossible), so $dp/dt = Q^\top p$ is a gather, not a scatter:

$$\frac{dp(s)}{dt} = \sum_h u_h(m_{src}(s^{(h)}))\,p(s^{(h)}) - p(s)\sum_h u_h(m_{src}(s)).$$

Time stepping is uniformisation: with $\Lambda \ge \max_s$ exit rate,
$p(t) = \sum_k \mathrm{Pois}(k;\Lambda t)\,(I + Q^\top/\Lambda)^k p(0)$ — positive, mass
conserving, matrix-free, and differentiable in B (forward mode is cheapest).

**Product form.** With one flux law on equal walls ($c_w$ all equal) the process is a
zero-range process with symmetric hopping: the rate $u(m_k)$ of a hop depends only on the
departure box. Then $\pi(m) \propto \prod_k \prod_{i=1}^{m_k} 1/u(i)$ satisfies detailed
balance across every wall,
$\pi(m)\,u(m_k) = \pi(m - e_k + e_j)\,u(m_j + 1)$ (forward hop k -> j against its
reverse j -> k), because with $f(m) = \prod_{i\le m} 1/u(i)$ one has $f(m)/f(m-1) = 1/u(m)$,
so $\pi(m)/\pi(m - e_k + e_j) = u(m_j + 1)/u(m_k)$.
So it is stationary on any connected wall graph and does not depend on the graph. With
unequal walls $u_w(m) = P F(m/P; c_w B)$ depends on the wall, detailed balance fails and
there is no product form; `master_stationary` still gives the law.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import as_float64, is_concrete, require_x64
from ._jump import hop_rates


MAX_STATES = 400_000


def _check_P(where: str, P) -> int:
    if isinstance(P, bool) or not isinstance(P, (int, np.integer)):
        raise TypeError(f"`{where}` needs an integer number of beads P, got P={P!r}.")
    if P < 1:
        raise ValueError(f"`{where}` needs P >= 1 beads, got P={P}.")
    return int(P)


@functools.lru_cache(maxsize=16)
def _compositions(N: int, P: int) -> np.ndarray:
    if N == 1:
        return np.array([[P]], dtype=np.int64)
    rows = [np.column_stack([np.full(len(rest), first), rest])
            for first in range(P, -1, -1) for rest in [_compositions(N - 1, P - first)]]
    return np.concatenate(rows).astype(np.int64)


def state_space(N: int, P: int) -> np.ndarray:
    """All count vectors of P beads in N boxes, shape (S, N), in a fixed order (host numpy)."""
    P = _check_P("state_space", P)
    S = math.comb(P + N - 1, N - 1)
    if S > MAX_STATES:
        raise ValueError(
            f"`state_space(N={N}, P={P})` has {S} states, above the limit {MAX_STATES}; "
            "use the jump process (simulate_jump) instead."
        )
    return _compositions(N, P)


def _state_index(states: np.ndarray, P: int, queries: np.ndarray) -> np.ndarray:
    # Encode count vectors as base-(P+1) integers; sorted codes make lookup a searchsorted.
    base = (P + 1) ** np.arange(states.shape[1], dtype=np.int64)
    codes = states @ base
    order = np.argsort(codes)
    q = queries @ base
    pos = np.searchsorted(codes[order], q)
    pos = np.clip(pos, 0, len(codes) - 1)
    found = codes[order][pos] == q
    return np.where(found, order[pos], -1)


@functools.lru_cache(maxsize=16)
def _incoming(walls: tuple, N: int, P: int):
    states = state_space(N, P)
    w = np.asarray(walls, dtype=np.int64)
    src = np.concatenate([w[:, 0], w[:, 1]])
    dst = np.concatenate([w[:, 1], w[:, 0]])
    H = len(src)
    inc = np.empty((len(states), H), dtype=np.int64)
    for h in range(H):
        prev = states.copy()
        prev[:, dst[h]] -= 1
        prev[:, src[h]] += 1
        ok = prev[:, dst[h]] >= 0
        idx = _state_index(states, P, np.where(ok[:, None], prev, states))
        inc[:, h] = np.where(ok, idx, -1)
    return states, inc


class MasterEquation:
    """Sparse generator of the jump process for `model` with P beads (host-side tables).

    `states` (S, N) counts; `incoming` (S, H) as in the module docstring. Build once and
    reuse: the tables depend on N, P and the wall list only, never on B.
    """

    def __init__(self, model, P: int):
        require_x64("MasterEquation")
        self.model = model
        self.P = _check_P("MasterEquation", P)
        self.states, self.incoming = _incoming(tuple(model.topology.walls), model.n_boxes, self.P)
        self.src, self.dst, self.wall = model.topology.hops

    @property
    def n_states(self) -> int:
        return len(self.states)

    def index(self, counts) -> int:
        """Row of the state `counts` in `states`."""
        c = np.asarray(counts, dtype=np.int64).reshape(1, -1)
        if c.shape[1] != self.model.n_boxes or c.sum() != self.P or np.any(c < 0):
            raise ValueError(f"counts {c.ravel().tolist()} is not a state of P={self.P} beads in N={self.model.n_boxes} boxes.")
        return int(_state_index(self.states, self.P, c)[0])

    def exit_rates(self, B):
        """Rate of each hop out of each state, (S, H), as a JAX array (differentiable in B)."""
        return _exit_rates(self.model, self.P, self.arrays, B)

    @property
    def arrays(self):
        """(states, incoming) as JAX arrays, for compiled kernels."""
        return jnp.asarray(self.states), jnp.asarray(self.incoming)

    def operator(self, B, absorbing=None):
        """(apply, exit_total): `apply(p)` = Q^T p. `absorbing` (S,) bool: those states get no
        exit rate (first-passage problems)."""
        mask = None if absorbing is None else jnp.asarray(absorbing)
        return _operator(self.model, self.P, self.arrays, B, mask)

    def dense_generator(self, B, absorbing=None):
        """Q^T as a dense (S, S) matrix (S <= 6000): for null vectors and first-passage solves."""
        if self.n_states > 6000:
            raise ValueError(f"dense_generator needs <= 6000 states, this system has {self.n_states}.")
        apply, _ = self.operator(B, absorbing)
        return jax.vmap(apply, in_axes=1, out_axes=1)(jnp.eye(self.n_states))


def _exit_rates(model, P, arrays, B):
    return hop_rates(model, B, arrays[0].astype(jnp.float64), P)


def _operator(model, P, arrays, B, absorbing):
    rates = _exit_rates(model, P, arrays, B)
    if absorbing is not None:
        rates = jnp.where(absorbing[:, None], 0.0, rates)
    inc = arrays[1]
    valid = inc >= 0
    safe = jnp.where(valid, inc, 0)
    in_rate = jnp.where(valid, rates[safe, jnp.arange(rates.shape[1])[None, :]], 0.0)
    exit_total = jnp.sum(rates, axis=1)

    def apply(p):
        return jnp.sum(in_rate * p[safe], axis=1) - exit_total * p

    return apply, exit_total


def uniformisation_rate(me: MasterEquation, B) -> float:
    """A host-side Λ >= every exit rate at concrete B, rounded up to a power of 2^(1/4):
    nearby B values then share one step plan and one compiled kernel (<= 19 % extra work)."""
    top = float(np.max(np.asarray(jnp.sum(me.exit_rates(B), axis=1)))) * (1 + 1e-9) + 1e-12
    return float(2.0 ** (math.ceil(4 * math.log2(top)) / 4))


def evolve(me: MasterEquation, p0, ts, B, *, absorbing=None, rate: float | None = None, step_mean: float = 400.0):
    r"""Distributions $p(t)$ at the times `ts` from $p(0)$ = `p0`, by uniformisation.

    **Arguments:** `me` — a `MasterEquation`; `p0` (S,) probabilities; `ts` sorted concrete
    times >= 0; `B` scalar (may be traced, e.g. under `jax.jacfwd`); `absorbing` optional
    (S,) bool mask; `rate` — Λ, a bound on every exit rate (needed when B is traced; the
    result is exact for any Λ above the true maximum, the cost grows with Λ); `step_mean` —
    Λ·h per sub-step, which fixes the static number of Poisson terms (tail < 1e-15).

    **Returns:** (len(ts), S) array.
    """
    require_x64("evolve")
    ts_np = np.asarray(ts, dtype=np.float64).reshape(-1)
    if np.any(ts_np < 0) or np.any(np.diff(ts_np) < 0) or not np.all(np.isfinite(ts_np)):
        raise ValueError(f"`evolve(ts=...)` needs sorted finite times T >= 0, got {ts_np.tolist()}.")
    B = as_float64("evolve", "B", B)
    if rate is None:
        if not is_concrete(B):
            raise ValueError("`evolve` needs `rate=` (a bound on the exit rates) when B is traced.")
        rate = uniformisation_rate(me, B)
    n_terms = int(math.ceil(step_mean + 9.0 * math.sqrt(step_mean) + 25.0))
    p = as_float64("evolve", "p0", p0)
    steps, t_prev = [], 0.0
    for t in ts_np:
        dt = float(t - t_prev)
        n_sub = max(1, int(math.ceil(float(rate) * dt / step_mean))) if is_concrete(rate) else None
        if n_sub is None:
            raise ValueError("`evolve(rate=...)` must be a concrete number (it fixes the step count).")
        steps.append((n_sub, dt / n_sub))
        t_prev = t
    mask = None if absorbing is None else jnp.asarray(absorbing)
    return _evolve_kernel(me.model, me.P, me.arrays, B, p, mask, jnp.asarray(float(rate)), tuple(steps), n_terms)


@eqx.filter_jit
def _evolve_kernel(model, P, arrays, B, p, absorbing, rate, steps, n_terms):
    # One compiled kernel per (model structure, P, step plan): sweeps over B reuse it.
    apply, _ = _operator(model, P, arrays, B, absorbing)
    k = jnp.arange(n_terms, dtype=jnp.float64)

    def advance(p, n_sub, h):
        lam = rate * h
        weights = jnp.exp(-lam + k * jnp.log(jnp.maximum(lam, 1e-300)) - jax.scipy.special.gammaln(k + 1.0))
        weights = jnp.where(lam > 0, weights, (k == 0).astype(jnp.float64))

        def substep(_, p):
            def term(j, acc):
                v, total = acc
                return (v + apply(v) / rate, total + weights[j] * v)

            return jax.lax.fori_loop(0, n_terms, term, (p, jnp.zeros_like(p)))[1]

        return jax.lax.fori_loop(0, n_sub, substep, p)

    # Consecutive intervals with the same step plan (equally spaced times) share one scan,
    # so a long list of record times costs one compiled loop, not one per time.
    out, i = [], 0
    while i < len(steps):
        j = i
        while j < len(steps) and steps[j] == steps[i]:
            j += 1
        n_sub, h = steps[i]
        p, block = jax.lax.scan(lambda p, _: (lambda q: (q, q))(advance(p, n_sub, h)), p, None, length=j - i)
        out.append(block)
        i = j
    return jnp.concatenate(out)


def product_form_stationary(model, P: int, B):
    r"""The exact stationary law $\pi(m) \propto \prod_k\prod_{i=1}^{m_k} 1/u(i)$, $u(i) = P F(i/P; cB)$.

    Valid for equal walls only (raises otherwise). Returns `(states, pi)` with `pi` (S,)
    summing to 1; differentiable in B. Any wall graph gives the same law.
    """
    require_x64("product_form_stationary")
    P = _check_P("product_form_stationary", P)
    factors = model.topology.wall_factors
    if is_concrete(factors):
        f = np.asarray(factors)
        if not np.allclose(f, f[0], rtol=0, atol=0):
            raise ValueError(
                "`product_form_stationary` needs equal walls (one wall factor); got factors "
                f"{f.tolist()}: with unequal walls detailed balance fails and there is no product "
                "form; use master_stationary."
            )
    B = as_float64("product_form_stationary", "B", B)
    i = jnp.arange(1, P + 1, dtype=jnp.float64)
    log_u = jnp.log(P * model.flux(i / P, B * factors[0], model.n_boxes))
    log_f = jnp.concatenate([jnp.zeros(1), -jnp.cumsum(log_u)])  # log prod_{i<=m} 1/u(i)
    states = state_space(model.n_boxes, P)
    log_pi = jnp.sum(log_f[jnp.asarray(states)], axis=1)
    return states, jax.nn.softmax(log_pi)


def master_stationary(me: MasterEquation, B):
    """Stationary law as the normalised null vector of the dense generator (S <= 6000)."""
    Qt = me.dense_generator(B)
    S = me.n_states
    # Replace one balance row by the normalisation sum(p) = 1 (the rows sum to zero).
    A = Qt.at[-1].set(jnp.ones(S))
    rhs = jnp.zeros(S).at[-1].set(1.0)
    return jnp.linalg.solve(A, rhs)
