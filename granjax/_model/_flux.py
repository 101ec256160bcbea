"""Flux laws: the rate at which the fraction n leaves a box over one wall.

A flux law is any callable `law(n, B, N) -> F` acting elementwise on the box
fractions `n` (float64 array), with `B` the shaking parameter of seed eq. (2)
(broadcast against `n`; per-wall factors multiply it) and `N` the number of boxes
(a Python int). Laws that are `equinox.Module`s carry their parameters as pytree
leaves, so `jax.grad` flows to them through every granjax solver.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import as_float64, bisect, newton_polish


# Gauss–Legendre nodes on [0, 1] for `AbstractFlux.log_integral`: its integrand is smooth
# (analytic for the usual laws), so 32 nodes give it to rounding.
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(32)
# ... in s = t^2 (ds = 2t dt), which smooths a power x^beta of the law at x = 0 to t^(2 beta + 1).
_GL_NODES, _GL_WEIGHTS = (0.5 * (_GL_NODES + 1)) ** 2, (0.5 * (_GL_NODES + 1)) * _GL_WEIGHTS
# Below this fraction a box counts as empty in `log_integral` (its G is ~ -1e-28). Not
# smaller: the derivatives of F'/F = (ln F)' with respect to the law's parameters divide
# by F^2, which underflows for F below ~1e-154.
_EMPTY = 1e-30


class AbstractFlux(eqx.Module):
    r"""Base class for flux laws `F(n; B, N)`, elementwise in `n`.

    A subclass defines `__call__`. The calibration (`granjax.fit`) also uses three derived
    quantities, computed here generically from `__call__` by autodiff and quadrature;
    a law with closed forms may override them for speed (`PowerFlux` does):

    - `log_derivative`: $F'(n)/F(n)$, the stiffness $G''$ of the product-form law;
    - `log_integral`: $G(n) = \int_0^n \ln F(x)\,dx$, its quasi-potential per box;
    - `uniform_instability_B`: the B where $F'(1/N) = 0$ (the uniform state's loss of
      stability with equal walls).
    """

    def __call__(self, n, B, N: int):
        raise NotImplementedError

    def log_derivative(self, n, B, N: int):
        r"""$d\ln F/dn = F'(n)/F(n)$, elementwise (forward-mode AD of ln F)."""
        n = jnp.asarray(n, dtype=jnp.float64)
        return jax.jvp(lambda x: jnp.log(self(x, B, N)), (n,), (jnp.ones_like(n),))[1]

    def log_integral(self, n, B, N: int):
        r"""$G(n) = \int_0^n \ln F(x)\,dx$, elementwise, by parts:
        $G(n) = n\ln F(n) - n\int_0^1 \psi(n s)\,ds$ with $\psi(x) = x\,F'(x)/F(x)$.

        The boundary term $x \ln F(x)$ vanishes at 0 for any law with $F \sim x^a$, and
        $\psi$ is smooth there ($\psi(0) = a$), where $\ln F$ itself is singular: 32-node
        Gauss–Legendre in $s = t^2$. Fractions below 1e-30 count as empty (G ~ 0)."""
        n = jnp.maximum(jnp.asarray(n, dtype=jnp.float64), _EMPTY)
        B = jnp.asarray(B, dtype=jnp.float64)
        B_nodes = B[..., None] if B.ndim else B
        x = n[..., None] * jnp.asarray(_GL_NODES)
        # Nodes where F < 1e-140 (a steep law very near 0) are left out, psi = 0 there: the
        # derivatives of F'/F divide by F^2, which would underflow, and those nodes move G
        # by < n * (their weight) * psi(0), negligible where they occur. Double where: the
        # left-out nodes are evaluated at a harmless point, so no NaN reaches a gradient.
        kept = jax.lax.stop_gradient(self(x, B_nodes, N)) > 1e-140
        x_kept = jnp.where(kept, x, 0.5 / N)
        psi = jnp.where(kept, x_kept * self.log_derivative(x_kept, B_nodes, N), 0.0)
        return n * jnp.log(self(n, B, N)) - n * jnp.sum(psi * jnp.asarray(_GL_WEIGHTS), axis=-1)

    def uniform_instability_B(self, N: int):
        r"""The B at which the uniform state $n = 1/N$ loses stability with equal walls,
        where $F'(1/N) = 0$: bisection in ln B on [-20, 5] for the sign change of
        $F'/F$ (positive for weak B, negative for strong; a non-finite value, where F
        underflows, counts as strong), then one Newton step so that its derivatives
        follow the implicit function theorem. NaN if F'/F does not change sign in that
        range (such a law has no clustering transition there)."""
        n = jnp.asarray(1.0 / N)
        slope = lambda log_B: self.log_derivative(n, jnp.exp(log_B), N)  # noqa: E731
        lo, hi = jnp.asarray(-20.0), jnp.asarray(5.0)
        ok = (slope(lo) > 0) & ~(slope(hi) > 0)

        root = newton_polish(slope, bisect(lambda m: slope(m) > 0, lo, hi, 80))
        return jnp.where(ok, jnp.exp(root), jnp.nan)


