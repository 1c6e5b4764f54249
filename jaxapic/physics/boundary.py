"""Domain-wall boundary conditions on grid velocities.

A wall of thickness b acts on the nodes whose index along an axis is < b or > n - b (n nodes on
that axis), the convention of the mpm88 example (Hu et al. 2018):

    sticky    v = 0
    slip      the normal component is removed
    separate  the normal component is removed only where it points into the wall

With Coulomb friction mu_b = ``friction`` > 0 (slip and separate walls; Stomakhin et al. 2013,
*A Material Point Method for Snow Simulation*, Sec. 8), where the velocity points into a wall its
tangential part v_t is first reduced by mu_b |v_n|, and stops where that exceeds |v_t|:

    v_t <- max(0, 1 - mu_b |v_n| / |v_t|) v_t          (v_n its component along the wall's normal)

The walls are at rest, so the relative velocity is v. At a node in the walls of several axes they
act one axis after another. friction = 0 is the frictionless wall, the same program as without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..grid import Grid
from ..rotation import components

WallKind = Literal["none", "sticky", "slip", "separate"]
BOUNDARY_KINDS = get_args(WallKind)


def into_wall(u, low, high):
    """Where the velocity component u (along the walls' axis) points into a wall: the lower wall's
    nodes with u < 0 and the upper wall's with u > 0."""
    return (low & (u < 0)) | (high & (u > 0))


@dataclass(frozen=True)
class Boundary:
    """Static wall description: ``kind`` (one of BOUNDARY_KINDS), ``thickness`` b in cells and the
    Coulomb ``friction`` coefficient mu_b >= 0 of slip and separate walls."""

    kind: WallKind = "none"
    thickness: int = 3
    friction: float = 0.0

    def __post_init__(self):
        if self.kind not in BOUNDARY_KINDS:
            raise ValueError(f'Boundary.kind = "{self.kind}": allowed: {", ".join(BOUNDARY_KINDS)}')
        if not (isinstance(self.thickness, int) and self.thickness >= 0):
            raise ValueError(f"Boundary.thickness = {self.thickness!r}: expected an integer >= 0")
        if not (isinstance(self.friction, (int, float)) and 0 <= self.friction < float("inf")):
            raise ValueError(f"Boundary.friction = {self.friction!r}: expected a number >= 0")
        if self.friction > 0 and self.kind not in ("slip", "separate"):
            raise ValueError(f'Boundary.friction = {self.friction!r} with Boundary.kind = "{self.kind}": '
                             'friction acts on "slip" and "separate" walls only')

    def wall_masks(self, grid: Grid) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """(low, high): per axis a, bool arrays of the grid's shape, node inside the lower / upper
        wall of axis a."""
        b = self.thickness
        low, high = [], []
        for a, n in enumerate(grid.shape):
            index = np.arange(n).reshape([-1 if c == a else 1 for c in range(grid.ndim)])
            low.append(np.broadcast_to(index < b, grid.shape))
            high.append(np.broadcast_to(index > n - b, grid.shape))
        return low, high

    def apply(self, velocity: Float[Array, " d *shape"], grid: Grid) -> Float[Array, " d *shape"]:
        """Grid velocity (component-major, ``grid.GridRows``) after the wall condition."""
        if self.kind == "none" or self.thickness == 0:
            return velocity
        low, high = self.wall_masks(grid)
        if self.kind == "sticky":
            wall = np.logical_or.reduce([lo | hi for lo, hi in zip(low, high, strict=True)])
            return jnp.where(wall, 0.0, velocity)
        # the components through rotation.components, whose transpose in reverse mode is one stack
        velocity = self._friction(velocity, low, high) if self.friction > 0 else components(velocity)
        if self.kind == "slip":
            return jnp.stack([jnp.where(lo | hi, 0.0, u)
                              for u, lo, hi in zip(velocity, low, high, strict=True)])
        return jnp.stack([jnp.where(into_wall(u, lo, hi), 0.0, u)
                          for u, lo, hi in zip(velocity, low, high, strict=True)])

    def _friction(self, velocity, low, high):
        """The velocity components after Coulomb friction, wall by wall (axis a's walls act where
        the velocity's component a points into them; the normal component is left for `apply`)."""
        velocity = list(components(velocity))
        for a, (lo, hi) in enumerate(zip(low, high, strict=True)):
            pressing = into_wall(velocity[a], lo, hi)
            tangential = [b for b in range(len(velocity)) if b != a]
            square = sum(velocity[b] * velocity[b] for b in tangential)
            moving = square > 0
            speed = jnp.sqrt(jnp.where(moving, square, 1.0))
            scale = jnp.where(moving, jnp.maximum(0.0, 1 - self.friction * jnp.abs(velocity[a]) / speed), 0.0)
            for b in tangential:
                velocity[b] = jnp.where(pressing, scale * velocity[b], velocity[b])
        return velocity
