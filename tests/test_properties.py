"""Invariants as properties (hypothesis): mass, the simplex, bead conservation, label symmetry.

The default run draws a few examples per property (each new N compiles new programs);
`pytest -m slow tests/test_properties.py` draws many more (the "long" profile)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

import granjax as gj


# No shrinking: every new shape compiles, so a shrink takes minutes; the failing example
# is printed as drawn.
NO_SHRINK = (Phase.explicit, Phase.reuse, Phase.generate)
SHORT = settings(max_examples=2, deadline=None, derandomize=True, phases=NO_SHRINK, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
LONG = settings(max_examples=25, deadline=None, phases=NO_SHRINK,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@st.composite
def models(draw, max_boxes=5):
    N = draw(st.integers(2, max_boxes))
    kind = draw(st.sampled_from(["cyclic", "row"] if N > 2 else ["cyclic"]))
    walls = gj.Topology.from_name(kind, N).walls
    factors = draw(st.lists(st.floats(0.5, 2.0), min_size=len(walls), max_size=len(walls)))
    topology = gj.Topology.from_walls(N, walls, np.asarray(factors), name=kind)
    if draw(st.booleans()):
        flux = gj.EggersFlux()
    else:
        flux = gj.PowerFlux(alpha=draw(st.floats(1.5, 3.0)), beta=draw(st.floats(1.5, 3.0)))
    return gj.GranularModel(topology, flux)


@st.composite
def states(draw, N):
    w = np.asarray(draw(st.lists(st.floats(0.0, 1.0), min_size=N, max_size=N))) + 1e-3
    w = w / w.sum()
    w[-1] = 1.0 - w[:-1].sum()  # sums to 1 to rounding
    return w


def assert_on_simplex(n, *, atol=1e-9):
    n = np.asarray(n)
    assert np.all(np.isfinite(n))
    assert n.min() >= -atol, n.min()
    assert n.max() <= 1 + atol, n.max()
    np.testing.assert_allclose(n.sum(axis=-1), 1.0, atol=atol)


def check_trajectory(data):
    model = data.draw(models())
    n0 = data.draw(states(model.n_boxes))
    B = data.draw(st.floats(0.2, 3.0))
    ys, ok = gj.trajectory(model, B, jnp.asarray(n0), jnp.linspace(0.0, 200.0, 9))
    assert bool(ok)
    assert_on_simplex(ys)


def check_ramp(data):
    model = data.draw(models(max_boxes=4))
    sigma = data.draw(st.sampled_from([0.0, 1e-10, 1e-4, 1e-2, 1.0]))
    out = gj.ramp(model, 0.5, 1.5, 1e-2, perturbation=sigma, points=41)
    assert bool(out.ok)
    assert_on_simplex(out.n_up)
    assert_on_simplex(out.n_down)


def check_jump(data):
    model = data.draw(models(max_boxes=4))
    P = data.draw(st.integers(1, 60))
    counts0 = np.zeros(model.n_boxes, dtype=np.int64)
    counts0[data.draw(st.integers(0, model.n_boxes - 1))] = P
    B = data.draw(st.floats(0.3, 2.0))
    method = data.draw(st.sampled_from(["exact", "tau"]))
    path = gj.stochastic.simulate_jump(model, B, jnp.asarray(counts0), jnp.array([1.0, 5.0, 20.0]),
                                       key=jax.random.key(data.draw(st.integers(0, 2**31))), method=method)
    counts = np.asarray(path.counts)
    assert counts.min() >= 0
    assert np.all(counts.sum(axis=-1) == P)


def check_langevin(data):
    model = data.draw(models(max_boxes=4))
    n0 = data.draw(states(model.n_boxes))
    P = data.draw(st.sampled_from([20, 200, 2000]))
    B = data.draw(st.floats(0.3, 2.0))
    path = gj.stochastic.simulate_langevin(model, B, jnp.asarray(n0), jnp.linspace(0.0, 5.0, 6), P,
                                           key=jax.random.key(data.draw(st.integers(0, 2**31))), dt=0.05)
    # Found by the long profile: with P = 20 a nearly empty box is carried below 0 by the
    # chemical Langevin equation. Such states must be flagged; the others are physical,
    # and mass is conserved on every path.
    n = np.asarray(path.n)
    np.testing.assert_allclose(n.sum(axis=-1), 1.0, atol=1e-9)
    flagged = ~np.asarray(path.on_simplex)
    assert np.all(np.any((n < 0) | (n > 1), axis=-1) == flagged)
    assert_on_simplex(n[~flagged])


def check_label_symmetry(data):
    # Relabelling the boxes of a ring by a rotation relabels the trajectory the same way.
    N = data.draw(st.integers(3, 5))
    model = gj.GranularModel(gj.Topology.cyclic(N))
    n0 = data.draw(states(N))
    shift = data.draw(st.integers(1, N - 1))
    B = data.draw(st.floats(0.3, 2.0))
    ts = jnp.linspace(0.0, 50.0, 5)
    a = np.asarray(gj.trajectory(model, B, jnp.asarray(n0), ts)[0])
    b = np.asarray(gj.trajectory(model, B, jnp.asarray(np.roll(n0, shift)), ts)[0])
    np.testing.assert_allclose(np.roll(a, shift, axis=-1), b, atol=1e-7)


PROPERTIES = [check_trajectory, check_ramp, check_jump, check_langevin, check_label_symmetry]


# The default suite runs the short form of the cheaper three (ramp and label symmetry
# cost 10 s each even short); all five run long with the slow tests.
@pytest.mark.parametrize("prop", [check_trajectory, check_jump, check_langevin], ids=lambda f: f.__name__)
def test_property_short(prop):
    SHORT(given(st.data())(prop))()


@pytest.mark.slow
@pytest.mark.parametrize("prop", PROPERTIES, ids=lambda f: f.__name__)
def test_property_long(prop):
    LONG(given(st.data())(prop))()
