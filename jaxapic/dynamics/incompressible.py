"""The incompressible step on the staggered MAC grid (Jiang et al. 2015, Sec. 6; Bridson 2015,
Ch. 4-7): P2G to the faces -> gravity -> walls -> pressure projection (``physics.fluid``) -> G2P from
the faces, then the particles move through the divergence-free face velocity with an explicit
Runge-Kutta step of diffrax (`Incompressible.advection`, midpoint RK2 by default).

After the projection the face velocity is extrapolated into air (`fluid.extrapolate_into_air`, as
far as the kernel and the advection reach) and then reflected into the walls, so G2P and the
advection read only projected velocities.

Walls are ``Boundary.thickness`` solid cells, free-slip (kind "slip") or no-slip ("sticky"), or
just the domain edge ("none", free-slip). Particles pushed into a wall by the advection are put
back on its surface (the wall's position condition); `State.out_of_domain` counts only those
clamped because their stencils would leave the grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .. import mac as staggered
from ..particles import Particles, from_rows, to_rows
from ..physics import fluid
from ..physics.boundary import Boundary
from ..state import Params, State
from .base import Dynamics

# explicit Runge-Kutta steps of the particle advection, from diffrax
ADVECTION = {"euler": diffrax.Euler, "midpoint": diffrax.Midpoint, "heun": diffrax.Heun,
             "ralston": diffrax.Ralston, "bosh3": diffrax.Bosh3}


def wall_thickness(boundary: Boundary) -> int:
    """Solid cells per side of the walls (0: only the domain edge)."""
    return boundary.thickness if boundary.kind in ("slip", "sticky") else 0


def particle_bounds(mac: staggered.MACGrid, kernel, thickness: int):
    """(stencil_lo, stencil_hi, lo, hi), each (d,): the positions whose stencils fit the face grids,
    and within them the fluid region the particles are kept in (inside the wall layer)."""
    fit_lo, fit_hi = mac.inside_bounds(kernel)
    origin, cells = np.asarray(mac.grid.origin), np.asarray(mac.cells)
    margin = 1e-3 * mac.dx
    lo = np.maximum(fit_lo, origin + thickness * mac.dx) + margin
    hi = np.minimum(fit_hi, origin + (cells - thickness) * mac.dx) - margin
    return fit_lo, fit_hi, lo, hi


def accelerate_faces(faces_state: staggered.FaceState, open_faces: tuple, gravity, dt) -> tuple:
    """Face velocities after gravity, u_a + dt g_a, on open faces that carry mass; 0 elsewhere."""
    return tuple(jnp.where((m > 0) & is_open, u + dt * jnp.asarray(gravity, u.dtype)[a], 0.0)
                 for a, (m, u, is_open) in enumerate(zip(faces_state.mass, faces_state.velocity, open_faces,
                                                         strict=True)))


@dataclass(frozen=True)
class Incompressible(Dynamics):
    """A liquid on the MAC grid, kept divergence-free by a pressure projection (no material).

    Attributes:
        advection: the explicit Runge-Kutta step of the particles (a key of ADVECTION).
        pressure_tolerance: the relative residual |r|/|b| the pressure CG must reach; None: by the
            state's precision (``fluid.pressure_tolerance``: 1e-8 float64, 1e-5 float32).
        pressure_max_iterations: CG iterations allowed.
    """

    advection: Literal["euler", "midpoint", "heun", "ralston", "bosh3"] = "midpoint"
    pressure_tolerance: float | None = None
    pressure_max_iterations: int = 2000

    name = "incompressible"
    staggered = True
    carries_stress = False

    def __post_init__(self):
        if self.advection not in ADVECTION:
            raise ValueError(f'Incompressible(advection="{self.advection}"): allowed: {", ".join(ADVECTION)}')

    def initial_state(self, model, particles: Particles) -> State:
        """Its grid kinetic energy is that of the P2G of `particles` to the faces outside the walls'
        solid layer, as every later step counts it."""
        scheme, grid = model.scheme, model.grid
        mac = staggered.MACGrid(grid)
        particles = scheme.with_moment(particles, mac.inertia_rows(particles.x, scheme.kernel))
        grid_ke = staggered.p2g(scheme, particles, mac).kinetic_energy(
            fluid.open_faces(fluid.solid_cells(mac, wall_thickness(model.walls))))
        zero, count = jnp.zeros((), particles.x.dtype), jnp.zeros((), jnp.int32)
        return State(particles, count, zero, count, grid_ke, fluid.PressureStats.zero(particles.x.dtype))

    def inertia(self, model, x):
        return staggered.MACGrid(model.grid).inertia_rows(x, model.scheme.kernel)

    def make_step(self, model, particle_axis: str | None = None):
        if particle_axis is not None:
            raise ValueError("particle sharding runs the collocated grid only, not the incompressible "
                             "dynamics")
        scheme, boundary, grid = model.scheme, model.walls, model.grid
        mac = staggered.MACGrid(grid)
        thickness = wall_thickness(boundary)
        no_slip = boundary.kind == "sticky"
        solid = fluid.solid_cells(mac, thickness)
        faces = fluid.open_faces(solid)
        fit_lo, fit_hi, lo, hi = particle_bounds(mac, scheme.kernel, thickness)
        kernel = scheme.kernel
        layers = fluid.extrapolation_layers(kernel.order, grid.ndim)
        solver = ADVECTION[self.advection]()

        def keep_inside(x):
            return jnp.clip(x, jnp.asarray(lo, x.dtype), jnp.asarray(hi, x.dtype))

        def step(state: State, params: Params, dt) -> State:
            p = state.particles
            rows = to_rows(p)
            dt = jnp.asarray(dt, p.x.dtype)
            stencils = mac.stencils_rows(rows.x, kernel)
            with jax.named_scope("p2g"):
                before = staggered.p2g_rows(scheme, rows, mac, stencils)
            with jax.named_scope("grid_update"):
                velocity = accelerate_faces(before, faces, params.gravity, dt)
                labels = fluid.label_cells(p.x, mac, solid)
            with jax.named_scope("pressure"):
                tolerance = fluid.pressure_tolerance(self.pressure_tolerance, p.x.dtype)
                velocity, stats = fluid.project(velocity, labels, faces, mac, dt, tolerance,
                                                self.pressure_max_iterations)
                velocity = fluid.extrapolate_into_air(velocity, labels, faces, layers)
                velocity = fluid.extend_into_walls(velocity, thickness, no_slip)
            after = staggered.FaceState(before.mass, velocity)
            with jax.named_scope("g2p"):
                moved = staggered.g2p_rows(scheme, rows, before, after, mac, params.scheme, stencils)
                moved = from_rows(moved)
            with jax.named_scope("advect"):
                term = diffrax.ODETerm(
                    lambda t, x, args: staggered.interpolate_velocity(velocity, keep_inside(x), mac, kernel))
                zero = jnp.zeros((), p.x.dtype)
                solver_state = solver.init(term, zero, dt, p.x, None)
                x = solver.step(term, zero, dt, p.x, None, solver_state, False)[0]
                outside = (x < jnp.asarray(fit_lo, x.dtype)) | (x >= jnp.asarray(fit_hi, x.dtype))
                out = jnp.sum(jnp.any(outside, axis=-1)).astype(jnp.int32)
            particles = moved.replace(x=keep_inside(x))  # with G2P's v, C (and B)
            return State(particles, state.step + 1, state.time + dt, out, after.kinetic_energy(faces), stats)

        return step
