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

import functools
import itertools
import operator
from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .grid import Grid
from .rotation import components


def node_offsets(support: int, ndim: int) -> np.ndarray:
    """The offsets of a support^d stencil block from its first node, (support**d, d) int32, in
    row-major order (itertools.product: the last axis fastest)."""
    return np.array(list(itertools.product(range(support), repeat=ndim)), dtype=np.int32)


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

    def weights_1d(self, f: Float[Array, "..."], axis: int = -1) -> Float[Array, "... k"]:
        """Weights of the ``support`` nodes along one axis, stacked on `axis`; f = X - first node, in
        grid units."""
        if self.order == 1:
            return jnp.stack([1 - f, f], axis=axis)
        if self.order == 2:
            return jnp.stack([0.5 * (1.5 - f) ** 2, 0.75 - (f - 1) ** 2, 0.5 * (f - 0.5) ** 2], axis)
        r1, s2 = f - 1, 2 - f  # distances to the two inner nodes, both in [0, 1]
        return jnp.stack(
            [
                (2 - f) ** 3 / 6,
                0.5 * r1**3 - r1**2 + 2 / 3,
                0.5 * s2**3 - s2**2 + 2 / 3,
                (f - 1) ** 3 / 6,
            ],
            axis=axis,
        )

    def dweights_1d(self, f: Float[Array, "..."], axis: int = -1) -> Float[Array, "... k"]:
        """Derivatives of `weights_1d` with respect to f (grid units), stacked on `axis`."""
        if self.order == 1:
            return jnp.stack([-jnp.ones_like(f), jnp.ones_like(f)], axis=axis)
        if self.order == 2:
            return jnp.stack([f - 1.5, -2 * (f - 1), f - 0.5], axis=axis)
        r1, s2 = f - 1, 2 - f
        return jnp.stack(
            [-0.5 * (2 - f) ** 2, 1.5 * r1**2 - 2 * r1, -(1.5 * s2**2 - 2 * s2), 0.5 * (f - 1) ** 2],
            axis=axis,
        )

    def inertia_1d(self, f: Float[Array, "..."]) -> Float[Array, "..."]:
        """Diagonal entry of D_p along one axis, in units of dx^2."""
        if self.order == 1:
            return f * (1 - f)
        return jnp.full_like(f, 1.0 / self.inverse_inertia)

    def offsets(self, ndim: int) -> np.ndarray:
        """Static stencil offsets, (support**d, d) int (`node_offsets`)."""
        return node_offsets(self.support, ndim)


LINEAR = Kernel("linear", 1)
QUADRATIC = Kernel("quadratic", 2)
CUBIC = Kernel("cubic", 3)
KERNELS: dict[str, Kernel] = {k.name: k for k in (LINEAR, QUADRATIC, CUBIC)}


def get_kernel(name: str | Kernel) -> Kernel:
    """Look a kernel up by name; raises ValueError naming the allowed kernels."""
    if isinstance(name, Kernel):
        return name
    if name not in KERNELS:
        raise ValueError(f"unknown kernel {name!r}; allowed: {', '.join(KERNELS)}")
    return KERNELS[name]


class Stencil(eqx.Module):
    """The grid nodes a batch of particles touches, s = support**d nodes each, in the order of
    `Kernel.offsets` (row-major over the support^d block).

    Particles are on the minor axis: every per-(particle, node) quantity is stored (s, n), and a
    vector one component-major, (d, s, n). The transfers are then elementwise arithmetic on
    contiguous (n,) rows and sums over the node axis, which XLA fuses into a few loops (no
    small-matrix contractions, no (n, s, d) tensors with a tiny minor axis).

    Attributes:
        base: the first stencil node along each axis, (d, n) int32 (node = base + offset).
        flat: row-major flat node indices, (s, n) int32; ``grid.num_nodes`` for nodes outside the
            grid, so scatters with mode="drop" ignore them and gathers read 0 there.
        weight: w_ip, (s, n).
        grad: grad w_ip, (d, s, n), 1/length.
        dpos: d_ip = x_i - x_p, (d, s, n), length.
        inertia: diagonal of D_p = sum_i w_ip d_ip d_ip^T, (d, n), length^2.
        support: nodes per axis (static).
    """

    base: Int[Array, "d n"]
    flat: Int[Array, "s n"]
    weight: Float[Array, "s n"]
    grad: Float[Array, "d s n"]
    dpos: Float[Array, "d s n"]
    inertia: Float[Array, "d n"]
    support: int = eqx.field(static=True)

    @property
    def node(self) -> Int[Array, "n s d"]:
        """Node multi-indices of every stencil node, (n, s, d)."""
        return self.base.T[:, None, :] + node_offsets(self.support, self.base.shape[0])


