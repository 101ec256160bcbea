"""A clustered start near and below the ring of 3's fold in a short run, against the exact
jump process: its passage through the fold's ghost is late and spread in time, so at the
end of the run the kept runs lag along the drain (`kept_lag_log_weights`) and the escaped
ones are still on their way back to the uniform state (`_return_fresh_nodes`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax._inference import _likelihood as L
from granjax.inference import Channels, clustered_start_fullest_box
from granjax.stochastic import experiment

P = 600
T = 60.0
EDGES = np.array([0.0, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001])


# Measured 2026-12-23 (key 3, 800 runs): B = 0.679, total variation 0.479 -> 0.073 and mean
# log-likelihood -10.29 -> -9.42; B = 0.70, 0.326 -> 0.230 and -8.94 -> -8.73. (At B = 0.72
# the timing reading is worse, docs/likelihood.md: not asserted.)
@pytest.mark.slow  # ~40 s: two jump-process batches and four compiled likelihoods
@pytest.mark.parametrize("B, gain, closer, within", [(0.679, 0.5, 0.5, 0.15), (0.70, 0.1, 0.8, 0.3)])
def test_clustered_starts_read_by_their_timing_match_the_jump_process(B, gain, closer, within):
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux(A=1.0))
    channels = Channels.of(model.topology)
    counts = np.asarray(experiment(model, P, start="clustered", time=T, key=jax.random.key(3), runs=800,
                                   B=jnp.asarray([B])))[0]
    jump = np.histogram(counts.max(axis=1) / P, bins=EDGES)[0] / counts.shape[0]
    score, distance = {}, {}
    for timing in (True, False):  # False: the line model's reading (kept at the drain's end, escaped at uniform)
        flags = dict(use_spin_down=False, escape_drain=timing, kept_lag=timing)
        law = L.run_law(model, channels, float(P), B, True, T, 0.0, 2.0, **flags)
        distance[timing] = 0.5 * np.abs(np.asarray(clustered_start_fullest_box(law, channels, EDGES)) - jump).sum()
        per_run = jax.jit(jax.vmap(lambda c: L.run_log_likelihood(model, channels, c, B, True, 0, T, 0.0, 2.0,
                                                                  **flags)))(jnp.asarray(counts))
        score[timing] = float(np.mean(np.asarray(per_run)))
    print(f"B = {B}: total variation {distance[False]:.3f} -> {distance[True]:.3f}, mean log-likelihood "
          f"{score[False]:.2f} -> {score[True]:.2f}")
    # The exact runs are draws from the true law: the better model gives them the higher
    # mean log-likelihood (a proper score), and its histogram is closer to theirs.
    assert score[True] > score[False] + gain
    assert distance[True] < closer * distance[False]
    assert distance[True] < within


@pytest.mark.slow  # a run law's compile (~10 s)
def test_fullest_box_distribution_is_a_probability_under_jit_and_vmap():
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux(A=1.0))
    channels = Channels.of(model.topology)
    laws = jax.jit(jax.vmap(lambda b: L.run_law(model, channels, float(P), b, True, T, 0.0, 2.0, use_spin_down=False,
                                                escape_drain=True, kept_lag=True)))(jnp.asarray([0.679, 0.70]))
    hist = jax.jit(jax.vmap(lambda law: clustered_start_fullest_box(law, channels, EDGES)))(laws)
    one = clustered_start_fullest_box(jax.tree.map(lambda x: x[1], laws), channels, EDGES)
    np.testing.assert_allclose(np.asarray(hist).sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(hist[1]), np.asarray(one), atol=1e-12)
    assert np.all(np.asarray(hist) >= 0)


def _full_drain_time_to(model, box, B, x_target):
    # Independent of the likelihood's fixed-step RK4: diffrax (Tsit5, rtol 1e-10) from
    # every bead in `box`, the time at which the low boxes' mean fraction reaches x_target.
    ts = np.linspace(0.0, 400.0, 40001)
    ys, ok = gj.trajectory(model, B, model.clustered_state(box), jnp.asarray(ts), rtol=1e-10, atol=1e-12)
    assert bool(ok)
    progress = (1 - np.asarray(ys)[:, box]) / (model.n_boxes - 1)
    return float(np.interp(x_target, np.maximum.accumulate(progress), ts))


# The row of 3's end box: the flow from a full end box fills its neighbour first and
# leaves the line "one box high, the others equal"; the line's own passage to the escape
# point takes 209 / 290 (B = 0.655 / 0.69) where the full drain takes 118 / 192.
@pytest.mark.parametrize("B", [0.655, 0.69])
def test_passage_on_drain_takes_the_full_drains_time_where_the_line_is_not_invariant(B):
    model = gj.GranularModel(gj.Topology.row(3), gj.EggersFlux(A=1.0))
    channels = Channels.of(model.topology)
    end = [i for i, box in enumerate(channels.reps) if box == 0][0]
    line = channels.line(model, end)
    assert not line.invariant
    law = L._channel_law(line, float(P), B, True, True)
    assert not bool(law.exists) and float(law.barrier_weight) == 0.0  # below the fold: no barrier
    moved = L.passage_on_drain_law(model, line, law, B, 120.0, True, float(P))
    t_full = _full_drain_time_to(model, 0, B, float(law.x_return))
    # The law's mean (noise shortens the passage through the ghost a little) against the
    # deterministic full drain: within 10%, where the line's own was 1.5-1.8 times longer.
    assert abs(np.exp(float(moved.log_T1)) / t_full - 1) < 0.1
    assert np.exp(float(law.log_T1)) / t_full > 1.4
    # The CV is kept: T2 / T1^2 unchanged.
    np.testing.assert_allclose(float(moved.log_T2 - 2 * moved.log_T1), float(law.log_T2 - 2 * law.log_T1), rtol=1e-12)
    # A uniform start's law is left alone.
    uniform_law = L._channel_law(line, float(P), B, False, True)
    kept = L.passage_on_drain_law(model, line, uniform_law, B, 120.0, False, float(P))
    assert float(kept.log_T1) == float(uniform_law.log_T1)


@pytest.mark.slow  # ~55 s: two run_log_likelihood compiles and their jacfwd
def test_passage_on_drain_changes_nothing_on_an_invariant_line_and_is_differentiable():
    model = gj.GranularModel(gj.Topology.row(3), gj.EggersFlux(A=1.0))
    channels = Channels.of(model.topology)
    middle = [i for i, box in enumerate(channels.reps) if box == 1][0]
    line = channels.line(model, middle)
    assert line.invariant
    law = L._channel_law(line, float(P), 0.69, True, True)
    assert L.passage_on_drain_law(model, line, law, 0.69, 120.0, True, float(P)) is law
    # ln P(counts) of a run started in the end box (the channel it moves), under jit and
    # forward-mode autodiff, against central differences. (h = 1e-4: the timing reading
    # is rough at the 1e-5 level in B, docs/likelihood.md; ln P curves fast here, -537/B.)
    counts = jnp.asarray([300, 180, 120])

    def f(b, on):
        return L.run_log_likelihood(model, channels, counts, b, True, 0, 120.0, 0.5, 2.0,
                                    escape_drain=True, kept_lag=True, passage_on_drain=on)

    B, h = 0.69, 1e-4
    on = jax.jit(lambda b: f(b, True))
    assert np.isfinite(float(on(B))) and float(on(B)) != float(jax.jit(lambda b: f(b, False))(B))
    fd = (float(on(B + h)) - float(on(B - h))) / (2 * h)
    np.testing.assert_allclose(float(jax.jacfwd(on)(B)), fd, rtol=1e-2)


@pytest.mark.slow  # ~40 s: two run_log_likelihood compiles and their jacfwd
@pytest.mark.parametrize("B", [0.834, 1.15])
def test_passage_on_drain_over_a_barrier_changes_nothing_and_keeps_finite_gradients(B):
    # Ring of 4 far above its fold (B_sn = 0.489): Kramers' T1 is inf and the barrier
    # weight 1, so the full drain's clock is phased out entirely. (Its horizon from
    # exp(T1) clipped had given NaN gradients there, and a fit stuck at its start.)
    model = gj.GranularModel(gj.Topology.cyclic(4), gj.EggersFlux(A=1.0))
    channels = Channels.of(model.topology)
    counts = jnp.asarray([580, 8, 4, 8])

    def f(b, on):
        return L.run_log_likelihood(model, channels, counts, b, True, 0, 120.0, 0.5, 2.0,
                                    escape_drain=True, kept_lag=True, passage_on_drain=on)

    # (Forward mode, as the likelihood is differentiated.)
    on, off = (jax.jit(lambda b, flag=flag: jax.jvp(lambda x: f(x, flag), (b,), (1.0,))) for flag in (True, False))
    (v_on, g_on), (v_off, g_off) = on(B), off(B)
    assert np.isfinite(float(g_on))
    assert float(v_on) == float(v_off)
    np.testing.assert_allclose(float(g_on), float(g_off), rtol=1e-12)


# Measured 2026-12-25 (key 1, 800 runs, no spin-down, T = 120): row of 3, B = 0.655, total
# variation of the timing reading 0.191 -> 0.075 with the passage on the full drain.
@pytest.mark.slow  # ~40 s: a jump-process batch and two compiled run laws
def test_row_of_3_clustered_start_below_the_fold_matches_the_jump_process_on_the_full_drains_clock():
    model = gj.GranularModel(gj.Topology.row(3), gj.EggersFlux(A=1.0))
    channels = Channels.of(model.topology)
    B, T_row = 0.655, 120.0
    counts = np.asarray(experiment(model, P, start="clustered", time=T_row, key=jax.random.key(5), runs=800,
                                   B=jnp.asarray([B])))[0]
    jump = np.histogram(counts.max(axis=1) / P, bins=EDGES)[0] / counts.shape[0]
    distance = {}
    for on in (False, True):
        law = L.run_law(model, channels, float(P), B, True, T_row, 0.0, 2.0, use_spin_down=False,
                        escape_drain=True, kept_lag=True, passage_on_drain=on)
        distance[on] = 0.5 * np.abs(np.asarray(clustered_start_fullest_box(law, channels, EDGES)) - jump).sum()
    print(f"total variation {distance[False]:.3f} -> {distance[True]:.3f}")
    assert distance[True] < 0.13
    assert distance[True] < 0.6 * distance[False]
