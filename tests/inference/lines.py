"""Test helpers: reaction lines of the pair and the ring of 3 built from a `GranularModel`,
and the general run likelihood called on them."""

import jax.numpy as jnp

import granjax as gj
from granjax._inference import _likelihood as L
from granjax.inference import Channels, line_of


def make_line(N, alpha=2.0, beta=2.0, *, flux=None, topology=None):
    """The line of box 1 of the pair (N = 2) or the ring (N >= 3) with the power law at
    unit rate, or with `flux`."""
    law = gj.PowerFlux(A=1.0, alpha=jnp.asarray(alpha), beta=jnp.asarray(beta)) if flux is None else flux
    topology = topology or (gj.Topology.pair() if N == 2 else gj.Topology.cyclic(N))
    return line_of(gj.GranularModel(topology, law))


def run_ll(line, counts, B, clustered, A_T, A_t_off, gamma, *, start_box=-1, **kw):
    """`run_log_likelihood` of the line's model, start box unknown unless given."""
    channels = Channels.of(line.model.topology)
    return L.run_log_likelihood(line.model, channels, counts, B, clustered, start_box, A_T, A_t_off, gamma, **kw)