def sum_over_nodes(values: Float[Array, "... s n"], support: int) -> Float[Array, "... n"]:
    """sum_i over the stencil nodes (axis -2) as elementwise sums of contiguous rows: the s/k
    (k, n) blocks of `stencil_rows` first, then the k rows (k = `support`). XLA:CPU fuses it
    into one loop, where a reduction over a short major axis is many times slower."""
    s, n = values.shape[-2:]
    blocks = values.reshape(*values.shape[:-2], s // support, support, n)
    total = functools.reduce(operator.add, components(blocks, -3))
    return functools.reduce(operator.add, components(total, -2))


def cell_coordinates(x: Float[Array, "... d"], grid: Grid, kernel: Kernel):
    """(base, f): the first stencil node floor(X - shift) along each axis (as floats) and the
    position relative to it, f = X - base, with X = (x - origin) / dx in grid units."""
    X = (x - jnp.asarray(grid.origin, x.dtype)) / grid.dx
    base = jnp.floor(X - kernel.shift)
    return base, X - base


def stencil(x: Float[Array, "n d"], grid: Grid, kernel: Kernel) -> Stencil:
    """Stencils of all particles at positions x, (n, d), on `grid` with `kernel` (`stencil_rows`)."""
    if x.ndim != 2 or x.shape[1] != grid.ndim:
        raise ValueError(
            f"particle positions have shape {tuple(x.shape)}; expected (n, {grid.ndim}) "
            f"for a {grid.ndim}D grid of shape {list(grid.shape)}"
        )
    return stencil_rows(x.T, grid, kernel)


def stencil_rows(x: Float[Array, "d n"], grid: Grid, kernel: Kernel) -> Stencil:
    """Stencils of all particles at positions x given component-major, (d, n).

    Written as XLA:CPU runs it fastest and compiles it in bounded time: per axis the k = support
    weights, derivatives and node indices are (k, n) arrays; a static Python loop over the
    k^(d-1) nodes of the leading axes builds each one's (k, n) block along the last axis by
    elementwise arithmetic, and the blocks are concatenated to (s, n). (A broadcast over the whole
    (k, ..., k, n) block reshaped to (s, n) computes the same values and measured 2-3x slower for
    the whole step; one scalar row per node compiles 2.5x slower for 3D cubic, 64 nodes.)"""
    d, k = grid.ndim, kernel.support
    X = [(xa - grid.origin[a]) / grid.dx for a, xa in enumerate(components(x))]  # grid units, (n,) per axis
    base = [jnp.floor(Xa - kernel.shift) for Xa in X]
    f = [Xa - b for Xa, b in zip(X, base, strict=True)]
    first = [b.astype(jnp.int32) for b in base]
    w = [kernel.weights_1d(f[a], axis=0) for a in range(d)]  # (k, n) per axis
    dw = [kernel.dweights_1d(f[a], axis=0) / grid.dx for a in range(d)]
    w_rows, dw_rows = [components(wa) for wa in w], [components(da) for da in dw]  # k (n,) rows each
    steps = np.arange(k, dtype=np.int32)[:, None]
    node = [first[a] + steps for a in range(d)]  # (k, n) per axis
    inside = [(node[a] >= 0) & (node[a] < grid.shape[a]) for a in range(d)]
    strides = np.cumprod((1,) + grid.shape[:0:-1])[::-1]
    last = d - 1
    weight, grad, dpos, flat = [], [[] for _ in range(d)], [[] for _ in range(d)], []
    for lead in itertools.product(range(k), repeat=d - 1):  # the nodes of the leading axes
        w_lead = [w_rows[a][i] for a, i in enumerate(lead)]  # (n,) each
        weight.append(functools.reduce(operator.mul, w_lead, w[last]))
        for b in range(last):
            others = [w_lead[a] for a in range(last) if a != b]
            grad[b].append(functools.reduce(operator.mul, others, dw_rows[b][lead[b]]) * w[last])
            dpos[b].append(jnp.broadcast_to((lead[b] - f[b]) * grid.dx, (k, *f[b].shape)))
        grad[last].append(functools.reduce(operator.mul, w_lead, dw[last]))
        dpos[last].append((steps - f[last]) * grid.dx)
        index = sum((node[a][i] * int(strides[a]) for a, i in enumerate(lead)),
                    node[last] * int(strides[last]))
        node_inside = functools.reduce(operator.and_, [inside[a][i] for a, i in enumerate(lead)],
                                       inside[last])
        flat.append(jnp.where(node_inside, index, grid.num_nodes))
    blocks = lambda rows: jnp.concatenate(rows, axis=0)  # noqa: E731
    return Stencil(
        base=jnp.stack(first),
        flat=blocks(flat),
        weight=blocks(weight),
        grad=jnp.stack([blocks(g) for g in grad]),
        dpos=jnp.stack([blocks(p) for p in dpos]),
        inertia=jnp.stack([kernel.inertia_1d(fa) for fa in f]) * grid.dx**2,
        support=k,
    )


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
