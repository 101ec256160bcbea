import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from helpers import eggers_np


@pytest.mark.parametrize("N", [2, 3, 5])
@pytest.mark.parametrize("B", [0.5, 1.0, 2.3])
def test_eggers_values_and_maximum(N, B):
    law = gj.EggersFlux(A=1.7)
    n = jnp.linspace(0.0, 1.0, 2001)
    np.testing.assert_allclose(law(n, B, N), eggers_np(n, B, N, A=1.7), rtol=1e-14, atol=1e-300)
    # Seed: maximum at n = 1/(N sqrt(B)); dF/dn vanishes there and changes sign.
    n_max = 1.0 / (N * np.sqrt(B))
    dF = jax.grad(lambda x: law(x, B, N))
    assert abs(float(dF(n_max))) < 1e-14
    assert float(dF(0.9 * n_max)) > 0 > float(dF(1.1 * n_max))


def test_power_family_reduces_to_eggers_and_matches_formula():
    n = jnp.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(gj.PowerFlux(A=1.0, alpha=2.0, beta=2.0)(n, 0.8, 3),
                               gj.EggersFlux()(n, 0.8, 3), rtol=1e-14)
    law = gj.PowerFlux(A=0.5, alpha=1.7, beta=2.4)
    ref = 0.5 * np.asarray(n) ** 1.7 * np.exp(-9 * 0.8 * np.asarray(n) ** 2.4)
    np.testing.assert_allclose(law(n, 0.8, 3), ref, rtol=1e-13)


@pytest.mark.parametrize("alpha", [0.5, 1.0, 1.5, 2.0, 3.3])
def test_power_flux_safe_at_zero(alpha):
    def F(n, a, b):
        return gj.PowerFlux(alpha=a, beta=b)(n, 0.9, 3)

    assert float(F(0.0, alpha, 1.3)) == 0.0
    grads = jax.grad(F, argnums=(0, 1, 2))(0.0, alpha, 1.3)
    assert all(np.isfinite(float(g)) for g in grads)
    # d/dalpha and d/dbeta of n^alpha exp(...) vanish at n = 0 (n^alpha log n -> 0).
    assert float(grads[1]) == 0.0 and float(grads[2]) == 0.0


def test_flux_derivative_matches_analytic():
    n = jnp.linspace(0.01, 0.99, 50)
    B, N = 0.7, 3
    ref = 2 * n * np.exp(-(N**2) * B * n**2) * (1 - (N**2) * B * n**2)
    np.testing.assert_allclose(gj.model.flux_derivative(gj.EggersFlux(), n, B, N), ref, rtol=1e-12)


def test_power_flux_rejects_non_positive_exponents():
    with pytest.raises(ValueError, match=r"PowerFlux\(alpha=...\)` must be > 0, got alpha=-1"):
        gj.PowerFlux(alpha=-1.0)


def test_float32_parameters_refused():
    with pytest.raises(TypeError, match="EggersFlux\\(A=...\\)` has dtype float32"):
        gj.EggersFlux(A=np.float32(1.0))
