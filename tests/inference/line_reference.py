r"""FROZEN REFERENCE (tests only): the one-high line model that `granjax.fit` used up to
session 5, kept unchanged so that the general likelihood can be checked against it where
the two models coincide (the pair and the ring of 3). Not part of the package.

Likelihood of measured end counts under the flux model with finite-P switching.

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
The switching times come from the line's reduced diffusion
$dx = h\,dt + \sqrt{2D/P}\,dW$, whose drift is the mean-field rate h and whose
stationary law is $e^{-P\Phi}$ (`diffusivity`): the first two moments of the
first-passage time (`passage_time_moments`, exact for a 1-D diffusion) fix a Weibull law
for it (`passage_time_law`). That one formula covers Kramers' exponential escape over a
high barrier (it reproduces Kramers' rate, N saddles around the uniform state), the
marginal cases where Kramers' prefactor vanishes (near $B_\mathrm{sn}$ and
$B_\mathrm{bif}$), and passages with no barrier left (a uniform start above
$B_\mathrm{bif}$, a clustered start through the fold's ghost below $B_\mathrm{sn}$,
including the slow first drain of the full box), which are nearly deterministic. The
probability of having passed in shaking time T is the law's distribution function at
$A T$, with A the flux rate per second (parameter `rate`).

**Finite shaking time.** A clustered start that has not left is at the state the
mean-field flow reaches from $(1, 0, \dots)$ in time $A T$ (with weak shaking the full
box leaks so slowly that it stays near $(1, 0, \dots)$ — not at the equilibrium). A
uniform start that clustered left the uniform state at a random time $s$ (that law,
conditioned on $s < A T$) and has since drained its low boxes along the mean-field flow
from just past the saddle (a distance $1/(2\sqrt P)$) for the remaining time
$d = A T - s$ (slowly: the flux out of a nearly empty box is ~ n²). A run that escaped
late is caught half drained, so the end state is a mixture over d
(`switch_time_nodes`).

**Spin-down.** Counting happens at rest after the shaker stops over $t_\mathrm{off}$
(f falls linearly, so $B(t) = B_0 (1 - t/t_\mathrm{off})^{-\gamma}$): the mean-field flow
under that drive carries beads from the nearly empty boxes into the full one, the seed's
bias towards {1, 0}. A run still at the uniform state spreads out instead: its fluctuations
follow the widening stationary law and then grow while B(t) is past $B_\mathrm{bif}$,
until the fluxes freeze (`uniform_spin_down_variance`, linear-noise approximation), the
N = 2 pitchfork's bias. The fit's parameter is `spin_down` = t_off in seconds (fitted in
the coordinate sqrt(t_off)); the likelihood sees A t_off. Switch it off with
`build_problem(..., use_spin_down=False)`.

**Counts.** Gaussian around each state with the width of the product-form law
(`log_counts_gaussian`), mixed over the states' probabilities and over which box holds
the cluster. For the pair (N = 2) the line is the whole state space and the exact
product-form law is used instead (`pair_uniform_spread`, `pair_cluster_log_density`):
near the pitchfork its wells are flat and join, where a Gaussian misreads the counts. Not modelled: runs caught in the two-high saddle transient at the end of
the shaking time (largest fraction near 1/2), which the seed sees at B >> 1.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from granjax import AbstractFlux, PowerFlux
from granjax._inference import _likelihood as _L


# The low-box fraction is kept above this in the counting model, so a run that found a
# bead in a box the model calls (almost) empty costs a large but finite likelihood.
MIN_FRACTION = 1e-12


class LineModel(eqx.Module):
    """A flux law restricted to the one-high line, at unit rate (the rate A is the fit's
    `rate`): `LineModel(N, alpha, beta)` for the power family
    $F(n) = n^\alpha e^{-N^2 B n^\beta}$, or `LineModel(N, flux=law)` for any
    `AbstractFlux` (a user's law; its closed forms are used where it has them)."""

    N: int = eqx.field(static=True)
    flux: AbstractFlux

    def __init__(self, N, alpha=None, beta=None, *, flux=None):
        if flux is None:
            flux = PowerFlux(A=1.0, alpha=2.0 if alpha is None else alpha, beta=2.0 if beta is None else beta)
        elif alpha is not None or beta is not None:
            raise TypeError("LineModel: give either alpha/beta (the power family) or flux=..., not both")
        if not isinstance(flux, AbstractFlux):
            raise TypeError(f"LineModel(flux=...) needs a granjax.AbstractFlux, got {type(flux).__name__}")
        self.N = int(N)
        self.flux = flux

    def F(self, n, B):
        return self.flux(n, B, self.N)

    def h(self, x, B):
        """dx/dt on the line: the low boxes gain F(high) - F(low) (pair and 3-ring)."""
        return self.F(1 - (self.N - 1) * x, B) - self.F(x, B)

    def G(self, n, B):
        r"""$G(n) = \int_0^n \ln F$, the product-form quasi-potential of one box."""
        return self.flux.log_integral(n, B, self.N)

    def potential(self, x, B):
        """Phi on the line, per bead (the P in the exponent is applied by the caller)."""
        return self.G(1 - (self.N - 1) * x, B) + (self.N - 1) * self.G(x, B)

    def B_bif(self):
        r"""Uniform state loses stability where F'(1/N) = 0 ($\alpha N^{\beta-2}/\beta$ for
        the power family)."""
        return self.flux.uniform_instability_B(self.N)


def _bisect(f, lo, hi, iterations=56):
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
    # (A double root — the saddle passing through the uniform state at B_bif — has zero
    # slope; keep the value there rather than divide by zero.)
    slope = jnp.where(jnp.abs(slope) > 1e-300, slope, 1.0)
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

    # 60 steps shrink the bracket 0.618^60 ~ 3e-13 times: x_min only separates the roots.
    a, b = jax.lax.fori_loop(0, 60, golden, (jnp.asarray(1e-14), jnp.asarray(top)))
    x_min = jax.lax.stop_gradient(0.5 * (a + b))
    exists = h(x_min) < 0
    x_c = _polish(h, _bisect(h, jnp.asarray(1e-300), x_min))
    below_bif = B < line.B_bif()
    x_s = _polish(h, _bisect(h, x_min, top * (1 - 1e-12)))
    # Below the fold x_min is the ghost's bottleneck, which the likelihood uses: polished
    # as the root of h' so that its derivatives are exact too.
    ghost = _polish(jax.grad(h), x_min)
    # (No interior minimum far below the fold: no bottleneck, see granjax's line_roots.)
    interior = (jax.grad(jax.grad(h))(x_min) > 0) & (ghost > 0) & (ghost < top)
    x_c = jnp.where(exists, x_c, jnp.where(interior, ghost, x_min))
    x_s = jnp.where(exists & below_bif, x_s, top)
    return x_c, x_s, exists, exists | interior


def uniform_exit(line: LineModel, B, x_s, delta):
    r"""Where a run from the uniform state counts as having left it: `delta` past the
    saddle, $x_\mathrm{exit} = 1/N - \delta - w\,\mathrm{softplus}(y/w)$ with
    $y = 1/N - x_s$ and $w = \delta/2$.

    For N >= 3 the saddle passes through the uniform state at $B_\mathrm{bif}$
    (transcritically, onto the two-high side $x_s > 1/N$), so y changes sign smoothly
    and so does the exit: $x_s - \delta$ below $B_\mathrm{bif}$, $1/N - \delta$ above.
    A plain min(x_s, 1/N) would put a kink in the likelihood at $B_\mathrm{bif}$.
    """
    N = line.N
    top = 1.0 / N
    saddle = x_s
    if N >= 3:
        h = lambda x: line.h(x, B)  # noqa: E731
        two_high = _polish(h, _bisect(h, top * (1 + 1e-12), (1.0 / (N - 1)) * (1 - 1e-12)))
        saddle = jnp.where(B <= line.B_bif(), x_s, two_high)  # x_s = 1/N at B_bif itself
        # Within ~1e-3 of the uniform state h is too flat there to bracket the saddle in
        # double precision (h ~ y (B - B_bif) sits below rounding): take the
        # transcritical normal form y = -2 h'/h'' at 1/N and Newton on h(1/N + y)/y,
        # which has the saddle, not the uniform state, as its root.
        hy = lambda y: line.h(top + y, B)  # noqa: E731
        y = -2 * jax.grad(hy)(0.0) / jax.grad(jax.grad(hy))(0.0)
        near = jnp.abs(y) < 1e-3
        q = lambda y: hy(y) / y  # noqa: E731
        for _ in range(3):
            moving = jnp.abs(y) > 1e-9
            y_safe = jnp.where(moving, y, 1e-9)
            y = jnp.where(moving, y_safe - q(y_safe) / jax.grad(q)(y_safe), y)
        saddle = jnp.where(near, top + y, saddle)
    w = delta / 2
    return top - delta - w * jax.nn.softplus((top - saddle) / w)


MAX_TIME_STEP = 0.5  # model time units; RK4 is stable for |h'| dt < 2.8 and |h'| <~ 3 here;
# halving it changes the shipped data's log-likelihood by 1e-6
RK4_HORIZON = 1000.0  # beyond this, implicit Euler on geometric steps (L-stable, cheap)
LONG_STEPS = 48


def _flow_on_line(line: LineModel, x0, B_of_t, t1, *, long_tail: bool = True):
    """x(t1) under dx/dt = h(x, B(t)).

    Classical RK4 with steps of at most MAX_TIME_STEP up to RK4_HORIZON, then implicit
    Euler on LONG_STEPS geometrically growing steps (the flow there is near its fixed
    point or frozen, so first order suffices and stability is what matters);
    `long_tail=False` stops at RK4_HORIZON and saves those steps. A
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
    if not long_tail:
        return x
    # Remaining time, if any, on geometric implicit Euler steps.
    rest = jnp.maximum(t1 - t_rk, 0.0)
    ratio = 1.25
    first = rest * (ratio - 1) / (ratio**LONG_STEPS - 1)

    def long_step(carry):
        k, t, x = carry
        h_k = first * ratio**k
        y = x
        for _ in range(8):  # Newton on y - x - h_k f(t + h_k, y) = 0
            r = y - x - h_k * f(t + h_k, y)
            dr = 1 - h_k * jax.grad(lambda z: f(t + h_k, z))(y)
            y = jnp.clip(y - r / jnp.where(jnp.abs(dr) > 1e-300, dr, 1.0), 0.0, top)
        return k + 1.0, t + h_k, y

    # A while loop with no trips when no time is left (the usual case: A T < 1000), so
    # the tail costs nothing then, also under vmap.
    n_long = jnp.where(rest > 0, float(LONG_STEPS), 0.0)
    _, _, x = jax.lax.while_loop(lambda c: c[0] < n_long, long_step, (jnp.asarray(0.0), t_rk, x))
    return jnp.clip(x, 0.0, top)


SPIN_DOWN_LOG_RANGE = 12.0  # u = log(B/B0) in [0, 12]: B has grown 1.6e5-fold, all frozen
SPIN_DOWN_STEPS = 32  # 1e-6 typical, 4e-5 at the slowest (A t_off = 8) against Radau
MAX_SPIN_DOWN = 8.0  # A t_off; RK4 in u is stable up to |h'| A t_off du / gamma ~ 2.8


def spin_down(line: LineModel, x, B0, A_t_off, gamma):
    r"""Low-box fraction after the shaker stops over A·t_off (model time units).

    f falls linearly to 0, so $B(t) = B_0 (1 - t/t_\mathrm{off})^{-\gamma}$ diverges at
    the end. In $u = \ln(B/B_0)$ the drive is smooth and the flow is
    $dx/du = (A t_\mathrm{off}/\gamma)\, e^{-u/\gamma}\, h(x, B_0 e^u)$, whose rate dies
    off double-exponentially as the fluxes freeze: SPIN_DOWN_STEPS fixed RK4 steps over
    $u \in [0, 12]$, so the result is smooth in every parameter (no data-dependent step
    count). A·t_off is capped at MAX_SPIN_DOWN (8 flux times, far slower than a shaker
    stops), where the fixed steps stop being stable.
    """
    top = 1.0 / line.N
    scale = jnp.minimum(A_t_off, MAX_SPIN_DOWN) / gamma
    du = SPIN_DOWN_LOG_RANGE / SPIN_DOWN_STEPS
    f = lambda u, y: scale * jnp.exp(-u / gamma) * line.h(jnp.clip(y, 0.0, top), B0 * jnp.exp(u))  # noqa: E731

    def step(k, y):
        u = k * du
        k1 = f(u, y)
        k2 = f(u + du / 2, y + du / 2 * k1)
        k3 = f(u + du / 2, y + du / 2 * k2)
        k4 = f(u + du, y + du * k3)
        return jnp.clip(y + du / 6 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0, top)

    return jax.lax.fori_loop(0, SPIN_DOWN_STEPS, step, x)


PAIR_SPREAD_NODES = 256


def _pair_log_law(line: LineModel, y, B, P):
    r"""log of the pair's product-form law at low-box fraction y, up to a constant.

    $\ln\pi(m) = -\sum_{i\le m}\ln F(i/P) - \sum_{i\le P-m}\ln F(i/P)$; Euler–Maclaurin
    turns each sum into $P\,G(m/P) + \ln F(m/P)/2$ (the half-term moves the variance by
    ~8% at B = 1 for P = 600). The half-term is floored at half a bead, where the
    continuum form of the empty sum diverges."""
    y = jnp.clip(y, MIN_FRACTION, 1 - MIN_FRACTION)
    half = lambda v: jnp.log(line.F(jnp.maximum(v, 0.5 / P), B))  # noqa: E731
    return -P * line.potential(y, B) - 0.5 * (half(y) + half(1 - y))


def pair_uniform_spread(line: LineModel, B, P):
    r"""N = 2: the spread of the uniform state from the exact product-form law, in units
    of 1/G'' (the units of `log_counts_gaussian`'s precision).

    For the pair the one-high line is the whole state space, so the stationary law of the
    low-box fraction is $e^{-P\Phi(x)}$ itself, quartic terms and all:
    $V_0 = N(N-1)\,P\,E[(x - 1/2)^2]$ (for a quadratic $\Phi$ this is $1/G''(1/2)$,
    as $\Phi'' = N(N-1)G''$ on the line). At the pitchfork $G''(1/2) = 0$ and the
    Gaussian width diverges, while this one stays finite ($\propto \sqrt P$): it
    replaces the MIN_CURVATURE floor there, and above $B_{bif}$ it grows smoothly as the
    law moves to the clustered states. With the Euler–Maclaurin half-terms of the discrete
    sums this matches the exact P-bead law to ~1% (tests). Trapezoid rule on PAIR_SPREAD_NODES even nodes in
    (0, 1/2] (the law is symmetric about 1/2).
    """
    x = jnp.linspace(0.5 / PAIR_SPREAD_NODES, 0.5, PAIR_SPREAD_NODES)
    log_pi = lambda v: _pair_log_law(line, v, B, P)  # noqa: E731
    log_w = jax.vmap(log_pi)(x) - log_pi(jnp.asarray(0.5))
    log_w = log_w.at[-1].add(-jnp.log(2.0))  # the end node of the trapezoid rule
    w = jnp.exp(log_w - jnp.max(log_w))
    return 2 * P * jnp.sum(w * (x - 0.5) ** 2) / jnp.sum(w)


PAIR_WELL_NODES = 256
PAIR_WELL_WINDOW = 0.02  # width of the logistic split between the pair's two wells


def _pair_well_log_q(line: LineModel, y, B, P):
    """log of one well of the pair's law: `_pair_log_law` times the logistic window."""
    return _pair_log_law(line, y, B, P) - jax.nn.softplus((y - 0.5) / PAIR_WELL_WINDOW)


def pair_well_log_normaliser(line: LineModel, B, P):
    """log of the integral of one well (`_pair_well_log_q`) over y: left Riemann sum on
    PAIR_WELL_NODES nodes even in sqrt(y) (dense near 0, where deep wells are narrow)."""
    t = jnp.linspace(0.0, jnp.sqrt(0.5 + 10 * PAIR_WELL_WINDOW), PAIR_WELL_NODES + 1)[1:]
    y = t**2
    dy = jnp.diff(jnp.concatenate([jnp.zeros(1), y]))
    return logsumexp(jax.vmap(lambda v: _pair_well_log_q(line, v, B, P))(y) + jnp.log(dy))


def pair_cluster_log_density(line: LineModel, counts, B, x_c, x_nodes, widths, log_Z):
    r"""N = 2: log density of the counts given the run sits at each node x_k (low-box
    fraction), with the *exact* well shape of the pair's product-form law instead of a
    Gaussian.

    The stationary law of the pair, $\pi(y) \propto e^{-P\Phi(y)}$ (with half-terms), is split
    into its two wells by a logistic window $\sigma(y) = 1/(1 + e^{(y - 1/2)/w})$, which has
    $\sigma(y) + \sigma(1-y) = 1$, so that the label average of the two wells is exactly
    $\pi$: at equilibrium ($x_k = x_c$, width factor 1) this *is* the exact law, also near
    the pitchfork, where the wells are flat and join and a Gaussian at $x_c$ misreads the
    counts badly. Away from equilibrium (a drain not finished, or the spin-down's shift)
    the well is translated to $x_k$ and scaled by `widths[k]`:
    $y = x_c + (m_\mathrm{low}/P - x_k)/s_k$. `log_Z` is `pair_well_log_normaliser`
    (the same for every node and x_c, so computed once per run).
    """
    P = jnp.sum(counts)

    def one(x_k, s_k):
        terms = jnp.stack([_pair_well_log_q(line, x_c + (counts[j] / P - x_k) / s_k, B, P) for j in range(2)])
        return logsumexp(terms) - jnp.log(2.0) - log_Z - jnp.log(P * s_k)

    return jax.vmap(one)(x_nodes, widths)


UNIFORM_SPIN_DOWN_STEPS = 128  # midpoint-frozen steps: 1e-3 relative at A t_off = 8 against Radau


def uniform_spin_down_variance(line: LineModel, V0, B0, A_t_off, gamma):
    r"""Spread of a run at the uniform state after the shaker stops, in units of 1/G''.

    Linear-noise approximation around $n = 1/N$ (exact to second order in the count
    fluctuations). The deviation along each tangent direction relaxes at
    $\lambda = -N F'(1/N) = -\kappa\, g$, with $\kappa = N F(1/N)$ and $g = G''(1/N)$
    (`curvature`), and is driven by the noise that keeps its stationary variance at the
    product-form value $1/(P g)$. In units of $1/P$ (the units of $1/g$) its variance obeys
    $dV/dt = 2\kappa(t)\,(1 - g(t)\,V)$. During the stop $B(t)$ grows through $B_{bif}$,
    where g changes sign: the spread first follows the widening stationary law, then
    grows as $e^{2\int|\lambda|dt}$ until the fluxes freeze. That broadening is the N = 2
    pitchfork's spin-down bias (uniform runs counted as lopsided).

    Integrated in $u = \ln(B/B_0)$ like `spin_down`, with the coefficients frozen at each
    step's midpoint and each linear step solved exactly (stable for any stiffness):
    $V \leftarrow V e^{-c_k} + a_k\,\Delta u\,(1 - e^{-c_k})/c_k$, $c_k = a_k g_k \Delta u$,
    $a = 2\kappa\,(A t_\mathrm{off}/\gamma)\,e^{-u/\gamma}$. The recursion is linear,
    so it is summed in closed form, $V_K = V_0 e^{-\sum c} + \sum_k a_k \Delta u\,
    \varphi(c_k)\, e^{-\sum_{j>k} c_j}$: vector operations, no sequential loop.
    """
    N = line.N
    x = jnp.asarray(1.0 / N)
    scale = jnp.minimum(A_t_off, MAX_SPIN_DOWN) / gamma
    du = SPIN_DOWN_LOG_RANGE / UNIFORM_SPIN_DOWN_STEPS
    u = (jnp.arange(UNIFORM_SPIN_DOWN_STEPS) + 0.5) * du
    B = B0 * jnp.exp(u)
    F = line.F(x, B)
    a = 2 * N * F * scale * jnp.exp(-u / gamma)
    # Once the fluxes have frozen the step does nothing; a law without a closed-form F'/F
    # cannot give G'' there (ln 0, and its derivatives divide by F^2), so it is taken only
    # where F > 1e-100 (a step with less moves V by < 1e-98).
    live = F > 1e-100
    g = curvature(line, x, jnp.where(live, B, B0))
    c = jnp.where(live, a * g, 0.0) * du
    small = jnp.abs(c) < 1e-8
    phi = jnp.where(small, 1 - c / 2, -jnp.expm1(-c) / jnp.where(small, 1.0, c))
    later = jnp.cumsum(c[::-1])[::-1] - c  # sum over j > k of c_j (no cancellation)
    return jnp.asarray(V0, jnp.float64) * jnp.exp(-jnp.sum(c)) + jnp.sum(a * du * phi * jnp.exp(-later))


def diffusivity(line: LineModel, x, B):
    r"""D(x) of the line's reduced diffusion $dx = h\,dt + \sqrt{2D/P}\,dW$, fixed by
    $h = -D\,\Phi'$ so that its stationary law is the product form $e^{-P\Phi}$:
    $D = L(F_\mathrm{high}, F_\mathrm{low})/(N-1)$ with L the logarithmic mean."""
    N = line.N
    low = line.F(jnp.maximum(x, MIN_FRACTION), B)
    d = jnp.log(line.F(1 - (N - 1) * x, B)) - jnp.log(low)
    small = jnp.abs(d) < 1e-8
    ratio = jnp.where(small, 1 + d / 2, jnp.expm1(d) / jnp.where(small, 1.0, d))
    return low * ratio / (N - 1)


# Quadrature nodes of the first-passage integrals, evenly spaced in sqrt(x): the well and
# barrier widths (~1/sqrt(P Phi''), about 0.014 in sqrt(x) at P = 600 in a low box) span
# several node spacings. More beads need more nodes.
PASSAGE_NODES = 96
# The quadrature itself (exponential fitting in log space, the running sums) is the
# library's: a numerical method, not part of the line model this file keeps.
_log_exponential_cells = _L._log_exponential_cells
_log_cumulative = _L._log_cumulative


def passage_time_moments(line: LineModel, B, P, x_from, x_to, nodes: int = PASSAGE_NODES):
    r"""Mean and second moment of the first-passage time from `x_from` to `x_to` (model
    time units) of the line's diffusion $dx = h\,dt + \sqrt{2D/P}\,dW$, reflected at
    `x_from`, as `granjax._inference._likelihood.passage_time_moments` (the mean with
    source 1, the variance with source $2(D/P)T_1'^2$, exponential fitting on nodes
    evenly spaced in sqrt(x)). Returns (log T_1, log T_2)."""
    root = jnp.linspace(jnp.sqrt(x_from), jnp.sqrt(x_to), nodes)
    x = root**2
    widths = jnp.abs(jnp.diff(x))
    phi = P * jax.vmap(lambda v: line.potential(v, B))(x)
    log_w = -phi + jnp.log(P / jax.vmap(lambda v: diffusivity(line, v, B))(x))
    log_inner = _log_cumulative(_log_exponential_cells(log_w, widths))
    log_outer = phi + log_inner
    log_T1 = _log_cumulative(_log_exponential_cells(log_outer, widths)[::-1])[::-1]
    log_inner_V = _log_cumulative(_log_exponential_cells(jnp.log(2.0) - phi + 2 * log_outer, widths))
    log_V = logsumexp(_log_exponential_cells(phi + log_inner_V, widths))
    return log_T1[0], jnp.logaddexp(2 * log_T1[0], log_V)


def passage_time_law(log_T1, log_T2):
    r"""(shape k, log scale) of the Weibull law $P(T \le t) = 1 - e^{-(t/\lambda)^k}$ with
    the passage time's coefficient of variation, $\Gamma(1+2/k)/\Gamma(1+1/k)^2 =
    1 + \mathrm{CV}^2$ (solved by Newton in log k from Justus' $k \approx
    \mathrm{CV}^{-1.086}$), and its mean, $\lambda = T_1/\Gamma(1 + 1/k)$. k = 1 is Kramers'
    exponential escape; a nearly deterministic passage has large k. Kept in [0.5, 100].
    (Weibull rather than gamma: its distribution function is closed-form, cheap to
    differentiate in its shape.)"""
    gammaln = jax.scipy.special.gammaln
    log_ratio = jnp.clip(log_T2 - 2 * log_T1, 2e-4, 2.5)  # log(1 + CV^2), k in ~[0.5, 100]
    log_k = -0.543 * jnp.log(jnp.expm1(log_ratio))  # Justus' approximation, then Newton
    excess = lambda lk: gammaln(1 + 2 * jnp.exp(-lk)) - 2 * gammaln(1 + jnp.exp(-lk)) - log_ratio  # noqa: E731
    for _ in range(4):
        log_k = log_k - excess(log_k) / jax.grad(excess)(log_k)
    shape = jnp.clip(jnp.exp(log_k), 0.5, 100.0)
    log_scale = log_T1 - gammaln(1 + 1 / shape)
    return shape, log_scale


def passage_probability(shape, log_scale, t):
    """P(passage time <= t) under the Weibull law (shape, exp(log_scale)). The scale is
    carried as a logarithm: over a high barrier it overflows (e^{P ΔΦ})."""
    z = jnp.exp(shape * (jnp.log(jnp.maximum(t, 1e-300)) - log_scale))
    return jnp.where(t > 0, -jnp.expm1(-z), 0.0)


# Nodes of the switching-time mixture (uniform start, runs that clustered). They are
# spaced evenly in sqrt(x), the variable in which the count noise of a low box (variance
# ~ P x / alpha) has constant width, 1/(2 sqrt(alpha P)) ~ 0.014 at P = 600: the spacing
# (sqrt(x_s) - sqrt(x_c)) / 63 <~ 0.006 resolves it.
SWITCH_NODES = 64
SPIN_DOWN_STRIDE = 7  # (SWITCH_NODES - 1) % SPIN_DOWN_STRIDE == 0: the last node is an anchor


def switch_time_nodes(line: LineModel, B, x_start, x_end, x_attractor, shape, log_scale, S,
                      nodes: int = SWITCH_NODES):
    r"""Where a run that escaped at a random time is at the end, as weighted nodes.

    The run leaves at a time s with the Weibull law (`shape`, exp(`log_scale`)) conditioned on
    $s \le S$ ($S = A T$), then drains along $dx/dt = h(x)$ from `x_start` for
    $d = S - s$; `x_end` is where a full drain ($d = S$) gets to. Nodes $x_i$ run from
    `x_start` to `x_end` evenly in $\sqrt x$; the drain clock
    $d(x) = \int_x^{x_\mathrm{start}} dx'/|h(x')|$ comes from the trapezoid rule in
    $\ln|x - x^*|$, x* the attractor the drain heads for (cut at S); node i carries the
    probability that d falls in its cell, $P(d \le D) = [G(S) - G(S - D)]/G(S)$ with G
    the law's distribution function.

    Returns (x_nodes, log_weights), the weights summing to 1.
    """
    u = jnp.linspace(0.0, 1.0, nodes)
    # (The floor keeps d sqrt(x)/dx finite at a clustered start, x_start = 0.)
    r0, r1 = jnp.sqrt(jnp.maximum(x_start, 1e-30)), jnp.sqrt(jnp.maximum(x_end, 1e-30))
    root = r0 + (r1 - r0) * u
    x = root**2
    rate = jnp.abs(jax.vmap(lambda xi: line.h(xi, B))(x))
    # dt = |dx|/|h| = |x - x*| dw/|h| with w = log|x - x*|: near the attractor x* the
    # integrand |x - x*|/|h| tends to 1/|h'(x*)|, smooth, where 1/|h| itself diverges.
    gap = jnp.maximum(jnp.abs(x - x_attractor), 1e-300)
    w = jnp.log(gap)
    g = gap / jnp.maximum(rate, 1e-300)
    clock = jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (g[1:] + g[:-1]) * jnp.abs(jnp.diff(w)))])
    clock = jnp.minimum(clock, S)
    # Cell edges: midpoints of the clock, then [0, ., ..., S].
    edges = jnp.concatenate([jnp.zeros(1), 0.5 * (clock[1:] + clock[:-1]), jnp.full((1,), S)])
    G_S = passage_probability(shape, log_scale, S)
    cdf = (G_S - passage_probability(shape, log_scale, S - edges)) / jnp.maximum(G_S, 1e-300)
    weights = jnp.maximum(jnp.diff(jnp.clip(cdf, 0.0, 1.0)), 0.0)
    return x, jnp.log(jnp.maximum(weights, 1e-300))


