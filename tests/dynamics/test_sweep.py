import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from test_equilibria import depleted_fraction_on_symmetry_line


@pytest.fixture(scope="module")
def three_cyclic():
    return gj.GranularModel(gj.Topology.cyclic(3))


@pytest.fixture(scope="module")
def seed_sweep(three_cyclic):
    """Both starts over B in [0.5, 1.5] plus the issue's edge values, in one batched call."""
    grid = np.linspace(0.5, 1.5, 41)
    edges = np.array([0.723, 0.733, 0.995, 1.005])
    B = np.concatenate([grid, edges])
    uniform = gj.initial_state(three_cyclic, "uniform", key=jax.random.key(0))
    clustered = gj.initial_state(three_cyclic, "clustered")
    n0 = np.concatenate([np.repeat(np.asarray(uniform)[None], len(B), 0),
                         np.repeat(np.asarray(clustered)[None], len(B), 0)])
    result = gj.sweep(three_cyclic, np.concatenate([B, B]), n0)
    return B, result


def test_seed_hysteresis_from_both_starts(seed_sweep):
    B, r = seed_sweep
    M = len(B)
    assert r.converged.all() and r.stable.all(), gj.dynamics.STATUS_NAMES
    peak = r.final.max(axis=1)
    up, down = peak[:M], peak[M:]
    uniform_peak = 1 / 3
    assert np.all(np.abs(up[B <= 0.995] - uniform_peak) < 1e-10)
    assert np.all(up[B >= 1.005] > 0.9)
    assert np.all(np.abs(down[B <= 0.723] - uniform_peak) < 1e-10)
    assert np.all(down[B >= 0.733] > 0.75)


def test_final_clustered_state_matches_independent_root(seed_sweep):
    B, r = seed_sweep
    M = len(B)
    for i in np.flatnonzero(B >= 0.733):
        state = np.sort(r.final[M + i])
        x = depleted_fraction_on_symmetry_line(B[i], 1e-9, 0.1255)
        np.testing.assert_allclose(state, [x, x, 1 - 2 * x], atol=1e-8)


def test_long_integration_agrees_with_newton(three_cyclic):
    n0 = jnp.array([0.5, 0.3, 0.2])
    ys, ok = gj.trajectory(three_cyclic, 1.2, n0, jnp.array([0.0, 2e4]))
    assert bool(ok)
    eq = gj.equilibrium(three_cyclic, 1.2, ys[-1])
    np.testing.assert_allclose(ys[-1], eq.n, atol=1e-7)


@pytest.mark.slow
def test_vmap_equals_loop_and_jit_equals_eager(three_cyclic):
    Bs = np.array([0.7, 0.85, 1.1])
    n0 = jnp.array([0.6, 0.25, 0.15])
    batched = gj.sweep(three_cyclic, Bs, n0)
    for i, b in enumerate(Bs):
        eager = gj.settle(three_cyclic, b, n0)
        np.testing.assert_allclose(batched.final[i], eager.final, rtol=1e-13, atol=1e-15)
        assert int(batched.status[i]) == int(eager.status)
    jitted = jax.jit(lambda m, b, y: gj.settle(m, b, y))(three_cyclic, Bs[1], n0)
    np.testing.assert_allclose(jitted.final, batched.final[1], rtol=1e-13, atol=1e-15)


