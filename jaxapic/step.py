"""Compose the stages of one step into a single pure function.

For now the Delta t = 0 round trip, P2G then G2P with the grid update the identity: the
experiment that isolates what a transfer scheme does to mass, momentum and energy
(Jiang et al. 2015, Sec. 7). The dynamics step (grid forces, boundaries, advection) composes the
same stages with a grid update in between.
"""

from __future__ import annotations

from .grid import Grid
from .schemes import SchemeParams, TransferScheme


def make_round_trip(scheme: TransferScheme, grid: Grid):
    """A pure ``trip(particles, params) -> (particles, grid_state)``: one P2G -> G2P round trip.

    The returned grid state is the P2G grid (before = after, nothing changes it).
    """

    def trip(particles, params: SchemeParams):
        state = scheme.p2g(particles, grid, params)
        return scheme.g2p(particles, state, state, grid, params), state

    return trip
