"""Symmetries of a wall graph and the orbits of box subsets under them (host-side, numpy).

Equilibria related by a permutation of the boxes that maps every wall onto a wall with
the same factor are copies of each other, with the same stability; the bifurcation
diagram reports each orbit once, with its size as the multiplicity.
"""

from __future__ import annotations

import functools
import itertools

import equinox as eqx
import jax
import numpy as np

from ._topology import Topology


def equal_walls(topology: Topology) -> bool:
    """True when every wall has the same factor on B."""
    f = np.asarray(topology.wall_factors)
    return bool(np.all(f == f[0]))


def line_is_invariant(topology: Topology, box: int) -> bool:
    """Whether the flow keeps the line of `box` (box high, every other box equal).

    It does when the symmetries that fix `box` move one other box onto every other one
    (they are then transitive on the low boxes, which the flow therefore treats alike):
    every box of the pair and of a ring with equal walls, only the middle box of a row of
    3. Wall factors count; traced factors (under a transformation) are taken as equal,
    so only the graph's shape decides then.
    """
    N = topology.n_boxes
    if not 0 <= box < N:
        raise ValueError(f"box {box!r} is not one of the boxes 0..{N - 1}.")
    if isinstance(topology.wall_factors, jax.core.Tracer):
        topology = eqx.tree_at(lambda t: t.wall_factors, topology, np.ones(len(topology.walls)))
    stabiliser = [p for p in automorphisms(topology) if p[box] == box]
    first = (box + 1) % N
    return len({int(p[first]) for p in stabiliser}) == N - 1


def _key(topology: Topology) -> tuple:
    return (topology.n_boxes, topology.walls, topology.name, tuple(np.asarray(topology.wall_factors).tolist()))


def automorphisms(topology: Topology) -> np.ndarray:
    """All box permutations p (rows, p[k] = image of box k) preserving walls and factors.

    Ring and row with equal walls have the dihedral and reflection groups; any other
    graph is searched exhaustively (N <= 9, which covers N! = 362880 candidates).
    """
    return _automorphisms(_key(topology)).copy()


@functools.lru_cache(maxsize=64)
def _automorphisms(key):
    # Cached on the wall graph's values (the diagram asks for it several times per call).
    N, walls, name, factors = key
    equal = all(c == factors[0] for c in factors)
    if equal and name in ("cyclic", "pair") or (name == "row" and N == 2 and equal):
        rotations = [np.roll(np.arange(N), k) for k in range(N)]
        return np.unique(np.array(rotations + [r[::-1] for r in rotations]), axis=0)
    if equal and name == "row":
        return np.array([np.arange(N), np.arange(N)[::-1]])
    if N > 9:
        raise ValueError(f"`automorphisms` searches all N! permutations for custom graphs; N={N} > 9.")
    W = np.zeros((N, N))
    for (i, j), c in zip(walls, factors):
        W[i, j] = W[j, i] = c
    perms = [p for p in itertools.permutations(range(N)) if np.array_equal(W[np.ix_(p, p)], W)]
    # W[p][:, p] == W means box p[k] plays the role of box k; invert to get images.
    return np.array([np.argsort(p) for p in perms])


def _canonical(subset: frozenset, group: np.ndarray, unordered: bool, N: int) -> tuple:
    images = []
    for p in group:
        S = tuple(sorted(int(p[k]) for k in subset))
        images.append(S)
        if unordered:
            images.append(tuple(sorted(set(range(N)) - set(S))))
    return min(images, key=lambda s: (len(s), s))


def subset_orbits(topology: Topology, *, unordered: bool) -> list[tuple[tuple[int, ...], int]]:
    """Orbit representatives of the box subsets S (1 <= |S| <= N-1) with orbit sizes.

    `unordered=True` identifies S with its complement (a two-level family contains both
    halves: S high and S low); the representative then is the smaller side.
    """
    return list(_subset_orbits(_key(topology), unordered))


@functools.lru_cache(maxsize=64)
def _subset_orbits(key, unordered):
    N = key[0]
    group = _automorphisms(key)
    orbits: dict[tuple, set] = {}
    for size in range(1, N):
        for S in itertools.combinations(range(N), size):
            key = _canonical(frozenset(S), group, unordered, N)
            member = frozenset([S, tuple(sorted(set(range(N)) - set(S)))]) if unordered else S
            orbits.setdefault(key, set()).add(member)
    return [(rep, len(members)) for rep, members in sorted(orbits.items(), key=lambda kv: (len(kv[0]), kv[0]))]


def orbit_states(n: np.ndarray, group: np.ndarray) -> np.ndarray:
    """All images of the state(s) n (..., N) under the group: shape (|G|, ..., N)."""
    out = np.empty((len(group),) + n.shape)
    for g, p in enumerate(group):
        out[g][..., p] = n
    return out
