r"""Switching statistics at finite P: leaving the uniform or clustered state, and the
transition values B_bif, B_sn that an experiment of given P, T and repetitions measures.

A state is *clustered* when its fullest box holds more than `threshold` of the beads,
by default halfway between uniform and all-in-one, (1 + 1/N)/2 (2/3 for N = 3, where the
clustered equilibria hold > 0.74 in one box for all B > B_sn, the uniform state 1/3 and
the two-peak transients at most 1/2; 3/4 for N = 2).

**Differentiable switching probabilities (for likelihoods).** `switching_probability` solves
the master equation exactly (absorbing or not) and is smooth in B: use it inside a
likelihood with a fixed `rate` (a bound on the exit rates over the B range, so the
static step count does not depend on the traced B) and prefer `jax.jacfwd` (one forward
pass per parameter; reverse mode stores every Poisson term). Feasible for N = 2 up to
P ~ 2000 and N = 3 up to P ~ 150. `escape_rate` = 1 / mean first-passage time gives the
Kramers-type form $p(T) \approx 1 - e^{-T/\tau}$ (exact for N ≤ 3, P ≤ ~100, dense solve).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .._core import first_crossing, require_x64
from ._master import MasterEquation, evolve
from ._protocols import start_counts


def default_threshold(N: int) -> float:
    """(1 + 1/N) / 2: halfway between the uniform share and all beads in one box."""
    return 0.5 * (1.0 + 1.0 / N)


def is_clustered(counts, threshold: float | None = None):
    """True where the fullest box holds more than `threshold` of the beads. Works on (..., N)."""
    # numpy in, numpy out (a host caller pays no eager program); anything else through jnp.
    xp = np if isinstance(counts, np.ndarray) else jnp
    counts = xp.asarray(counts)
    if threshold is None:
        threshold = default_threshold(counts.shape[-1])
    P = xp.sum(counts, axis=-1)
    return xp.max(counts, axis=-1) > threshold * P


def _switched_mask(me: MasterEquation, start: str, threshold):
    # Host-side (numpy) so the mask stays a constant under jit and vmap.
    N = me.model.n_boxes
    thr = default_threshold(N) if threshold is None else threshold
    clustered = me.states.max(axis=1) > thr * me.P
    if start not in ("uniform", "clustered"):
        raise ValueError(f"unknown start {start!r}; choose one of uniform, clustered.")
    return clustered if start == "uniform" else ~clustered


def _start_vector(me: MasterEquation, start: str):
    p0 = np.zeros(me.n_states)
    p0[me.index(start_counts(start, me.model.n_boxes, me.P))] = 1.0
    return jnp.asarray(p0)


def switching_probability(me: MasterEquation, B, T, start: str, *, first_passage: bool = True,
                          threshold: float | None = None, rate=None):
    r"""Probability that a run started in `start` has switched by time(s) `T` (exact).

    From `uniform`, switched = clustered; from `clustered`, switched = not clustered.
    `first_passage=True` gives P(left by T) (the switched states absorb); `False` gives
    P(found switched at T), what one count at T measures. Smooth in B (see module doc).

    **Arguments:** `me` — a `MasterEquation` (fixes model and P); `B` scalar (may be
    traced if `rate` is given); `T` concrete time or sorted times; `start`; `threshold`;
    `rate` — uniformisation bound Λ. **Returns:** array of shape like `T`.
    """
    require_x64("switching_probability")
    target = _switched_mask(me, start, threshold)
    p0 = _start_vector(me, start)
    T_arr = np.atleast_1d(np.asarray(T, dtype=np.float64))
    p = evolve(me, p0, T_arr, B, absorbing=target if first_passage else None, rate=rate)
    out = p @ jnp.asarray(target, dtype=jnp.float64)
    return out.reshape(np.shape(T))


def mean_first_passage_time(me: MasterEquation, B, start: str, *, threshold: float | None = None):
    r"""Mean time to reach the switched set from `start`: solve $Q_{AA}\,\tau = -1$ on the
    non-switched states A (dense; S <= 6000). Differentiable in B."""
    require_x64("mean_first_passage_time")
    target = _switched_mask(me, start, threshold)
    keep = np.flatnonzero(~target)
    Qt = me.dense_generator(B, absorbing=target)
    Q = Qt.T[np.ix_(keep, keep)]  # generator rows: Q[s, s'] rate s -> s'
    tau = jnp.linalg.solve(Q, -jnp.ones(len(keep)))
    pos = int(np.flatnonzero(keep == me.index(start_counts(start, me.model.n_boxes, me.P)))[0])
    return tau[pos]


def escape_rate(me: MasterEquation, B, start: str, *, threshold: float | None = None):
    """1 / mean first-passage time: the Kramers-type rate of leaving `start`."""
    return 1.0 / mean_first_passage_time(me, B, start, threshold=threshold)


def majority_probability(p, repetitions: int):
    """P(more than half of `repetitions` independent runs switch), each with probability p."""
    # The binomial tail sum_{k > R/2} C(R, k) p^k (1-p)^(R-k), in logs (exact for any R
    # an experiment repeats; numpy only, so the stochastic layer needs no scipy).
    p = np.asarray(p, dtype=np.float64)
    R = int(repetitions)
    k = np.arange(R // 2 + 1, R + 1, dtype=np.float64)
    log_comb = np.array([math.lgamma(R + 1) - math.lgamma(x + 1) - math.lgamma(R - x + 1) for x in k])
    with np.errstate(divide="ignore", invalid="ignore"):  # p = 0 or 1: a term 0 * log 0 is 0
        log_p, log_q = np.log(p)[..., None], np.log1p(-p)[..., None]
        terms = np.where(k > 0, k * log_p, 0.0) + np.where(R - k > 0, (R - k) * log_q, 0.0)
    return np.sum(np.exp(log_comb + terms), axis=-1)


def crossing(B_grid, p, level: float = 0.5, *, increasing: bool = True):
    """B where p(B) first crosses `level` (linear interpolation; NaN if it never does).

    `increasing=True` scans B upwards for p rising through `level` (B_bif from a uniform
    start); `increasing=False` scans B downwards for p rising through `level` as B falls
    (B_sn: p = probability the cluster dissolved). A grid whose first value (in scan
    order) already has p >= `level` starts past the transition: that value is what an
    experiment on this grid reads, and is returned.
    """
    B_grid, p = np.asarray(B_grid, dtype=np.float64), np.asarray(p, dtype=np.float64)
    if not increasing:
        B_grid, p = B_grid[::-1], p[::-1]
    if p.size and p[0] >= level:
        return float(B_grid[0])
    return float(first_crossing(B_grid, p, level)) if p.size > 1 else float("nan")


def apparent_transition(B_grid, p, repetitions: int | None = None, *, increasing: bool = True):
    r"""The transition B an experiment measures from switching probabilities `p` on `B_grid`.

    With `repetitions=None`, the B where p crosses 1/2 (many repetitions). With R
    repetitions per B, the experiment calls the first grid value (in sweep order) where a
    majority switched: its probability is $q_i\prod_{j<i}(1-q_j)$ with
    $q_i = P(\mathrm{Bin}(R, p_i) > R/2)$; returns (mean, standard deviation, P(never)).
    """
    if repetitions is None:
        return crossing(B_grid, p, increasing=increasing)
    B_grid, p = np.asarray(B_grid, dtype=np.float64), np.asarray(p, dtype=np.float64)
    if not increasing:
        B_grid, p = B_grid[::-1], p[::-1]
    q = majority_probability(p, repetitions)
    survive = np.concatenate([[1.0], np.cumprod(1.0 - q)[:-1]])
    w = q * survive
    total = w.sum()
    if total == 0:
        return float("nan"), float("nan"), 1.0
    mean = float((w * B_grid).sum() / total)
    sd = float(np.sqrt(max((w * B_grid**2).sum() / total - mean**2, 0.0)))
    return mean, sd, float(1.0 - total)


def apparent_ratio(B_grid, p_from_uniform, p_from_clustered, repetitions: int | None = None):
    """(B_bif, B_sn, B_sn / B_bif) as measured. `p_from_uniform[i]`: P(clustered at the end |
    uniform start, B_i); `p_from_clustered[i]`: P(no longer clustered | clustered start, B_i)."""
    b = apparent_transition(B_grid, p_from_uniform, repetitions, increasing=True)
    s = apparent_transition(B_grid, p_from_clustered, repetitions, increasing=False)
    b0 = b if repetitions is None else b[0]
    s0 = s if repetitions is None else s[0]
    return b0, s0, s0 / b0


def switched_fraction(counts, start: str, threshold: float | None = None):
    """Monte Carlo switching probability from final counts (..., runs, N) of `experiment`."""
    c = is_clustered(counts, threshold)
    sw = c if start == "uniform" else ~c
    return jnp.mean(sw.astype(jnp.float64), axis=-1)
