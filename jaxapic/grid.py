"""The background grid: a static, hashable spec (`Grid`) and the traced node fields (`GridState`,
and `GridRows`, the same fields component-major as the step computes them).

Grid node (i, j[, k]) sits at ``origin + (i, j[, k]) * dx`` (a collocated grid, as in
Jiang et al. 2015 and Hu et al. 2018). Changing a `Grid` recompiles; `GridState` is data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import no_type_check

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


@no_type_check  # __init__ takes any input and validates it in __post_init__, naming the bad field
@dataclass(frozen=True)
class Grid:
    """Static description of a regular grid.

    Attributes:
        shape: number of nodes per axis; its length (2 or 3) is the dimension.
        dx: node spacing (length units), > 0.
        origin: position of node 0 (length units); defaults to all zeros.
    """

    shape: tuple[int, ...]
    dx: float
    origin: tuple[float, ...] | None = None

    def __post_init__(self):
        try:
            shape = tuple(self.shape)
        except TypeError:
            raise ValueError(f"grid.shape = {self.shape!r}: expected a list of 2 or 3 integers") from None
        if len(shape) not in (2, 3) or not all(
            isinstance(n, (int, np.integer)) and not isinstance(n, bool) for n in shape
        ):
            raise ValueError(f"grid.shape = {list(shape)}: expected a list of 2 or 3 integers")
        if any(n < 2 for n in shape):
            raise ValueError(f"grid.shape = {list(shape)}: every axis needs at least 2 nodes")
        if isinstance(self.dx, bool) or not isinstance(self.dx, (int, float, np.floating)):
            raise ValueError(f"grid.dx = {self.dx!r}: expected a positive number")
        if not (math.isfinite(self.dx) and self.dx > 0):
            raise ValueError(f"grid.dx = {self.dx!r}: must be finite and > 0")
        origin = (0.0,) * len(shape) if self.origin is None else tuple(self.origin)
        if len(origin) != len(shape) or not all(
            isinstance(o, (int, float, np.floating)) and math.isfinite(o) for o in origin
        ):
            raise ValueError(
                f"grid.origin = {list(origin)}: expected {len(shape)} finite numbers "
                f"(one per axis of grid.shape = {list(shape)})"
            )
        object.__setattr__(self, "shape", tuple(int(n) for n in shape))
        object.__setattr__(self, "dx", float(self.dx))
        object.__setattr__(self, "origin", tuple(float(o) for o in origin))

    @property
    def ndim(self) -> int:
        """Spatial dimension d (2 or 3)."""
        return len(self.shape)

    @property
    def num_nodes(self) -> int:
        return math.prod(self.shape)

    @property
    def lower(self) -> np.ndarray:
        """Position of the first node, (d,)."""
        return np.asarray(self.origin)

    @property
    def upper(self) -> np.ndarray:
        """Position of the last node, (d,)."""
        return np.asarray(self.origin) + (np.asarray(self.shape) - 1) * self.dx

    def node_positions(self, dtype=None) -> Float[Array, "*shape d"]:
        """Positions of all nodes, shape (*shape, d)."""
        axes = [self.origin[a] + self.dx * jnp.arange(n, dtype=dtype) for a, n in enumerate(self.shape)]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)


class GridState(eqx.Module):
    """Fields on the grid nodes after P2G (and after a grid update).

    Attributes:
        mass: node mass m_i, shape (*shape,) (mass units).
        velocity: node velocity v_i, shape (*shape, d) (length/time); 0 where mass is 0.
    """

    mass: Float[Array, "*shape"]
    velocity: Float[Array, "*shape d"]

    @property
    def momentum(self) -> Float[Array, "*shape d"]:
        """Node momentum m_i v_i, shape (*shape, d)."""
        return self.mass[..., None] * self.velocity

    def rows(self) -> GridRows:
        """The component-major layout of the step (`GridRows`)."""
        return GridRows(self.mass, jnp.moveaxis(self.velocity, -1, 0))


class GridRows(eqx.Module):
    """`GridState` in the component-major layout the step computes in: each velocity component a
    contiguous field of the grid's shape.

    Attributes:
        mass: node mass m_i, (*shape,).
        velocity: node velocity, (d, *shape); 0 where mass is 0.
    """

    mass: Float[Array, "*shape"]
    velocity: Float[Array, " d *shape"]

    def state(self) -> GridState:
        """The public layout, velocity (*shape, d)."""
        return GridState(self.mass, jnp.moveaxis(self.velocity, 0, -1))

    def kinetic_energy(self) -> Float[Array, ""]:
        """sum_i 1/2 m_i |v_i|^2, accumulated in float64 when x64 is enabled."""
        wide = jnp.result_type(float)
        speed2 = sum(u.astype(wide) ** 2 for u in self.velocity)
        return 0.5 * jnp.sum(self.mass.astype(wide) * speed2)
