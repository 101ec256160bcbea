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
