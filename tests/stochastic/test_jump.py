"""Exact jump process and tau-leaping against the master equation, the product form and the ODE."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

import granjax as gj
from granjax.stochastic import simulate_jump, simulate_runs
from granjax.stochastic import MasterEquation, evolve, product_form_stationary


def ring3():
    return gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux())


def chi_square_pvalue(samples_idx, expected_p, min_expected=5.0):
    """Pearson chi-square p-value, pooling the states expected fewer than 5 times into one bin."""
    n = len(samples_idx)
    observed = np.bincount(samples_idx, minlength=len(expected_p)).astype(float)
    expected = n * np.asarray(expected_p)
    big = expected >= min_expected
    obs = np.concatenate([observed[big], [observed[~big].sum()]])
    exp = np.concatenate([expected[big], [expected[~big].sum()]])
    keep = exp > 0
    stat = np.sum((obs[keep] - exp[keep]) ** 2 / exp[keep])
    return chi2.sf(stat, keep.sum() - 1)


def final_state_indices(me, counts):
    return np.array([me.index(c) for c in np.asarray(counts)])


@pytest.fixture(scope="module")
def small_ring_runs():
    model, P, B, T = ring3(), 12, 0.9, 2.0
    me = MasterEquation(model, P)
    runs = simulate_runs(model, B, jnp.array([4, 4, 4]), jnp.array([T]), key=jax.random.PRNGKey(11), runs=20000)
    return model, me, B, T, runs


def test_counts_are_conserved_integers(small_ring_runs):
    _, _, _, _, runs = small_ring_runs
    assert jnp.issubdtype(runs.counts.dtype, jnp.integer)
    assert np.all(np.asarray(runs.counts).sum(-1) == 12) and np.all(np.asarray(runs.counts) >= 0)
    tau = simulate_runs(ring3(), 0.9, jnp.array([200, 200, 200]), jnp.array([5.0, 10.0]),
                        key=jax.random.PRNGKey(0), runs=50, method="tau")
    assert jnp.issubdtype(tau.counts.dtype, jnp.integer)
    assert np.all(np.asarray(tau.counts).sum(-1) == 600) and np.all(np.asarray(tau.counts) >= 0)


def test_exact_histogram_matches_master_equation(small_ring_runs):
    # 20,000 runs over 91 states: the chi-square test (states expected < 5 times pooled)
    # must not reject at p = 1e-3, and the same test must reject the law at a shifted B or
    # a shorter time (p < 1e-6), which shows it has the power to see a wrong process.
    model, me, B, T, runs = small_ring_runs
    idx = final_state_indices(me, runs.counts[:, -1])
    p0 = jnp.zeros(me.n_states).at[me.index([4, 4, 4])].set(1.0)
    p_true = np.asarray(evolve(me, p0, [T], B)[0])
    assert chi_square_pvalue(idx, p_true) > 1e-3
    assert chi_square_pvalue(idx, np.asarray(evolve(me, p0, [T], 1.2)[0])) < 1e-6
    assert chi_square_pvalue(idx, np.asarray(evolve(me, p0, [0.8 * T], B)[0])) < 1e-6


@pytest.mark.slow
def test_exact_histogram_unequal_walls_row():
    # A row of 3 with one wall 1.6x higher: no product form, but the jump process must still
    # match the master equation.
    model = gj.GranularModel(gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.6]), gj.EggersFlux())
    me = MasterEquation(model, 10)
    runs = simulate_runs(model, 0.7, jnp.array([10, 0, 0]), jnp.array([3.0]), key=jax.random.PRNGKey(5), runs=20000)
    p0 = jnp.zeros(me.n_states).at[me.index([10, 0, 0])].set(1.0)
    p_true = np.asarray(evolve(me, p0, [3.0], 0.7)[0])
    assert chi_square_pvalue(final_state_indices(me, runs.counts[:, -1]), p_true) > 1e-3


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_long_runs_reach_product_form():
    # N = 2, P = 40, B = 0.5: relaxation time ~ 1/(2 |F'(1/2)|) ~ 1; T = 40 is stationary.
    model = gj.GranularModel(gj.Topology.pair(), gj.EggersFlux())
    me = MasterEquation(model, 40)
    runs = simulate_runs(model, 0.5, jnp.array([40, 0]), jnp.array([40.0]), key=jax.random.PRNGKey(2), runs=10000)
    states, pi = product_form_stationary(model, 40, 0.5)
    assert np.array_equal(states, me.states)
    assert chi_square_pvalue(final_state_indices(me, runs.counts[:, -1]), np.asarray(pi)) > 1e-3


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_tau_leaping_total_variation_against_master():
    # N = 2, P = 600, 20,000 runs. Stated bound: the TV distance of the epsilon = 0.01 (default)
    # histogram to the exact law stays below the 99.9 % quantile of the TV of exact multinomial
    # samples of the same size (the sampling floor, ~0.029) plus 0.003. Measured: exact
    # Gillespie 0.021, tau 0.021 with 32 leaps per run against 269 events; at epsilon = 0.03
    # (4 leaps) it grows to 0.033, above the bound.
    model = gj.GranularModel(gj.Topology.pair(), gj.EggersFlux())
    P, B, T, n = 600, 0.8, 2.0, 20000
    me = MasterEquation(model, P)
    runs = simulate_runs(model, B, jnp.array([300, 300]), jnp.array([T]), key=jax.random.PRNGKey(9),
                         runs=n, method="tau")
    p0 = jnp.zeros(me.n_states).at[me.index([300, 300])].set(1.0)
    p_true = np.asarray(evolve(me, p0, [T], B)[0])
    p_true = p_true / p_true.sum()
    rng = np.random.default_rng(0)
    floor = [0.5 * np.abs(rng.multinomial(n, p_true) / n - p_true).sum() for _ in range(300)]
    hist = np.bincount(np.asarray(runs.counts[:, -1, 1]), minlength=P + 1) / n  # state index = m_2
    assert np.array_equal(me.states[:, 1], np.arange(P + 1))
    assert 0.5 * np.abs(hist - p_true).sum() < np.quantile(floor, 0.999) + 0.003
    # Exact events ~ T x total rate near the uniform state, 2 P F(1/2) (about 270 here).
    exact_events = T * 2 * P * float(model.flux(jnp.asarray(0.5), B, 2))
    assert float(runs.events.mean()) < 0.2 * exact_events


def test_large_P_mean_follows_ode():
    model, P, B = ring3(), 3000, 0.5
    ts = jnp.array([0.5, 1.5, 3.0])
    runs = simulate_runs(model, B, jnp.array([1500, 750, 750]), ts, key=jax.random.PRNGKey(3), runs=200)
    frac = np.asarray(runs.counts) / P
    sol = diffrax.diffeqsolve(diffrax.ODETerm(lambda t, n, B: model.vector_field(n, B)), diffrax.Tsit5(),
                              0.0, 3.0, 0.01, jnp.array([0.5, 0.25, 0.25]), args=B,
                              saveat=diffrax.SaveAt(ts=ts),
                              stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12))
    se = frac.std(0) / np.sqrt(200)
    # 5 standard errors plus the O(1/P) finite-size correction of the mean.
    assert np.all(np.abs(frac.mean(0) - np.asarray(sol.ys)) < 5 * se + 1.0 / P)


def test_same_key_same_runs_different_keys_differ():
    model, m0, ts = ring3(), jnp.array([20, 20, 20]), jnp.array([1.0, 2.0])
    a = simulate_runs(model, 0.9, m0, ts, key=jax.random.PRNGKey(1), runs=8)
    b = simulate_runs(model, 0.9, m0, ts, key=jax.random.PRNGKey(1), runs=8)
    c = simulate_runs(model, 0.9, m0, ts, key=jax.random.PRNGKey(2), runs=8)
    assert np.array_equal(a.counts, b.counts)
    assert not np.array_equal(a.counts, c.counts)
    assert len({tuple(r.ravel()) for r in np.asarray(a.counts)}) > 1  # runs differ from each other


def test_jit_and_vmap_over_B_match_loop():
    model, m0, ts = ring3(), jnp.array([10, 10, 10]), jnp.array([1.0])
    key = jax.random.PRNGKey(4)
    Bs = jnp.array([0.5, 1.3])
    f = jax.jit(lambda B: simulate_jump(model, B, m0, ts, key=key).counts)
    batched = jax.vmap(f)(Bs)
    looped = jnp.stack([f(B) for B in Bs])
    assert np.array_equal(batched, looped)
    # jit against eager (eager still compiles the loops, but through a different path).
    assert np.array_equal(f(1.3), simulate_jump(model, 1.3, m0, ts, key=key).counts)


def test_piecewise_constant_B_equals_scalar_when_constant():
    model, m0, ts = ring3(), jnp.array([10, 10, 10]), jnp.array([0.5, 1.0, 2.0])
    key = jax.random.PRNGKey(8)
    a = simulate_jump(model, 0.9, m0, ts, key=key)
    b = simulate_jump(model, jnp.full(3, 0.9), m0, ts, key=key)
    assert np.array_equal(a.counts, b.counts)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(counts0=jnp.array([0, 0, 0])), ValueError, "needs P >= 1 beads"),
        (dict(counts0=jnp.array([3, -1, 2])), ValueError, "has negative counts"),
        (dict(counts0=jnp.array([1.0, 2.0, 3.0])), TypeError, "must hold integers"),
        (dict(counts0=jnp.array([1, 2])), ValueError, "must have shape (3,)"),
        (dict(ts=jnp.array([-1.0])), ValueError, "needs finite times T >= 0"),
        (dict(ts=jnp.array([2.0, 1.0])), ValueError, "must be sorted"),
        (dict(B=-0.5), ValueError, "needs B > 0"),
        (dict(method="magic"), ValueError, "must be 'exact' or 'tau'"),
    ],
)
def test_bad_input_is_rejected(kwargs, error, message):
    args = dict(counts0=jnp.array([2, 2, 2]), ts=jnp.array([1.0]), B=0.9)
    args.update({k: v for k, v in kwargs.items() if k in args})
    extra = {k: v for k, v in kwargs.items() if k not in args}
    with pytest.raises(error, match=message.replace("(", r"\(").replace(")", r"\)")):
        simulate_jump(ring3(), args["B"], args["counts0"], args["ts"], key=jax.random.PRNGKey(0), **extra)


def test_negative_rate_and_too_few_boxes_are_rejected():
    bad = gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux(A=-1.0))
    with pytest.raises(ValueError, match="needs non-negative jump rates"):
        simulate_jump(bad, 0.9, jnp.array([2, 2, 2]), jnp.array([1.0]), key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="needs N >= 2 boxes, got N=1"):
        gj.Topology.row(1)


@pytest.mark.slow
def test_tau_leaping_moments_at_large_P_match_exact():
    # P = 6000 near the uniform state, where leaps are long (~30 per run against ~11,000
    # events). 1,000 runs each: means within 5 combined standard errors, standard deviations
    # within 9 % (about 3 standard errors of the ratio). Without the per-box departure bound
    # the tau standard deviations came out 6-15 % low.
    model, P = ring3(), 6000
    ts = jnp.array([6.0])
    m0 = jnp.array([2000, 2000, 2000])
    exact = np.asarray(simulate_runs(model, 0.8, m0, ts, key=jax.random.PRNGKey(3), runs=1000).counts) / P
    tau = simulate_runs(model, 0.8, m0, ts, key=jax.random.PRNGKey(4), runs=1000, method="tau")
    leap = np.asarray(tau.counts) / P
    se = np.sqrt(exact.var(0) / 1000 + leap.var(0) / 1000)
    assert np.all(np.abs(exact.mean(0) - leap.mean(0)) < 5 * se)
    assert np.all(np.abs(leap.std(0) / exact.std(0) - 1) < 0.09)
    assert float(tau.events.mean()) < 0.05 * 6.0 * 6 * P * float(model.flux(jnp.asarray(1 / 3), 0.8, 3))


def test_repeated_eager_simulate_jump_compiles_nothing_new(count_compiles):
    # Eager, the jump process's scan (a closure per call) was traced and compiled on
    # every call (~0.5 s). A second call at another B and key must reuse the program,
    # and conserve the beads.
    model = gj.GranularModel(gj.Topology.cyclic(3))
    ts = jnp.linspace(0.0, 5.0, 6)
    c0 = jnp.array([200, 200, 200])
    simulate_jump(model, 0.8, c0, ts, key=jax.random.key(0)).counts.block_until_ready()
    path = []
    assert count_compiles(lambda: path.append(
        simulate_jump(model, 0.9, c0, ts, key=jax.random.key(1)).counts.block_until_ready())) == 0
    assert (np.asarray(path[0]).sum(axis=1) == 600).all() and (np.asarray(path[0]) >= 0).all()
