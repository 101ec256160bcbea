r"""Experimental protocols on top of the jump process: starts, drive schedules, spin-down.

A *schedule* is a pair `(ts, B)` of segment end times and the constant B on each segment
$(t_{s-1}, t_s]$ — exactly what `simulate_jump` takes. A smooth B(t) is sampled at each
segment's midpoint; refining the segments is the only approximation (the jump process is
exact on each segment).

**Spin-down.** The shaker stops over `t_off` seconds with the frequency falling linearly,
$f(t) = f_0 (1 - s)$, $s = (t - T)/t_\mathrm{off}$, so with $B = \kappa / f^\gamma$:
$B(t) = B_0 (1 - s)^{-\gamma}$ → ∞. The full box freezes first (its flux carries
$e^{-N^2 B n^2}$ with n near 1) while a nearly empty box keeps emitting until
$N^2 B / P^2 \sim 1$: beads end up in the full box, the seed's bias towards {1, 0}.
The segments are geometric in $1 - s$ down to $1 - s = 10^{-4}$ (B grows by a fixed
factor per segment); the rest is frozen ($B \ge 10^{8} B_0$ for γ = 2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._core import as_float64, check_n_boxes, compiled, is_concrete, require_x64
from ._jump import simulate_jump
from .._model import STARTS




def start_counts(start: str, N: int, P: int) -> np.ndarray:
    """`uniform`: counts as equal as possible (the first P mod N boxes get one more);
    `clustered`: all P beads in box 1. Returns (N,) int64 (host numpy)."""
    N = check_n_boxes("start_counts", N)
    if isinstance(P, bool) or not isinstance(P, (int, np.integer)):
        raise TypeError(f"`start_counts` needs an integer number of beads P, got P={P!r}.")
    if P < 1:
        raise ValueError(f"`start_counts` needs P >= 1 beads, got P={P}.")
    if start == "uniform":
        c = np.full(N, P // N, dtype=np.int64)
        c[: P % N] += 1
        return c
    if start == "clustered":
        c = np.zeros(N, dtype=np.int64)
        c[0] = P
        return c
    raise ValueError(f"unknown start {start!r}; choose one of {', '.join(STARTS)}.")


def _check_time(where: str, name: str, T) -> float:
    T = float(T)
    if not np.isfinite(T) or T < 0:
        raise ValueError(f"`{where}({name}=...)` must be a finite time >= 0, got {name}={T!r}.")
    return T


def constant_schedule(B, T, segments: int = 1):
    """Constant B for a time T, cut into `segments` equal segments (records at each end)."""
    T = _check_time("constant_schedule", "T", T)
    ts = jnp.linspace(T / segments, T, segments)
    return ts, jnp.full((segments,), as_float64("constant_schedule", "B", B))


def function_schedule(B_of_t, t_start, t_end, segments: int):
    """A general drive B(t) (a JAX-callable), sampled at the midpoints of `segments` equal segments."""
    if segments < 1:
        raise ValueError(f"`function_schedule(segments=...)` must be >= 1, got {segments}.")
    edges = jnp.linspace(t_start, t_end, segments + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    return edges[1:], jax.vmap(B_of_t)(mid)


def ramp_schedule(B_start, B_stop, duration, segments: int, *, t_start: float = 0.0):
    """A slow linear ramp of B from `B_start` to `B_stop` over `duration` (up or down)."""
    duration = _check_time("ramp_schedule", "duration", duration)
    return function_schedule(
        lambda t: B_start + (B_stop - B_start) * (t - t_start) / duration,
        t_start, t_start + duration, segments,
    )


def spin_down_schedule(B0, t_start, t_off, *, gamma=2.0, segments: int = 48, floor: float = 1e-4):
    r"""Segments for the spin-down $B = B_0 (1 - s)^{-\gamma}$ from `t_start` over `t_off`.

    Returns `(ts, B)`. The last segment ends at `t_start + t_off`; from $1-s$ = `floor`
    on the drive is taken as frozen (the final segment carries B at its geometric midpoint
    and is the frozen tail's approximation).
    """
    t_off = _check_time("spin_down_schedule", "t_off", t_off)
    if segments < 1:
        raise ValueError(f"`spin_down_schedule(segments=...)` must be >= 1, got {segments}.")
    # Geometric in (1 - s): B grows by the same factor across every segment.
    rest = np.concatenate([np.geomspace(1.0, floor, segments), [0.0]])
    mid = np.sqrt(rest[:-1] * np.maximum(rest[1:], floor * floor))
    ts = t_start + t_off * (1.0 - rest[1:])
    B = B0 * jnp.asarray(mid) ** (-jnp.asarray(gamma))
    return jnp.asarray(ts), B


def experiment(model, P: int, *, start: str, time, key, runs: int, B=None, frequency=None,
               frequency_map=None, spin_down=None, segments: int = 48, method: str = "exact"):
    r"""Final counts of `runs` repetitions of the seed's protocol: start, shake, (spin down), count.

    Each run starts from `start` (`uniform` or `clustered`), is shaken at constant drive for
    `time`, then — if `spin_down` = t_off is given — the shaker stops over t_off seconds
    (see the module docstring) and the beads are counted at rest. The drive is `B`, or
    `frequency` (Hz) mapped through `frequency_map` (a `FrequencyMap`, B = κ/f^γ, whose γ
    also shapes the spin-down; with `B` given the spin-down uses γ = 2, the seed's 1/f²).

    This is the generator for synthetic datasets: `B` (or `frequency`) may be a 1-D array,
    giving one batch of runs per drive value.

    **Returns:** int64 counts of shape (runs, N), or (len(B), runs, N) for an array drive.
    """
    require_x64("experiment")
    if (B is None) == (frequency is None):
        raise ValueError("`experiment` needs exactly one of B=... or frequency=... (with frequency_map).")
    gamma = 2.0
    if frequency is not None:
        if frequency_map is None:
            raise ValueError("`experiment(frequency=...)` needs frequency_map=FrequencyMap(kappa, gamma).")
        B = frequency_map.B(frequency)
        gamma = frequency_map.gamma
    B = as_float64("experiment", "B", B)
    if is_concrete(B) and np.any(~(np.asarray(B) > 0)):
        raise ValueError(f"`experiment` needs B > 0, got B={np.asarray(B).tolist()}.")
    T = _check_time("experiment", "time", time)
    if spin_down is not None:
        _check_time("experiment", "spin_down", spin_down)
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise ValueError(f"`experiment(runs=...)` must be an integer >= 1, got runs={runs!r}.")
    counts0 = jnp.asarray(start_counts(start, model.n_boxes, P))
    sd = None if spin_down is None else float(spin_down)
    gamma = jnp.asarray(gamma, dtype=jnp.float64)
    if B.ndim == 0:
        keys = jax.random.split(key, runs)
        return _experiment_kernel(model, counts0, B, keys, gamma, T, sd, int(segments), method)
    keys = jax.vmap(lambda k: jax.random.split(k, runs))(jax.random.split(key, B.shape[0]))
    return _experiment_batch(model, counts0, B, keys, gamma, T, sd, int(segments), method)


def _one_drive(model, counts0, B0, keys, gamma, T, spin_down, segments, method):
    ts, Bs = jnp.array([T]), B0[None]
    if spin_down is not None:
        ts_d, B_d = spin_down_schedule(B0, T, spin_down, gamma=gamma, segments=segments)
        ts, Bs = jnp.concatenate([ts, ts_d]), jnp.concatenate([Bs, B_d])
    run = jax.vmap(lambda k: simulate_jump(model, Bs, counts0, ts, key=k, method=method).counts[-1])
    return run(keys)


# Module-level compiled kernels: repeated experiments with the same structure reuse them.
_experiment_kernel = compiled(_one_drive)
_experiment_batch = compiled(
    jax.vmap(_one_drive, in_axes=(None, None, 0, 0, None, None, None, None, None))
)
