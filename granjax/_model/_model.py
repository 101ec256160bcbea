"""The N-box flux model: a flux law on a wall graph."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._flux import AbstractFlux, EggersFlux
from ._topology import Topology


class GranularModel(eqx.Module):
    r"""Flux law + wall graph. The mean-field dynamics (seed eqs. 3 and 5, any graph):

    $$\frac{dn_k}{dt} = \sum_{w=(k,j)} \big[F(n_j;\,c_w B) - F(n_k;\,c_w B)\big],$$

    with $c_w$ the wall's factor on B. B is an explicit argument everywhere (the sweep,
    continuation and gradient axis), never a field.

    **Arguments:** `topology` — a `Topology`; `flux` — a flux law (default `EggersFlux()`).
    """

    topology: Topology
    flux: AbstractFlux | eqx.Module = eqx.field(default_factory=EggersFlux)

    @property
    def n_boxes(self) -> int:
        return self.topology.n_boxes

    def vector_field(self, n, B):
        """dn/dt at state `n` (shape (N,)) and drive `B` (scalar). Pure; jit/vmap/grad safe."""
        out_src, out_dst = self.wall_fluxes(n, B)
        # Net transfer over each wall, from its first box to its second.
        net = out_src - out_dst
        return -jnp.asarray(self.topology.incidence) @ net

    def wall_fluxes(self, n, B):
        r"""(F out of each wall's first box, F out of its second box), (..., W) each:
        $F(n_i;\ c_w B, N)$ and $F(n_j;\ c_w B, N)$ for wall w = (i, j). The one place the
        flux meets the walls (`hop_fluxes` stacks the two for the stochastic layer).
        `n` may carry leading batch axes (..., N)."""
        N = self.topology.n_boxes
        walls = np.asarray(self.topology.walls)
        B_wall = B * self.topology.wall_factors
        return self.flux(n[..., walls[:, 0]], B_wall, N), self.flux(n[..., walls[:, 1]], B_wall, N)

    def hop_fluxes(self, n, B):
        r"""$F(n_{src};\ c_w B, N)$ over every directed hop of `topology.hops` (..., 2W): the
        walls crossed forwards, then backwards, for the jump process, the master equation
        and the Langevin noise."""
        return jnp.concatenate(self.wall_fluxes(n, B), axis=-1)

    def uniform_state(self):
        N = self.topology.n_boxes
        return jnp.full((N,), 1.0 / N)

    def clustered_state(self, box: int = 0):
        return jnp.zeros(self.topology.n_boxes).at[box].set(1.0)


def mass_residual(n, args):
    """Square residual whose roots are the equilibria on the simplex sum(n) = 1.

    The N rates sum to zero, so one of them is redundant; it is replaced by the mass
    constraint. The Jacobian [J[:-1]; 1ᵀ] is then nonsingular exactly when the
    Jacobian restricted to the tangent space sum(dn) = 0 is (away from folds and
    branch points), which is what Newton and the implicit adjoint need.
    """
    model, B = args
    f = model.vector_field(n, B)
    return jnp.concatenate([f[:-1], jnp.sum(n, keepdims=True) - 1.0])


def tangent_basis(N: int) -> np.ndarray:
    """Orthonormal basis Q (N x N-1) of the tangent space sum(dn) = 0."""
    A = np.eye(N) - 1.0 / N
    Q, _ = np.linalg.qr(A[:, : N - 1])
    return Q


def tangent_jacobian(model: GranularModel, B, n):
    """Jacobian of the flow restricted to sum(dn) = 0, in the basis `tangent_basis(N)`."""
    Q = jnp.asarray(tangent_basis(model.n_boxes))
    J = jax.jacfwd(model.vector_field)(n, B)
    return Q.T @ J @ Q
