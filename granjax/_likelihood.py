r"""Likelihood of measured end counts under the flux model with finite-P switching.

Each run ends in one of two kinds of state on the line "one box high, the others low",
$n = (1-(N-1)x, x, \dots, x)$ (exact for the pair and the 3-ring, whose symmetry keeps
that line invariant), in any box (label symmetry: the cluster may form in any box).

**Switching, from the stochastic model.** With P beads hopping at rate $P F(m_k/P)$
over each wall (a zero-range process), the stationary law has product form,
$\pi(m) \propto \prod_k \prod_{i \le m_k} 1/(P F(i/P))$, so for large P
$-\ln\pi \approx P\,\Phi(n)$ with the quasi-potential

$$\Phi(n) = \sum_k G(n_k),\qquad G(n) = \int_0^n \ln F(x)\,dx
 = \alpha (n \ln n - n) - \frac{N^2 B\, n^{\beta+1}}{\beta+1} + \text{const}\cdot n ,$$

whose stationary points on the simplex are exactly the equilibria (F equal in every box).
A metastable state $a$ is left over the saddle $s$ at the Kramers rate
$r = \nu\, e^{-P[\Phi(s)-\Phi(a)]}$ with $\nu = m\sqrt{|h'(x_a) h'(x_s)|}/2\pi$ (the
mean-field rates on the line at the well and the saddle; m = N saddles around the uniform
state, 1 from a cluster); in shaking time T the probability of having switched is
$1 - e^{-r A T}$, with A the flux rate per second (parameter `rate`). Outside
the bistable range the switch is deterministic: a uniform start clusters for
$B \ge B_\mathrm{bif}$; a clustered start below $B_\mathrm{sn}$ follows the flow.

**Finite shaking time.** A clustered start that has not switched is at the state the
mean-field flow reaches from $(1, 0, \dots)$ in time $A T$ (with weak shaking the full
box leaks so slowly that it stays near $(1, 0, \dots)$ — not at the equilibrium); a
uniform start that clustered is where the flow from just past the saddle (a distance
$1/(2\sqrt P)$) has drained the low boxes in $A T$ (slowly: the flux out of a nearly
empty box is ~ n²).

**Spin-down.** Counting happens at rest after the shaker stops over $t_\mathrm{off}$
(f falls linearly, so $B(t) = B_0 (1 - t/t_\mathrm{off})^{-\gamma}$): the mean-field flow
under that drive carries beads from the nearly empty boxes into the full one, the seed's
bias towards {1, 0}. Parameter `log_spin_down` = log(A t_off); switch it off with
`spin_down=False`.

**Counts.** Gaussian around each state with the width of the product-form law
(`log_counts_gaussian`), mixed over the states' probabilities and over which box holds
the cluster. Not modelled: runs caught in the two-high saddle transient at the end of
the shaking time (largest fraction near 1/2), which the seed sees at B >> 1.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from ._flux import PowerFlux


# The low-box fraction is kept above this in the counting model, so a run that found a
# bead in a box the model calls (almost) empty costs a large but finite likelihood.
MIN_FRACTION = 1e-12


class LineModel(eqx.Module):
    """Flux F(n) = n^alpha exp(-N^2 B n^beta) restricted to the one-high line (A = 1)."""

    N: int = eqx.field(static=True)
    alpha: jax.Array
    beta: jax.Array

    def F(self, n, B):
        return PowerFlux(A=1.0, alpha=self.alpha, beta=self.beta)(n, B, self.N)

    def h(self, x, B):
        """dx/dt on the line: the low boxes gain F(high) - F(low) (pair and 3-ring)."""
        return self.F(1 - (self.N - 1) * x, B) - self.F(x, B)

    def G(self, n, B):
        n = jnp.maximum(n, 1e-300)
        return self.alpha * (n * jnp.log(n) - n) - self.N**2 * B * n ** (self.beta + 1) / (self.beta + 1)

    def potential(self, x, B):
        """Phi on the line, per bead (the P in the exponent is applied by the caller)."""
        return self.G(1 - (self.N - 1) * x, B) + (self.N - 1) * self.G(x, B)

    def B_bif(self):
        r"""Uniform state loses stability where F'(1/N) = 0: $B = \alpha N^{\beta-2}/\beta$."""
        return self.alpha * self.N ** (self.beta - 2) / self.beta