def curvature(line: LineModel, n, B):
    r"""$G''(n) = F'(n)/F(n)$ ($\alpha/n - N^2 B \beta n^{\beta-1}$ for the power family):
    the stiffness of the quasi-potential in each box, which sets the finite-P count
    fluctuations."""
    return line.flux.log_derivative(jnp.maximum(n, MIN_FRACTION), B, line.N)


# Floor on G'' (per box, in units of 1/fraction). Near B_bif the uniform state's stiffness
# vanishes and its fluctuations stop being Gaussian; the floor keeps the width finite.
MIN_CURVATURE = 0.2


def soft_floor_curvature(g):
    """G'' floored smoothly at MIN_CURVATURE (a hard max would put kinks in the likelihood
    as runs cross B_bif)."""
    return 0.5 * (g + jnp.sqrt(g**2 + 4 * MIN_CURVATURE**2))


def log_counts_gaussian(counts, n, g, *, floor: bool = True):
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
    if floor:  # off for a precision that is already a (positive) dynamic result
        g = soft_floor_curvature(g)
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
    x_c, x_s, exists, bottleneck = line_equilibria(line, B)
    uniform = 1.0 / N
    delta = 0.5 / jnp.sqrt(P)  # "past the saddle": half a count-noise width
    # No bottleneck (far below the fold, the pair below B_bif): dissolved delta short of
    # the uniform state.
    x_c = jnp.where(bottleneck, x_c, uniform - 2 * delta)
    # Leaving the uniform state: from 1/N to just past the saddle (or past the uniform
    # state itself above B_bif). Below B_sn there is no cluster to go to.
    x_exit = uniform_exit(line, B, x_s, delta)
    # Leaving a clustered start: from the full box (x = 0, floored at half a bead) to just
    # past the saddle, or past the bottleneck of the fold's ghost below B_sn (x_c is the
    # bottleneck there). The passage includes the slow first drain of the full box.
    x_return = jnp.where(exists, jnp.minimum(x_s + delta, uniform), jnp.minimum(x_c + delta, uniform))
    x_from = jnp.where(clustered_start, 0.5 / P, uniform)
    x_to = jnp.where(clustered_start, x_return, x_exit)
    shape, log_scale = passage_time_law(*passage_time_moments(line, B, P, x_from, x_to))
    p_passed = passage_probability(shape, log_scale, A_T)
    p_cluster = jnp.where(clustered_start, 1 - p_passed, jnp.where(exists, p_passed, 0.0))
    # Finite time. A clustered start that has not passed is where the flow from (1, 0, ..)
    # has got to; a uniform start that clustered has drained its low boxes from just past
    # the saddle for the time left after its escape. Both approaches are slow (the flux
    # out of a nearly empty box is ~ n^2), so the equilibrium itself would misread the
    # counts.
    x_start = jnp.where(clustered_start, 0.0, x_exit)
    x_cluster_end = _flow_on_line(line, x_start, lambda t: B, A_T)
    # A uniform start that clustered escaped at a random time and drained for the rest of
    # the shaking time; a clustered start that stayed is at the end of the full flow: all
    # weight on the last node.
    x_nodes, log_w = switch_time_nodes(line, B, x_start, x_cluster_end, x_c, shape, log_scale, A_T)
    log_w = jnp.where(clustered_start, jnp.where(jnp.arange(SWITCH_NODES) == SWITCH_NODES - 1, 0.0, -jnp.inf),
                      log_w)
    g_low = curvature(line, x_nodes, B)
    g_high = curvature(line, 1 - (N - 1) * x_nodes, B)
    x_fresh = x_nodes  # the nodes before the spin-down moves them
    width_change = jnp.ones_like(x_nodes)
    if use_spin_down:
        # Spin-down is a smooth, monotone map of the fraction: computed at every
        # SPIN_DOWN_STRIDE-th node (the last one, where a full drain or a clustered start
        # sits, included) and interpolated between, in sqrt(x) like the nodes.
        anchors = jnp.arange(0, SWITCH_NODES, SPIN_DOWN_STRIDE)
        shift = jax.vmap(lambda x: x - spin_down(line, x, B, A_t_off, gamma))(x_nodes[anchors])
        x_counted = x_nodes - jnp.interp(jnp.arange(SWITCH_NODES), anchors, shift)
        # Beads leave the low boxes during spin-down: their spread thins with their mean.
        g_low = g_low * x_nodes / jnp.maximum(x_counted, MIN_FRACTION)
        width_change = jnp.sqrt(jnp.maximum(x_counted, MIN_FRACTION) / jnp.maximum(x_nodes, MIN_FRACTION))
        x_nodes = x_counted
    if N == 2:  # the exact stationary spread (see `pair_uniform_spread`)
        g_uniform = 1.0 / pair_uniform_spread(line, B, P)
    else:
        g_uniform = soft_floor_curvature(curvature(line, jnp.asarray(uniform), B))
    V0 = 1.0 / g_uniform
    if use_spin_down:
        # The uniform state spreads while B(t) passes B_bif during the stop.
        g_uniform = 1.0 / uniform_spin_down_variance(line, V0, B, A_t_off, gamma)
    if N == 2:
        log_Z = pair_well_log_normaliser(line, B, P)
        # The pair's exact law at the uniform state (flat-topped near the pitchfork), widened
        # by the spin-down (width sqrt(V / V0)); the same law as the clustered component's
        # as x_c -> 1/2, so the two agree where the pitchfork makes them one state.
        log_uniform = pair_cluster_log_density(line, counts, B, jnp.asarray(0.5), jnp.full((1,), 0.5),
                                               (1.0 / jnp.sqrt(V0 * g_uniform))[None], log_Z)[0]
        # Within the pitchfork's critical window, |B - B_bif| ~ B_bif / sqrt(P) (where the
        # quartic term of the law matters as much as the quadratic), "uniform" and
        # "clustered" are one state: the switch to the clustered reading is phased in
        # smoothly there instead of jumping at B_bif.
        z = jnp.maximum(B / line.B_bif() - 1.0, 0.0) * jnp.sqrt(P)
        p_cluster = p_cluster * -jnp.expm1(-(z**2))
        # The exact well shape of the pair, translated to each node; its width follows the
        # local stiffness (floored near the pitchfork, where it is ~ the well's own) and
        # the spin-down's thinning, as the Gaussian's would.
        # Below B_bif the pair has no clustered state (and p_cluster = 0): x_c is then the
        # "bottleneck" of a flow with none, which can be anywhere; use the uniform state.
        x_well = jnp.where(exists, jnp.clip(x_c, MIN_FRACTION, 0.5), 0.5)
        g_c = soft_floor_curvature(curvature(line, x_well, B))
        widths = jnp.sqrt(g_c / soft_floor_curvature(curvature(line, x_fresh, B))) * width_change
        log_cluster = logsumexp(log_w + pair_cluster_log_density(line, counts, B, x_well, x_nodes, widths, log_Z))
    else:
        log_uniform = log_counts_gaussian(counts, jnp.full((N,), uniform), jnp.full((N,), g_uniform), floor=False)
        log_cluster = logsumexp(log_w + jax.vmap(lambda x, gl, gh: _log_counts_given_line(counts, x, gl, gh))(
            x_nodes, g_low, g_high))
    tiny = 1e-300
    return logsumexp(jnp.stack([jnp.log(jnp.maximum(1 - p_cluster, tiny)) + log_uniform,
                                jnp.log(jnp.maximum(p_cluster, tiny)) + log_cluster]))
