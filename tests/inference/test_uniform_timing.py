"""A uniform start's law at the end of a short run, against the exact jump process.

Where a switched uniform start is handed to the deterministic drain (`uniform_exit`)
decides how many runs are still leaving the uniform state when the shaker stops near
B_bif; below it, some of those that stayed are still on the barrier
(`barrier_occupation`). The
exact process (ring of 3, P = 600, Eggers' law, A T = 60, spin-down on) is the reference:
the run law's log-density of the exact runs (a proper score: higher is closer to the exact
law) and the share of runs in transit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax._inference._likelihood import log_counts_under, run_law
from granjax.inference import Channels
from granjax.stochastic import experiment

pytestmark = pytest.mark.slow(seconds=45)  # each; 3 x 1500 exact runs and densities over every count vector

P = 600
KAPPA = 625.0


def _exact_runs(B, runs=1500, time=60.0):
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux(A=1.0))
    f = jnp.asarray([np.sqrt(KAPPA / B)])
    counts = experiment(model, P, start="uniform", time=time, key=jax.random.key(3), runs=runs, frequency=f,
                        frequency_map=gj.FrequencyMap(kappa=KAPPA, gamma=2.0), spin_down=0.5)
    return np.asarray(counts)[0].astype(float)


def _log_density(B, exit_drop, counts, barrier_nodes=True):
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(A=1.0, alpha=jnp.asarray(2.0),
                                                                  beta=jnp.asarray(2.0)))
    channels = Channels.of(model.topology)
    law = run_law(model, channels, float(P), B, False, 60.0, 0.5, 2.0, exit_drop=exit_drop,
                  barrier_nodes=barrier_nodes)
    return np.asarray(jax.jit(jax.vmap(lambda m: log_counts_under(law, model, channels, m, -1)))(jnp.asarray(counts)))


def _every_count_vector():
    n1, n2 = np.meshgrid(np.arange(P + 1), np.arange(P + 1), indexing="ij")
    ok = n1 + n2 <= P
    return np.stack([n1[ok], n2[ok], P - n1[ok] - n2[ok]], 1).astype(float)


def _transit_share(fullest, weights=None, lo=0.36, hi=0.7):
    inside = (fullest > lo) & (fullest < hi)
    w = np.ones_like(fullest) if weights is None else weights
    return float(np.sum(w * inside) / np.sum(w))


@pytest.mark.parametrize("B", [0.95, 1.0])
def test_exit_past_the_noise_layer_scores_the_exact_runs_better(B):
    exact = _exact_runs(B)
    old = _log_density(B, None, exact, barrier_nodes=False)
    new = _log_density(B, 2.0, exact, barrier_nodes=False)
    # Mean log-density of 1500 exact runs: its standard error is ~0.05 (sd ~2 per run);
    # measured gains 0.18 (B = 0.95) and 0.41 (B = 1).
    assert np.mean(new) - np.mean(old) > 0.12
    # The law is still a normalised density over the simplex's count vectors.
    grid = _every_count_vector()
    p = np.exp(_log_density(B, 2.0, grid, barrier_nodes=False))
    assert p.sum() == pytest.approx(1.0, abs=2e-3)
    # More of the runs still leaving at the end (0.36-0.7 of the beads in the fullest
    # box), as in the exact process; the fixed-distance exit had almost none at B = 1.
    fullest = grid.max(1) / P
    share_exact = _transit_share(exact.max(1) / P)
    share_new = _transit_share(fullest, p)
    share_old = _transit_share(fullest, np.exp(_log_density(B, None, grid, barrier_nodes=False)))
    assert share_old < share_new < 1.5 * share_exact
    assert share_new > 0.3 * share_exact


def test_barrier_nodes_hold_the_runs_still_on_the_barrier():
    # B = 0.85: a barrier of ~2 units of P Phi; runs that have not left sit on it too, with
    # 0.45-0.55 of the beads in one box (the saddle's 0.46 and its neighbourhood), where
    # the uniform state's Gaussian has almost nothing.
    B = 0.85
    exact = _exact_runs(B)
    grid = _every_count_vector()
    fullest = grid.max(1) / P
    with_nodes = np.exp(_log_density(B, 2.0, grid))
    without = np.exp(_log_density(B, 2.0, grid, barrier_nodes=False))
    assert with_nodes.sum() == pytest.approx(1.0, abs=2e-3)
    share_exact = _transit_share(exact.max(1) / P, lo=0.45, hi=0.55)  # measured 0.066
    assert 0.6 * share_exact < _transit_share(fullest, with_nodes, lo=0.45, hi=0.55) < 1.6 * share_exact
    assert _transit_share(fullest, without, lo=0.45, hi=0.55) < 0.3 * share_exact
    # The exact runs score better (measured -9.85 -> -9.60 per run).
    gain = np.mean(_log_density(B, 2.0, exact)) - np.mean(_log_density(B, 2.0, exact, barrier_nodes=False))
    assert gain > 0.12
