"""Incompressibility on the MAC grid: cell labels, the pressure projection and its PCG solve.

Each step the particles label the cells (Harlow & Welch 1965; Zhu & Bridson 2005): a cell holding
a particle is FLUID, a cell of the wall layer (``boundary.thickness`` cells deep; the domain edge
is always a wall) is SOLID, the rest AIR. The projection makes the face velocity u
divergence-free in fluid cells,

    u <- u - D q,   L q = -dx div u      (q = dt p / (rho dx): the pressure in velocity units,
                                          D the face difference and L = -div D in grid units)

with walls where u . n = 0 (zero-flux Neumann for q; free-slip or no-slip for the tangential
velocity, `extend_into_walls`) and a free surface where q = 0 in air cells. L is the matrix-free
5-point (7-point in 3D) Laplacian over fluid cells, in grid units, symmetric positive
(semi)definite; it is solved by conjugate gradients with the
Jacobi preconditioner inside ``jax.lax.custom_linear_solve``, so derivatives come from a second
solve with the same operator (implicit differentiation), never from unrolling the iterations.
The projected velocity is then extrapolated into air as far as the stencils reach
(`extrapolate_into_air`, Bridson 2015 Sec. 4.4) and reflected into the walls.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ..mac import MACGrid

AIR, FLUID, SOLID = 0, 1, 2
# the pressure CG's relative tolerance when none is given, by the dtype of the state
DEFAULT_TOLERANCE = {"float64": 1e-8, "float32": 1e-5}


def pressure_tolerance(tolerance: float | None, dtype) -> float:
    """`tolerance`, or for None the default of `dtype` (DEFAULT_TOLERANCE: 1e-8 float64, 1e-5
    float32); the one place both the library step and configs take it from."""
    return DEFAULT_TOLERANCE[jnp.dtype(dtype).name] if tolerance is None else tolerance


class PressureStats(eqx.Module):
    """Diagnostics of one pressure solve (a `State` field of incompressible runs).

    Attributes:
        iterations: CG iterations taken, () int32.
        residual: final |r| / |b| (0 when b = 0), ().
        converged: whether residual <= the tolerance, () bool.
        divergence: max over fluid cells of |div u| dt after the projection, () (the fraction of
            a cell's volume gained or lost per step).
    """

    # ArrayLike: Python scalars build the neutral element of `loop.advance_interval`; the int
    # and bool are floats inside diffrax's loop, which promotes every leaf to the time dtype
    iterations: Int[ArrayLike, ""] | Float[Array, ""]
    residual: Float[ArrayLike, ""]
    converged: Bool[ArrayLike, ""] | Float[Array, ""]
    divergence: Float[ArrayLike, ""]

    @classmethod
    def zero(cls, dtype) -> PressureStats:
        z = jnp.zeros((), dtype)
        return cls(jnp.zeros((), jnp.int32), z, jnp.ones((), bool), z)


def solid_cells(mac: MACGrid, thickness: int) -> np.ndarray:
    """Static bool mask (*cells,) of the wall layer: `thickness` cells at both ends of every axis."""
    index = np.stack(np.meshgrid(*[np.arange(n) for n in mac.cells], indexing="ij"), -1)
    return np.any((index < thickness) | (index >= np.asarray(mac.cells) - thickness), axis=-1)


def open_faces(solid: np.ndarray) -> tuple[np.ndarray, ...]:
    """Static bool masks, one per face grid: faces between two non-solid cells. The faces on the
    domain edge and those touching a solid cell are closed (u . n = 0 there)."""
    faces = []
    for a in range(solid.ndim):
        fluid_side = ~solid
        inner = np.take(fluid_side, range(solid.shape[a] - 1), axis=a) & np.take(
            fluid_side, range(1, solid.shape[a]), axis=a)
        pad = [(0, 0)] * solid.ndim
        pad[a] = (1, 1)
        faces.append(np.pad(inner, pad))
    return tuple(faces)


def extend_into_walls(velocity: tuple, thickness: int, no_slip: bool = False) -> tuple:
    """The face velocity continued into the wall layer by reflection across each wall plane: odd
    for the normal component (zero on the wall), and for the tangential ones even (free slip: no
    shear at the wall) or, with `no_slip`, odd (zero tangential velocity on the wall). Particles
    next to a wall then interpolate the wall condition asked for, not the zeros of closed faces
    (which would act as a half-way no-slip drag)."""
    if thickness == 0:
        return velocity
    out = []
    for a, u in enumerate(velocity):
        for b in range(u.ndim):
            n = u.shape[b]
            index = np.arange(n)
            if b == a:  # faces 0..cells; walls at faces t and cells - t
                cells = n - 1
                lower, upper = index < thickness, index > cells - thickness
                source = np.where(lower, 2 * thickness - index,
                                  np.where(upper, 2 * (cells - thickness) - index, index))
                sign = np.where(lower | upper, -1.0, 1.0)
            else:  # cell rows 0..cells-1; walls between rows t-1, t and cells-t-1, cells-t
                lower, upper = index < thickness, index >= n - thickness
                source = np.where(lower, 2 * thickness - 1 - index,
                                  np.where(upper, 2 * (n - thickness) - 1 - index, index))
                sign = np.where(lower | upper, -1.0, 1.0) if no_slip else np.ones(n)
            shape = [1] * u.ndim
            shape[b] = n
            u = jnp.take(u, np.clip(source, 0, n - 1), axis=b) * sign.reshape(shape).astype(u.dtype)
        out.append(u)
    return tuple(out)


def extrapolation_layers(kernel_order: int, ndim: int) -> int:
    """Layers of air faces `extrapolate_into_air` fills so that every stencil a particle reads is
    projected: a point in a fluid cell reaches (order + 1) // 2 faces past the known ones along an
    axis, one more for the advection's Runge-Kutta stages (which leave the cell at CFL <= 1), and
    layers grow one face-grid neighbour at a time, so a stencil's far corner is ndim times that away."""
    return ndim * ((kernel_order + 1) // 2 + 1)


def face_touches(cells: Bool[Array, "*cells"], axis: int) -> Bool[Array, "*faces"]:
    """Per face normal to `axis`: whether a cell on either side of it is set (the domain edge has
    one cell)."""
    pad = [(0, 0)] * cells.ndim
    pad[axis] = (1, 1)
    padded = jnp.pad(cells, pad)
    n = padded.shape[axis]
    return jnp.take(padded, np.arange(n - 1), axis=axis) | jnp.take(padded, np.arange(1, n), axis=axis)


def shifted(field: Array, axis: int, step: int, fill) -> Array:
    """field[i - step] along `axis` (the neighbour `step` faces back), `fill` past the edge."""
    pad = [(0, 0)] * field.ndim
    pad[axis] = (1, 1)
    padded = jnp.pad(field, pad, constant_values=fill)
    n = field.shape[axis]
    return jnp.take(padded, np.arange(n) + 1 - step, axis=axis)


def extrapolate_into_air(velocity: tuple, labels: Int[Array, "*cells"], faces: tuple, layers: int) -> tuple:
    """The projected face velocity continued into air (Bridson 2015, Sec. 4.4): the open faces that
    touch a fluid cell are known; each of `layers` passes gives every unknown open face with a known
    neighbour along its face grid (2 ndim of them) the average of those, then counts it known. The
    open faces no pass reaches, and the closed ones, are 0. Particles at the surface and the
    advection then read projected velocities, not the P2G value plus dt g of faces between two air
    cells. Static `layers` keeps shapes and the compiled program fixed (one loop body)."""
    fluid = labels == FLUID

    def layer(_, carry):
        out = []
        for (u, known), is_open in zip(carry, faces, strict=True):
            total, count = jnp.zeros_like(u), jnp.zeros(u.shape, jnp.int32)
            for b in range(u.ndim):
                for step in (1, -1):
                    neighbour_known = shifted(known, b, step, False)
                    total = total + jnp.where(neighbour_known, shifted(u, b, step, 0), 0)
                    count = count + neighbour_known
            new = is_open & ~known & (count > 0)
            out.append((jnp.where(new, total / jnp.maximum(count, 1).astype(u.dtype), u), known | new))
        return tuple(out)

    known = [face_touches(fluid, a) & is_open for a, is_open in enumerate(faces)]
    start = tuple((jnp.where(k, u, 0), k) for u, k in zip(velocity, known, strict=True))
    return tuple(u for u, _ in jax.lax.fori_loop(0, layers, layer, start))


def label_cells(x: Float[Array, "n d"], mac: MACGrid, solid: np.ndarray) -> Int[Array, "*cells"]:
    """AIR / FLUID / SOLID per cell: FLUID where a particle sits in a non-solid cell."""
    cell = jnp.floor((x - jnp.asarray(mac.grid.origin, x.dtype)) / mac.dx).astype(jnp.int32)
    cell = jnp.clip(cell, 0, jnp.asarray(mac.cells) - 1)
    occupied = jnp.zeros(mac.cells, bool).at[tuple(cell.T)].set(True)
    return jnp.where(solid, SOLID, jnp.where(occupied, FLUID, AIR)).astype(jnp.int8)


def divergence(velocity: tuple, dx: float) -> Float[Array, "*cells"]:
    """div u per cell, (*cells,): sum_a (u_a at the upper face - u_a at the lower face) / dx."""
    return sum(jnp.diff(u, axis=a) for a, u in enumerate(velocity)) / dx


def gradient(q: Float[Array, "*cells"], faces: tuple) -> tuple:
    """The face gradient of a cell field in grid units, zero on closed faces: one array per axis."""
    grads = []
    for a, is_open in enumerate(faces):
        pad = [(0, 0)] * q.ndim
        pad[a] = (1, 1)
        grads.append(jnp.where(is_open, jnp.pad(jnp.diff(q, axis=a), pad), 0))
    return tuple(grads)


def laplacian(q: Float[Array, "*cells"], fluid: Bool[Array, "*cells"], faces: tuple):
    """L q: sum over open faces of a fluid cell of (q_c - q_neighbour), with q = 0 in air; the
    identity on non-fluid cells (their q stays 0). Symmetric, in grid units."""
    qf = jnp.where(fluid, q, 0)
    Lq = -sum(jnp.diff(g, axis=a) for a, g in enumerate(gradient(qf, faces)))
    return jnp.where(fluid, Lq, q)


def laplacian_diagonal(fluid: Bool[Array, "*cells"], faces: tuple):
    """The diagonal of `laplacian`: open faces per fluid cell, 1 elsewhere (and for a fluid cell
    boxed in by solid)."""
    count = sum(np.take(f, range(f.shape[a] - 1), axis=a).astype(np.int32)
                + np.take(f, range(1, f.shape[a]), axis=a) for a, f in enumerate(faces))
    return jnp.where(fluid & (count > 0), count, 1)


def conjugate_gradients(matvec, b, inverse_diagonal, tolerance: float,
                        max_iterations: int | Int[Array, ""]):
    """Jacobi-preconditioned CG from x = 0 until |r| <= tolerance |b|: (x, (iterations, |r| / |b|))."""
    b_norm = jnp.sqrt(jnp.sum(b * b))
    goal = tolerance * b_norm
    z = inverse_diagonal * b
    initial = (jnp.zeros_like(b), b, z, z, jnp.sum(b * z), jnp.zeros((), jnp.int32))

    def unfinished(carry):
        x, r, z, p, rz, k = carry
        return (jnp.sqrt(jnp.sum(r * r)) > goal) & (k < max_iterations)

    def iterate(carry):
        x, r, z, p, rz, k = carry
        Ap = matvec(p)
        alpha = rz / jnp.sum(p * Ap)
        x, r = x + alpha * p, r - alpha * Ap
        z = inverse_diagonal * r
        rz_new = jnp.sum(r * z)
        return x, r, z, z + (rz_new / rz) * p, rz_new, k + 1

    x, r, _, _, _, k = jax.lax.while_loop(unfinished, iterate, initial)
    residual = jnp.sqrt(jnp.sum(r * r))
    return x, (k, jnp.where(b_norm > 0, residual / jnp.where(b_norm > 0, b_norm, 1), 0.0))


def project(velocity: tuple, labels: Int[Array, "*cells"], faces: tuple, mac: MACGrid, dt,
            tolerance: float, max_iterations: int | Int[Array, ""]) -> tuple[tuple, PressureStats]:
    """The divergence-free part of the face velocity (closed faces already 0) and the solve's stats.

    A fluid region with no air cell (a full, closed tank) makes L singular with constants in its
    null space; the right-hand side then has its mean over fluid cells removed, which makes the
    system consistent (it is already so up to round-off: the walls let nothing through).

    A solve that misses `tolerance` within `max_iterations` gives NaN velocities; so does the
    adjoint solve of reverse mode (its cotangent), so a gradient run reports it too."""
    fluid = labels == FLUID
    rhs = jnp.where(fluid, -mac.dx * divergence(velocity, mac.dx), 0)
    n_fluid = jnp.sum(fluid)
    mean = jnp.sum(rhs) / jnp.maximum(n_fluid, 1)
    rhs = jnp.where(fluid & ~jnp.any(labels == AIR), rhs - mean, rhs)
    inverse_diagonal = 1.0 / laplacian_diagonal(fluid, faces).astype(rhs.dtype)
    matvec = lambda q: laplacian(q, fluid, faces)  # noqa: E731

    def solve(mv, b):  # also the adjoint solve of reverse mode: a failed one poisons the cotangent
        x, (iterations, residual) = conjugate_gradients(mv, b, inverse_diagonal, tolerance, max_iterations)
        return jnp.where(residual <= tolerance, x, jnp.nan), (iterations, residual)

    q, (iterations, residual) = jax.lax.custom_linear_solve(matvec, rhs, solve, symmetric=True, has_aux=True)
    projected = tuple(u - g for u, g in zip(velocity, gradient(q, faces), strict=True))
    converged = residual <= tolerance
    projected = tuple(jnp.where(converged, u, jnp.nan) for u in projected)  # a failed solve is loud
    div = jnp.max(jnp.where(fluid, jnp.abs(divergence(projected, mac.dx)), 0)) * dt
    return projected, PressureStats(iterations, residual, converged, div.astype(residual.dtype))