def _bisect(f, lo, hi, iterations=80):
    """Root of f on [lo, hi] with f(lo) > 0 > f(hi) (or the reverse), fixed iterations."""
    f_lo = f(lo)

    def body(_, bounds):
        a, b = bounds
        m = 0.5 * (a + b)
        same = jnp.sign(f(m)) == jnp.sign(f_lo)
        return jnp.where(same, m, a), jnp.where(same, b, m)

    a, b = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    return 0.5 * (a + b)


def _polish(h, x0):
    # One Newton step from a root found without gradients: exact first derivatives of the
    # root by the implicit function theorem (dx/dθ = -h_θ / h_x), value unchanged.
    x0 = jax.lax.stop_gradient(x0)
    slope = jax.lax.stop_gradient(jax.grad(h)(x0))
    return x0 - h(x0) / slope


def line_equilibria(line: LineModel, B):
    """Cluster root x_c, saddle root x_s of h on (0, 1/N), and whether they exist."""
    N = line.N
    top = 1.0 / N
    h = lambda x: line.h(x, B)  # noqa: E731
    # The minimum of h on (0, 1/N) separates the two roots (golden-section, no gradient).
    def golden(_, ab):
        a, b = ab
        c = b - 0.6180339887 * (b - a)
        d = a + 0.6180339887 * (b - a)
        left = h(c) < h(d)
        return jnp.where(left, a, c), jnp.where(left, d, b)

    a, b = jax.lax.fori_loop(0, 90, golden, (jnp.asarray(1e-14), jnp.asarray(top)))
    x_min = jax.lax.stop_gradient(0.5 * (a + b))
    exists = h(x_min) < 0
    x_c = _polish(h, _bisect(h, jnp.asarray(1e-300), x_min))
    below_bif = B < line.B_bif()
    x_s = _polish(h, _bisect(h, x_min, top * (1 - 1e-12)))
    x_c = jnp.where(exists, x_c, x_min)
    x_s = jnp.where(exists & below_bif, x_s, top)
    return x_c, x_s, exists


MAX_TIME_STEP = 0.25  # model time units; RK4 is stable for |h'| dt < 2.8 and |h'| <~ 3 here
RK4_HORIZON = 1000.0  # beyond this, implicit Euler on geometric steps (L-stable, cheap)
LONG_STEPS = 48


def _flow_on_line(line: LineModel, x0, B_of_t, t1):
    """x(t1) under dx/dt = h(x, B(t)).

    Classical RK4 with steps of at most MAX_TIME_STEP up to RK4_HORIZON, then implicit
    Euler on LONG_STEPS geometrically growing steps (the flow there is near its fixed
    point or frozen, so first order suffices and stability is what matters). A
    hand-written 1-D integrator rather than diffrax: the likelihood is differentiated in
    forward mode (see `granjax._fit`), and this loop compiles in a fraction of the time.
    """
    top = 1.0 / line.N
    f = lambda t, x: line.h(jnp.clip(x, 0.0, top), B_of_t(t))  # noqa: E731
    t_rk = jnp.minimum(t1, RK4_HORIZON)
    n_steps = jnp.maximum(jnp.ceil(t_rk / MAX_TIME_STEP), 1.0)
    dt = t_rk / n_steps

    def step(carry):
        k, x = carry
        t = k * dt
        k1 = f(t, x)
        k2 = f(t + dt / 2, x + dt / 2 * k1)
        k3 = f(t + dt / 2, x + dt / 2 * k2)
        k4 = f(t + dt, x + dt * k3)
        return k + 1.0, jnp.clip(x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0, top)

    _, x = jax.lax.while_loop(lambda c: c[0] < n_steps, step, (jnp.asarray(0.0), x0))
    # Remaining time, if any, on geometric implicit Euler steps.
    rest = jnp.maximum(t1 - t_rk, 0.0)
    ratio = 1.25
    first = rest * (ratio - 1) / (ratio**LONG_STEPS - 1)

    def long_step(k, carry):
        t, x = carry
        h_k = first * ratio**k
        y = x
        for _ in range(8):  # Newton on y - x - h_k f(t + h_k, y) = 0
            r = y - x - h_k * f(t + h_k, y)
            dr = 1 - h_k * jax.grad(lambda z: f(t + h_k, z))(y)
            y = jnp.clip(y - r / jnp.where(jnp.abs(dr) > 1e-300, dr, 1.0), 0.0, top)
        return t + h_k, y

    _, x = jax.lax.fori_loop(0, LONG_STEPS, long_step, (t_rk, x))
    return jnp.clip(x, 0.0, top)


