"""What both mpm88 peers share: the step's constants, rounded as jaxapic rounds them, and the
interface they implement.

jaxapic computes each constant in the particles' dtype from Python floats (``jnp.asarray(dt,
dtype)``, weakly typed scalars), so the peers take the same values: e.g. the MLS stress factor is
``(-dt) * (4 / dx^2)`` with both factors rounded to the dtype first, the quadratic kernel's D_p is
``0.25 * dx^2`` (``kernels.Kernel.inertia_1d``), and the clamp interval is
``inside_bounds(grid) +- 1e-3 dx`` formed in float64 and then rounded (``dynamics.collocated``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

QUADRATIC_SHIFT = 0.5  # the first stencil node is floor(X - 0.5) (kernels.Kernel.shift)
QUADRATIC_INVERSE_INERTIA = 4.0  # D_p^-1 = 4 / dx^2 (kernels.Kernel.inverse_inertia)


@dataclass(frozen=True)
class StepConstants:
    """The scalars of one mpm88 step, each a Python float holding a value exact in `dtype`.

    Attributes:
        shape: grid nodes per axis, (2,) ints.
        dx, dt: node spacing (length) and time step (time).
        origin: position of node (0, 0), (2,).
        dt_gravity: dt * g per axis, (2,), length/time.
        stress_scale: (-dt) * D_p^-1 = -4 dt / dx^2; times V_p tau_p it is the MLS stress momentum.
        bulk_modulus, neg_bulk_modulus: K and -K (stress units).
        inertia: the diagonal of D_p, 0.25 dx^2 (length^2).
        lo, hi: the particle clamp interval per axis, (2,) each (length).
        thickness: wall thickness in nodes.
    """

    shape: tuple[int, int]
    dx: float
    dt: float
    origin: tuple[float, float]
    dt_gravity: tuple[float, float]
    stress_scale: float
    bulk_modulus: float
    neg_bulk_modulus: float
    inertia: float
    lo: tuple[float, float]
    hi: tuple[float, float]
    thickness: int


def step_constants(shape, dx: float, dt: float, gravity, bulk_modulus: float, thickness: int,
                   origin=(0.0, 0.0), dtype=np.float64) -> StepConstants:
    """The constants of jaxapic's mpm88 step for a 2D grid of `shape` nodes, rounded to `dtype`."""
    real = np.dtype(dtype).type
    if real not in (np.float32, np.float64):
        raise ValueError(f"dtype = {dtype!r}: allowed: float32, float64")
    shape = tuple(int(n) for n in shape)
    if len(shape) != 2:
        raise ValueError(f"shape = {list(shape)}: the mpm88 peers are 2D")
    origin64 = np.asarray(origin, np.float64)
    upper = origin64 + (np.asarray(shape) - 1) * dx
    margin = 1e-3 * dx
    lo = origin64 + QUADRATIC_SHIFT * dx + margin  # kernels.inside_bounds, then dynamics.collocated
    hi = upper + (1 + QUADRATIC_SHIFT - 2) * dx - margin
    dt_r = real(dt)
    K = real(bulk_modulus)
    as_float = lambda a: tuple(float(real(v)) for v in a)  # noqa: E731
    return StepConstants(
        shape=shape,
        dx=float(real(dx)),
        dt=float(dt_r),
        origin=as_float(origin64),
        dt_gravity=tuple(float(dt_r * real(g)) for g in gravity),
        stress_scale=float(-dt_r * real(QUADRATIC_INVERSE_INERTIA / dx**2)),
        bulk_modulus=float(K),
        neg_bulk_modulus=float(-K),
        inertia=float(real(1.0 / QUADRATIC_INVERSE_INERTIA) * real(dx**2)),
        lo=as_float(lo),
        hi=as_float(hi),
        thickness=int(thickness),
    )


def particle_arrays(x, v, C, J, mass, volume, dtype):
    """The particle fields as contiguous numpy arrays of `dtype`: x, v (n, 2), C (n, 2, 2), J, mass,
    volume (n,) (scalar mass and volume are broadcast)."""
    x = np.ascontiguousarray(x, dtype)
    n = x.shape[0]
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"x has shape {x.shape}; expected (n, 2)")
    shaped = lambda a, shape: np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype), shape))  # noqa: E731
    return (x, shaped(v, (n, 2)), shaped(C, (n, 2, 2)), shaped(J, (n,)), shaped(mass, (n,)),
            shaped(volume, (n,)))