@pytest.mark.slow
def test_row_topology_and_N2_pitchfork():
    pair = gj.GranularModel(gj.Topology.pair())
    r = gj.sweep(pair, np.array([0.9, 1.1, 2.0]), gj.initial_state(pair, "uniform", key=jax.random.key(1)))
    assert r.stable.all()
    np.testing.assert_allclose(r.final[0], [0.5, 0.5], atol=1e-12)
    assert r.final[1].max() > 0.6 and r.final[2].max() > r.final[1].max()
    row = gj.GranularModel(gj.Topology.row(4))
    r4 = gj.sweep(row, np.array([0.8, 1.5]), gj.initial_state(row, "uniform", key=jax.random.key(2)))
    assert r4.stable.all()
    np.testing.assert_allclose(r4.final[0], 0.25, atol=1e-12)
    assert r4.final[1].max() > 0.8


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_unreachable_steady_state_is_reported_not_hidden(three_cyclic):
    # At B = 5 a nearly empty box drains like dn/dt ~ -n^2 (F ~ n^2 there): from 0.1 it is
    # still ~1e-4 above its equilibrium (1.7e-10) at t_max = 1e4, far beyond steady_tol.
    r = gj.sweep(three_cyclic, np.array([5.0]), np.array([0.9, 0.1, 0.0]), t_max=1e4)
    assert not r.converged[0] and int(r.status[0]) == 1
    assert gj.dynamics.STATUS_NAMES[int(r.status[0])] == "time limit reached"
    assert 1e-5 < float(np.sort(np.asarray(r.final[0]))[1]) < 1e-3


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_a_start_within_steady_tol_of_a_slow_cluster_is_at_rest(three_cyclic):
    # From {1, 0, 0} at B = 5 the empty boxes fill at ~e^-45 per unit time, far slower
    # than t_max, but the state is already 1.7e-10 from the stable cluster: at rest
    # (steady_tol 1e-7), reported as that equilibrium, checked against a 1-D root of
    # seed eq. (6) F(1 - 2n) = F(n).
    from scipy.optimize import brentq

    r = gj.sweep(three_cyclic, np.array([5.0]), three_cyclic.clustered_state(), t_max=1e4)
    assert bool(r.converged[0]) and bool(r.stable[0]) and int(r.status[0]) == 0
    F = lambda n: n**2 * np.exp(-45.0 * n**2)  # noqa: E731
    x = brentq(lambda n: F(1 - 2 * n) - F(n), 1e-12, 1e-6, xtol=1e-25, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(r.final[0]), [1 - 2 * x, x, x], rtol=1e-9, atol=0)


@pytest.mark.slow
def test_sharded_sweep_is_identical_to_single_device(tmp_path):
    script = textwrap.dedent(
        """
        import jax, numpy as np, sys
        jax.config.update("jax_enable_x64", True)
        import granjax as gj
        m = gj.GranularModel(gj.Topology.cyclic(3))
        B = np.linspace(0.6, 1.4, 6)
        n0 = gj.initial_state(m, "uniform", key=jax.random.key(0))
        # On 1 device two lanes refill within each chunk; on 2 devices each device gets a
        # block of 2, and in the second (padded) chunk device 2's group is empty.
        r = gj.sweep(m, B, n0, chunk_size=4, lanes=2)
        np.save(sys.argv[1], np.concatenate([r.final.ravel(), r.status.astype(float), r.steps.astype(float),
                                             r.time]))
        print(jax.device_count())
        """
    )
    outputs = {}
    for devices in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
                   JAX_PLATFORMS="cpu")
        path = tmp_path / f"out{devices}.npy"
        done = subprocess.run([sys.executable, "-c", script, str(path)], env=env,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == str(devices)
        outputs[devices] = np.load(path)
    np.testing.assert_array_equal(outputs[1], outputs[2])


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_a_cluster_whose_empty_boxes_drain_like_one_over_t_comes_to_rest_by_default():
    # Issue 14: a ring of 6 swept from the uniform state flagged 86 of 120 elements
    # "time limit reached" at t_max = 1e7. Past B_bif the uniform state breaks into one
    # cluster, whose near-empty boxes drain like 1/t (F ~ n^2 there): at t = 1e7 they are
    # still ~4e-7 above their equilibrium (steady_tol 1e-7), at rest only by ~1e8. The
    # default t_max (1e9) reaches that rest, at the cluster the wall balance fixes
    # independently: every box has the same flux, F(n_e) = F(1 - 5 n_e) for the five
    # near-empty boxes (a 1-D root in mpmath).
    import mpmath as mp

    ring6 = gj.GranularModel(gj.Topology.cyclic(6))
    start = np.full(6, 1 / 6) + np.array([3e-3, 0, 0, -3e-3, 0, 0])
    B = np.array([1.05, 1.6])
    r = gj.sweep(ring6, B, np.repeat(start[None], 2, 0))
    assert gj.dynamics.DEFAULT_T_MAX == 1e9
    assert r.converged.all() and r.stable.all() and (np.asarray(r.status) == 0).all()
    # They came to rest after t = 1e7, where the old limit stopped them.
    assert (np.asarray(r.time) > 1e7).all() and (np.asarray(r.time) < 1e9).all()
    mp.mp.dps = 40
    for b, final in zip(B, np.asarray(r.final)):
        F = lambda n: n**2 * mp.exp(-36 * mp.mpf(b) * n**2)  # noqa: E731
        n_e = mp.findroot(lambda x: F(x) - F(1 - 5 * x), mp.exp(-18 * mp.mpf(b)))
        expected = np.full(6, float(n_e))
        expected[np.argmax(final)] = float(1 - 5 * n_e)
        # Newton stops at |step| < 1e-15 (atol), so the 3e-13 boxes at B = 1.6 carry ~1e-19.
        np.testing.assert_allclose(final, expected, rtol=1e-8, atol=1e-18)
