r"""The linear noise approximation of the jump process: Gaussian spread around the mean-field flow.

Each directed hop h moves one bead from `src[h]` to `dst[h]` at rate $P F_h(n)$. For large
P the fractions stay within $O(1/\sqrt P)$ of the mean-field path n(t), with covariance
$\mathrm{Cov}(n) = C/P$ where

$$\dot C = J C + C J^\top + D(n(t)), \qquad D = \sum_h F_h\,(e_{dst(h)} - e_{src(h)})(\cdot)^\top ,$$

J the flow's Jacobian (van Kampen's expansion; the same D is the chemical Langevin
equation's diffusion, `simulate_langevin`). With equal walls (detailed balance) the
stationary C at a stable state is the inverse Hessian of the product-form law's
quasi-potential on the tangent space; away from rest — a cluster draining into empty
boxes — it is not, and only this equation gives the spread.

At the next order the mean itself moves off the mean field: $E[n] = n(t) + \delta/P$ with

$$\dot\delta = J\delta + \tfrac12\, v''(n(t)) : C, \qquad
(v'':C)_k = \sum_{ij} \partial_i\partial_j v_k\, C_{ij},$$

(the flux is convex in a box's own fraction, so the spread pulls the mean below the mean
field: about $-\mathrm{var}/(2m)$ in a box holding m beads). $\delta$ is in beads, as C is
in beads$^2$/P. `linear_noise_moments` steps C and $\delta$ together.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def hop_changes(model):
    """(N, H): column h is the change $e_{dst(h)} - e_{src(h)}$ of the bead counts when hop
    h happens (`topology.hops` order), so that the mean-field flow is E @ hop_fluxes."""
    src, dst, _ = model.topology.hops
    E = np.zeros((model.n_boxes, len(src)))
    E[dst, np.arange(len(src))] += 1.0
    E[src, np.arange(len(src))] -= 1.0
    return jnp.asarray(E)


def noise_matrix(model, n, B):
    r"""The noise intensity D(n) of the jump process (module docstring): the fractions'
    covariance grows like D/P per unit model time. (N, N), symmetric, positive
    semi-definite, rows summing to 0. Pure; jit/vmap/grad safe; an unchecked building
    block like `GranularModel.vector_field`."""
    E = hop_changes(model)
    F = jnp.maximum(model.hop_fluxes(n, B), 0.0)
    return (E * F[None, :]) @ E.T


SQUARINGS = 5  # exp(M) = T4(M / 32)^32: |M|/32 <~ 0.3 on the likelihood's steps (dt <~ 9), 1e-5 relative
VAN_LOAN_NORM = 9.6  # |M|_1 above which `linear_noise_step` halves its step (32 x 0.3, as above)
MAX_HALVINGS = 20  # |M|_1 up to 9.6 * 2^20 ~ 1e7: far past any drain (a step past it is NaN);
# a static count of masked doublings, so that reverse mode runs through the step


def _halvings(M):
    """(halvings the step M needs to bring its 1-norm under VAN_LOAN_NORM, those capped at
    MAX_HALVINGS): piecewise constant in the step, so held out of differentiation."""
    norm = jax.lax.stop_gradient(jnp.max(jnp.sum(jnp.abs(M), axis=0)))
    needed = jnp.maximum(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / VAN_LOAN_NORM)), 0.0)
    return needed, jnp.minimum(needed, float(MAX_HALVINGS))


def _expm_taylor(M):
    # Scaling and squaring with a fixed count (static shapes, no data-dependent loop).
    A = M / 2.0**SQUARINGS
    eye = jnp.eye(M.shape[0])
    T = eye + A @ (eye + A @ (eye + A @ (eye + A / 4) / 3) / 2)
    for _ in range(SQUARINGS):
        T = T @ T
    return T


def linear_noise_covariance(model, path, B, duration, C0=None):
    r"""C = P Cov(n) at the end of a mean-field `path` ((K+1, N) states at K equal steps
    over model time `duration`, e.g. `granjax.inference`'s drains), from C0 (default 0:
    an exactly known start, such as every bead in one box).

    Each step freezes J and D at the step's midpoint and takes the exact solution of the
    frozen equation (Van Loan's block exponential: with
    $M = [[-J, D], [0, J^\top]]\,\Delta t$ and $e^M = [[\cdot, F_{12}], [0, F_{22}]]$,
    $\Phi = F_{22}^\top$ and $C \to \Phi C \Phi^\top + \Phi F_{12}$), so fast modes that
    an explicit step would make unstable relax to their stationary spread. Second order in
    the step. Pure; jit/vmap/grad safe."""
    return _linear_noise_scan(model, path, B, duration, C0, mean_offset=False)[0]


def linear_noise_moments(model, path, B, duration, C0=None, delta0=None):
    r"""(C, delta) at the end of a mean-field `path` (as `linear_noise_covariance`): the
    covariance C = P Cov(n) and the mean's offset from the mean field in beads,
    $\delta = P(E[n] - n(t))$, the next order of the system-size expansion (module
    docstring), from C0 and delta0 (default 0: an exactly known start).

    Each step freezes J at the step's midpoint and the drive $b = \tfrac12 v'':C$ at the
    midpoint state with the mean of the step's two covariances, and takes the exact
    solution of the frozen equation (`mean_offset_step`); C as in
    `linear_noise_covariance`. Second order in the step. Pure; jit/vmap/grad safe."""
    return _linear_noise_scan(model, path, B, duration, C0, mean_offset=True, delta0=delta0)


def hop_flux_curvatures(model, n, B):
    r"""$F_h''(n_{src(h)})$ over every directed hop (`topology.hops` order): each hop's flux
    depends on its source box's fraction alone, so the vector field's Hessian is
    $\partial_i\partial_j v_k = \sum_h E_{kh} F_h''\,[i = j = src(h)]$ and
    $v'':C = E\,(F''_h\, C_{src(h)\,src(h)})$ — two forward passes along the ones vector,
    not an N x N x N Hessian."""
    fluxes = lambda n: model.hop_fluxes(n, B)  # noqa: E731
    ones = jnp.ones_like(n)
    return jax.jvp(lambda m: jax.jvp(fluxes, (m,), (ones,))[1], (n,), (ones,))[1]


def _linear_noise_scan(model, path, B, duration, C0, *, mean_offset, delta0=None):
    N = path.shape[-1]
    dt = duration / (path.shape[0] - 1)
    f = lambda n: model.vector_field(n, B)  # noqa: E731
    E = hop_changes(model)
    src = np.asarray(model.topology.hops[0])

    def step(carry, ends):
        C, delta = carry
        n = 0.5 * (ends[0] + ends[1])
        J = jax.jacfwd(f)(n)
        C_next = linear_noise_step(C, J, noise_matrix(model, n, B), dt)
        if mean_offset:
            variance = 0.5 * (jnp.diagonal(C) + jnp.diagonal(C_next))
            drive = 0.5 * E @ (hop_flux_curvatures(model, n, B) * variance[src])
            delta = mean_offset_step(delta, J, drive, dt)
            # The offset moves beads, never adds them: keep it on the tangent space, where
            # J's zero mode (the bead total) would otherwise keep every rounding error.
            delta = delta - jnp.mean(delta)
        return (C_next, delta), None

    start = (jnp.zeros((N, N)) if C0 is None else C0, jnp.zeros(N) if delta0 is None else delta0)
    (C, delta), _ = jax.lax.scan(step, start, (path[:-1], path[1:]))
    return C, delta


def mean_offset_step(delta, J, b, dt):
    r"""delta after model time dt of $\dot\delta = J\delta + b$ with J and b frozen: the
    exact solution $e^{J\Delta t}\delta + \int_0^{\Delta t} e^{Js}\,ds\; b$, read off the
    exponential of the augmented $[[J, b/s], [0, 0]]\,\Delta t$ (which holds both, also where
    J is singular: the bead total's direction), its last column times s. The scale
    $s = \|b\|_1$ (held constant under differentiation: the result is linear in b) keeps
    the drive out of the exponential's norm, which a frozen step through a fast transient
    would otherwise blow past the halvings' cap (a row of 4 dissolving in one 150-unit
    step: b ~ 1e7). Above VAN_LOAN_NORM the exponential is of the step halved k times,
    squared back k times (masked, as in `linear_noise_step`): squaring multiplies
    decaying factors only. Pure; jit/vmap/grad safe."""
    N = delta.shape[-1]
    scale = jax.lax.stop_gradient(jnp.maximum(jnp.sum(jnp.abs(b)), 1e-300))
    M = jnp.zeros((N + 1, N + 1)).at[:N, :N].set(J).at[:N, N].set(b / scale) * dt
    needed, halvings = _halvings(M)
    E = _expm_taylor(M * 2.0**-halvings)
    E = jax.lax.fori_loop(0, MAX_HALVINGS, lambda i, E: jnp.where(i < halvings, E @ E, E), E)
    out = E[:N, :N] @ delta + scale * E[:N, N]
    return jnp.where(needed <= MAX_HALVINGS, out, jnp.nan)


def linear_noise_step(C, J, D, dt):
    r"""C after model time dt of $\dot C = J C + C J^\top + D$ with J and D frozen: the exact
    solution by Van Loan's block exponential (`linear_noise_covariance`), symmetrised.
    Any square size (box space, or a tangent basis). Pure; jit/vmap/grad safe.

    The block exponential holds $e^{-J\Delta t}$, which grows where the flow decays: past
    $\|M\|_1 \approx$ VAN_LOAN_NORM its rounding swamps the decaying half (a long drain's
    covariance came out negative). The step is then halved k times until it is not, and the
    halves composed, $(\Phi, Q) \to (\Phi^2, \Phi Q \Phi^\top + Q)$, which multiplies
    decaying factors only (k = 0, the usual case, is the single exponential). The
    doublings are MAX_HALVINGS masked ones (a fixed trip count: reverse mode cannot run
    a loop whose count depends on the data); a step that would need more is NaN."""
    N = C.shape[-1]
    M = jnp.block([[-J, D], [jnp.zeros_like(J), J.T]]) * dt
    needed, halvings = _halvings(M)
    F = _expm_taylor(M * 2.0**-halvings)
    Phi = F[N:, N:].T
    Q = Phi @ F[:N, N:]

    def double(i, step):
        Phi, Q = step
        again = i < halvings
        return jnp.where(again, Phi @ Phi, Phi), jnp.where(again, Phi @ Q @ Phi.T + Q, Q)

    Phi, Q = jax.lax.fori_loop(0, MAX_HALVINGS, double, (Phi, Q))
    C = Phi @ C @ Phi.T + Q
    return jnp.where(needed <= MAX_HALVINGS, 0.5 * (C + C.T), jnp.nan)
