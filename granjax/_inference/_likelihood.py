r"""Likelihood of measured end counts under the N-box flux model with finite-P switching.

One likelihood for every wall graph the fit supports (rings and rows of N = 2..8, any
wall factors), built on `GranularModel` itself: `run_law` covers what a run's
conditions fix (states, escape laws, drains, spin-down, widths), `log_counts_under` the
density of its counts, `run_log_likelihood` both. The derivation (product-form
quasi-potential, Langer's rate, the passage-time law, drains, spin-down, count widths)
and what is not modelled: docs/likelihood.md.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from .._core import bisect, newton_polish
from .._dynamics import LineRoots, line_roots
from .._model import tangent_basis
from .._stochastic import linear_noise_moments, linear_noise_step, noise_matrix
from ._passage import blended_log_cumulative_hazard, inverse_gaussian_weight, smoothstep
from ._reaction import MIN_FRACTION, Channels, ReactionLine, cholesky_small, solve_spd_small


def line_equilibria(line: ReactionLine, B):
    """Cluster root x_c, saddle root x_s of h on (0, 1/N), and whether they exist
    (`line_roots` on the line's root function; x_c is the ghost's bottleneck where there
    is no cluster, x_s = 1/N from B_bif on)."""
    roots = _line_roots(line, B)
    return roots.cluster, roots.saddle_below, roots.exists


def _line_roots(line: ReactionLine, B, uniform_stable=None) -> LineRoots:
    # (`uniform_stable`: `line.uniform_stable(B)`, passed by a caller that needs it too;
    # with unequal walls it is a derivative of the projected force.)
    if uniform_stable is None:
        uniform_stable = line.uniform_stable(B)
    return line_roots(lambda x: line.root_function(x, B), line.N, uniform_stable)


# A switched uniform start is followed deterministically from where the product form's
# P Phi has dropped this far below the saddle it crossed (see `uniform_exit`).
EXIT_DROP = 2.0
# Gauss-Legendre nodes of the drop's integral with unequal walls (where Phi is a line
# integral of the force): the interval spans a few widths of a smooth integrand.
EXIT_DROP_NODES = 8
EXIT_BISECTIONS = 48
# Over a well shallower than that, the exit drops by this share of the well's depth
# instead (`uniform_exit`), joined to EXIT_DROP by a parabola over ±EXIT_SMOOTHING of it.
EXIT_DEPTH_SHARE = 0.75
EXIT_SMOOTHING = 0.2


def smooth_min_one(u, eps):
    """min(u, 1), continuously differentiable: the parabola u - (u - 1 + eps)^2 / (4 eps)
    joins u (below 1 - eps) to 1 (above 1 + eps) with matching value and slope."""
    parabola = u - (u - 1 + eps) ** 2 / (4 * eps)
    return jnp.where(u <= 1 - eps, u, jnp.where(u >= 1 + eps, 1.0, parabola))


def uniform_exit(line: ReactionLine, saddle, delta, B, P, well, drop=EXIT_DROP):
    r"""Where a run from the uniform state counts as having left it, past the saddle
    $x_s$ on either side of the uniform state (`LineRoots.saddle`): at
    $x_\mathrm{exit} = r - \sqrt{\delta^2 + \ell^2}$, where $r = 1/N - w\,\mathrm{softplus}(y/w)$,
    $y = 1/N - x_s$, $w = \delta/2$, is the top of the barrier it crossed (a smooth
    $\min(x_s, 1/N)$) and ℓ is where the product form has dropped by `drop` below it,
    $P\,[\Phi(r) - \Phi(r - \ell)] = $ `drop`.

    Why a drop in $P\Phi$ and not a fixed distance: from the exit on, the run is
    followed by the deterministic drain (and its count law), which is right only where
    the drift has taken over from the noise, about one unit of $P\Phi$ below the saddle
    and more. A fixed distance δ = 1/(2√P) lies 0.2-0.7 units below it on the ring of 3
    at P = 600 (0.2 at $B_\mathrm{bif}$, where the barrier's top is flat and the noise's
    layer is wider, ~ $P^{-1/3}$): the drain from there was too fast and the runs still
    leaving the uniform state at the end were missing (0.1% of runs at 0.36-0.7 of the
    beads in the fullest box at B = 1 after A T = 60, against 5% in the exact process;
    5% against 19% at B = 0.95; now 2% and 13%). `drop=None` exits δ past the saddle (the
    line model's).

    For N >= 3 the saddle passes through the uniform state at $B_\mathrm{bif}$
    (transcritically, onto the two-high side $x_s > 1/N$), so y changes sign smoothly and
    so does r: a plain min(x_s, 1/N) would put a kink in the likelihood at $B_\mathrm{bif}$.
    ℓ is bisected on (0, r - `well`) (the drop grows monotonically towards the cluster's
    well, the one-high cluster's x; beyond it Φ rises again towards x = 0) and
    polished (`newton_polish`), so it is differentiable.

    Just above the fold the well is shallower than `drop` below the ridge (its depth
    $d = P[\Phi(r) - \Phi(\mathrm{well})] \to 0$ at the fold, where the exit is δ past r,
    as below the fold, with no cluster). The drop asked for is therefore
    $\mathrm{drop}\cdot\mathrm{smooth\_min\_one}(\theta d/\mathrm{drop})$, θ =
    EXIT_DEPTH_SHARE: `drop` over wells deeper than (1 + EXIT_SMOOTHING) drop / θ, a share
    θ of the depth over shallow ones, so that ℓ goes to 0 with d, never reaches the well
    (where the drop is flat in ℓ) and the exit is continuously differentiable through
    the fold's neighbourhood. (Until 2026-12-24 the exit jumped from δ past r to about
    the well where d crossed `drop`: the log-likelihood of a uniform run there jumped by
    ~0.015, with a square-root cusp beside it, and the three-parameter fit of the
    shipped data could stop on it.)
    """
    top = 1.0 / line.N
    w = delta / 2
    ridge = top - w * jax.nn.softplus((top - saddle) / w)
    if drop is None:
        return ridge - delta
    nodes, weights = np.polynomial.legendre.leggauss(EXIT_DROP_NODES)

    def drop_below_ridge(length):
        # P [Phi(ridge) - Phi(ridge - length)], Phi' = -force.
        if line.equal:
            return P * (line.potential(ridge, B) - line.potential(ridge - length, B))
        x = ridge - 0.5 * length * (1.0 + jnp.asarray(nodes))
        force = jax.vmap(lambda v: line.force(v, B))(x)
        return -P * 0.5 * length * jnp.sum(jnp.asarray(weights) * force)

    span = jax.lax.stop_gradient(jnp.maximum(ridge - well, 0.0)) * (1 - 1e-9)
    # (The depth's derivative is exact with span held: Phi' = 0 at the well.)
    depth = drop_below_ridge(span)
    target = drop * smooth_min_one(EXIT_DEPTH_SHARE * depth / drop, EXIT_SMOOTHING)
    excess = lambda length: drop_below_ridge(length) - target  # noqa: E731
    length = bisect(lambda m: excess(m) < 0, jnp.zeros_like(span), span, EXIT_BISECTIONS)
    reached = depth > 0
    length = newton_polish(excess, jnp.where(reached, length, 0.0))
    return ridge - jnp.where(reached, jnp.sqrt(delta**2 + length**2), delta)


def escape_point(line: ReactionLine, roots: LineRoots, B, delta):
    r"""Where a clustered start counts as having escaped: `delta` past its saddle,
    $x_s + \delta$, continued smoothly through the fold.

    With m the rate's least point between cluster and saddle (`LineRoots.least`),
    $x_s = m + \sqrt{D}$, $D = (x_s - m)^2$. At the fold $x_s - m \propto
    \sqrt{B - B_\mathrm{sn}}$, so $x_s + \delta$ has a diverging derivative in B there (and
    with it the log-likelihood of every clustered run near the fold: NUTS had to shrink its
    step size to ~0.1 in the fit's whitened coordinates for it). D itself is $C^1$ in B
    across the fold when continued past it, where no saddle exists, by the normal form's
    $D = -2 r(m)/r''(m) < 0$ (r the line's rate). The escape point is
    $m + \delta + g(D)$ with $g = \sqrt D$ for $D \ge D_0 = (\delta/2)^2$ (so exactly
    $x_s + \delta$ there), $g = 0$ for $D \le -D_0$ (the ghost's bottleneck plus δ, as
    before), and between them the cubic Hermite blend $g = \sqrt{D_0}\,(2t^2 - t^3)$,
    $t = (D + D_0)/(2 D_0)$, which matches value and slope at both ends. Meaningful where
    `roots.bottleneck` (a cluster or its ghost exists).
    """
    rate = lambda x: line.root_function(x, B)  # noqa: E731
    m = roots.least
    m_safe = jnp.where(roots.bottleneck, m, 0.5 / line.N)
    slope_curvature = jax.grad(jax.grad(rate))(m_safe)
    convex = slope_curvature > 0
    # (-1: any D <= -D0 gives g = 0, the ghost's bottleneck plus delta.)
    ghost_D = jnp.where(convex, -2 * rate(m_safe) / jnp.where(convex, slope_curvature, 1.0), -1.0)
    D = jnp.where(roots.exists, (roots.saddle_below - m_safe) ** 2, ghost_D)
    D0 = (delta / 2) ** 2
    t = jnp.clip((D + D0) / (2 * D0), 0.0, 1.0)
    g = jnp.where(D >= D0, jnp.sqrt(jnp.maximum(D, D0)), jnp.sqrt(D0) * t**2 * (2 - t))
    return m_safe + delta + g


def bottleneck_phase(line: ReactionLine, roots: LineRoots, B):
    r"""How far a clustered start's escape point has moved from delta short of the
    uniform state to the fold's ghost m: $t = 1 - r(m)/r(0^+)$, smoothstepped, with r the
    line's rate and $r(0^+)$ its value at the start (all beads in one box).

    `line_roots` reports a bottleneck once the rate's interior minimum is lower than
    $r(0^+)$ (its golden section looks for the least rate on (0, 1/N)): there t = 0,
    so the escape point does not jump where the ghost is first seen (a jump there put a
    kink of ~2 in the log-likelihood of a short protocol's clustered runs at B = 0.706);
    at the fold r(m) = 0 and t = 1. 1 where a cluster exists, and where $r(0^+)$ is
    below rounding (a projected rate, which vanishes with the low boxes' mobility: there
    the least rate is at x -> 0 unless an interior minimum exists, as before)."""
    top = 1.0 / line.N
    m = jnp.where(roots.bottleneck, roots.least, 0.5 * top)
    r_m = line.root_function(m, B)
    r_0 = line.root_function(jnp.asarray(1e-14), B)
    resolved = r_0 > 1e-6 * roots.rate_scale
    t = jnp.clip(1.0 - r_m / jnp.where(resolved, r_0, 1.0), 0.0, 1.0)
    phase = jnp.where(resolved, smoothstep(t), 1.0)
    return jnp.where(roots.exists, 1.0, jnp.where(roots.bottleneck, phase, 0.0))


MAX_TIME_STEP = 0.5  # model time units; RK4 is stable for |h'| dt < 2.8 and |h'| <~ 3 here;
# halving it changes the shipped data's log-likelihood by 1e-6
RK4_HORIZON = 1000.0  # beyond this, implicit Euler on geometric steps (L-stable, cheap)
LONG_STEPS = 48


def _flow_on_line(line: ReactionLine, x0, B_of_t, t1, *, long_tail: bool = True):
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

        def newton(_, y):  # on y - x - h_k f(t + h_k, y) = 0
            r = y - x - h_k * f(t + h_k, y)
            dr = 1 - h_k * jax.grad(lambda z: f(t + h_k, z))(y)
            return jnp.clip(y - r / jnp.where(jnp.abs(dr) > 1e-300, dr, 1.0), 0.0, top)

        # A loop, not 8 unrolled copies: those were a fifth of the fit's whole program
        # (~6,000 of ~32,000 operations for the ring of 3) and of its compile time.
        return k + 1.0, t + h_k, jax.lax.fori_loop(0, 8, newton, x)

    # A while loop with no trips when no time is left (the usual case: A T < 1000), so
    # the tail costs nothing then, also under vmap.
    n_long = jnp.where(rest > 0, float(LONG_STEPS), 0.0)
    _, _, x = jax.lax.while_loop(lambda c: c[0] < n_long, long_step, (jnp.asarray(0.0), t_rk, x))
    return jnp.clip(x, 0.0, top)


SPIN_DOWN_LOG_RANGE = 12.0  # u = log(B/B0) in [0, 12]: B has grown 1.6e5-fold, all frozen
SPIN_DOWN_STEPS = 32  # 1e-6 typical, 4e-5 at the slowest (A t_off = 8) against Radau
MAX_SPIN_DOWN = 8.0  # A t_off; RK4 in u is stable up to |h'| A t_off du / gamma ~ 2.8


def spin_down(line: ReactionLine, x, B0, A_t_off, gamma):
    r"""Low-box fraction after the shaker stops over A·t_off (model time units).

    f falls linearly to 0, so $B(t) = B_0 (1 - t/t_\mathrm{off})^{-\gamma}$ diverges at
    the end. In $u = \ln(B/B_0)$ the drive is smooth and the flow is
    $dx/du = (A t_\mathrm{off}/\gamma)\, e^{-u/\gamma}\, h(x, B_0 e^u)$, whose rate dies
    off double-exponentially as the fluxes freeze: SPIN_DOWN_STEPS fixed RK4 steps over
    $u \in [0, 12]$, so the result is smooth in every parameter (no data-dependent step
    count). A·t_off is capped at MAX_SPIN_DOWN (8 flux times, far slower than a shaker
    stops), where the fixed steps stop being stable.
    """
    return _spin_down_flow(line.h, x, 1.0 / line.N, B0, A_t_off, gamma)


def _spin_down_flow(rate, y, top, B0, A_t_off, gamma):
    """y after the stop under dy/du = (A t_off/γ) e^{-u/γ} rate(y, B0 e^u), fixed RK4 in
    u (see `spin_down`), the state clipped to [0, top]: one scheme for a line's fraction
    and for the full N-box state."""
    scale = jnp.minimum(A_t_off, MAX_SPIN_DOWN) / gamma
    du = SPIN_DOWN_LOG_RANGE / SPIN_DOWN_STEPS
    f = lambda u, y: scale * jnp.exp(-u / gamma) * rate(jnp.clip(y, 0.0, top), B0 * jnp.exp(u))  # noqa: E731

    def step(k, y):
        u = k * du
        k1 = f(u, y)
        k2 = f(u + du / 2, y + du / 2 * k1)
        k3 = f(u + du / 2, y + du / 2 * k2)
        k4 = f(u + du, y + du * k3)
        return jnp.clip(y + du / 6 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0, top)

    return jax.lax.fori_loop(0, SPIN_DOWN_STEPS, step, y)


PAIR_SPREAD_NODES = 256


def _pair_log_law(line: ReactionLine, y, B, P):
    r"""log of the pair's product-form law at low-box fraction y, up to a constant.

    $\ln\pi(m) = -\sum_{i\le m}\ln F(i/P) - \sum_{i\le P-m}\ln F(i/P)$; Euler–Maclaurin
    turns each sum into $P\,G(m/P) + \ln F(m/P)/2$ (the half-term moves the variance by
    ~8% at B = 1 for P = 600). The half-term is floored at half a bead, where the
    continuum form of the empty sum diverges."""
    y = jnp.clip(y, MIN_FRACTION, 1 - MIN_FRACTION)
    half = lambda v: jnp.log(line.F(jnp.maximum(v, 0.5 / P), B))  # noqa: E731
    return -P * line.potential(y, B) - 0.5 * (half(y) + half(1 - y))


def pair_uniform_spread(line: ReactionLine, B, P):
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


def _pair_well_log_q(line: ReactionLine, y, B, P):
    """log of one well of the pair's law: `_pair_log_law` times the logistic window."""
    return _pair_log_law(line, y, B, P) - jax.nn.softplus((y - 0.5) / PAIR_WELL_WINDOW)


def pair_well_log_normaliser(line: ReactionLine, B, P):
    """log of the integral of one well (`_pair_well_log_q`) over y: left Riemann sum on
    PAIR_WELL_NODES nodes even in sqrt(y) (dense near 0, where deep wells are narrow)."""
    t = jnp.linspace(0.0, jnp.sqrt(0.5 + 10 * PAIR_WELL_WINDOW), PAIR_WELL_NODES + 1)[1:]
    y = t**2
    dy = jnp.diff(jnp.concatenate([jnp.zeros(1), y]))
    return logsumexp(jax.vmap(lambda v: _pair_well_log_q(line, v, B, P))(y) + jnp.log(dy))


def pair_cluster_log_density(line: ReactionLine, counts, B, x_c, x_nodes, widths, log_Z, box=None):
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
    (the same for every node and x_c, so computed once per run). `box` (0 or 1): the
    density with the cluster in that box (low box the other one); None: the label average.
    """
    P = jnp.sum(counts)

    def one(x_k, s_k):
        terms = jnp.stack([_pair_well_log_q(line, x_c + (counts[j] / P - x_k) / s_k, B, P) for j in range(2)])
        # terms[j]: box j is the low one, so the cluster sits in box 1 - j.
        mixed = logsumexp(terms) - jnp.log(2.0) if box is None else terms[1 - box]
        return mixed - log_Z - jnp.log(P * s_k)

    return jax.vmap(one)(x_nodes, widths)


UNIFORM_SPIN_DOWN_STEPS = 128  # midpoint-frozen steps: 1e-3 relative at A t_off = 8 against Radau


def uniform_spin_down_variance(line: ReactionLine, V0, B0, A_t_off, gamma, mode_rate=None):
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

    `mode_rate` is the tangent mode's eigenvalue of the wall graph's Laplacian (default N,
    every mode of the pair and the ring of 3): on a general graph the mode with Laplacian
    eigenvalue λ relaxes at $-\lambda F'(1/N)$, so $\kappa = \lambda F(1/N)$.
    """
    N = line.N
    rate_factor = N if mode_rate is None else mode_rate
    x = jnp.asarray(1.0 / N)
    scale = jnp.minimum(A_t_off, MAX_SPIN_DOWN) / gamma
    du = SPIN_DOWN_LOG_RANGE / UNIFORM_SPIN_DOWN_STEPS
    u = (jnp.arange(UNIFORM_SPIN_DOWN_STEPS) + 0.5) * du
    B = B0 * jnp.exp(u)
    F = line.F(x, B)
    a = 2 * rate_factor * F * scale * jnp.exp(-u / gamma)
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


def diffusivity(line: ReactionLine, x, B):
    r"""D(x) of the line's reduced diffusion $dx = h\,dt + \sqrt{2D/P}\,dW$: the mobility of
    motion along the line, $1/(v^\top M^{+} v)$ (`ReactionLine.diffusivity`), so that
    $h = -D\,\Phi'$ and the stationary law is the product form $e^{-P\Phi}$. For the pair
    and the ring of 3 this is $\Lambda(F_\mathrm{high}, F_\mathrm{low})/(N-1)$, Λ the
    logarithmic mean."""
    return line.diffusivity(x, B)


def potential_at_nodes(line: ReactionLine, x, B):
    r"""Φ at the nodes x (per bead, up to a constant): the product form with equal walls;
    with unequal walls the line integral $-\int h/D\,dx$ from the first node (trapezoid
    rule on the nodes), see `granjax._inference._reaction`."""
    if line.equal:
        return jax.vmap(lambda v: line.potential(v, B))(x)
    force = jax.vmap(lambda v: line.force(v, B))(x)
    steps = -0.5 * (force[1:] + force[:-1]) * jnp.diff(x)
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(steps)])


# Quadrature nodes of the first-passage integrals, evenly spaced in sqrt(x): the well and
# barrier widths (~1/sqrt(P Phi''), about 0.014 in sqrt(x) at P = 600 in a low box) span
# several node spacings. More beads need more nodes.
PASSAGE_NODES = 96
LOG_ZERO = -1e4  # log of an empty integral: finite, so that gradients stay finite


def _log_exponential_cells(log_f, widths):
    r"""log of the cells $\int_{x_i}^{x_{i+1}} f\,dx$ with log f linear in x on each
    cell (exponential fitting): $w_i\,(f_{i+1} - f_i)/(\ln f_{i+1} - \ln f_i)$, the
    logarithmic mean of the ends times the width.

    Why not the trapezoid rule: the integrands are $e^{\mp P\Phi}$, and where a run
    passes with no barrier (a clustered start through the fold's ghost) $P\Phi$ changes
    by several units per cell; the trapezoid then overestimates each cell (the mean of
    the ends of a convex exponential). At P = 600 and 96 nodes it put the ring of 3's
    mean passage 36-47% late and its coefficient of variation 27-34% low below the fold;
    exponential fitting is within 1% there (tests/inference/test_likelihood.py)."""
    hi = jnp.maximum(log_f[1:], log_f[:-1])
    d = jnp.abs(log_f[1:] - log_f[:-1])
    small = d < 1e-6
    d_safe = jnp.where(small, 1.0, d)
    # log((1 - e^-d)/d), -d/2 + O(d^2) as d -> 0.
    shrink = jnp.where(small, -0.5 * d, jnp.log(-jnp.expm1(-d_safe)) - jnp.log(d_safe))
    # A cell that starts from an empty integral (LOG_ZERO: a running sum's first entry)
    # grows from zero, linearly, not exponentially: the trapezoid there.
    empty = jnp.minimum(log_f[1:], log_f[:-1]) <= 0.5 * LOG_ZERO
    return jnp.where(empty, jnp.logaddexp(log_f[1:], log_f[:-1]) + jnp.log(0.5), hi + shrink) + jnp.log(widths)


def _log_cumulative(log_cells):
    """log of the running sums 0, c_0, c_0 + c_1, ... (one more entry than cells).

    Shifted by the largest cell only (cheap to compile, unlike a log-space scan): sums
    more than e^-700 below the largest cell come out as LOG_ZERO, and they are
    negligible in every integral here, which the largest cells dominate."""
    shift = jax.lax.stop_gradient(jnp.max(log_cells))
    sums = jnp.cumsum(jnp.exp(log_cells - shift))
    log_sums = jnp.where(sums > 0, jnp.log(jnp.where(sums > 0, sums, 1.0)) + shift, LOG_ZERO)
    return jnp.concatenate([jnp.full((1,), LOG_ZERO), jnp.maximum(log_sums, LOG_ZERO)])


def _log_integrals_to_end(log_f, widths):
    """log of the integrals of f from each node to the last (the last: LOG_ZERO), with
    `_log_exponential_cells`: a reversed running sum."""
    return _log_cumulative(_log_exponential_cells(log_f, widths)[::-1])[::-1]


def passage_time_moments(line: ReactionLine, B, P, x_from, x_to, nodes: int = PASSAGE_NODES):
    r"""Mean and second moment of the first-passage time from `x_from` to `x_to` (model
    time units) of the line's diffusion $dx = h\,dt + \sqrt{2D/P}\,dW$, reflected at
    `x_from`. Each moment solves a backward equation $(D/P)\,u'' + h\,u' = -s$ with
    $u(x_\mathrm{to}) = 0$ and $u'(x_\mathrm{from}) = 0$, whose solution is, with
    $w = (P/D)\,e^{-P\Phi}$ and the inner integral taken from `x_from`,

    $$u(x) = \int_x^{x_\mathrm{to}} dy\, e^{P\Phi(y)} \int^{y} w\,s\,dz:$$

    the mean $T_1$ with $s = 1$, and the variance $V = T_2 - T_1^2$ with
    $s = 2 (D/P)\,T_1'^2$ (from $L T_2 = -2T_1$ and $L(T_1^2) = 2 T_1 L T_1 + 2(D/P)T_1'^2$),
    so that $w s = 2\,e^{-P\Phi} T_1'^2$ and $T_1' = -e^{P\Phi} \int^y w$. The variance
    is integrated directly: as $T_2 - T_1^2$ it would be the difference of two nearly
    equal quadratures where the passage is nearly deterministic (CV ~ 0.1 at P = 600
    below the fold). Exact for a 1-D diffusion and through every regime: Kramers escape
    over a barrier (then $T_2 \approx 2T_1^2$, an exponential law), a passage with no
    barrier left (near and beyond a fold, or away from an unstable state: $T_2 \approx
    T_1^2$, nearly deterministic) and the marginal cases between, where Kramers' prefactor
    would vanish. Exponential fitting in log space (`_log_exponential_cells`) on nodes
    evenly spaced in sqrt(x). Returns (log T_1, log T_2), $T_2 = T_1^2 + V$.
    """
    root = jnp.linspace(jnp.sqrt(x_from), jnp.sqrt(x_to), nodes)
    x = root**2
    widths = jnp.abs(jnp.diff(x))
    phi = P * potential_at_nodes(line, x, B)
    log_w = -phi + jnp.log(P / jax.vmap(lambda v: diffusivity(line, v, B))(x))
    log_inner = _log_cumulative(_log_exponential_cells(log_w, widths))
    log_outer = phi + log_inner  # log |T_1'|
    # T_1(x_i) = integral of the outer integrand from x_i to x_to: a reversed running sum.
    log_T1 = _log_integrals_to_end(log_outer, widths)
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


def _log_passage_probability(shape, log_scale, t):
    """log P(passage time <= t) under the Weibull law, from log z = k (log t - log λ)
    (log z - z/2 where z is small, so that it never underflows); LOG_ZERO for t <= 0."""
    positive = t > 0
    log_z = shape * (jnp.log(jnp.where(positive, t, 1.0)) - log_scale)
    small = log_z < -20.0
    z = jnp.exp(jnp.where(small, -20.0, jnp.minimum(log_z, 700.0)))
    log_G = jnp.where(small, log_z - 0.5 * jnp.exp(jnp.minimum(log_z, -20.0)), jnp.log(-jnp.expm1(-z)))
    return jnp.where(positive, jnp.maximum(log_G, LOG_ZERO), LOG_ZERO)


# Nodes of the switching-time mixture (uniform start, runs that clustered). They are
# spaced evenly in sqrt(x), the variable in which the count noise of a low box (variance
# ~ P x / alpha) has constant width, 1/(2 sqrt(alpha P)) ~ 0.014 at P = 600: the spacing
# (sqrt(x_s) - sqrt(x_c)) / 63 <~ 0.006 resolves it.
SWITCH_NODES = 64
SPIN_DOWN_STRIDE = 7  # (SWITCH_NODES - 1) % SPIN_DOWN_STRIDE == 0: the last node is an anchor


def switch_time_nodes(line: ReactionLine, B, x_start, x_end, x_attractor, shape, log_scale, S,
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
    x = _sqrt_spaced(x_start, x_end, nodes)
    return x, drain_time_log_weights(line_drain_clock(line, B, x, x_attractor), shape, log_scale, S)


def _sqrt_spaced(x_start, x_end, nodes):
    # (The floor keeps d sqrt(x)/dx finite at a clustered start, x_start = 0.)
    r0, r1 = jnp.sqrt(jnp.maximum(x_start, 1e-30)), jnp.sqrt(jnp.maximum(x_end, 1e-30))
    return (r0 + (r1 - r0) * jnp.linspace(0.0, 1.0, nodes)) ** 2


# Where the uniform state's Gaussian gives way to the barrier's nodes (see
# `barrier_occupation`): this many of its standard deviations along the line, over a
# logistic window of half a standard deviation.
GAUSSIAN_REACH = 2.5
# Cap on the share of the stayed runs on the barriers together (where the window reaches
# past a flat barrier near B_bif), so that the uniform state's Gaussian keeps a weight.
MAX_BARRIER_SHARE = 0.9


def barrier_occupation(line: ReactionLine, B, P, x_exit, nodes: int = SWITCH_NODES):
    r"""Where a uniform start that has not left by the end is along its channel's line,
    beyond the reach of the uniform state's Gaussian: nodes from $1/N$ to the exit, their
    log weights (summing to 1) and the log of the share of the stayed runs they carry.

    A run that has not reached the exit $x_e$ is distributed, once the well has relaxed,
    as the occupation density of the line's diffusion before its exit (the Green's
    function of the backward equation that gives `passage_time_moments`' mean, which is
    its integral): $\rho(x) \propto D(x)^{-1} e^{-P\Phi(x)} \int_x^{x_e} e^{P\Phi(y)}\,dy$,
    times the transverse volume $(G''(1/N)/G''(x))^{(N-2)/2}$ of the product form across the
    line (its other N-2 directions, the low boxes' stiffness).
    Near the uniform state that is the product form's Gaussian; towards the saddle it is
    not: there Φ flattens and then falls, and the Gaussian (curvature at $1/N$) gives the
    runs still sitting on the barrier when the shaker stops almost no probability (ring of
    3, P = 600, A T = 60, B = 0.85: 6.6% of exact runs have 0.45-0.55 of the beads in one
    box; the Gaussian gave 0.4%, these nodes 6.9%; a single such run had moved a fit's
    beta by 1.8 standard errors). The nodes carry ρ's mass beyond `GAUSSIAN_REACH` standard deviations of the
    Gaussian along the line (a logistic window), the Gaussian the rest.
    """
    N = line.N
    top = 1.0 / N
    x = _sqrt_spaced(jnp.asarray(top), x_exit, nodes)
    widths = jnp.abs(jnp.diff(x))
    phi = P * potential_at_nodes(line, x, B)
    log_D = jnp.log(jax.vmap(lambda v: diffusivity(line, v, B))(x))
    log_tail = _log_integrals_to_end(phi, widths)  # log of the integral of e^{P Phi} to the exit
    # The line is one direction of N-1: the product form's transverse widths (the low
    # boxes' G'') change along it, and with them the volume the runs at x spread over,
    # as in Langer's prefactor (`_channel_law`).
    g_low = soft_floor_curvature(jax.vmap(lambda v: curvature(line, v, B))(x))
    log_rho = -phi - log_D + log_tail + 0.5 * (N - 2) * (jnp.log(g_low[0]) - jnp.log(g_low))
    cells = _log_exponential_cells(jnp.maximum(log_rho, LOG_ZERO), widths) - jnp.log(2.0)
    pad = jnp.full((1,), LOG_ZERO)
    log_mass = jnp.logaddexp(jnp.concatenate([pad, cells]), jnp.concatenate([cells, pad]))
    # The Gaussian's standard deviation along the line: its curvature in x is
    # -d(force)/dx at 1/N (N(N-1) G''(1/N) with equal walls), floored like G''.
    scale = N * (N - 1)
    stiffness = scale * soft_floor_curvature(-jax.grad(lambda v: line.force(v, B))(jnp.asarray(top)) / scale)
    sigma = 1.0 / jnp.sqrt(P * stiffness)
    reach = (top - GAUSSIAN_REACH * sigma - x) / (0.5 * sigma)
    log_beyond = log_mass + jax.nn.log_sigmoid(reach)
    # The share among all stayed runs on the line: its nodes run from 1/N to the exit
    # only, and the Gaussian's core has as much again on the line's other side (x > 1/N).
    log_core = logsumexp(log_mass + jax.nn.log_sigmoid(-reach))
    log_share = logsumexp(log_beyond) - jnp.logaddexp(logsumexp(log_mass), log_core)
    return x, log_beyond - logsumexp(log_beyond), log_share


def line_drain_clock(line: ReactionLine, B, x, x_attractor):
    r"""Time the drain $dx/dt = h(x)$ takes from `x[0]` to each node of `x` (monotone
    nodes): $\int dx'/|h|$ by the trapezoid rule in $\ln|x - x^*|$, x* the attractor the
    drain heads for."""
    rate = jnp.abs(jax.vmap(lambda xi: line.h(xi, B))(x))
    # dt = |dx|/|h| = |x - x*| dw/|h| with w = log|x - x*|: near the attractor x* the
    # integrand |x - x*|/|h| tends to 1/|h'(x*)|, smooth, where 1/|h| itself diverges.
    gap = jnp.maximum(jnp.abs(x - x_attractor), 1e-300)
    w = jnp.log(gap)
    # A cell with a node where h is 0 (a drain that ends at a fixed point other than x*,
    # e.g. the uniform state below the fold, or nodes that all sit at the uniform state,
    # where an escaped start's escape point is the uniform state itself) is never
    # reached: a huge time with no derivative. (Dividing by h floored at 1e-300 gave that
    # time, but its derivative's 1/h^2 underflowed to 0/0: NaN gradients at such nodes.
    # A huge g times the cell's width in w gave 1e300 times the width's derivative where
    # the width was 0 to rounding: gradients of 1e185 in a fit over a high barrier.)
    moving = rate > 1e-300
    g = jnp.where(moving, gap / jnp.where(moving, rate, 1.0), 0.0)
    cell = jnp.where(moving[1:] & moving[:-1], 0.5 * (g[1:] + g[:-1]) * jnp.abs(jnp.diff(w)), 1e300)
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(cell)])


MAX_LAG = 1e8  # model time: τ_det is clamped at S + MAX_LAG (overflow, and no difference beyond)
LAG_SMOOTHING = 0.5  # model time: the width of the smoothed cut of t_eff at τ_det


def kept_lag_log_weights(clock, tau_det, shape, log_scale, S):
    r"""log weights of a clustered start that has not escaped by S, over nodes along its
    drain reached at times `clock` (from 0 to S at the last node).

    Where the passage has no barrier (below the fold: the caller phases this in with
    $1 - w$, w the channel's barrier weight), a run's fluctuations mostly shift
    its timing: it follows the deterministic drain X(t) late or early, and when its
    passage time τ to the escape point is later than the deterministic one, τ_det, by
    $\tau - \tau_\mathrm{det}$, at the end it is at $X(t_\mathrm{eff})$ with
    $t_\mathrm{eff} = S + \tau_\mathrm{det} - \tau$. Kept runs have τ > S, so node i
    carries $P(t_\mathrm{eff} \in \text{its cell} \mid \tau > S)$ from the passage law's
    survival function; runs with $t_\mathrm{eff} > S$ (ahead of the deterministic drain,
    between its end and the escape point) go to the last node. τ_det is clamped at
    S + MAX_LAG. The time shift means nothing over a barrier (where τ is Kramers'
    exponential law and kept runs sit in the cluster's well, at the drain's end): hence
    the caller's phasing."""
    tau_det = jnp.minimum(tau_det, S + MAX_LAG)
    clock = jnp.minimum(clock, S)
    mids = 0.5 * (clock[1:] + clock[:-1])
    # Cell i holds t_eff in [mids[i-1], mids[i]] (the first from -inf, the last to +inf):
    # tau in [S + tau_det - mids[i], S + tau_det - mids[i-1]], cut at S; its weight is
    # R(lo) - R(hi) with R(t) = P(tau > t | tau > S) = exp(-(z(t) - z(S))), z = (t/λ)^k.
    # (max(S, .) smoothed over LAG_SMOOTHING: a hard max put a kink in the likelihood
    # wherever tau_det crossed a node's clock.)
    edge = S + LAG_SMOOTHING * jax.nn.softplus((tau_det - mids) / LAG_SMOOTHING)
    z = lambda t: jnp.exp(jnp.minimum(shape * (jnp.log(t) - log_scale), 700.0))  # noqa: E731
    z_S = z(S)
    R = jnp.exp(-jnp.maximum(z(edge) - z_S, 0.0))  # at the cell boundaries, first to last
    R_lo = jnp.concatenate([R, jnp.ones(1)])  # the last cell reaches down to tau = S
    R_hi = jnp.concatenate([jnp.zeros(1), R])  # the first cell reaches up to tau = infinity
    weights = jnp.maximum(R_lo - R_hi, 0.0)
    return jnp.log(jnp.maximum(weights, 1e-300))


def drain_time_log_weights(clock, shape, log_scale, S):
    r"""log weights of nodes reached after drain times `clock` (increasing, from 0): node i
    carries the probability that the drain time d = S - s falls in its cell, with s the
    escape time (Weibull (`shape`, exp(`log_scale`)) conditioned on s <= S):
    $P(d \le D) = [G(S) - G(S - D)]/G(S)$, G the law's distribution function."""
    clock = jnp.minimum(clock, S)
    # Cell edges: midpoints of the clock, then [0, ., ..., S].
    edges = jnp.concatenate([jnp.zeros(1), 0.5 * (clock[1:] + clock[:-1]), jnp.full((1,), S)])
    # 1 - G(S - D)/G(S) from log G: over a high barrier G underflows (the ratio does not,
    # and as a quotient of underflowed numbers its derivative would be 0/0).
    cdf = -jnp.expm1(_log_passage_probability(shape, log_scale, S - edges)
                     - _log_passage_probability(shape, log_scale, S))
    weights = jnp.maximum(jnp.diff(jnp.clip(cdf, 0.0, 1.0)), 0.0)
    return jnp.log(jnp.maximum(weights, 1e-300))


def curvature(line: ReactionLine, n, B):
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


def lattice_precision(g, P):
    r"""A box's precision g (variance $P/g$ in beads²) with the unit cell of the integer
    counts added to its variance, $P/g + 1/12$: a count is an integer, so a law narrower
    than one bead (a box the drain has all but emptied) must not give a density above
    ~1 per count — the continuous Gaussian would, and would reward predicting emptier
    boxes without bound."""
    return g / (1 + g / (12 * P))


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



def log_counts_gaussian_tangent(counts, n, precision):
    r"""Log density of counts m around fractions n with a general precision on the tangent
    space: $\log\pi = -\frac{1}{2P} z^\top \Lambda z + \frac12\ln\det\Lambda
    + \frac12\ln N - \frac{N-1}{2}\ln(2\pi P)$, $z = Q^\top(m - P n)$ in the orthonormal
    tangent basis Q (`precision` = Λ, (N-1) x (N-1), in units of 1/fraction like G'').
    The ½ ln N is the lattice of integer compositions (cell volume √N in the plane
    Σm = P); with $\Lambda = Q^\top \mathrm{diag}(g) Q$ this is `log_counts_gaussian`."""
    P = jnp.sum(counts)
    N = counts.shape[0]
    Q = jnp.asarray(tangent_basis(N))
    z = Q.T @ (counts - P * n)
    L_chol = cholesky_small(precision)
    log_det = 2 * jnp.sum(jnp.log(jnp.diagonal(L_chol)))
    return (-0.5 * z @ precision @ z / P + 0.5 * log_det + 0.5 * jnp.log(N)
            - 0.5 * (N - 1) * (jnp.log(2 * jnp.pi) + jnp.log(P)))


# ---------------------------------------------------------------------------------------
# The general likelihood: channels (one per symmetry class of boxes) on the full model.

DRAIN_STEPS = 128  # RK4 steps of the full-ODE drains (step S/128: 0.94 at S = 120; the shipped-size
# ring-of-4 likelihood moves by 2e-3 of 3167 against 256 steps)
GENERAL_SPIN_DOWN_STRIDE = SPIN_DOWN_STRIDE  # spin-down anchors of the full-ODE path (stride 21
# moves the ring of 3's run log-likelihoods by up to 0.22 against the 1-D path, stride 7 by 0.02)


RK4_STABLE_STEP = 2.5  # |lambda| dt: classical RK4 is stable on the negative real axis up to 2.785
MAX_DRAIN_SUBSTEPS = 512  # RK4 substeps per stored step: S up to ~128 * 512 * 2.5 / |lambda|max
STIFFNESS_GRID = 129  # fractions in [0, 1] on which |F'| is maximised for the stiffness bound
MASS_TOLERANCE = 1e-6  # an RK4 drain conserves beads to rounding (clipping a box at 0 adds ~1e-12)


def flow_stiffness_bound(model, B):
    r"""A bound on the modulus of every eigenvalue of the flow's Jacobian on the simplex,
    from Gershgorin's discs: row k of J has $|J_{kk}| + \sum_j |J_{kj}| =
    \sum_{w=(k,j)} (|F_w'(n_k)| + |F_w'(n_j)|) \le 2 d_{max} \max_{w,n} |F'(n; c_w B)|$,
    with $d_{max}$ the most walls of any box and the maximum over STIFFNESS_GRID fractions
    in [0, 1] and every wall factor (at unit rate, the likelihood's time unit)."""
    N = model.n_boxes
    degree = int(np.max(np.sum(np.abs(model.topology.incidence), axis=1)))
    B_wall = B * jnp.asarray(model.topology.wall_factors)
    n = jnp.broadcast_to(jnp.linspace(0.0, 1.0, STIFFNESS_GRID)[:, None], (STIFFNESS_GRID, B_wall.shape[0]))
    _, slope = jax.jvp(lambda x: model.flux(x, B_wall, N), (n,), (jnp.ones_like(n),))
    return 2.0 * degree * jnp.max(jnp.abs(slope))


def drain_path(model, n0, B, S, steps: int = DRAIN_STEPS):
    """The full mean-field flow from n0 for model time S: (steps + 1, N) states at the
    times k S / steps (classical RK4, fixed steps, so every parameter enters smoothly).

    Each stored step takes as many equal RK4 substeps as stability needs (|lambda| h <=
    RK4_STABLE_STEP with `flow_stiffness_bound`; one at the usual S ~ 100, and then
    exactly the single step of S / steps): a long run (S = 2400: 19-unit steps) would
    otherwise blow up into states off the simplex that clipping alone cannot mend. A
    path whose bead total still drifts (a law too stiff for MAX_DRAIN_SUBSTEPS) is
    returned as NaN: a failed drain is flagged, not passed on as counts. Differentiable
    in forward mode, as the likelihood is (the substep count is a dynamic trip count,
    which reverse mode cannot run through)."""
    dt = S / steps
    f = lambda n: model.vector_field(n, B)  # noqa: E731
    bound = jax.lax.stop_gradient(flow_stiffness_bound(model, B))
    substeps = jnp.clip(jnp.ceil(jax.lax.stop_gradient(dt) * bound / RK4_STABLE_STEP), 1.0, MAX_DRAIN_SUBSTEPS)
    h = dt / substeps

    def rk4(_, n):
        k1 = f(n)
        k2 = f(n + h / 2 * k1)
        k3 = f(n + h / 2 * k2)
        k4 = f(n + h * k3)
        return jnp.clip(n + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0, 1.0)

    def step(n, _):
        out = jax.lax.fori_loop(0, substeps.astype(jnp.int32), rk4, n)
        return out, out

    _, path = jax.lax.scan(step, n0, None, length=steps)
    path = jnp.concatenate([n0[None], path])
    conserved = jnp.abs(jnp.sum(path[-1]) - jnp.sum(n0)) <= MASS_TOLERANCE
    return jnp.where(conserved, path, jnp.nan)


LINEAR_NOISE_STRIDE = 4  # the covariance steps over every 4th state of the 128-step drain:
# exact frozen-J steps, within 2.5e-2 of RK4 at 4096 steps on the worst drain tried (a row of
# 3 dissolving below its fold; 2e-3 elsewhere), at a quarter of the cost of every state
MIN_LINEAR_NOISE_VARIANCE = 1e-12  # C_kk floor: a box no bead has reached yet (lattice_precision
# then caps its precision at one count's cell)


def drain_nodes(line: ReactionLine, path, S, shape, log_scale, nodes: int = SWITCH_NODES):
    r"""`switch_time_nodes` on the full ODE: nodes along a stored drain `path` (from
    `drain_path`), evenly spaced in $\sqrt{\bar x}$ with $\bar x = (1 - n_k)/(N-1)$ the mean
    low-box fraction of the line's box k, each at the drain time where the path passes it
    (linear interpolation between stored steps), weighted by `drain_time_log_weights`.
    Returns (states (nodes, N), log_weights, the nodes' mean low-box fractions, their
    drain times)."""
    N = line.N
    steps = path.shape[0] - 1
    times = jnp.linspace(0.0, 1.0, steps + 1) * S
    x_path = (1 - path[:, line.box]) / (N - 1)
    # The progress coordinate is monotone along a drain up to rounding; make it so.
    rising = x_path[-1] >= x_path[0]
    sign = jnp.where(rising, 1.0, -1.0)
    z = jax.lax.cummax(sign * x_path)
    x = _sqrt_spaced(x_path[0], x_path[-1], nodes)
    clock = jnp.interp(sign * x, z, times)
    clock = clock.at[-1].set(S)
    states = jax.vmap(lambda c: jnp.interp(clock, times, c), out_axes=1)(path.T)
    states = states.at[-1].set(path[-1])
    return states, drain_time_log_weights(clock, shape, log_scale, S), x, clock


def spin_down_state(model, n, B0, A_t_off, gamma):
    """`spin_down` on the full ODE: the state after the shaker stops (same drive, same
    fixed RK4 steps in u = ln(B/B0))."""
    return _spin_down_flow(model.vector_field, n, 1.0, B0, A_t_off, gamma)


POWER_ITERATIONS = 64


def _lowest_eigenvalue(S):
    """The lowest eigenvalue of a small symmetric S: power iteration on ||S||_F I - S
    (whose dominant eigenvalue it maps to), from a fixed start, then the Rayleigh
    quotient. Plain jnp (see `cholesky_small`)."""
    shift = jnp.sqrt(jnp.sum(S**2))
    A = shift * jnp.eye(S.shape[0]) - S
    u = jnp.ones(S.shape[0]) + 0.1 * jnp.arange(S.shape[0])

    def step(_, u):
        w = A @ u
        return w / jnp.sqrt(jnp.sum(w**2))

    u = jax.lax.fori_loop(0, POWER_ITERATIONS, step, u / jnp.sqrt(jnp.sum(u**2)))
    return u @ S @ u


def growth_rate_ratio(line: ReactionLine, n, B):
    r"""Langer's growth rate at a saddle n over the line's own: $R = \theta_-/\theta(v)$,
    with $\theta_-$ the negative eigenvalue of the pencil $(H, M^{-1})$ on the tangent space
    ($-\theta_-$ is the unstable eigenvalue of the Jacobian $-M H$, H = diag G'' the
    Hessian of Φ) and $\theta(v) = v^\top H v / v^\top M^{-1} v = D\,\Phi''$ its Rayleigh
    quotient along the line. R >= 1, and R = 1 where the line is the unstable direction
    (pair, ring of 3). Returns 1 where n is not a saddle."""
    Q = jnp.asarray(tangent_basis(line.N))
    g = curvature(line, n, B)
    H = Q.T @ (g[:, None] * Q)
    M, _ = line.mobility(n, B)
    C = cholesky_small(M)
    theta = _lowest_eigenvalue(C.T @ H @ C)
    v = Q.T @ line.direction()
    rq = (v @ H @ v) / (v @ solve_spd_small(M, v))
    ok = (rq < -1e-12) & (theta < 0)
    return jnp.clip(jnp.where(ok, theta / jnp.where(ok, rq, -1.0), 1.0), 1.0, 100.0)


class ChannelLaw(eqx.Module):
    """One channel's escape: Weibull (shape, log_scale, Langer's prefactor folded into the
    scale) of its passage, with a clustered start's blend with the inverse Gaussian
    (`_passage`: the moments log_T1, log_T2, the blend's weight, Langer's log time rate
    and log hazard factor), its barrier and equilibria on its line."""

    shape: jax.Array
    log_scale: jax.Array
    log_T1: jax.Array
    log_T2: jax.Array
    ig_weight: jax.Array  # the inverse Gaussian's weight (0: the Weibull alone, as for a uniform start)
    log_rate: jax.Array
    log_hazard: jax.Array
    x_c: jax.Array
    x_s: jax.Array
    exists: jax.Array
    x_start: jax.Array
    barrier_depth: jax.Array  # P ΔΦ from the well to the saddle (0 without a barrier)
    x_return: jax.Array  # where a clustered start counts as escaped (its passage's end)
    x_exit: jax.Array  # where a uniform start counts as having left (`uniform_exit`)

    @property
    def barrier_weight(self):
        r"""$1 - e^{-P\Delta\Phi}$: 1 deep in Kramers' regime, 0 without a barrier."""
        return weight_of_barrier(self.barrier_depth)

    def log_cumulative_hazard(self, t):
        """log of the passage's cumulative hazard -ln P(T > t) at t > 0: the Weibull's
        k (ln t - ln λ) where the blend's weight is 0, else `blended_log_cumulative_hazard`."""
        weibull = self.shape * (jnp.log(t) - self.log_scale)
        blended = blended_log_cumulative_hazard(t, self.shape, self.log_scale + self.log_rate
                                                + self.log_hazard / self.shape, self.log_T1, self.log_T2,
                                                self.ig_weight, self.log_rate, self.log_hazard)
        return jnp.where(self.ig_weight > 0, blended, weibull)


def _barrier_depth(line: ReactionLine, x_saddle, x_well, B, P, ok):
    r"""$P\Delta\Phi$, the line's potential from the well to the saddle times P, floored at
    0, and 0 where `ok` is False."""
    depth = P * (line.potential(x_saddle, B) - line.potential(x_well, B))
    return jnp.where(ok, jnp.maximum(depth, 0.0), 0.0)


def weight_of_barrier(depth):
    r"""$1 - e^{-P\Delta\Phi}$ of a barrier's depth $P\Delta\Phi$: 1 deep in Kramers'
    regime, 0 without a barrier, smooth in between."""
    return -jnp.expm1(-depth)


def _barrier_weight(line: ReactionLine, x_saddle, x_well, B, P, ok):
    r"""`weight_of_barrier` of `_barrier_depth`."""
    return weight_of_barrier(_barrier_depth(line, x_saddle, x_well, B, P, ok))


def _clustered_passage_start(P):
    # Where a clustered start's passage along its line begins: half a bead out of the
    # full box (the line's h vanishes with the low boxes' mobility at x = 0).
    return 0.5 / P


def _channel_law(line, counts_P, B, clustered_start, langer, ghost_phase=True, exit_drop=EXIT_DROP,
                 passage_blend=True):
    N = line.N
    P = counts_P
    uniform = 1.0 / N
    uniform_stable = line.uniform_stable(B)
    roots = _line_roots(line, B, uniform_stable)
    x_c, x_s, exists = roots.cluster, roots.saddle_below, roots.exists
    delta = 0.5 / jnp.sqrt(P)
    # With no bottleneck (far below the fold; the pair below B_bif) a clustered start
    # drains straight to the uniform state: it has dissolved delta short of it, as a
    # uniform start has left it delta past its saddle. (x_c then stands delta before that
    # point, so that the well-side quantities below stay finite and x_return follows.)
    x_c = jnp.where(roots.bottleneck, x_c, uniform - 2 * delta)
    x_exit = uniform_exit(line, roots.saddle, delta, B, P, jnp.where(exists, x_c, 0.0), exit_drop)
    # The escape point moves continuously from delta short of the uniform state to the
    # ghost's as the bottleneck deepens (`bottleneck_phase`).
    phase = bottleneck_phase(line, roots, B) if ghost_phase else jnp.where(roots.bottleneck, 1.0, 0.0)
    x_escape = jnp.where(roots.bottleneck, escape_point(line, roots, B, delta), x_c + delta)
    x_return = jnp.minimum(phase * x_escape + (1 - phase) * (uniform - delta), uniform)
    x_from = jnp.where(clustered_start, _clustered_passage_start(P), uniform)
    x_to = jnp.where(clustered_start, x_return, x_exit)
    log_T1, log_T2 = passage_time_moments(line, B, P, x_from, x_to)
    shape, log_scale = passage_time_law(log_T1, log_T2)
    # A clustered start's passage: the Weibull blended with the inverse Gaussian by its CV
    # (`_passage`: a nearly deterministic passage is skewed to the right); a uniform
    # start's channels compete through their Weibull hazards (`run_law`).
    ig_weight = jnp.where(clustered_start & passage_blend, inverse_gaussian_weight(log_T1, log_T2), 0.0)
    if langer:
        # Langer's N-1 dimensional prefactor over the 1-D one: the growth rate (time scale)
        # and the transverse curvatures at well and saddle (hazard), phased in with the
        # barrier P ΔΦ, since the marginal regimes (folds, B_bif) are the 1-D passage's.
        saddle_ok = exists & (clustered_start | uniform_stable)
        x_saddle = jnp.where(saddle_ok, x_s, jnp.where(exists, x_c, uniform))
        x_well = jnp.where(clustered_start, x_c, uniform)
        depth = _barrier_depth(line, x_saddle, x_well, B, P, saddle_ok)
        weight = weight_of_barrier(depth)  # (the depth is kept for ln(1 - w))
        # (On an invariant line the line is the unstable direction: R = 1 exactly.)
        R = 1.0 if line.invariant else growth_rate_ratio(line, line.state(x_saddle), B)
        g_well = soft_floor_curvature(curvature(line, x_well, B))
        g_saddle = soft_floor_curvature(curvature(line, x_saddle, B))
        log_transverse = 0.5 * (N - 2) * (jnp.log(g_well) - jnp.log(g_saddle))
        # A uniform start's line leaves its well on one side only: half its hazard.
        log_hazard = weight * log_transverse + jnp.where(clustered_start, 0.0, jnp.log(0.5))
        log_rate = weight * jnp.log(R)
    else:
        depth = jnp.asarray(0.0)
        # The line model's count: the uniform start's one line carries the escapes of all
        # N boxes (its hazard is split evenly between them).
        log_rate = jnp.asarray(0.0)
        log_hazard = -jnp.where(clustered_start, 0.0, jnp.log(N))
    log_scale = log_scale - log_rate - log_hazard / shape
    return ChannelLaw(shape, log_scale, log_T1, log_T2, ig_weight, log_rate, log_hazard, x_c, x_s, exists,
                      jnp.where(clustered_start, 0.0, x_exit), depth, x_return, x_exit)


def passage_on_drain_law(model, line: ReactionLine, law: ChannelLaw, B, S, clustered_start, P) -> ChannelLaw:
    r"""A clustered start's passage law with its time scale taken from the full N-box
    drain: mean and scale times $r = t_\mathrm{ODE}(x^*)/t_\mathrm{line}(x^*)$, the CV kept,
    phased out over a barrier by $1 - w$ (Kramers' time has nothing to do with the
    drain's). $x^*$ is the escape point, or the full drain's progress by S where it has not
    got there (mean low-box fraction of the line's box), $t_\mathrm{ODE}$ the full drain's
    time to it (`drain_path`), $t_\mathrm{line}$ the line's (`line_drain_clock`).

    Why: where the line is not invariant (rows, rings of 4 and more, unequal walls) the
    flow from a full box does not follow it, and the line's passage below the fold is
    slower than the drain's (row of 3, end box, B = 0.655: T1 = 209 against the full
    drain's 118 to the same escape point; ring of 4 at 0.9 B_sn: 136 against 100).
    `P`: the number of beads (the line's passage starts half a bead out of the full box,
    as in `_channel_law`). Part of the clustered-timing reading
    (`fit(..., clustered_timing=True)`), off by default (docs/likelihood.md)."""
    if line.invariant:
        return law
    N = line.N
    # The full drain over the line's own passage time (it is the faster of the two),
    # clipped to [1, 1e4] in the log by a select: over a barrier T1 is inf, and clip's
    # derivative (a mask times the tangent, 0 * inf) gave NaN gradients on the ring of 4
    # above its fold, where a fit then stayed at its start.
    log_max = jnp.log(1e4)
    horizon = jnp.exp(jnp.where(law.log_T1 < log_max, jnp.maximum(law.log_T1, 0.0), log_max))
    path = drain_path(model, model.clustered_state(line.box), B, horizon)
    times = jnp.linspace(0.0, 1.0, path.shape[0]) * horizon
    progress = jax.lax.cummax((1 - path[:, line.box]) / (N - 1))
    x_star = jnp.minimum(law.x_return, progress[-1])
    t_ode = jnp.interp(x_star, progress, times)
    attractor = jnp.where(law.exists, law.x_c, 1.0 / N)
    # From the line's own start (`_clustered_passage_start`).
    start = jnp.asarray(_clustered_passage_start(P), jnp.float64)
    t_line = line_drain_clock(line, B, _sqrt_spaced(start, x_star, SWITCH_NODES), attractor)[-1]
    ok = (t_ode > 0) & (t_line > 0) & (t_line < 1e250)
    log_r = jnp.where(ok, jnp.log(jnp.where(ok, t_ode, 1.0)) - jnp.log(jnp.where(ok, t_line, 1.0)), 0.0)
    # (1 - w = e^{-P ΔΦ} exactly, as in `_kept_or_switched`.)
    log_r = jnp.where(clustered_start, jnp.exp(-law.barrier_depth) * log_r, 0.0)
    return eqx.tree_at(lambda l: (l.log_T1, l.log_T2, l.log_scale), law,
                       (law.log_T1 + log_r, law.log_T2 + 2 * log_r, law.log_scale + log_r))


def _fresh_line_nodes(line, law, B, S, clustered_start, node_log_scale, kept_lag=False):
    """Fast path where the flow keeps the line (pair, ring of 3): the 1-D drain and its
    nodes (low-box fraction x), equal to the full ODE there. A clustered start's kept
    runs: at the last node, or with `kept_lag` spread by their timing
    (`kept_lag_log_weights`)."""
    x_end = _flow_on_line(line, law.x_start, lambda t: B, S)
    if not kept_lag:
        x_nodes, log_w = switch_time_nodes(line, B, law.x_start, x_end, law.x_c, law.shape, node_log_scale, S)
        return x_nodes, _only_last_if(clustered_start, log_w)
    # `switch_time_nodes`' nodes and weights, with their clock kept for the kept runs' lag.
    x_nodes = _sqrt_spaced(law.x_start, x_end, SWITCH_NODES)
    # The drain's attractor: the cluster where it exists; below the fold a clustered start
    # drains through the ghost (law.x_c there) to the uniform state. (The ghost as x* put
    # a node next to it at ln|x - x*| -> -inf: the clock, and ln P(counts), had spikes of
    # up to 20 at single values of B, ring of 3, B = 0.68-0.70.)
    attractor = jnp.where(clustered_start & ~law.exists, 1.0 / line.N, law.x_c)
    clock = line_drain_clock(line, B, x_nodes, attractor)
    log_w = drain_time_log_weights(clock, law.shape, node_log_scale, S)
    return x_nodes, _kept_or_switched(line, law, B, S, clustered_start, x_nodes, clock, log_w)


def _kept_or_switched(line, law, B, S, clustered_start, x_nodes, clock, log_w):
    # A clustered start's kept runs by their timing; a uniform start's switched ones as given.
    # τ_det: the passage law's mean (the deterministic drain's time to the escape point up
    # to the noise's O(1/P) shift, and smooth in every parameter, where a clock along the
    # nodes would jump as a bottleneck narrows between two of them).
    log_mean = law.log_scale + jax.scipy.special.gammaln(1 + 1 / law.shape)
    tau_det = jnp.exp(jnp.minimum(log_mean, jnp.log(S + MAX_LAG)))
    lag = kept_lag_log_weights(clock, tau_det, law.shape, law.log_scale, S)
    # Over a barrier (weight w = 1 - e^{-P ΔΦ} -> 1) the kept runs are at the drain's end,
    # next to the cluster. (ln(1 - w) = -P ΔΦ exactly: 1 - w from w in floats had steps of
    # 1e-16 where w rounds to 1, which left ln P(counts) flat with jumps of ln 2 over B.)
    log_w_barrier = jnp.log(jnp.maximum(law.barrier_weight, 1e-300))
    last = jnp.where(jnp.arange(log_w.shape[0]) == log_w.shape[0] - 1, 0.0, -jnp.inf)
    kept = jnp.logaddexp(-law.barrier_depth + lag, log_w_barrier + last)
    return jnp.where(clustered_start, kept, log_w)


def _only_last_if(clustered_start, log_w):
    # A clustered start that stayed is at the end of the full drain: all weight on the last node.
    last = jnp.arange(log_w.shape[0]) == log_w.shape[0] - 1
    return jnp.where(clustered_start, jnp.where(last, 0.0, -jnp.inf), log_w)


def _anchor_shifts(fn, node_sets, stride=SPIN_DOWN_STRIDE):
    """Spin-down is a smooth, monotone map of the state: computed at every `stride`-th
    node (the last one, where a full drain or a clustered start sits, included) and
    interpolated between. One shift per set of nodes, all the sets' anchors in one
    vmapped call (one spin-down loop, not one per set)."""
    anchors = jnp.arange(0, SWITCH_NODES, stride)
    count = anchors.shape[0]
    shifts = jax.vmap(fn)(jnp.concatenate([nodes[anchors] for nodes in node_sets]))
    grid = jnp.arange(SWITCH_NODES)
    out = []
    for k in range(len(node_sets)):
        shift = shifts[k * count:(k + 1) * count]
        if shift.ndim == 1:
            out.append(jnp.interp(grid, anchors, shift))
        else:
            out.append(jax.vmap(lambda v: jnp.interp(grid, anchors, v), in_axes=1, out_axes=1)(shift))
    return out


def _spun_down(model, line, node_sets, B, A_t_off, gamma):
    """Each set of nodes (line fractions (SWITCH_NODES,) on an invariant line, else states
    (SWITCH_NODES, N)) after the spin-down (`_anchor_shifts`): the 1-D flow on an
    invariant line, the full N-box one otherwise."""
    if line.invariant:
        fn, stride = (lambda x: x - spin_down(line, x, B, A_t_off, gamma)), SPIN_DOWN_STRIDE  # noqa: E731
    else:
        # Each anchor is a full N-box spin-down, the costliest part of the general path.
        fn, stride = (lambda n: n - spin_down_state(model, n, B, A_t_off, gamma)), GENERAL_SPIN_DOWN_STRIDE
    return [nodes - shift for nodes, shift in zip(node_sets, _anchor_shifts(fn, node_sets, stride))]


def _counted_and_widths(model, line, fresh_nodes, counted_nodes, B, use_spin_down):
    """(counted states, product-form precisions g, thinned by the spin-down in the low
    boxes, the fresh states, the thinning fresh/counted) from fresh and spun-down nodes."""
    low = line.low_boxes()
    if line.invariant:
        fresh = jax.vmap(line.state)(fresh_nodes)
        counted = jax.vmap(line.state)(jnp.maximum(counted_nodes, MIN_FRACTION))
        thinning = (fresh_nodes / jnp.maximum(counted_nodes, MIN_FRACTION))[:, None]
    else:
        fresh = fresh_nodes
        thinning = fresh / jnp.maximum(counted_nodes, MIN_FRACTION)
        counted = jnp.maximum(counted_nodes, MIN_FRACTION)
    g = curvature(line, fresh, B)
    if use_spin_down:
        # Beads leave the low boxes during spin-down: their spread thins with their mean.
        g = jnp.where(low, g * thinning, g)
    return counted, g, fresh, thinning


def _channel_nodes(model, line, law, B, S, P, clustered_start, node_log_scale, A_t_off, gamma, use_spin_down,
                   linear_noise=True, kept_lag=False, escape_drain=False, barrier=True):
    """One channel's nodes, in the frame of its box: (counted states (nodes, N),
    precisions g (nodes, N), log weights) of its clustered runs; with `escape_drain`
    `_return_fresh_nodes`' (counted, g, log weights, log weight read as uniform) of an escaped
    clustered start (else None); with `barrier` `barrier_occupation`'s (counted, g, log
    weights, log share) of a uniform start that stayed (else None)."""
    low = line.low_boxes()
    path = None
    if line.invariant:
        kept, log_w = _fresh_line_nodes(line, law, B, S, clustered_start, node_log_scale, kept_lag)
    else:
        n0 = jnp.where(clustered_start, model.clustered_state(line.box), line.state(law.x_start))
        path = drain_path(model, n0, B, S)
        kept, log_w, x_mean, clock = drain_nodes(line, path, S, law.shape, node_log_scale)
        if kept_lag:
            log_w = _kept_or_switched(line, law, B, S, clustered_start, x_mean, clock, log_w)
        else:
            log_w = _only_last_if(clustered_start, log_w)
    if linear_noise:
        # A clustered start that stayed is at the last node; its low boxes have the spread
        # of the filling (linear noise along the drain from the exact start), not yet the
        # product-form law's (about half of it in a nearly empty box while it drains), and
        # its mean lies below the mean field there by the next order's offset (a convex
        # emptying rate: about var/(2m), a third of a bead in a box of 8 at B = 1).
        # The expansion is about a well: it is phased in with the cluster's barrier P ΔΦ
        # and is off where no cluster exists (below the fold a kept run is still
        # dissolving, and the frozen offset there is tens of beads at the ghost).
        filling = path if path is not None else drain_path(model, model.clustered_state(line.box), B, S)
        C, offset = linear_noise_moments(model, filling[::LINEAR_NOISE_STRIDE], B, S)
        x_saddle = jnp.where(law.exists, law.x_s, law.x_c)  # (no NaN from a saddle that is not there)
        in_well = _barrier_weight(line, x_saddle, law.x_c, B, P, law.exists)
        kept = jnp.where(clustered_start, _offset_last_node(line, kept, in_well * offset / P), kept)
    sets = [kept]
    if escape_drain:
        back, log_w_back = _return_fresh_nodes(model, line, law, B, S, P)
        sets.append(back)
    if barrier:
        x_barrier, log_w_barrier, log_barrier_share = barrier_occupation(line, B, P, law.x_exit)
        on_barrier = x_barrier if line.invariant else jax.vmap(line.state)(x_barrier)
        sets.append(on_barrier)
    spun = _spun_down(model, line, sets, B, A_t_off, gamma) if use_spin_down else sets
    counted, g, _, thinning = _counted_and_widths(model, line, kept, spun[0], B, use_spin_down)
    if linear_noise:
        g_kept = jnp.where(low, 1.0 / jnp.maximum(jnp.diagonal(C), MIN_LINEAR_NOISE_VARIANCE), g[-1])
        if use_spin_down:
            g_kept = jnp.where(low, g_kept * thinning[-1], g_kept)
        last = (jnp.arange(g.shape[0]) == g.shape[0] - 1)[:, None]
        g = jnp.where(clustered_start & last, g_kept[None, :], g)
    returned = None
    if escape_drain:
        c_back, g_back, fresh_back, _ = _counted_and_widths(model, line, back, spun[1], B, use_spin_down)
        delta = 0.5 / jnp.sqrt(P)
        x_mean = (1.0 - fresh_back[:, line.box]) / (line.N - 1)
        offset = (x_mean - (1.0 / line.N - 2 * delta)) / (0.5 * delta)
        returned = (c_back, g_back, log_w_back + jax.nn.log_sigmoid(-offset),
                    logsumexp(log_w_back + jax.nn.log_sigmoid(offset)))
    stayed = None
    if barrier:
        c_bar, g_bar, _, _ = _counted_and_widths(model, line, on_barrier, spun[-1], B, use_spin_down)
        stayed = (c_bar, g_bar, log_w_barrier, log_barrier_share)
    return counted, g, log_w, returned, stayed


def _offset_last_node(line, nodes, offset):
    r"""`nodes` (line fractions on an invariant line, else (nodes, N) states) with the last
    one moved by the mean's offset (fractions, summing to 0; `linear_noise_moments`),
    each box held at >= half its mean-field fraction (the expansion in 1/m breaks down
    in a box of well under one bead; at B = 2 the offset is 0.001 of the box's 0.003
    beads, so the floor is a guard, not a regime) and the beads it holds back taken from
    the line's own box."""
    if line.invariant:
        low_mean = jnp.sum(jnp.where(line.low_boxes(), offset, 0.0)) / (line.N - 1)
        return nodes.at[-1].set(jnp.maximum(nodes[-1] + low_mean, 0.5 * nodes[-1]))
    n = nodes[-1]
    moved = jnp.maximum(n + offset, 0.5 * n)
    moved = moved.at[line.box].add(jnp.sum(n) - jnp.sum(moved))
    return nodes.at[-1].set(moved)


def _return_fresh_nodes(model, line, law, B, S, P):
    r"""Where an escaped clustered start is at the end, before the spin-down: it left at
    a time s (its channel's passage law conditioned on s <= S) from its escape point
    `law.x_return` and has drained towards the uniform state for S - s since, as a
    uniform start that switched drains towards its cluster (`switch_time_nodes`, or
    `drain_nodes` on the full ODE). Near and below the fold the drain from the escape
    point takes tens of seconds: reading every escaped run as the uniform state (what
    this replaces) misread runs still on their way. `_channel_nodes` reads a node within
    about one count's spread of the uniform state ($\bar x > 1/N - 2\delta$, $\delta =
    1/(2\sqrt P)$, $\bar x$ its mean low-box fraction; phased in over $\delta/2$) by the
    uniform state's law, which carries the spin-down's widening of each mode.

    Returns (nodes: line fractions on an invariant line, else states; log weights)."""
    N = line.N
    if line.invariant:
        # The nodes end where a full drain from the escape point gets in S, so that they
        # move with the parameters. (Nodes up to a fixed point near the uniform state,
        # those past S unweighted, saved the drain's integration but put a kink in the
        # likelihood wherever S crossed a node: NaN uncertainties in most short-protocol
        # fits.)
        x_end = _flow_on_line(line, law.x_return, lambda t: B, S)
        return switch_time_nodes(line, B, law.x_return, x_end, 1.0 / N, law.shape, law.log_scale, S)
    path = drain_path(model, line.state(law.x_return), B, S)
    states, log_w, _, _ = drain_nodes(line, path, S, law.shape, law.log_scale)
    return states, log_w


def run_log_likelihood(model, channels: Channels, counts, B, clustered_start, start_box, A_T, A_t_off, gamma,
                       *, use_spin_down: bool = True, langer: bool = True, lattice: bool = True,
                       linear_noise: bool = True, escape_drain: bool = False, kept_lag: bool = False,
                       ghost_phase: bool = True, exit_drop: float | None = EXIT_DROP,
                       barrier_nodes: bool = True, passage_blend: bool = True,
                       passage_on_drain: bool = False):
    r"""log p(counts | model) for one run (see the module docstring).

    `model`: a `GranularModel` at unit rate (A T is the shaking time in model units);
    `channels`: `Channels.of(model.topology)`; `start_box`: the 0-based box a clustered
    start was filled in, or -1 (unknown: averaged over the boxes); `langer=False` drops
    Langer's N-1 dimensional prefactor (the line model's rates, for comparison);
    `lattice=False` drops the integer-count cell from the widths (`lattice_precision`),
    which the line model also left out; `linear_noise=False` gives a kept clustered start
    the product-form law's widths instead of the filling's and its mean-field state
    instead of the next order's mean (`linear_noise_moments`), as the line model did. A
    clustered start's timing (docs/likelihood.md, "A clustered start's timing"; off by
    default: smooth in B since 2026-12-25, but on the row of 3 it did not bring the
    intervals of beta closer to their coverage and it costs 30%): `escape_drain=True`
    reads an escaped clustered start on its way back to the uniform state
    (`_return_fresh_nodes`) instead of at it; `kept_lag=True` spreads a kept one along its
    drain by its timing (`kept_lag_log_weights`) instead of putting it at the drain's end.
    Both False is the line model's reading. `ghost_phase=False` moves a clustered start's
    escape point to the ghost's bottleneck at once where the ghost is detected (the line
    model's, a jump in B) instead of continuously (`bottleneck_phase`). `exit_drop`: how far below the
    saddle's product form, in units of $P\Phi$, a uniform start that left counts as
    switched and is followed by its drain (`uniform_exit`); None: δ past the saddle.
    `barrier_nodes=False` reads every uniform start that stayed by the uniform state's
    Gaussian, also those still on a barrier (N >= 3; `barrier_occupation`).
    `passage_blend=False` gives a clustered start's passage the moment-matched Weibull
    law alone (the line model's) instead of its blend with the inverse Gaussian
    (`granjax._inference._passage`), which enters its probability of keeping its cluster
    by the end of the shaking; the optional timings above (`escape_drain`, `kept_lag`)
    use the Weibull. `passage_on_drain=True` times a clustered start's passage on a
    line that is not invariant by the full N-box drain (`passage_on_drain_law`).

    The composition of `run_law` (everything that depends on the run's conditions) and
    `log_counts_under` (the density of its counts); runs measured under the same
    conditions share the first (the fit computes it once per condition)."""
    P = jnp.sum(counts).astype(jnp.float64)
    law = run_law(model, channels, P, B, clustered_start, A_T, A_t_off, gamma,
                  use_spin_down=use_spin_down, langer=langer, lattice=lattice, linear_noise=linear_noise,
                  escape_drain=escape_drain, kept_lag=kept_lag, ghost_phase=ghost_phase, exit_drop=exit_drop,
                  barrier_nodes=barrier_nodes, passage_blend=passage_blend, passage_on_drain=passage_on_drain)
    return log_counts_under(law, model, channels, counts, start_box)


class RunLaw(eqx.Module):
    """The law of a run's end state under given conditions (B, start, shaking time, P),
    before its counts are seen (`run_law`). N >= 3: per box j the cluster's nodes in j's
    channel frame (`counted`, precisions `g`, log weights), the uniform state's precision,
    and the probabilities of each outcome; N = 2: the pair's exact-law pieces."""

    B: jax.Array
    clustered_start: jax.Array
    log_p_uniform: jax.Array  # uniform start: log P(still at the uniform state)
    log_p_box: jax.Array  # (N,) uniform start: log P(clustered in box j); pair: (2,) [uniform, cluster]
    log_p_escaped: jax.Array  # (N,) clustered start in box j: log P(escaped back to uniform)
    log_p_kept: jax.Array  # (N,) clustered start in box j: log P(still clustered there)
    counted: tuple  # per channel: (nodes, N) counted states; pair: (nodes,) low-box fractions
    g: tuple  # per channel: (nodes, N) precisions; pair: (nodes,) width factors
    log_w: tuple  # per channel: (nodes,) log weights of the nodes
    uniform_precision: jax.Array  # (N-1, N-1); pair: () width factor of the uniform reading
    returned: tuple  # N >= 3, per channel: (nodes, N) counted states of an escaped clustered start
    g_returned: tuple  # per channel: (nodes, N) their precisions
    log_w_returned: tuple  # per channel: (nodes,) log weights of those read there
    log_returned_uniform: jax.Array  # (channels,) log weight of those read as the uniform state
    x_well: jax.Array  # pair only: the well the cluster's law is translated from
    log_Z: jax.Array  # pair only: `pair_well_log_normaliser`
    # N >= 3, per channel: a uniform start that stayed, on its barrier (`barrier_occupation`):
    # counted states (nodes, N), precisions, log weights; (N,) the log share of the stayed
    # runs on each box's barrier, and the log share left at the uniform state's Gaussian
    # (None: all there).
    barrier: tuple = ()
    g_barrier: tuple = ()
    log_w_barrier: tuple = ()
    log_barrier_share: jax.Array | None = None
    log_gaussian_share: jax.Array | None = None
    floor: bool = eqx.field(static=True, default=False)


def _per_channel(model, channels: Channels, fn, *per_channel_args):
    """[fn(line_i, *(a[i] for a in per_channel_args)) for each channel i]. Channels whose
    lines take the same code path (the same `invariant` flag) run as one computation
    vmapped over their boxes: with unequal walls or in a row the channels are traced once
    per path instead of once each (a row of 3 with one wall higher has three channels;
    each one's escape, drain and spin-down was a full copy in the program)."""
    out = [None] * len(channels.reps)
    for invariant in sorted(set(channels.invariant)):
        members = [i for i, flag in enumerate(channels.invariant) if flag == invariant]
        if len(members) == 1:
            i = members[0]
            out[i] = fn(channels.line(model, i), *(a[i] for a in per_channel_args))
            continue
        boxes = jnp.asarray([channels.reps[i] for i in members])
        stacked = [jax.tree.map(lambda *leaves: jnp.stack(leaves), *(a[i] for i in members))
                   for a in per_channel_args]
        batched = jax.vmap(lambda box, *args: fn(ReactionLine(model, box, invariant, channels.equal), *args))(
            boxes, *stacked)
        for k, i in enumerate(members):
            out[i] = jax.tree.map(lambda leaf: leaf[k], batched)
    return out


def run_law(model, channels: Channels, P, B, clustered_start, A_T, A_t_off, gamma, *,
            use_spin_down: bool = True, langer: bool = True, lattice: bool = True,
            linear_noise: bool = True, escape_drain: bool = False, kept_lag: bool = False,
            ghost_phase: bool = True, exit_drop: float | None = EXIT_DROP,
            barrier_nodes: bool = True, passage_blend: bool = True,
            passage_on_drain: bool = False) -> RunLaw:
    """The part of `run_log_likelihood` that does not depend on the counts (only on their
    total P): equilibria, escape laws, drains, spin-down, widths and outcome
    probabilities, as a `RunLaw`."""
    N = channels.n_boxes
    P = jnp.asarray(P, dtype=jnp.float64)
    S = A_T
    sizes = channels.orbit_sizes()
    # (Each channel's own line is built inside `_per_channel`; the first one also
    # serves the pair's closed forms and the uniform state's precision.)
    first_line = channels.line(model, 0)
    def channel_law(line):
        law = _channel_law(line, P, B, clustered_start, langer, ghost_phase, exit_drop, passage_blend)
        return passage_on_drain_law(model, line, law, B, S, clustered_start, P) if passage_on_drain else law

    laws = _per_channel(model, channels, channel_law)
    # Cumulative hazards at S, per box of each channel; a uniform start's channels compete.
    log_H = [law.log_cumulative_hazard(S) for law in laws]
    log_H_total = logsumexp(jnp.stack([jnp.log(float(m)) + h for m, h in zip(sizes, log_H)]))
    # The escape time of a uniform start that clustered through a channel has the total
    # hazard (taken with the channel's shape); a clustered start's is its own channel's.
    node_scales = [jnp.where(clustered_start, law.log_scale, jnp.log(S) - log_H_total / law.shape) for law in laws]
    if N == 2:
        return _pair_run_law(first_line, laws[0], P, B, clustered_start, S, log_H[0], node_scales[0], A_t_off,
                             gamma, use_spin_down)
    tiny = 1e-300
    parts = _per_channel(model, channels,
                         lambda line, law, scale: _channel_nodes(model, line, law, B, S, P, clustered_start, scale,
                                                                 A_t_off, gamma, use_spin_down, linear_noise,
                                                                 kept_lag, escape_drain, barrier_nodes),
                         laws, node_scales)
    precision = (lambda g: lattice_precision(soft_floor_curvature(g), P)) if lattice else (lambda g: g)  # noqa: E731
    counted = [part[0] for part in parts]
    gs = [precision(part[1]) for part in parts]
    log_ws = [part[2] for part in parts]
    returned = [part[3] for part in parts if part[3] is not None]
    stayed = [part[4] for part in parts if part[4] is not None]
    log_returned_uniform = [r[3] for r in returned]
    box_H = jnp.stack([log_H[channels.orbit[j]] for j in range(N)])
    exists = jnp.stack([laws[channels.orbit[j]].exists for j in range(N)])
    # Uniform start: it clustered in box j with the share of j's hazard over a barrier;
    # without one (near and above B_bif) the uniform state's instability picks the box.
    p_passed = -jnp.expm1(-jnp.exp(log_H_total))
    share = jnp.exp(box_H - log_H_total)
    if langer:
        w = jnp.mean(jnp.stack([laws[channels.orbit[j]].barrier_weight for j in range(N)]))
        share = w * share + (1 - w) * instability_shares(channels, P)
    p_box = jnp.where(exists, p_passed * share, 0.0)
    # (Its survival as exp(-H), not 1 - p: accurate when nearly every run clustered.)
    p_stayed = jnp.exp(-jnp.exp(log_H_total)) + p_passed * jnp.sum(jnp.where(exists, 0.0, share))
    # Clustered start in box j: it stayed (and drained) or escaped back to the uniform state.
    H = jnp.exp(box_H)
    log_barrier_share = log_gaussian_share = None
    if stayed:
        # A uniform start that stayed, on box j's barrier; the boxes' shares softly capped
        # (their sum at most ~MAX_BARRIER_SHARE), the rest at the uniform state's Gaussian.
        log_barrier_share = jnp.stack([stayed[channels.orbit[j]][3] for j in range(N)])
        over = logsumexp(log_barrier_share) - jnp.log(MAX_BARRIER_SHARE)
        log_barrier_share = log_barrier_share - 0.1 * jax.nn.softplus(over / 0.1)
        log_gaussian_share = jnp.log1p(-jnp.exp(logsumexp(log_barrier_share)))
    return RunLaw(
        B=jnp.asarray(B), clustered_start=jnp.asarray(clustered_start),
        log_p_uniform=jnp.log(jnp.maximum(p_stayed, tiny)), log_p_box=jnp.log(jnp.maximum(p_box, tiny)),
        log_p_escaped=jnp.log(jnp.maximum(-jnp.expm1(-H), tiny)), log_p_kept=jnp.log(jnp.maximum(jnp.exp(-H), tiny)),
        counted=tuple(counted), g=tuple(gs), log_w=tuple(log_ws),
        uniform_precision=uniform_precision(first_line, channels, B, A_t_off, gamma, use_spin_down),
        returned=tuple(r[0] for r in returned), g_returned=tuple(precision(r[1]) for r in returned),
        log_w_returned=tuple(r[2] for r in returned),
        log_returned_uniform=(jnp.stack(log_returned_uniform) if escape_drain else jnp.zeros(len(channels.reps))),
        x_well=jnp.asarray(0.0), log_Z=jnp.asarray(0.0),
        barrier=tuple(b[0] for b in stayed), g_barrier=tuple(precision(b[1]) for b in stayed),
        log_w_barrier=tuple(b[2] for b in stayed), log_barrier_share=log_barrier_share,
        log_gaussian_share=log_gaussian_share, floor=not lattice)


def _log_node_mixture(seen, nodes, g, log_w, floor):
    """log of the mixture over nodes of `log_counts_gaussian(seen, node, g)` with log weights."""
    return logsumexp(log_w + jax.vmap(lambda n, gk: log_counts_gaussian(seen, n, gk, floor=floor))(nodes, g))


def log_counts_under(law: RunLaw, model, channels: Channels, counts, start_box):
    """log p(counts | the run's conditions), from `run_law`'s law; `start_box` as in
    `run_log_likelihood`."""
    N = channels.n_boxes
    P = jnp.sum(counts).astype(jnp.float64)
    counts = counts.astype(jnp.float64)
    if N == 2:
        return _pair_log_counts(law, channels.line(model, 0), counts, P, start_box)
    log_cluster = []
    for j in range(N):
        c = channels.orbit[j]
        seen = counts[np.asarray(channels.to_rep[j])]
        log_cluster.append(_log_node_mixture(seen, law.counted[c], law.g[c], law.log_w[c], law.floor))
    log_cluster = jnp.stack(log_cluster)
    log_uniform = log_counts_gaussian_tangent(counts, jnp.full((N,), 1.0 / N), law.uniform_precision)
    log_stayed = log_uniform
    if law.log_barrier_share is not None:
        # A uniform start that stayed: at the uniform state's Gaussian, or on one of the N
        # boxes' barriers (`barrier_occupation`).
        on_barrier = []
        for j in range(N):
            c = channels.orbit[j]
            seen = counts[np.asarray(channels.to_rep[j])]
            on_barrier.append(law.log_barrier_share[j] + _log_node_mixture(
                seen, law.barrier[c], law.g_barrier[c], law.log_w_barrier[c], law.floor))
        log_stayed = logsumexp(jnp.concatenate([(law.log_gaussian_share + log_uniform)[None],
                                                jnp.stack(on_barrier)]))
    from_uniform = logsumexp(jnp.concatenate([law.log_p_uniform[None] + log_stayed, law.log_p_box + log_cluster]))
    # An escaped clustered start: on its way back (`_return_fresh_nodes`), or at the uniform state.
    log_escaped = []
    for j in range(N):
        c = channels.orbit[j]
        log_at_uniform = law.log_returned_uniform[c] + log_uniform
        if law.returned:
            seen = counts[np.asarray(channels.to_rep[j])]
            log_on_way = _log_node_mixture(seen, law.returned[c], law.g_returned[c], law.log_w_returned[c],
                                           law.floor)
            log_at_uniform = jnp.logaddexp(log_at_uniform, log_on_way)
        log_escaped.append(log_at_uniform)
    per_start = jnp.logaddexp(law.log_p_escaped + jnp.stack(log_escaped), law.log_p_kept + log_cluster)
    from_cluster = logsumexp(per_start + _start_box_log_weights(start_box, N))
    return jnp.where(law.clustered_start, from_cluster, from_uniform)


def clustered_start_fullest_box(law: RunLaw, channels: Channels, edges):
    r"""The law's distribution of the fullest box's fraction for a clustered start in box
    1 (N >= 3), as probabilities of the bins between `edges` (increasing): kept runs over
    their nodes, escaped ones on their way back (`escape_drain`) or at the uniform
    state. Compares with a histogram of exact runs' counts
    (experiments/check_clustered_transit.py). Bin probabilities by node weight, each
    node's mean state placed in its bin (widths ignored)."""
    box = channels.orbit[0]
    edges = jnp.asarray(edges)
    bins = edges.shape[0] - 1
    bin_of = lambda x: jnp.clip(jnp.searchsorted(edges, x, side="right") - 1, 0, bins - 1)  # noqa: E731
    add = lambda hist, x, w: hist + jax.ops.segment_sum(w, bin_of(x), num_segments=bins)  # noqa: E731
    p_kept, p_escaped = jnp.exp(law.log_p_kept[0]), jnp.exp(law.log_p_escaped[0])
    hist = add(jnp.zeros(bins), jnp.max(law.counted[box], axis=1), p_kept * jnp.exp(law.log_w[box]))
    near = jnp.exp(law.log_returned_uniform[box]) if law.returned else 1.0
    hist = add(hist, jnp.full((1,), 1.0 / channels.n_boxes), jnp.reshape(p_escaped * near, (1,)))
    if law.returned:
        hist = add(hist, jnp.max(law.returned[box], axis=1), p_escaped * jnp.exp(law.log_w_returned[box]))
    return hist


INSTABILITY_SAMPLES = 4096


def instability_shares(channels: Channels, P):
    r"""Which box a run leaving an unstable uniform state clusters in: the probability that
    box j is the highest when the growing fluctuation reaches the nonlinear scale.

    Linear noise around $n = 1/N$ past $B_\mathrm{bif}$: the Laplacian mode m (eigenvalue
    $\lambda_m$) grows at $-\lambda_m F'(1/N)$ from noise of intensity $\propto\lambda_m$,
    so all modes start with the same spread and mode m's amplitude relative to the fastest
    one's is $a^{\lambda_m/\lambda_\max - 1}$ once the fastest has grown by the factor
    $a = \sqrt P$ (from the count noise, ~$1/\sqrt P$, to the nonlinear scale ~1). With
    equal walls this does not depend on B or on the flux law. A two-high direction (the
    row's ends, the 4-ring's opposite boxes) splits by the slower modes, as the flow does
    afterwards. Fixed normal samples (INSTABILITY_SAMPLES, seed 0), so the result is a
    deterministic function of P. (Unequal walls: the unit-weight Laplacian's modes, an
    approximation.)"""
    N = channels.n_boxes
    rates = np.asarray(channels.mode_rates)
    modes = np.asarray(channels.modes)  # rows: tangent-basis eigenvectors
    xi = np.random.default_rng(0).standard_normal((INSTABILITY_SAMPLES // 2, N - 1))
    log_a = 0.5 * jnp.log(P)
    sigma = jnp.exp(log_a * (jnp.asarray(rates) / rates.max() - 1.0))
    Q = jnp.asarray(tangent_basis(N))
    xi = np.concatenate([xi, -xi])  # antithetic pairs: the law is symmetric under z -> -z
    n = (jnp.asarray(xi) * sigma) @ jnp.asarray(modes) @ Q.T  # (samples, N) box deviations
    shares = jnp.mean(jax.nn.one_hot(jnp.argmax(n, axis=1), N), axis=0)
    # Boxes related by the wall graph's symmetry have equal shares: average each orbit
    # (removes the sampling noise between them).
    orbit = np.asarray(channels.orbit)
    member = jnp.asarray((orbit[:, None] == orbit[None, :]) / np.bincount(orbit)[orbit][:, None])
    return member @ shares


def _start_box_log_weights(start_box, N):
    """log P(start box = j): the given box, or 1/N each when unknown (start_box < 0)."""
    j = jnp.arange(N)
    return jnp.where(start_box < 0, -jnp.log(float(N)), jnp.where(j == start_box, 0.0, -jnp.inf))


def uniform_precision(line, channels: Channels, B, A_t_off, gamma, use_spin_down):
    r"""Precision (tangent basis, units of 1/fraction) of the counts of a run at the uniform
    state. Equal walls: $G''(1/N)$ (floored near $B_\mathrm{bif}$) in every direction, each
    relaxation mode of the wall graph then widened by the spin-down at its own rate
    (`uniform_spin_down_variance` with the mode's Laplacian eigenvalue). Unequal walls:
    the linear-noise covariance of the full model (`unequal_walls_uniform_precision`)."""
    N = channels.n_boxes
    if not channels.equal:
        return unequal_walls_uniform_precision(line.model, B, A_t_off, gamma, use_spin_down)
    g_u = soft_floor_curvature(curvature(line, jnp.asarray(1.0 / N), B))
    if not use_spin_down:
        return g_u * jnp.eye(N - 1)
    rates = sorted(set(round(r, 12) for r in channels.mode_rates))
    V = {r: uniform_spin_down_variance(line, 1.0 / g_u, B, A_t_off, gamma, mode_rate=r) for r in rates}
    modes = np.asarray(channels.modes)
    return sum(np.outer(q, q) / V[round(r, 12)] for r, q in zip(channels.mode_rates, modes))


def unequal_walls_uniform_precision(model, B, A_t_off, gamma, use_spin_down):
    r"""Precision (tangent basis, units of 1/fraction) of the counts at the uniform state
    with any wall factors: the inverse of the linear-noise covariance Σ (Cov(n) = Σ/P).

    At rest Σ solves $J Σ + Σ J + D = 0$ on the tangent space, with the Jacobian
    $J = -\sum_w F'_w\, a_w a_w^\top$ and the noise $D = \sum_w 2F_w\, a_w a_w^\top$
    ($a_w = Q^\top(e_i - e_j)$ for wall w = (i, j), $F_w$, $F'_w$ at n = 1/N and the wall's
    own $c_w B$). Each wall has its own stiffness $g_w = F'_w/F_w$, so the mode across a
    higher wall is softer and loses its stiffness first (a row of 3 with one wall 20%
    higher: at B = 1/1.2, where the full model's uniform state goes unstable); the product
    form's single $G''(1/N)$ holds only with equal walls, where this reduces to it
    ($Σ = I/g$). Near that instability each $g_w$ is floored like $G''$
    (`soft_floor_curvature`), i.e. $F'_w \to \hat g_w F_w$. With the spin-down, Σ then
    follows $\dot Σ = J Σ + Σ J^\top + D$ through the stop, B(t) = B e^u with
    $dt = (A t_\mathrm{off}/\gamma) e^{-u/\gamma} du$ on the grid of
    `uniform_spin_down_variance` (unfloored J: past the instability the spread grows),
    each step exact for its midpoint coefficients (`linear_noise_step`). With equal walls
    the two paths agree (tested)."""
    N = model.n_boxes
    Q = jnp.asarray(tangent_basis(N))
    uniform = jnp.full((N,), 1.0 / N)
    incidence = jnp.asarray(model.topology.incidence)
    F_w, _ = model.wall_fluxes(uniform, B)  # each wall's F(1/N; c_w B), both ways alike
    B_wall = B * model.topology.wall_factors
    g_w = soft_floor_curvature(model.flux.log_derivative(jnp.full(B_wall.shape, 1.0 / N), B_wall, N))
    J = Q.T @ (-(incidence * (g_w * F_w)) @ incidence.T) @ Q
    D = Q.T @ noise_matrix(model, uniform, B) @ Q
    k = N - 1
    eye = jnp.eye(k)
    lyapunov = jnp.kron(eye, J) + jnp.kron(J, eye)  # vec(JΣ + ΣJ), J symmetric
    # (k² unknowns, at most 49: a dense solve, not the unrolled small Cholesky.)
    sigma = jnp.linalg.solve(-lyapunov, D.reshape(-1)).reshape(k, k)
    sigma = 0.5 * (sigma + sigma.T)
    if use_spin_down:
        scale = jnp.minimum(A_t_off, MAX_SPIN_DOWN) / gamma
        du = SPIN_DOWN_LOG_RANGE / UNIFORM_SPIN_DOWN_STEPS
        u = (jnp.arange(UNIFORM_SPIN_DOWN_STEPS) + 0.5) * du

        def step(S, u_k):
            B_k = B * jnp.exp(u_k)
            J_k = Q.T @ jax.jacfwd(model.vector_field)(uniform, B_k) @ Q
            D_k = Q.T @ noise_matrix(model, uniform, B_k) @ Q
            return linear_noise_step(S, J_k, D_k, scale * jnp.exp(-u_k / gamma) * du), None

        sigma, _ = jax.lax.scan(step, sigma, u)
    return solve_spd_small(sigma, eye)


def _pair_run_law(line, law, P, B, clustered_start, S, log_H, node_log_scale, A_t_off, gamma, use_spin_down):
    """N = 2: the pieces of the exact product-form law of the pair around its states (see
    `pair_uniform_spread`, `pair_cluster_log_density`) that do not depend on the counts."""
    x_nodes, log_w = _fresh_line_nodes(line, law, B, S, clustered_start, node_log_scale)
    H = jnp.exp(log_H)  # per box; the uniform start's total is twice that
    p_cluster = jnp.where(clustered_start, jnp.exp(-H), jnp.where(law.exists, -jnp.expm1(-2 * H), 0.0))
    x_fresh = x_nodes
    width_change = jnp.ones_like(x_nodes)
    if use_spin_down:
        x_counted = x_nodes - _anchor_shifts(lambda x: x - spin_down(line, x, B, A_t_off, gamma), [x_nodes])[0]
        width_change = jnp.sqrt(jnp.maximum(x_counted, MIN_FRACTION) / jnp.maximum(x_nodes, MIN_FRACTION))
        x_nodes = x_counted
    V0 = pair_uniform_spread(line, B, P)
    g_uniform = 1.0 / V0
    if use_spin_down:
        # The uniform state spreads while B(t) passes B_bif during the stop.
        g_uniform = 1.0 / uniform_spin_down_variance(line, V0, B, A_t_off, gamma)
    log_Z = pair_well_log_normaliser(line, B, P)
    # Within the pitchfork's critical window, |B - B_bif| ~ B_bif / sqrt(P) (where the
    # quartic term of the law matters as much as the quadratic), "uniform" and
    # "clustered" are one state: the switch to the clustered reading is phased in smoothly.
    z = jnp.maximum(B / line.B_bif() - 1.0, 0.0) * jnp.sqrt(P)
    p_cluster = p_cluster * -jnp.expm1(-(z**2))
    # Below B_bif the pair has no clustered state (and p_cluster = 0): x_c is then the
    # "bottleneck" of a flow with none, which can be anywhere; use the uniform state.
    x_well = jnp.where(law.exists, jnp.clip(law.x_c, MIN_FRACTION, 0.5), 0.5)
    g_c = soft_floor_curvature(curvature(line, x_well, B))
    widths = jnp.sqrt(g_c / soft_floor_curvature(curvature(line, x_fresh, B))) * width_change
    tiny = 1e-300
    log_p = jnp.stack([jnp.log(jnp.maximum(1 - p_cluster, tiny)), jnp.log(jnp.maximum(p_cluster, tiny))])
    nothing = jnp.zeros(2)
    return RunLaw(B=jnp.asarray(B), clustered_start=jnp.asarray(clustered_start), log_p_uniform=log_p[0],
                  log_p_box=log_p, log_p_escaped=nothing, log_p_kept=nothing, counted=(x_nodes,), g=(widths,),
                  log_w=(log_w,), uniform_precision=1.0 / jnp.sqrt(V0 * g_uniform), returned=(), g_returned=(),
                  log_w_returned=(), log_returned_uniform=jnp.zeros(1), x_well=x_well, log_Z=log_Z)


def _pair_log_counts(law: RunLaw, line, counts, P, start_box):
    """N = 2: log density of the counts under `_pair_run_law`'s law."""
    B, log_Z, log_w = law.B, law.log_Z, law.log_w[0]
    x_nodes, widths = law.counted[0], law.g[0]
    # The pair's exact law at the uniform state (flat-topped near the pitchfork), widened by
    # the spin-down (width sqrt(V / V0)); the same law as the clustered component's as
    # x_c -> 1/2, so the two agree where the pitchfork makes them one state.
    log_uniform = pair_cluster_log_density(line, counts, B, jnp.asarray(0.5), jnp.full((1,), 0.5),
                                           law.uniform_precision[None], log_Z)[0]

    def cluster_in(box):
        return logsumexp(log_w + pair_cluster_log_density(line, counts, B, law.x_well, x_nodes, widths, log_Z, box))

    known = jnp.logaddexp(cluster_in(0) + jnp.log(jnp.where(start_box == 0, 1.0, 1e-300)),
                          cluster_in(1) + jnp.log(jnp.where(start_box == 1, 1.0, 1e-300)))
    mixed = logsumexp(log_w + pair_cluster_log_density(line, counts, B, law.x_well, x_nodes, widths, log_Z))
    log_cluster = jnp.where(law.clustered_start & (start_box >= 0), known, mixed)
    return logsumexp(jnp.stack([law.log_p_box[0] + log_uniform, law.log_p_box[1] + log_cluster]))
