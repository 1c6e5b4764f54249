"""Domain-wall boundary conditions on grid velocities.

A wall of thickness b acts on the nodes whose index along an axis is < b or > n - b (n nodes on
that axis), the convention of the mpm88 example (Hu et al. 2018):

    sticky    v = 0
    slip      the normal component is removed
    separate  the normal component is removed only where it points into the wall
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..grid import Grid

WallKind = Literal["none", "sticky", "slip", "separate"]
BOUNDARY_KINDS = get_args(WallKind)


@dataclass(frozen=True)
class Boundary:
    """Static wall description: ``kind`` (one of BOUNDARY_KINDS) and ``thickness`` b in cells."""

    kind: WallKind = "none"
    thickness: int = 3

    def __post_init__(self):
        if self.kind not in BOUNDARY_KINDS:
            raise ValueError(f'Boundary.kind = "{self.kind}": allowed: {", ".join(BOUNDARY_KINDS)}')
        if not (isinstance(self.thickness, int) and self.thickness >= 0):
            raise ValueError(f"Boundary.thickness = {self.thickness!r}: expected an integer >= 0")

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
        if self.kind == "slip":
            return jnp.stack([jnp.where(lo | hi, 0.0, u)
                              for u, lo, hi in zip(velocity, low, high, strict=True)])
        return jnp.stack([jnp.where((lo & (u < 0)) | (hi & (u > 0)), 0.0, u)
                          for u, lo, hi in zip(velocity, low, high, strict=True)])
