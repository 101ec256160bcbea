r"""Reaction lines of the N-box model: where the likelihood's one-dimensional passages run.

For box k the line $n(x) = x\,\mathbf 1 + (1 - N x)\,e_k$ ("box k high, the others at
x") holds every equilibrium that switching connects: the uniform state ($x = 1/N$), the
one-high cluster of box k and the index-1 saddle between them. With equal walls this is
exact on any wall graph (a steady state has F equal in every box, so all low boxes sit at
the same root); the topology changes the rates along the line, not the states on it.

**Drift and mobility from the full model.** The zero-range flux over a wall can be written
$F(n_i) - F(n_j) = \Lambda(F_i, F_j)\,(\ln F_i - \ln F_j)$ with Λ the logarithmic mean, so
the mean-field flow is $\dot n = -M(n)\,\nabla\Phi$ with $\Phi = \sum_k G(n_k)$ and the
mobility $M = \sum_w \Lambda_w\,\ell_w$ ($\ell_w = (e_i - e_j)(e_i - e_j)^\top$, the wall's
Laplacian; wall factors enter through $F_w = F(\cdot; c_w B)$). Motion constrained to the
line has the mobility $D(x) = 1/(v^\top M^{+} v)$ ($v = dn/dx$, $M^{+}$ the inverse on the
tangent space) and the drift $h = D\,v^\top M^{+} \dot n$, which is $-D\,\Phi'(x)$ with
equal walls: the 1-D diffusion $dx = h\,dt + \sqrt{2D/P}\,dW$ then has the product-form
law $e^{-P\Phi}$ as its stationary law. For the pair and the ring of 3 the line is
invariant (`invariant`): D is then the line model's $\Lambda/(N-1)$ and h is the flow's own
component, $F(\text{high}) - F(x)$.

**Unequal walls** break the product form (detailed balance fails across walls with
different B, see `granjax.stochastic.master_stationary`): the line's potential is then the
line integral of the constrained force, $\Phi(x) = -\int h/D\,dx$, whose stationary points
are where the flow has no component along the line. It is exact at the uniform state and
on lines a mirror symmetry keeps, and an approximation elsewhere.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._model import GranularModel, Topology, automorphisms, equal_walls, line_is_invariant
from .._model import tangent_basis

# Fractions are floored here wherever a logarithm of the flux is taken (ln F ~ 2 ln n).
MIN_FRACTION = 1e-12


def logarithmic_mean(a, b):
    r"""$\Lambda(a, b) = (a - b)/(\ln a - \ln b)$, with its limit a at a = b."""
    d = jnp.log(a) - jnp.log(b)
    small = jnp.abs(d) < 1e-8
    ratio = jnp.where(small, 1 + d / 2, jnp.expm1(d) / jnp.where(small, 1.0, d))
    return b * ratio


def cholesky_small(A):
    """Lower Cholesky factor of a small SPD matrix, unrolled in plain jnp (static size).

    The likelihood solves thousands of (N-1) x (N-1) systems per run, batched over runs,
    starts and tangents; written out they fuse into the surrounding program, where
    batched LAPACK calls of this size were both slower and, in large batches on the CPU,
    seen to stall."""
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A[j, j] - sum(L[j][k] ** 2 for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, 1e-300))
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    zero = jnp.zeros_like(A[0, 0])
    return jnp.stack([jnp.stack([L[i][j] if j <= i else zero for j in range(n)]) for i in range(n)])


def solve_spd_small(A, b):
    """A^-1 b for a small SPD A (`cholesky_small`, then two unrolled triangular solves)."""
    L = cholesky_small(A)
    n = A.shape[-1]
    y = []
    for i in range(n):
        y.append((b[i] - sum(L[i, k] * y[k] for k in range(i))) / L[i, i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k, i] * x[k] for k in range(i + 1, n))) / L[i, i]
    return jnp.stack(x)


@functools.lru_cache(maxsize=None)
def box_wall_pencil(walls: tuple[tuple[int, int], ...], N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""The mobility's shape on every box's line with equal walls, as a pencil.

    At n(x) with equal walls a wall between two low boxes has the weight $\Lambda(F_x, F_x)
    = F_x$ and a wall of the box $a = \Lambda(F_{high}, F_x)$, so on the tangent space
    $M = a\,L_b + F_x\,L_r = F_x L + (a - F_x) L_b$ (L the wall graph's Laplacian, $L_b$
    that of the box's own walls). With $L_b V = L V \mathrm{diag}(\mu)$, $V^\top L V = I$:
    $M^{-1} = V \mathrm{diag}(1/(F_x + (a - F_x)\mu))\,V^\top$. The flow at n(x) is
    $(F_{high} - F_x)\,\varphi$ (only the box's walls carry a net flux), so both
    projections are sums over the pencil's modes:
    $v^\top M^{-1} v = \sum_i u_i^2/d_i$, $v^\top M^{-1}\dot n = (F_{high} - F_x) \sum_i u_i z_i/d_i$,
    $d_i = F_x + (a - F_x)\mu_i$, $u = V^\top v$, $z = V^\top \varphi$ (tangent basis). Returns
    (mu, u, z), each (N, N-1), one row per box, in numpy (the wall graph is static)."""
    Q = tangent_basis(N)
    D = np.zeros((N, len(walls)))
    for w, (i, j) in enumerate(walls):
        D[i, w], D[j, w] = 1.0, -1.0
    L_t = Q.T @ D @ D.T @ Q
    # L_t = C C^T; the symmetric problem C^-1 L_b C^-T y = mu y, V = C^-T Y.
    C = np.linalg.cholesky(L_t)
    C_inv = np.linalg.inv(C)
    mus, us, zs = [], [], []
    for box in range(N):
        own = [w for w, wall in enumerate(walls) if box in wall]
        Lb_t = Q.T @ D[:, own] @ D[:, own].T @ Q
        mu, Y = np.linalg.eigh(C_inv @ Lb_t @ C_inv.T)
        # The directions the box's walls do not touch have mu = 0 exactly; rounding's 1e-17
        # would give them a weight a * 1e-17, far above F_x of a nearly empty box.
        null = np.abs(mu) < 1e-10
        V = C_inv.T @ Y
        v = np.ones(N)
        v[box] = -(N - 1.0)
        sign = np.array([1.0 if i == box else -1.0 if j == box else 0.0 for i, j in walls])
        phi = -D @ sign
        # ... and the flow has no component on them (phi is in the range of L_b): exact
        # zeros, where rounding's would be divided by F_x.
        mus.append(np.where(null, 0.0, mu)), us.append(V.T @ (Q.T @ v))
        zs.append(np.where(null, 0.0, V.T @ (Q.T @ phi)))
    return np.stack(mus), np.stack(us), np.stack(zs)