def spin_down(line: LineModel, x, B0, A_t_off, gamma):
    """Low-box fraction after the shaker stops over A·t_off (model time units)."""
    end = A_t_off * (1 - 1e-4)
    return _flow_on_line(line, x, lambda t: B0 * (1 - t / A_t_off) ** (-gamma), end)


def curvature(line: LineModel, n, B):
    r"""$G''(n) = F'(n)/F(n) = \alpha/n - N^2 B \beta n^{\beta-1}$: the stiffness of the
    quasi-potential in each box, which sets the finite-P count fluctuations."""
    n = jnp.maximum(n, MIN_FRACTION)
    return line.alpha / n - line.N**2 * B * line.beta * n ** (line.beta - 1)


# Floor on G'' (per box, in units of 1/fraction). Near B_bif the uniform state's stiffness
# vanishes and its fluctuations stop being Gaussian; the floor keeps the width finite.
MIN_CURVATURE = 0.2


def log_counts_gaussian(counts, n, g):
    r"""Log density of counts m around fractions n under the product-form stationary law
    to second order: $\log\pi \approx -\frac{1}{2P}\sum_k g_k (m_k - P n_k)^2$ on the
    simplex $\sum m = P$, normalised there: with $g_k = G''(n_k)$ the precision of
    $(m_1..m_{N-1})$ is $(\mathrm{diag}(g_{<N}) + g_N \mathbf{1}\mathbf{1}^T)/P$, whose
    determinant is $P^{-(N-1)} \prod_k g_k \sum_k 1/g_k$.

    Unlike a multinomial (variance P n(1-n)), this is the width the stochastic model gives:
    at the uniform state it grows like 1/(1-B) towards B = 1 (about 3x the multinomial
    variance at B = 0.82), and in a nearly empty box it is sub-Poisson (P n / alpha).
    """
    P = jnp.sum(counts)
    N = counts.shape[0]
    # Smooth floor (a hard max would put kinks in the likelihood as runs cross B_bif).
    g = 0.5 * (g + jnp.sqrt(g**2 + 4 * MIN_CURVATURE**2))
    d = counts - P * n
    quad = jnp.sum(g * d**2) / P
    log_det = jnp.sum(jnp.log(g)) + jnp.log(jnp.sum(1.0 / g)) - (N - 1) * jnp.log(P)
    return -0.5 * quad + 0.5 * log_det - 0.5 * (N - 1) * jnp.log(2 * jnp.pi)


def _line_state(N, x, k):
    x = jnp.maximum(x, MIN_FRACTION)
    return jnp.full((N,), x).at[k].set(1 - (N - 1) * x)


