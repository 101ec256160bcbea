"""What the README promises about gradients, and clear refusals where it does not hold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from helpers import central_difference


MODEL = gj.GranularModel(gj.Topology.cyclic(3))


def test_settle_refuses_a_derivative_with_a_pointer_to_equilibrium():
    n0 = jnp.array([0.6, 0.25, 0.15])
    with pytest.raises(ValueError, match=r"settle is not differentiable .* `equilibrium\(model, B, final\)`"):
        jax.grad(lambda b: gj.settle(MODEL, b, n0).final[0])(0.9)
    with pytest.raises(ValueError, match="settle_many is not differentiable"):
        jax.grad(lambda b: gj.dynamics.settle_many(MODEL, jnp.full(2, b), jnp.stack([n0, n0])).final[0, 0])(0.9)


def test_sweep_refuses_tracing():
    with pytest.raises(TypeError, match="`sweep` is a host-side driver"):
        jax.grad(lambda b: gj.sweep(MODEL, jnp.atleast_1d(b), MODEL.uniform_state()).final[0, 0])(0.9)


# (12 s, mostly compiling settle; the implicit B-gradient itself is also checked in
# tests/dynamics/test_equilibria.py, in the default suite.)
@pytest.mark.slow(seconds=15)
def test_the_documented_route_differentiates_a_settled_state():
    # settle (not differentiable) then equilibrium at its end state (implicit gradient),
    # against central differences of the whole route.
    n0 = jnp.array([0.6, 0.25, 0.15])
    final = gj.settle(MODEL, 0.9, n0).final
    g = jax.grad(lambda b: gj.equilibrium(MODEL, b, final).n[1])(0.9)
    fd = central_difference(lambda b: float(gj.equilibrium(MODEL, b, final).n[1]), 0.9, rel_step=1e-6)
    np.testing.assert_allclose(g, fd, rtol=1e-6)
