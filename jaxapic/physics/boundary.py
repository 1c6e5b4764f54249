"""Domain-wall boundary conditions on grid velocities.

A wall of thickness b acts on the nodes whose index along an axis is < b or > n - b (n nodes on
that axis), the convention of the mpm88 example (Hu et al. 2018):

    sticky    v = 0
    slip      the normal component is removed
    separate  the normal component is removed only where it points into the wall
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..grid import Grid

BOUNDARY_KINDS = ("none", "sticky", "slip", "separate")


@dataclass(frozen=True)
class Boundary:
    """Static wall description: ``kind`` (one of BOUNDARY_KINDS) and ``thickness`` b in cells."""

    kind: str = "none"
    thickness: int = 3

    def __post_init__(self):
        if self.kind not in BOUNDARY_KINDS:
            raise ValueError(f'boundary.kind = "{self.kind}": allowed: {", ".join(BOUNDARY_KINDS)}')
        if not (isinstance(self.thickness, int) and self.thickness >= 0):
            raise ValueError(f"boundary.thickness = {self.thickness!r}: expected an integer >= 0")

    def wall_masks(self, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) bool arrays (*shape, d): node inside the lower / upper wall of each axis."""
        b = self.thickness
        index = np.stack(np.meshgrid(*[np.arange(n) for n in grid.shape], indexing="ij"), -1)
        n = np.asarray(grid.shape)
        return index < b, index > n - b

    def apply(self, velocity: Float[Array, "*shape d"], grid: Grid) -> Float[Array, "*shape d"]:
        """Grid velocity after the wall condition."""
        if self.kind == "none" or self.thickness == 0:
            return velocity
        low, high = self.wall_masks(grid)
        wall = low | high
        if self.kind == "sticky":
            return jnp.where(wall.any(axis=-1, keepdims=True), 0.0, velocity)
        if self.kind == "slip":
            return jnp.where(wall, 0.0, velocity)
        into_wall = (low & (velocity < 0)) | (high & (velocity > 0))
        return jnp.where(into_wall, 0.0, velocity)
