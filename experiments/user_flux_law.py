"""Example user flux laws for `granjax fit --flux experiments/user_flux_law.py:SoftWall`.

A user's law is an `equinox.Module` subclass of `granjax.AbstractFlux` with a
`__call__(n, B, N)` elementwise in the box fractions n; its scalar float fields are the
parameters `granjax fit` can calibrate (their values are the start point). It needs no
closed forms: the fit gets F'/F, the quasi-potential G = ∫ ln F and the uniform state's
instability point from `__call__` by autodiff and quadrature.
"""

import jax
import jax.numpy as jnp

import granjax as gj


class SoftWall(gj.AbstractFlux):
    r"""$F(n) = n^2 \exp\!\big(-N^2 B\, n^2/(1 + c\,n)\big)$: Eggers' flux with the
    dense-box cut-off softened (c > 0) or sharpened (c < 0); c = 0 is seed eq. (1)."""

    c: jax.Array = 0.0

    def __call__(self, n, B, N):
        n = jnp.where(n > 0, n, 0.0)
        return n**2 * jnp.exp(-(N**2) * B * n**2 / (1 + self.c * n))


class ScaledEggers(gj.AbstractFlux):
    r"""$F(n) = n^2 \exp(-N^2 s B n^2)$: a deliberately redundant law, s only rescales B,
    so s and kappa cannot both be fitted (the fit must report them non-identifiable)."""

    s: jax.Array = 1.0

    def __call__(self, n, B, N):
        n = jnp.where(n > 0, n, 0.0)
        return n**2 * jnp.exp(-(N**2) * self.s * B * n**2)