def _log_counts_given_line(counts, x, g_low, g_high):
    """Label symmetry: the high box is any of the N boxes, equally likely."""
    N = counts.shape[0]
    terms = []
    for k in range(N):
        g = jnp.full((N,), g_low).at[k].set(g_high)
        terms.append(log_counts_gaussian(counts, _line_state(N, x, k), g))
    return logsumexp(jnp.stack(terms)) - jnp.log(N)


def run_log_likelihood(line: LineModel, counts, B, clustered_start, A_T, A_t_off, gamma,
                       *, use_spin_down: bool = True):
    """log p(counts | model) for one run; see the module docstring."""
    N = line.N
    P = jnp.sum(counts).astype(jnp.float64)
    counts = counts.astype(jnp.float64)
    x_c, x_s, exists = line_equilibria(line, B)
    uniform = 1.0 / N
    Phi_u = line.potential(jnp.asarray(uniform), B)
    barrier_from_uniform = jnp.maximum(line.potential(x_s, B) - Phi_u, 0.0)
    barrier_from_cluster = jnp.maximum(line.potential(x_s, B) - line.potential(x_c, B), 0.0)
    unstable_uniform = B >= line.B_bif()
    # Kramers prefactor of the 1-D reduction: sqrt(|lambda_well lambda_saddle|) / (2 pi), with
    # lambda = h'(x) the mean-field rates on the line; N equivalent saddles around the
    # uniform state (one per box that can take the cluster), one back from a cluster.
    slope = jax.grad(lambda x: line.h(x, B))
    lam_s = jnp.abs(slope(x_s))
    prefactor_u = line.N * jnp.sqrt(jnp.abs(slope(jnp.asarray(uniform))) * lam_s) / (2 * jnp.pi)
    prefactor_c = jnp.sqrt(jnp.abs(slope(x_c)) * lam_s) / (2 * jnp.pi)
    switch = lambda barrier, nu: -jnp.expm1(-A_T * nu * jnp.exp(-P * barrier))  # noqa: E731
    p_cluster_from_uniform = jnp.where(unstable_uniform, 1.0,
                                       jnp.where(exists, switch(barrier_from_uniform, prefactor_u), 0.0))
    p_uniform_from_cluster = jnp.where(exists & ~unstable_uniform,
                                       switch(barrier_from_cluster, prefactor_c), 0.0)
    # Finite time. A clustered start that did not switch is where the flow from (1, 0, ..)
    # has got to; a uniform start that clustered has drained its low boxes from just past
    # the saddle (or from the uniform state, above B_bif) for the shaking time. Both
    # approaches are slow (the flux out of a nearly empty box is ~ n^2), so the
    # equilibrium itself would misread the counts.
    x_start = jnp.where(clustered_start, 0.0, jnp.minimum(x_s, uniform) - 0.5 / jnp.sqrt(P))
    x_cluster_end = _flow_on_line(line, x_start, lambda t: B, A_T)
    p_cluster = jnp.where(clustered_start, 1 - p_uniform_from_cluster, p_cluster_from_uniform)
    g_low = curvature(line, x_cluster_end, B)
    g_high = curvature(line, 1 - (N - 1) * x_cluster_end, B)
    if use_spin_down:
        x_counted = spin_down(line, x_cluster_end, B, A_t_off, gamma)
        # Beads leave the low boxes during spin-down: their spread thins with their mean.
        g_low = g_low * x_cluster_end / jnp.maximum(x_counted, MIN_FRACTION)
        x_cluster_end = x_counted
    g_uniform = jnp.full((N,), curvature(line, jnp.asarray(uniform), B))
    log_uniform = log_counts_gaussian(counts, jnp.full((N,), uniform), g_uniform)
    log_cluster = _log_counts_given_line(counts, x_cluster_end, g_low, g_high)
    tiny = 1e-300
    return logsumexp(jnp.stack([jnp.log(jnp.maximum(1 - p_cluster, tiny)) + log_uniform,
                                jnp.log(jnp.maximum(p_cluster, tiny)) + log_cluster]))
