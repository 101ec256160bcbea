"""Wall graphs: which boxes share a wall, and how high each wall is relative to B.

dn_k/dt = sum over the walls w = (k, j) of k of  F(n_j; c_w B) - F(n_k; c_w B),
with c_w the wall's factor on B (seed eq. 2: B grows linearly with wall height h, so
c_w = h_w / h). A very high wall (large c_w) carries essentially no flux.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np

from .._core import as_float64, check_n_boxes


TOPOLOGIES = ("pair", "cyclic", "row")


def _check_connected(N: int, walls: tuple[tuple[int, int], ...]) -> None:
    parent = list(range(N))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in walls:
        parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for k in range(N):
        groups.setdefault(find(k), []).append(k + 1)
    if len(groups) > 1:
        parts = sorted(groups.values())
        raise ValueError(
            f"`Topology.from_walls` needs a connected wall graph; boxes split into {parts} "
            "(1-based box numbers)."
        )


class Topology(eqx.Module):
    """A connected wall graph on N boxes with a factor on B for each wall.

    Build one with `Topology.pair()`, `Topology.cyclic(N)`, `Topology.row(N)`,
    `Topology.from_walls(N, walls, factors)` or `Topology.from_name(name, N)`.
    Boxes are numbered 0..N-1 in code (1..N in messages and files).
    """

    n_boxes: int = eqx.field(static=True)
    walls: tuple[tuple[int, int], ...] = eqx.field(static=True)
    name: str = eqx.field(static=True)
    wall_factors: jax.Array

    @classmethod
    def from_walls(cls, N, walls, factors=None, *, name: str = "custom") -> Topology:
        N = check_n_boxes("Topology.from_walls", N)
        walls_t = tuple((int(i), int(j)) for i, j in walls)
        if len(walls_t) == 0:
            raise ValueError("`Topology.from_walls` needs at least one wall, got walls=[].")
        for i, j in walls_t:
            if not (0 <= i < N and 0 <= j < N):
                raise ValueError(
                    f"`Topology.from_walls` wall {(i, j)} names a box outside 0..{N - 1} (N={N})."
                )
            if i == j:
                raise ValueError(f"`Topology.from_walls` wall {(i, j)} joins box {i} to itself.")
        _check_connected(N, walls_t)
        if factors is None:
            factors = np.ones(len(walls_t))
        factors = as_float64("Topology.from_walls", "factors", factors)
        if factors.shape != (len(walls_t),):
            raise ValueError(
                f"`Topology.from_walls` needs one factor per wall ({len(walls_t)}), "
                f"got factors of shape {factors.shape}."
            )
        if not isinstance(factors, jax.core.Tracer) and not np.all(np.asarray(factors) > 0):
            raise ValueError(
                f"`Topology.from_walls` wall factors must be > 0, got {np.asarray(factors).tolist()}."
            )
        return cls(n_boxes=N, walls=walls_t, name=name, wall_factors=factors)

    @classmethod
    def pair(cls) -> Topology:
        """The seed's two boxes sharing one wall (seed eq. 3)."""
        return cls.from_walls(2, [(0, 1)], name="pair")

    @classmethod
    def cyclic(cls, N) -> Topology:
        """N >= 3 boxes in a ring: box k shares a wall with k-1 and k+1 (seed eq. 5 for N=3)."""
        N = check_n_boxes("Topology.cyclic", N)
        if N < 3:
            raise ValueError(
                f"`Topology.cyclic(N=...)` needs N >= 3, got N={N}; use Topology.pair() or "
                "Topology.row(2) for two boxes."
            )
        return cls.from_walls(N, [(k, (k + 1) % N) for k in range(N)], name="cyclic")

    @classmethod
    def row(cls, N) -> Topology:
        """N >= 2 boxes in a line: the end boxes have one wall, the others two."""
        N = check_n_boxes("Topology.row", N)
        return cls.from_walls(N, [(k, k + 1) for k in range(N - 1)], name="row")

    @classmethod
    def from_name(cls, name: str, N) -> Topology:
        """`pair` (N=2), `cyclic` or `row`; N=2 `cyclic` is the pair (one wall)."""
        N = check_n_boxes(f"Topology.from_name({name!r})", N)
        if name == "cyclic" and N == 2:
            return cls.pair()
        if name == "pair":
            if N != 2:
                raise ValueError(f"topology 'pair' has N=2 boxes, got N={N}.")
            return cls.pair()
        if name == "cyclic":
            return cls.cyclic(N)
        if name == "row":
            return cls.row(N)
        raise ValueError(f"unknown topology {name!r}; choose one of {', '.join(TOPOLOGIES)}.")

    @property
    def incidence(self) -> np.ndarray:
        """N x W matrix D with D[i, w] = +1, D[j, w] = -1 for wall w = (i, j)."""
        D = np.zeros((self.n_boxes, len(self.walls)))
        for w, (i, j) in enumerate(self.walls):
            D[i, w] = 1.0
            D[j, w] = -1.0
        return D

    @property
    def hops(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(src, dst, wall), int64 arrays of length 2W: every wall crossed in both
        directions, first each wall (i, j) as i -> j, then as j -> i."""
        walls = np.asarray(self.walls, dtype=np.int64).reshape(-1, 2)
        W = len(walls)
        src = np.concatenate([walls[:, 0], walls[:, 1]])
        dst = np.concatenate([walls[:, 1], walls[:, 0]])
        wall = np.concatenate([np.arange(W), np.arange(W)])
        return src, dst, wall

    @property
    def laplacian(self) -> np.ndarray:
        """Graph Laplacian (unit weights) of the wall graph."""
        D = self.incidence
        return D @ D.T
