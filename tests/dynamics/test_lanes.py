"""The persistent-lane engine (`settle_many`) against per-element `settle`, scipy and numpy."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax._dynamics._lanes import _prev_ulps, settle_many


T_MAX = 1e5  # short enough that B = 5 from (0.9, 0.1, 0) hits the time limit


@pytest.fixture(scope="module")
def three_cyclic():
    return gj.GranularModel(gj.Topology.cyclic(3))


@pytest.fixture(scope="module")
def mixed_batch(three_cyclic):
    """Elements whose step counts differ by ~100x, so with 2 lanes they finish out of order.

    0: from the cluster just below the fold B_sn ~ 0.72808 (a ghost: ~2700 steps; loaded
       first, done last);
    1: exactly uniform + 1e-9 at B = 1.2 (at rest at t = 0 on an unstable point: kicked);
    2: B = 5 from (0.9, 0.1, 0), whose second box drains like 1/t (time limit); the rest
       ordinary.
    """
    m = three_cyclic
    u = np.asarray(gj.initial_state(m, "uniform", key=jax.random.key(0)))
    c = np.asarray(m.clustered_state())
    near_uniform = np.full(3, 1 / 3) + 1e-9 * np.array([1.0, -0.5, -0.5])
    B = np.array([0.72808303, 1.2, 5.0, 0.6, 0.9, 1.3, 0.74, 1.1])
    n0 = np.stack([c, near_uniform, [0.9, 0.1, 0.0], c, u, [0.5, 0.3, 0.2], c, [0.2, 0.2, 0.6]])
    run = jax.jit(lambda b, y, count: settle_many(m, b, y, count=count, lanes=2, t_max=T_MAX, with_stats=True))
    out, stats = run(B, n0, len(B))
    return B, n0, jax.tree_util.tree_map(np.asarray, out), {k: int(v) for k, v in stats.items()}, run


def test_matches_per_element_settle_in_input_order(three_cyclic, mixed_batch):
    B, n0, out, stats, _ = mixed_batch
    assert out.steps[0] > 10 * np.max(out.steps[3:])  # element 0 really finishes last
    assert int(out.kicks[1]) >= 1 and gj.dynamics.STATUS_NAMES[int(out.status[2])] == "time limit reached"
    settle = jax.jit(lambda b, y: gj.settle(three_cyclic, b, y, t_max=T_MAX))
    for i in range(len(B)):
        ref = settle(B[i], n0[i])
        np.testing.assert_allclose(out.final[i], ref.final, atol=1e-9, err_msg=f"element {i}")
        assert int(out.status[i]) == int(ref.status), i
        assert bool(out.stable[i]) == bool(ref.stable) and bool(out.converged[i]) == bool(ref.converged), i
        assert int(out.kicks[i]) == int(ref.kicks), i
        # Same Tsit5 + PID steps up to rounding; the rest test may fire a step apart.
        assert abs(int(out.steps[i]) - int(ref.steps)) <= max(3, 0.05 * int(ref.steps)), i
        np.testing.assert_allclose(out.integrated[i], ref.integrated, atol=2e-7)
    # Every lane-step advanced some element.
    assert stats["busy"] == out.steps.sum()
    assert stats["lanes"] == 2 and stats["services"] >= 1


def test_final_states_match_scipy(mixed_batch):
    from scipy.integrate import solve_ivp

    B, n0, out, _, run = mixed_batch
    L = np.array([[2.0, -1.0, -1.0], [-1.0, 2.0, -1.0], [-1.0, -1.0, 2.0]])
    for i in (3, 4, 5, 6, 7):  # the ones that rest at a stable point without a kick
        b = B[i]

        def rhs(t, n):
            return -L @ (n**2 * np.exp(-9 * b * n**2))

        sol = solve_ivp(rhs, (0.0, out.time[i] * 3), n0[i], method="RK45", rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(out.final[i], sol.y[:, -1], atol=1e-6, err_msg=f"element {i}")


def test_traced_count_limits_the_work_without_recompiling(mixed_batch):
    B, n0, out, _, run = mixed_batch
    # count=5 through the same compiled call: the first five as before, the rest never loaded.
    part, stats = run(B, n0, 5)
    assert run._cache_size() == 1
    np.testing.assert_allclose(np.asarray(part.final[:5]), out.final[:5], atol=1e-12)
    np.testing.assert_array_equal(np.asarray(part.status[:5]), out.status[:5])
    assert np.all(np.asarray(part.steps[5:]) == 0) and int(stats["busy"]) == out.steps[:5].sum()


@pytest.mark.slow
def test_vmap_over_sweeps_equals_loop(three_cyclic):
    B = np.array([[0.6, 1.1, 0.95], [1.3, 0.8, 1.01]])
    n0 = np.broadcast_to(np.array([0.5, 0.3, 0.2]), (2, 3, 3))
    batched = jax.vmap(lambda b, y: settle_many(three_cyclic, b, y, lanes=2))(B, n0)
    for k in range(2):
        single = settle_many(three_cyclic, B[k], n0[k], lanes=2)
        np.testing.assert_allclose(np.asarray(batched.final[k]), np.asarray(single.final), atol=1e-12)
        np.testing.assert_array_equal(np.asarray(batched.status[k]), np.asarray(single.status))
        np.testing.assert_array_equal(np.asarray(batched.steps[k]), np.asarray(single.steps))


@pytest.mark.slow
def test_sweep_lanes_agree_with_vmapped_settle_on_seed_grid(three_cyclic):
    B = np.linspace(0.5, 1.5, 256)
    u = np.asarray(gj.initial_state(three_cyclic, "uniform", key=jax.random.key(0)))
    c = np.asarray(three_cyclic.clustered_state())
    BB = np.concatenate([B, B])
    n0 = np.concatenate([np.repeat(u[None], 256, 0), np.repeat(c[None], 256, 0)])
    lanes = gj.sweep(three_cyclic, BB, n0, lanes=16, chunk_size=200)  # 3 chunks, the last one padded
    ref = jax.jit(jax.vmap(lambda b, y: gj.settle(three_cyclic, b, y)))(jnp.asarray(BB), jnp.asarray(n0))
    np.testing.assert_allclose(lanes.final, np.asarray(ref.final), atol=1e-9)
    np.testing.assert_array_equal(lanes.status, np.asarray(ref.status))
    np.testing.assert_array_equal(lanes.stable, np.asarray(ref.stable))
    np.testing.assert_array_equal(lanes.kicks, np.asarray(ref.kicks))


def test_defaults_are_settles():
    ours = inspect.signature(settle_many).parameters
    for name, p in inspect.signature(gj.settle).parameters.items():
        if p.kind is inspect.Parameter.KEYWORD_ONLY:
            assert ours[name].default == p.default, name


def test_prev_ulps_is_repeated_nextafter():
    for t in (1e7, 1e7 - 3.3, 4.0, 1.0, 0.7, 1e-300):
        s = np.float64(t)
        for _ in range(100):
            s = np.nextafter(s, -np.inf)
        assert float(_prev_ulps(jnp.asarray(t), 100)) == s
