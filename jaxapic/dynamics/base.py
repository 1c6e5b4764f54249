"""What a dynamics is: how one step goes from particles through a grid and back (abstract).

    Collocated      P2G -> stress, gravity, walls on the nodes -> G2P -> F update, return mapping,
                    position update                                      (``collocated.py``)
    Incompressible  P2G to the MAC faces -> gravity, walls -> pressure projection -> G2P ->
                    Runge-Kutta advection through the face velocity   (``incompressible.py``)

A dynamics is a static, frozen dataclass holding its own options; `jaxapic.model.Model` composes it
with the scheme, the material, the walls and the grid.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from jaxtyping import Array, Float

from ..particles import Particles
from ..state import State

if TYPE_CHECKING:
    from ..model import Model


@dataclass(frozen=True)
class Dynamics(ABC):
    """Class attributes: name (``physics`` configs map to it), staggered (the MAC grid),
    carries_stress (a material may act)."""

    name: ClassVar[str]
    staggered: ClassVar[bool]
    carries_stress: ClassVar[bool]

    @abstractmethod
    def initial_state(self, model: Model, particles: Particles) -> State:
        """Step 0 of `particles` (public layout)."""

    @abstractmethod
    def make_step(self, model: Model, particle_axis: str | None = None) -> Callable:
        """A pure ``step(state, params, dt) -> state``; `particle_axis`: see ``Model.step_function``."""

    def inertia(self, model: Model, x: Float[Array, "n d"]) -> Float[Array, "n d d"] | None:
        """The rows of D_p the diagnostics count the affine part with (None: the collocated ones)."""
        return None