class ReactionLine(eqx.Module):
    """The line of box `box` of a `GranularModel` (see the module docstring).

    `box`: a Python int, or a traced integer when the likelihood runs the lines of
    several boxes as one vmapped computation. `invariant` (static): the flow keeps the
    line (each box's stabiliser in the wall graph's symmetry group moves every other box
    onto every other, as in the pair and the ring of 3). `equal` (static): all walls have
    the same factor on B, so the product-form potential is exact."""

    model: GranularModel
    box: int | jax.Array
    invariant: bool = eqx.field(static=True)
    equal: bool = eqx.field(static=True)

    @property
    def N(self) -> int:
        return self.model.n_boxes

    @property
    def flux(self):
        return self.model.flux

    def state(self, x):
        """n(x): box `box` at 1 - (N-1) x, every other box at x."""
        x = jnp.asarray(x, jnp.float64)
        return jnp.full((self.N,), x).at[self.box].set(1 - (self.N - 1) * x)

    def direction(self):
        """v = dn/dx: -(N-1) at the box, 1 elsewhere."""
        return jnp.ones(self.N).at[self.box].set(-(self.N - 1.0))

    def low_boxes(self):
        """(N,) bool: the boxes other than the line's own."""
        return jnp.arange(self.N) != self.box

    def F(self, n, B):
        """The flux law at the nominal B (the walls' factors are the model's business)."""
        return self.flux(n, B, self.N)

    def G(self, n, B):
        r"""$G(n) = \int_0^n \ln F$, the product-form quasi-potential of one box."""
        return self.flux.log_integral(n, B, self.N)

    def potential(self, x, B):
        """Φ on the line, per bead: G(high) + (N-1) G(x). Exact with equal walls."""
        return self.G(1 - (self.N - 1) * x, B) + (self.N - 1) * self.G(x, B)

    def B_bif(self):
        r"""Where the uniform state loses stability with equal walls, F'(1/N) = 0."""
        return self.flux.uniform_instability_B(self.N)

    def _line_fluxes(self, x, B):
        # (F at the box's fraction 1 - (N-1) x, F at the others' x): scalars with equal
        # walls (one B), else one per wall (its own factor on B).
        N = self.N
        x = jnp.asarray(x, jnp.float64)
        fractions = jnp.stack([1 - (N - 1) * x, x])
        factors = self.model.topology.wall_factors
        if self.equal:
            F_high, F_low = self.flux(fractions, B * factors[0], N)
            return F_high, F_low
        both = self.flux(fractions[:, None], (B * factors)[None, :], N)
        return both[0], both[1]

    def _walls_from(self, F_high, F_low):
        walls = np.asarray(self.model.topology.walls)
        return (jnp.where(walls[:, 0] == self.box, F_high, F_low),
                jnp.where(walls[:, 1] == self.box, F_high, F_low))

    def wall_fluxes(self, x, B):
        """`GranularModel.wall_fluxes` at n(x), with the law evaluated at the line's two
        fractions only (the box's 1 - (N-1) x and the others' x; with equal walls at one
        B), not at both ends of every wall: the flux is inside every step of the drains'
        loops and every derivative, and a ring of 4 has 8 wall ends."""
        return self._walls_from(*self._line_fluxes(x, B))

    def _tangent_flow(self, out_i, out_j):
        # `GranularModel.vector_field` from the wall fluxes, in the tangent basis.
        D = jnp.asarray(self.model.topology.incidence)
        return jnp.asarray(tangent_basis(self.N)).T @ (-D @ (out_i - out_j))

    def _tangent_mobility(self, out_i, out_j):
        # The mobility and the flow in the tangent basis, from the wall fluxes.
        Q = jnp.asarray(tangent_basis(self.N))
        weights = logarithmic_mean(jnp.maximum(out_i, 1e-300), jnp.maximum(out_j, 1e-300))
        D = jnp.asarray(self.model.topology.incidence)
        return Q.T @ ((D * weights) @ D.T) @ Q, self._tangent_flow(out_i, out_j)

    def mobility(self, n, B):
        """(M_t, flow_t): the mobility and the flow in the tangent basis, at state n."""
        return self._tangent_mobility(*self.model.wall_fluxes(n, B))

    def _projections(self, x, B):
        r"""$(v^\top M^{+} v,\ v^\top M^{+}\dot n)$ at n(x), in the tangent basis (fractions
        floored, so that the logarithmic means stay finite)."""
        F_high, F_low = self._line_fluxes(jnp.maximum(x, MIN_FRACTION), B)
        if not self.equal:
            M_t, flow_t = self._tangent_mobility(*self._walls_from(F_high, F_low))
            v_t = jnp.asarray(tangent_basis(self.N)).T @ self.direction()
            w = solve_spd_small(M_t, v_t)
            return w @ v_t, w @ flow_t
        # Equal walls: sums over the modes of `box_wall_pencil`, where a Cholesky factor sat
        # in every step of the drains' loops (and, for a nearly empty box, lost the modes
        # the box's walls do not touch to rounding).
        mu, u, z = (jnp.asarray(a)[self.box] for a in box_wall_pencil(self.model.topology.walls, self.N))
        F_low = jnp.maximum(F_low, 1e-300)
        a = logarithmic_mean(jnp.maximum(F_high, 1e-300), F_low)
        d = F_low + (a - F_low) * mu
        return jnp.sum(u * u / d), (F_high - F_low) * jnp.sum(u * z / d)

    def diffusivity(self, x, B):
        r"""$D(x) = 1/(v^\top M^{+} v)$, the mobility of motion along the line."""
        return 1.0 / self._projections(x, B)[0]

    def h(self, x, B):
        """dx/dt along the line: the flow's low-box component where the line is invariant,
        the constrained projection D vᵀM⁺ṅ otherwise."""
        if self.invariant:
            low = (self.box + 1) % self.N
            out_i, out_j = self.wall_fluxes(x, B)
            return (-jnp.asarray(self.model.topology.incidence) @ (out_i - out_j))[low]
        along, driven = self._projections(x, B)
        return driven / along

    def force(self, x, B):
        r"""$h/D = v^\top M^{+}\dot n$, the force along the line ($-\Phi'(x)$ with equal
        walls): the drift without the mobility, which vanishes with the low boxes."""
        return self._projections(x, B)[1]

    def root_function(self, x, B):
        """A function with the sign and the roots of h (the line's equilibria), cheap to
        evaluate and not vanishing at x -> 0 where h may: F(high) - F(x) with equal walls,
        h itself on an invariant line, the `force` h/D otherwise (h there vanishes with
        the mobility as x -> 0, so below the fold it was least at the rounding level at
        x ~ 0 as well as at the ghost, and `line_roots` picked either at random)."""
        if self.invariant:
            return self.h(x, B)
        if not self.equal:
            return self.force(x, B)
        return self.F(1 - (self.N - 1) * x, B) - self.F(x, B)

    def uniform_stable(self, B):
        """Whether the uniform state is stable along the line: B < B_bif with equal walls;
        with unequal walls each line loses it at its own B (where the root function's
        slope at 1/N changes sign; on a row of 3 with one wall 20% higher, at 1/1.2 for
        the box behind it, where the full model's uniform state goes unstable too)."""
        if self.equal:
            return B < self.B_bif()
        return jax.grad(lambda x: self.root_function(x, B))(jnp.asarray(1.0 / self.N)) < 0