def _same_law(law, cls) -> bool:
    """True when `law` computes F with `cls`'s own __call__ (so `cls`'s closed forms apply)."""
    return type(law).__call__ is cls.__call__


def _log_of_positive(n):
    # (n > 0, log n there and 0 elsewhere), with finite values *and* gradients at n <= 0
    # (the double-where trick: the discarded branch never sees log(0)).
    positive = n > 0
    return positive, jnp.log(jnp.where(positive, n, 1.0))


class EggersFlux(AbstractFlux):
    r"""Eggers' flux, seed eq. (1):  $F(n) = A\,n^2\,e^{-N^2 B n^2}$.

    One-humped, with its maximum at $n = 1/(N\sqrt{B})$; at the uniform state $n = 1/N$
    the exponent is $-B$ for every N, so the uniform state loses stability at B = 1.
    Fractions $n \le 0$ carry no flux (keeps the simplex invariant).

    **Arguments:** `A` — the absolute rate (sets the time unit; default 1).
    """

    A: jax.Array = eqx.field(converter=lambda a: as_float64("EggersFlux", "A", a), default=1.0)

    def __call__(self, n, B, N: int):
        n2 = jnp.where(n > 0, n, 0.0) ** 2
        return self.A * n2 * jnp.exp(-(N**2) * B * n2)

    # The closed forms hold for this class's own __call__: a subclass that changes the law
    # gets the generic versions (`_same_law`).
    def log_derivative(self, n, B, N: int):
        if not _same_law(self, EggersFlux):
            return super().log_derivative(n, B, N)
        return 2.0 / n - 2 * N**2 * B * n

    def log_integral(self, n, B, N: int):
        if not _same_law(self, EggersFlux):
            return super().log_integral(n, B, N)
        n = jnp.maximum(n, 1e-300)
        return 2 * (n * jnp.log(n) - n) - N**2 * B * n**3 / 3 + n * jnp.log(self.A)

    def uniform_instability_B(self, N: int):
        if not _same_law(self, EggersFlux):
            return super().uniform_instability_B(N)
        return jnp.asarray(1.0)


class PowerFlux(AbstractFlux):
    r"""The calibratable family  $F(n) = A\,n^\alpha\,e^{-N^2 B n^\beta}$  (Eggers at α = β = 2).

    Safe at n = 0 for any α, β > 0: value 0 and finite gradients (with respect to n the
    one-sided derivative is used; it is 0 for α > 1). Equilibria depend on B only through
    B/α, since $F = A\,(n\,e^{-N^2 (B/\alpha) n^\beta})^\alpha$.
    """

    A: jax.Array = eqx.field(converter=lambda a: as_float64("PowerFlux", "A", a), default=1.0)
    alpha: jax.Array = eqx.field(
        converter=lambda a: as_float64("PowerFlux", "alpha", a), default=2.0
    )
    beta: jax.Array = eqx.field(converter=lambda b: as_float64("PowerFlux", "beta", b), default=2.0)

    def __check_init__(self):
        for name in ("alpha", "beta"):
            value = getattr(self, name)
            if not isinstance(value, jax.core.Tracer) and not np.all(np.asarray(value) > 0):
                raise ValueError(f"`PowerFlux({name}=...)` must be > 0, got {name}={value}.")

    def __call__(self, n, B, N: int):
        # One logarithm for both powers, one exponential for the product: F is inside
        # every derivative the likelihood takes, and this form halves its operations
        # (and their share of the compile time); equal to rounding to
        # A n^alpha exp(-N^2 B n^beta).
        positive, log_n = _log_of_positive(n)
        return jnp.where(positive,
                         self.A * jnp.exp(self.alpha * log_n - (N**2) * B * jnp.exp(self.beta * log_n)), 0.0)

    def log_derivative(self, n, B, N: int):
        r"""$\alpha/n - N^2 B \beta n^{\beta-1}$."""
        if not _same_law(self, PowerFlux):
            return super().log_derivative(n, B, N)
        return self.alpha / n - N**2 * B * self.beta * n ** (self.beta - 1)

    def log_integral(self, n, B, N: int):
        r"""$\alpha(n\ln n - n) - N^2 B\, n^{\beta+1}/(\beta+1) + n\ln A$."""
        if not _same_law(self, PowerFlux):
            return super().log_integral(n, B, N)
        n = jnp.maximum(n, 1e-300)
        return (self.alpha * (n * jnp.log(n) - n) - N**2 * B * n ** (self.beta + 1) / (self.beta + 1)
                + n * jnp.log(self.A))

    def uniform_instability_B(self, N: int):
        r"""$\alpha N^{\beta-2}/\beta$."""
        if not _same_law(self, PowerFlux):
            return super().uniform_instability_B(N)
        return self.alpha * N ** (self.beta - 2) / self.beta


def flux_derivative(law, n, B, N: int):
    """dF/dn elementwise, by forward-mode AD (the law is elementwise in n)."""
    n = jnp.asarray(n)
    return jax.jvp(lambda x: law(x, B, N), (n,), (jnp.ones_like(n),))[1]
