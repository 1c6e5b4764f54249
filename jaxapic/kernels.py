"""B-spline interpolation kernels and the particle stencils built from them.

Linear, quadratic and cubic tensor-product B-splines (Steffen et al. 2008; Jiang et al. 2015,
"The Affine Particle-In-Cell Method", Sec. 5 and 6). For one particle at x the kernel touches
``support ** d`` nodes; for each we compute the weight w_ip = N_i(x_p), its gradient and the offset
d_ip = x_i - x_p.

Because the kernels are tensor products, the APIC inertia-like tensor
``D_p = sum_i w_ip d_ip d_ip^T`` is diagonal: dx^2/4 I (quadratic), dx^2/3 I (cubic) and
``diag(f_a (1 - f_a)) dx^2`` for the linear kernel, where f_a is the particle's fractional
position in its cell -- singular on grid lines, so APIC with the linear kernel uses the gradient
form C_p = sum_i v_i (grad w_ip)^T, which equals B_p D_p^-1 wherever D_p is invertible. Per axis
w_ip d_ip / D_p = grad w_ip for the (multi)linear kernel, so P2G applies the B_p = C_p D_p that
particles carry between steps as B_p grad w_ip and never divides (``Particles.B``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .grid import Grid


@dataclass(frozen=True)
class Kernel:
    """A B-spline kernel of the given polynomial order (1 linear, 2 quadratic, 3 cubic).

    Attributes:
        name: "linear", "quadratic" or "cubic".
        order: polynomial degree.
    """

    name: str
    order: int

    @property
    def support(self) -> int:
        """Nodes touched per axis (order + 1)."""
        return self.order + 1

    @property
    def shift(self) -> float:
        """The first stencil node along an axis is floor(X - shift), X in grid units."""
        return (self.order - 1) / 2

    @property
    def inverse_inertia(self) -> float | None:
        """D_p^-1 in units of 1/dx^2 when it is a constant multiple of I, else None (linear)."""
        return {2: 4.0, 3: 3.0}.get(self.order)

    def weights_1d(self, f: Float[Array, "..."]) -> Float[Array, "... k"]:
        """Weights of the ``support`` nodes along one axis; f = X - first node, in grid units."""
        if self.order == 1:
            return jnp.stack([1 - f, f], axis=-1)
        if self.order == 2:
            return jnp.stack([0.5 * (1.5 - f) ** 2, 0.75 - (f - 1) ** 2, 0.5 * (f - 0.5) ** 2], -1)
        r1, s2 = f - 1, 2 - f  # distances to the two inner nodes, both in [0, 1]
        return jnp.stack(
            [
                (2 - f) ** 3 / 6,
                0.5 * r1**3 - r1**2 + 2 / 3,
                0.5 * s2**3 - s2**2 + 2 / 3,
                (f - 1) ** 3 / 6,
            ],
            axis=-1,
        )

    def dweights_1d(self, f: Float[Array, "..."]) -> Float[Array, "... k"]:
        """Derivatives of `weights_1d` with respect to f (grid units)."""
        if self.order == 1:
            return jnp.stack([-jnp.ones_like(f), jnp.ones_like(f)], axis=-1)
        if self.order == 2:
            return jnp.stack([f - 1.5, -2 * (f - 1), f - 0.5], axis=-1)
        r1, s2 = f - 1, 2 - f
        return jnp.stack(
            [-0.5 * (2 - f) ** 2, 1.5 * r1**2 - 2 * r1, -(1.5 * s2**2 - 2 * s2), 0.5 * (f - 1) ** 2],
            axis=-1,
        )

    def inertia_1d(self, f: Float[Array, "..."]) -> Float[Array, "..."]:
        """Diagonal entry of D_p along one axis, in units of dx^2."""
        if self.order == 1:
            return f * (1 - f)
        return jnp.full_like(f, 1.0 / self.inverse_inertia)

    def offsets(self, ndim: int) -> np.ndarray:
        """Static stencil offsets, (support**d, d) int, from itertools.product (row-major)."""
        return np.array(list(itertools.product(range(self.support), repeat=ndim)), dtype=np.int32)


LINEAR = Kernel("linear", 1)
QUADRATIC = Kernel("quadratic", 2)
CUBIC = Kernel("cubic", 3)
KERNELS: dict[str, Kernel] = {k.name: k for k in (LINEAR, QUADRATIC, CUBIC)}


def get_kernel(name: str | Kernel) -> Kernel:
    """Look a kernel up by name; raises ValueError naming the allowed kernels."""
    if isinstance(name, Kernel):
        return name
    if name not in KERNELS:
        raise ValueError(f"scheme.kernel = {name!r}: unknown kernel; allowed: {', '.join(KERNELS)}")
    return KERNELS[name]


class Stencil(eqx.Module):
    """The grid nodes a batch of particles touches, s = support**d nodes each.

    Attributes:
        node: node multi-indices, (n, s, d) int32.
        flat: row-major flat node indices, (n, s) int32; ``grid.num_nodes`` for nodes outside the
            grid, so scatters with mode="drop" and gathers with mode="fill" ignore them.
        weight: w_ip, (n, s).
        grad: grad w_ip, (n, s, d), 1/length.
        dpos: d_ip = x_i - x_p, (n, s, d), length.
        inertia: diagonal of D_p = sum_i w_ip d_ip d_ip^T, (n, d), length^2.
    """

    node: Int[Array, "n s d"]
    flat: Int[Array, "n s"]
    weight: Float[Array, "n s"]
    grad: Float[Array, "n s d"]
    dpos: Float[Array, "n s d"]
    inertia: Float[Array, "n d"]


def cell_coordinates(x: Float[Array, "... d"], grid: Grid, kernel: Kernel):
    """(base, f): the first stencil node floor(X - shift) along each axis (as floats) and the
    position relative to it, f = X - base, with X = (x - origin) / dx in grid units."""
    X = (x - jnp.asarray(grid.origin, x.dtype)) / grid.dx
    base = jnp.floor(X - kernel.shift)
    return base, X - base


def _stencil_one(x: Float[Array, " d"], grid: Grid, kernel: Kernel, offsets: np.ndarray):
    d = grid.ndim
    base, f = cell_coordinates(x, grid, kernel)  # (d,) each
    w1 = kernel.weights_1d(f)  # (d, k)
    dw1 = kernel.dweights_1d(f) / grid.dx
    axes = np.arange(d)
    w_axes = w1[axes, offsets]  # (s, d): weight of each stencil node along each axis
    dw_axes = dw1[axes, offsets]
    weight = jnp.prod(w_axes, axis=-1)
    eye = np.eye(d, dtype=bool)
    others = jnp.prod(jnp.where(eye, 1.0, w_axes[:, None, :]), axis=-1)  # (s, d): prod_{b != a}
    grad = dw_axes * others
    dpos = (offsets - f) * grid.dx
    node = base.astype(jnp.int32) + offsets
    inertia = kernel.inertia_1d(f) * grid.dx**2
    return node, weight, grad, dpos, inertia


def flat_node_index(node: Int[Array, "... d"], grid: Grid) -> Int[Array, "..."]:
    """Row-major flat index of node multi-indices; ``grid.num_nodes`` where outside the grid."""
    shape = jnp.asarray(grid.shape, jnp.int32)
    inside = jnp.all((node >= 0) & (node < shape), axis=-1)
    strides = np.cumprod((1,) + grid.shape[:0:-1])[::-1].astype(np.int32)
    flat = jnp.sum(node * strides, axis=-1)
    return jnp.where(inside, flat, grid.num_nodes)


def stencil(x: Float[Array, "n d"], grid: Grid, kernel: Kernel) -> Stencil:
    """Stencils of all particles at positions x, (n, d), on `grid` with `kernel`."""
    if x.ndim != 2 or x.shape[1] != grid.ndim:
        raise ValueError(
            f"particle positions have shape {tuple(x.shape)}; expected (n, {grid.ndim}) "
            f"for a {grid.ndim}D grid of shape {list(grid.shape)}"
        )
    offsets = kernel.offsets(grid.ndim)
    node, weight, grad, dpos, inertia = jax.vmap(
        lambda xp: _stencil_one(xp, grid, kernel, offsets)
    )(x)
    return Stencil(node, flat_node_index(node, grid), weight, grad, dpos, inertia)


def inertia_diagonal(x: Float[Array, "n d"], grid: Grid, kernel: Kernel) -> Float[Array, "n d"]:
    """Diagonal of D_p for particles at x without building their stencils, (n, d), length^2."""
    return kernel.inertia_1d(cell_coordinates(x, grid, kernel)[1]) * grid.dx**2


def stencil_inside(x: Float[Array, "n d"], grid: Grid, kernel: Kernel) -> Bool[Array, " n"]:
    """Whether every node of each particle's stencil lies inside the grid, (n,) bool."""
    first = cell_coordinates(x, grid, kernel)[0]
    last = first + kernel.order
    return jnp.all((first >= 0) & (last <= jnp.asarray(grid.shape) - 1), axis=-1)


def inside_bounds(grid: Grid, kernel: Kernel) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis interval [lo, hi) of positions whose stencil lies inside the grid, each (d,)."""
    lo = grid.lower + kernel.shift * grid.dx
    hi = grid.upper + (1 + kernel.shift - kernel.order) * grid.dx
    return lo, hi
