"""Conserved quantities and energies of particles and grids (docs/design.md §3 and 4).

Particle angular momentum about the origin counts the affine part (Jiang et al. 2015, Sec. 5.3):

    L = sum_p m_p x_p x v_p + m_p eps:B_p^T,  B_p = C_p D_p   (2D: m_p (x v_y - y v_x + B_yx - B_xy))

and the particle kinetic energy splits into 1/2 m_p |v_p|^2 and the affine part
1/2 m_p tr(C_p D_p C_p^T), with the D_p of the stencil C_p was fitted on: the carried
``Particles.B`` where present (the linear kernel, whose D_p depends on the position), else D_p at
the current positions. Sums are accumulated in float64 when x64 is enabled, whatever the
dtype of the state.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .grid import Grid, GridState
from .kernels import Kernel, inertia_diagonal
from .particles import Particles
from .rotation import axial, cross


def _wide(a):
    return a.astype(jnp.result_type(float))


def particle_diagnostics(particles: Particles, grid: Grid, kernel: Kernel,
                         inertia: Float[Array, "n d d"] | None = None) -> dict[str, Array]:
    """Totals over particles: mass (), linear_momentum (d,), angular_momentum (2D () / 3D (3,)),
    kinetic_energy (), affine_kinetic_energy (). B_p = C_p D_p is ``particles.B`` where carried;
    else D_p comes from `kernel` at the positions on `grid`, or from `inertia`, its diagonal per
    velocity component (row a; ``MACGrid.inertia_rows``)."""
    x, v, m, C = (_wide(a) for a in (particles.x, particles.v, particles.mass, particles.C))
    if particles.B is not None:
        B = _wide(particles.B)
    else:
        if inertia is None:
            inertia = inertia_diagonal(particles.x, grid, kernel)[:, None, :]  # the same for every row
        B = C * _wide(inertia)  # C_p D_p with D_p diagonal per row
    x, v, C, B = x.T, v.T, jnp.moveaxis(C, 0, -1), jnp.moveaxis(B, 0, -1)  # rows: components lead
    d = grid.ndim
    return {
        "mass": jnp.sum(m),
        "linear_momentum": jnp.stack([jnp.sum(m * va) for va in v]),
        "angular_momentum": jnp.sum(m * (cross(x, v) + axial(B)), axis=-1),
        "kinetic_energy": 0.5 * jnp.sum(m * sum(va * va for va in v)),
        "affine_kinetic_energy": 0.5 * jnp.sum(m * sum(C[a, b] * B[a, b] for a in range(d)
                                                       for b in range(d))),
    }


def total_energy(diagnostics: dict) -> np.ndarray:
    """Kinetic + affine kinetic + potential (+ elastic) energy from a run's diagnostics, (T,)."""
    d = diagnostics
    kinetic = d["kinetic_energy"] + d["affine_kinetic_energy"]
    return kinetic + d["potential_energy"] + d.get("elastic_energy", 0.0)


def momentum_scales(particles: Particles) -> dict[str, float]:
    """Scales to normalise momentum drifts by, for fields whose total P or L is zero:
    "P" = sum_p m_p |v_p| and "L" = sum_p m_p |x_p - x_cm| |v_p| (host floats)."""
    m, x, v = (np.asarray(a, np.float64) for a in (particles.mass, particles.x, particles.v))
    speed = np.linalg.norm(v, axis=-1)
    arm = np.linalg.norm(x - np.average(x, axis=0, weights=m), axis=-1)
    return {"P": float(np.sum(m * speed)), "L": float(np.sum(m * arm * speed))}


def grid_kinetic_energy(state: GridState) -> Float[Array, ""]:
    """sum_i 1/2 m_i |v_i|^2, accumulated in float64 when x64 is enabled."""
    return state.rows().kinetic_energy()


def grid_diagnostics(state: GridState, grid: Grid) -> dict[str, Float[Array, "..."]]:
    """Totals over grid nodes: mass, linear_momentum, angular_momentum (about the origin) and
    kinetic_energy = sum_i 1/2 m_i |v_i|^2."""
    m = _wide(state.mass).reshape(-1)
    v = _wide(state.velocity).reshape(-1, grid.ndim)
    p = m[:, None] * v
    x = _wide(grid.node_positions(m.dtype)).reshape(-1, grid.ndim)
    return {
        "mass": jnp.sum(m),
        "linear_momentum": jnp.sum(p, axis=0),
        "angular_momentum": jnp.sum(cross(x.T, p.T), axis=-1),
        "kinetic_energy": grid_kinetic_energy(GridState(m, v)),
    }
