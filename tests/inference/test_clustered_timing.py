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
from granjax.inference import Channels
from granjax.stochastic import experiment

P = 600
T = 60.0
EDGES = np.array([0.0, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001])


def _law_histogram(law, channels, N):
    """The law's distribution of the fullest box's fraction over EDGES (start in box 1)."""
    box = channels.orbit[0]
    hist = np.zeros(len(EDGES) - 1)
    bin_of = lambda x: np.searchsorted(EDGES, x, side="right") - 1  # noqa: E731
    p_kept, p_escaped = float(np.exp(law.log_p_kept[0])), float(np.exp(law.log_p_escaped[0]))
    np.add.at(hist, bin_of(np.asarray(law.counted[box]).max(axis=1)), p_kept * np.exp(np.asarray(law.log_w[box])))
    near = float(np.exp(law.log_returned_uniform[box])) if law.returned else 1.0
    hist[bin_of(1.0 / N)] += p_escaped * near
    if law.returned:
        np.add.at(hist, bin_of(np.asarray(law.returned[box]).max(axis=1)),
                  p_escaped * np.exp(np.asarray(law.log_w_returned[box])))
    return hist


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
        distance[timing] = 0.5 * np.abs(_law_histogram(law, channels, 3) - jump).sum()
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
