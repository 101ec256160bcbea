"""Transient saddle states (N = 3): dwell times against the linearisation and an analytic case."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj


RING = gj.GranularModel(gj.Topology.cyclic(3))

transient_jit = eqx.filter_jit(gj.phase_plane.saddle_transient)


def near_uniform(eta):
    # One box slightly emptied (along the symmetry line towards the two-high saddle) and
    # a transverse offset eta that decides when the saddle is left.
    return (jnp.full(3, 1 / 3) + 1e-3 * jnp.array([-2.0, 1.0, 1.0]) / np.sqrt(6)
            + eta * jnp.array([0.0, 1.0, -1.0]) / np.sqrt(2))


@pytest.mark.slow
def test_dwell_time_grows_like_log_offset_over_unstable_eigenvalue():
    # Linearisation at the saddle: time to leave grows by ln(10)/lambda_u per decade of
    # smaller transverse offset; lambda_u from `stability`, here checked against numpy.
    B = 5.0
    ts = jnp.concatenate([jnp.zeros(1), jnp.logspace(-2, 10, 3000)])
    out = [transient_jit(RING, B, near_uniform(eta), ts) for eta in (1e-6, 1e-7)]
    assert all(bool(o.ok) for o in out)
    saddle = np.asarray(out[0].saddles)[np.asarray(out[0].saddle_valid)][0]
    J = np.asarray(jax.jacfwd(RING.vector_field)(jnp.asarray(saddle), B))
    Q = gj.model.tangent_basis(3)
    lam = np.max(np.linalg.eigvals(Q.T @ J @ Q).real)
    np.testing.assert_allclose(float(out[0].unstable_eigenvalue), lam, rtol=1e-9)
    growth = float(out[1].dwell - out[0].dwell)
    np.testing.assert_allclose(growth, np.log(10) / lam, rtol=0.03)
    # Frozen: the saddle (two boxes half full, one empty) holds for > 10^4 time units, and
    # the system ends in a single peak.
    assert float(out[0].dwell) > 1e4 and saddle.max() > 0.49
    assert float(jnp.max(out[0].ys[-1])) > 0.99


def test_dwell_time_analytic():
    ts = jnp.linspace(0.0, 10.0, 10001)
    np.testing.assert_allclose(gj.phase_plane.dwell_time(ts, jnp.abs(ts - 5.0), 1.0), 2.0, atol=2e-3)
    np.testing.assert_allclose(jax.jit(gj.phase_plane.dwell_time)(ts, jnp.abs(ts - 5.0), 1.0), 2.0, atol=2e-3)
