"""`line_is_invariant` against the flow itself: on an invariant line every low box moves alike."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj

TOPOLOGIES = [
    gj.Topology.pair(),
    gj.Topology.cyclic(3),
    gj.Topology.cyclic(4),
    gj.Topology.cyclic(5),
    gj.Topology.row(3),
    gj.Topology.row(4),
    gj.Topology.from_walls(3, [(0, 1), (1, 2), (2, 0)], [1.0, 1.0, 2.0], name="cyclic"),
    gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row"),
]


def _low_rates_alike(topology, box):
    # The line is kept when dn/dt of every low box is the same at every point of it.
    model = gj.GranularModel(topology)
    N = topology.n_boxes
    low = np.arange(N) != box
    for x in (0.03, 0.11, 0.9 / N):
        for B in (0.6, 1.7):
            n = jnp.full(N, x).at[box].set(1 - (N - 1) * x)
            rates = np.asarray(model.vector_field(n, B))[low]
            if np.ptp(rates) > 1e-13 * np.max(np.abs(rates)):
                return False
    return True


@pytest.mark.parametrize("topology", TOPOLOGIES, ids=lambda t: f"{t.name}{t.n_boxes}")
def test_invariance_is_what_the_flow_does(topology):
    for box in range(topology.n_boxes):
        assert gj.model.line_is_invariant(topology, box) == _low_rates_alike(topology, box), box


def test_traced_wall_factors_leave_only_the_graph_shape():
    ring = gj.Topology.from_walls(3, [(0, 1), (1, 2), (2, 0)], [1.0, 1.0, 2.0], name="cyclic")
    assert not gj.model.line_is_invariant(ring, 0)  # concrete factors: box 0's low boxes differ

    @jax.jit
    def traced(f):
        t = gj.Topology.from_walls(3, [(0, 1), (1, 2), (2, 0)], f, name="cyclic")
        return jnp.asarray(gj.model.line_is_invariant(t, 0))

    assert bool(traced(jnp.array([1.0, 1.0, 2.0])))  # the shape alone is a ring
    with pytest.raises(ValueError, match="box 3 is not one of the boxes 0..2"):
        gj.model.line_is_invariant(ring, 3)
