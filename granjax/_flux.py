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

from ._checks import as_float64


class AbstractFlux(eqx.Module):
    """Base class for flux laws `F(n; B, N)`, elementwise in `n`."""

    def __call__(self, n, B, N: int):
        raise NotImplementedError


def _positive_part_power(n, p):
    # n**p for n > 0 and 0 for n <= 0, with finite values *and* gradients at n = 0 for any
    # p > 0 (the double-where trick: the discarded branch never sees log(0)).
    positive = n > 0
    safe = jnp.where(positive, n, 1.0)
    return jnp.where(positive, jnp.exp(p * jnp.log(safe)), 0.0)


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
            if not isinstance(value, jax.core.Tracer) and not bool(jnp.all(value > 0)):
                raise ValueError(f"`PowerFlux({name}=...)` must be > 0, got {name}={value}.")

    def __call__(self, n, B, N: int):
        return self.A * _positive_part_power(n, self.alpha) * jnp.exp(
            -(N**2) * B * _positive_part_power(n, self.beta)
        )


def flux_derivative(law, n, B, N: int):
    """dF/dn elementwise, by forward-mode AD (the law is elementwise in n)."""
    n = jnp.asarray(n)
    return jax.jvp(lambda x: law(x, B, N), (n,), (jnp.ones_like(n),))[1]
