"""Batched sweeps: many (B, start) pairs settled in compiled calls with persistent lanes.

Each compiled call settles a chunk of elements with `settle_many` (a fixed number of lanes
that refill as elements finish, instead of a vmapped `settle` that runs until its slowest
element is done; see `granjax/_lanes.py`). All chunks have one shape, so one compilation
serves them, and progress is reported between chunks. When several JAX devices are
present each chunk is split across them with `jax.sharding` (`jax.shard_map`: each device
runs its own lanes on its own block, so no step waits on another device). Nothing here
assumes a CPU.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._core import check_fractions, check_positive_B, compiled, pad_rows, require_x64, round_up
from ._integrate import Settled, check_settle_options
from ._lanes import _settle_groups, default_lanes
from .._model import GranularModel, STARTS


UNIFORM_PERTURBATION = 1e-6


def initial_state(model: GranularModel, start, *, key=None, perturbation: float = UNIFORM_PERTURBATION):
    """A start state on the simplex.

    - `"uniform"`: 1/N plus a seeded perturbation of size `perturbation` (default 1e-6)
      with zero sum: δ = perturbation · (ξ - mean ξ)/max|ξ - mean ξ|, ξ ~ Normal(0, 1)
      from `key` (needed, so that the start is reproducible). Without it, the exactly
      uniform state never leaves an unstable uniform equilibrium.
    - `"clustered"`: all beads in box 1, (1, 0, ..., 0).
    - an array: used as given after validation (length N, non-negative, sum 1).
    """
    require_x64("initial_state")
    N = model.n_boxes
    if isinstance(start, str):
        if start == "clustered":
            return model.clustered_state()
        if start == "uniform":
            if key is None:
                raise ValueError("`initial_state('uniform')` needs `key=` (a jax.random key) for its perturbation.")
            xi = jax.random.normal(key, (N,), dtype=jnp.float64)
            xi = xi - jnp.mean(xi)
            return model.uniform_state() + perturbation * xi / jnp.max(jnp.abs(xi))
        raise ValueError(f"unknown start {start!r}; choose one of {', '.join(STARTS)} or pass a state.")
    return check_fractions("initial_state", "start", start, N, atol=1e-9)


def default_chunk_size(lanes_per_call: int = 32) -> int:
    """Elements per compiled call: `lanes_per_call` x `default_lanes()` (the default 32
    gives 4096 on CPU, 524288 on accelerators), the one chunking policy of every batch.

    With persistent lanes a bigger chunk costs nothing but progress granularity (the lanes
    refill within the call); each call ends with a tail where lanes run empty, so chunks
    much longer than the lanes waste least. Drivers that settle many small batches, each
    padded to a whole chunk (the basin maps: one batch per bisection pass or refinement
    level), ask for 2 lanes' worth instead, so that padding stays cheap.
    """
    return lanes_per_call * default_lanes()


def _shard(batch_arrays, n_devices):
    mesh = Mesh(np.asarray(jax.devices()[:n_devices]), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    return [jax.device_put(x, sharding) for x in batch_arrays]


@compiled  # options, lanes and n_devices are static (not arrays)
def _settle_chunk(model, B, n0, count, options, lanes, n_devices=1):
    """`settle_many` on one chunk of fixed shape, its first `count` elements real, and the
    engine's counters (see `settle_many(with_stats=True)`). With
    `n_devices` > 1 the chunk is cut into equal blocks, one lane group per device, and the
    engine's carry is sharded along the group axis (GSPMD partitions the loop; the groups
    only meet in a few scalar reductions per step)."""
    G = n_devices
    m = B.shape[0] // G
    counts = jnp.clip(count - m * jnp.arange(G), 0, m)
    if G == 1:
        constrain = lambda x: x  # noqa: E731
    else:
        mesh = Mesh(np.asarray(jax.devices()[:G]), ("batch",))
        sharding = NamedSharding(mesh, PartitionSpec("batch"))
        constrain = lambda x: jax.tree_util.tree_map(  # noqa: E731
            lambda a: jax.lax.with_sharding_constraint(a, sharding), x)
    out, stats = _settle_groups(model, B.reshape(G, m), n0.reshape(G, m, -1), counts, lanes=lanes,
                                constrain=constrain, **dict(options))
    out = jax.tree_util.tree_map(lambda x: x.reshape((G * m,) + x.shape[2:]), out)
    return out, stats


def sweep(
    model: GranularModel,
    B,
    n0,
    *,
    chunk_size: int | None = None,
    lanes: int | None = None,
    progress: Callable[[int], None] | None = None,
    **settle_options,
) -> Settled:
    """Settle every pair (B[i], n0[i]) to its attractor; see `settle` for the options.

    **Arguments:** `B` — shape (M,) (or a scalar, broadcast); `n0` — shape (M, N) or
    (N,) (broadcast); `chunk_size` — elements per compiled call (default
    `default_chunk_size()`); `lanes` — persistent integrator lanes per device (default
    `default_lanes()`; see `settle_many`); `progress` — called with the number of elements
    done after each chunk.

    **Returns:** `Settled` with a leading axis of length M (host-side numpy-backed
    arrays), the same answers as settling each element with `settle` (up to rounding).
    Errors for one element never stop the others: read `status`.
    """
    require_x64("sweep")
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((model, B, n0))):
        raise TypeError("`sweep` is a host-side driver (chunks, progress, numpy results) and cannot "
                        "be traced by jit, vmap or grad; inside traced code use `settle_many` (or "
                        "`settle`), and for gradients `equilibrium` at the settled states.")
    check_settle_options("sweep", settle_options)
    N = model.n_boxes
    # Host numpy from here on: slicing and padding device arrays chunk by chunk would be an
    # eager program per operation (each compiled once per shape, on a new machine).
    B = np.atleast_1d(np.asarray(check_positive_B("sweep", B)))
    n0 = np.asarray(check_fractions("sweep", "n0", n0, N, atol=1e-9))
    M = max(B.shape[0], n0.shape[0] if n0.ndim == 2 else 1)
    B = np.broadcast_to(B, (M,))
    n0 = np.broadcast_to(n0, (M, N))
    options = tuple(sorted(settle_options.items()))
    n_devices = jax.device_count()
    chunk = min(chunk_size or default_chunk_size(), M)
    chunk = round_up(chunk, n_devices)
    lanes = min(lanes or default_lanes(), chunk // n_devices)
    pieces = []
    for start in range(0, M, chunk):
        stop = min(start + chunk, M)
        Bc, nc = B[start:stop], n0[start:stop]
        # Padded with copies of the last element so every chunk has one compiled shape;
        # only the first `count` elements are settled.
        Bc, nc = pad_rows(Bc, chunk), pad_rows(nc, chunk)
        if n_devices > 1:
            Bc, nc = _shard([Bc, nc], n_devices)
        out, _ = _settle_chunk(model, Bc, nc, np.asarray(stop - start), options, lanes, n_devices)
        out = jax.tree_util.tree_map(lambda x: np.asarray(x)[: stop - start], out)
        pieces.append(out)
        if progress is not None:
            progress(stop)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *pieces)


def largest_fraction(states) -> np.ndarray:
    """max_k n_k per state: the order parameter of the seed's Figs. 1 and 2."""
    return np.max(np.asarray(states), axis=-1)