class Channels(eqx.Module):
    """The wall graph's boxes grouped by symmetry, for the likelihood (host-side, static).

    - `reps`: one box per orbit of the symmetry group (the channels computed);
    - `orbit`: for each box, the index of its representative in `reps`;
    - `to_rep`: for each box j, a permutation q with `n_j[q] = n_rep` for states related by
      the symmetry, so `counts[q]` reads box j's counts in the representative's frame;
    - `invariant`: per representative, whether the flow keeps its line;
    - `equal`: equal walls;
    - `mode_rates`, `modes`: the unit Laplacian's nonzero eigenvalues and eigenvectors in
      the tangent basis (the uniform state's relaxation modes).
    """

    n_boxes: int = eqx.field(static=True)
    reps: tuple[int, ...] = eqx.field(static=True)
    orbit: tuple[int, ...] = eqx.field(static=True)
    to_rep: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    invariant: tuple[bool, ...] = eqx.field(static=True)
    equal: bool = eqx.field(static=True)
    mode_rates: tuple[float, ...] = eqx.field(static=True)
    modes: tuple[tuple[float, ...], ...] = eqx.field(static=True)

    @classmethod
    def of(cls, topology: Topology) -> Channels:
        N = topology.n_boxes
        group = automorphisms(topology)  # rows p: p[k] = image of box k
        reps, orbit, to_rep = [], [None] * N, [None] * N
        for j in range(N):
            for r_index, r in enumerate(reps):
                hit = [p for p in group if p[r] == j]
                if hit:
                    p = hit[0]
                    orbit[j] = r_index
                    # n_j = n_rep moved by p: n_j[p[k]] = n_rep[k], so n_j[p] = n_rep.
                    to_rep[j] = tuple(int(i) for i in p)
                    break
            if orbit[j] is None:
                orbit[j] = len(reps)
                reps.append(j)
                to_rep[j] = tuple(range(N))
        invariant = [line_is_invariant(topology, r) for r in reps]
        Q = tangent_basis(N)
        rates, vecs = np.linalg.eigh(Q.T @ topology.laplacian @ Q)
        return cls(n_boxes=N, reps=tuple(reps), orbit=tuple(orbit), to_rep=tuple(to_rep),
                   invariant=tuple(invariant), equal=equal_walls(topology),
                   mode_rates=tuple(float(v) for v in rates),
                   modes=tuple(tuple(float(c) for c in row) for row in vecs.T))

    def orbit_sizes(self) -> tuple[int, ...]:
        return tuple(self.orbit.count(i) for i in range(len(self.reps)))

    def line(self, model: GranularModel, index: int) -> ReactionLine:
        return ReactionLine(model, self.reps[index], self.invariant[index], self.equal)


def line_of(model: GranularModel, box: int = 0) -> ReactionLine:
    """The reaction line of `box` (host-side symmetry analysis of the model's walls)."""
    channels = Channels.of(model.topology)
    # Every box of an orbit shares its representative's invariance.
    return ReactionLine(model, box, channels.invariant[channels.orbit[box]], channels.equal)
