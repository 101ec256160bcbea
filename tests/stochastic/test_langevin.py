"""Chemical Langevin SDE against the exact jump process (first two moments at P = 600)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax.stochastic import simulate_runs
from granjax.stochastic import simulate_langevin


def ring3():
    return gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux())


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_first_two_moments_match_jump_process_at_P600():
    # B = 0.5 is far from switching (the uniform state is the only attractor). 1,500 runs
    # each; means within 5 combined standard errors, standard deviations within 10 %
    # (the standard error of a standard deviation from 1,500 runs is ~2 %).
    model, P, B = ring3(), 600, 0.5
    ts = jnp.array([0.5, 2.0, 8.0])
    jump = np.asarray(simulate_runs(model, B, jnp.array([300, 150, 150]), ts,
                                    key=jax.random.PRNGKey(0), runs=1500).counts) / P
    sde = jax.jit(jax.vmap(lambda k: simulate_langevin(model, B, jnp.array([0.5, 0.25, 0.25]), ts, P,
                                                       key=k, dt=0.01).n))
    lang = np.asarray(sde(jax.random.split(jax.random.PRNGKey(1), 1500)))
    se = np.sqrt(jump.var(0) / 1500 + lang.var(0) / 1500)
    assert np.all(np.abs(jump.mean(0) - lang.mean(0)) < 5 * se)
    assert np.all(np.abs(lang.std(0) / jump.std(0) - 1) < 0.10)
    # Fluctuations are of order 1/sqrt(P): a non-trivial check that the noise is there.
    assert np.all(lang.std(0)[-1] > 0.3 / np.sqrt(P))


def test_mass_is_conserved_and_key_reproducible():
    model = ring3()
    ts = jnp.array([1.0, 3.0])
    a = simulate_langevin(model, 0.9, jnp.array([0.4, 0.3, 0.3]), ts, 200, key=jax.random.PRNGKey(3))
    b = simulate_langevin(model, 0.9, jnp.array([0.4, 0.3, 0.3]), ts, 200, key=jax.random.PRNGKey(3))
    c = simulate_langevin(model, 0.9, jnp.array([0.4, 0.3, 0.3]), ts, 200, key=jax.random.PRNGKey(4))
    assert np.allclose(np.asarray(a.n).sum(-1), 1.0, atol=1e-12)
    assert np.array_equal(a.n, b.n) and not np.array_equal(a.n, c.n)


def test_bad_input_is_rejected():
    model = ring3()
    with pytest.raises(ValueError, match="must sum to 1"):
        simulate_langevin(model, 0.9, jnp.array([0.5, 0.5, 0.5]), jnp.array([1.0]), 100, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="needs sorted times T >= 0"):
        simulate_langevin(model, 0.9, jnp.array([0.4, 0.3, 0.3]), jnp.array([-1.0]), 100, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="needs a concrete P > 0"):
        simulate_langevin(model, 0.9, jnp.array([0.4, 0.3, 0.3]), jnp.array([1.0]), 0, key=jax.random.PRNGKey(0))
