"""One simulation step as a single pure function: P2G -> grid update -> G2P -> advection.

    step = advect . g2p . grid_update . p2g            (Jiang et al. 2015, Alg. 1; Hu et al. 2018)

P2G scatters mass and momentum (with the scheme's affine part; for ``mls_mpm`` also the stress
impulse). The grid update adds the classical MPM stress force (every other scheme), gravity and
the wall condition. G2P gives new velocities and affine matrices; the velocity gradient updates
F <- (I + dt grad v) F, J = det F (the weakly compressible fluid tracks J <- (1 + dt tr grad v) J
instead), and particles move x <- x + dt v. A particle that would leave the region where its
stencil fits inside the grid is clamped back and counted.

With ``physics.model = "none"``, no walls and dt = 0 a step is exactly one P2G -> G2P round trip.

``physics.model = "incompressible"`` steps on the staggered MAC grid instead (Jiang et al. 2015,
Sec. 6; Bridson 2015, Ch. 4-7): P2G to the faces -> gravity -> walls -> pressure projection
(``physics.fluid``) -> G2P from the faces, then the particles move through the divergence-free
face velocity with an explicit Runge-Kutta step of diffrax (``physics.advection``, midpoint RK2
by default).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import mac as staggered
from .grid import Grid, GridRows
from .kernels import inertia_diagonal, inside_bounds, stencil_rows
from .particles import Particles, from_rows, to_rows
from .physics import fluid
from .physics.boundary import Boundary
from .physics.forces import grid_force, mls_stress_momentum
from .physics.materials import MATERIALS, Material, MaterialParams
from .rotation import determinant, matmul, trace
from .schemes.base import (
    SchemeParams,
    TransferScheme,
    gather_from_nodes,
    gradient_of_interpolant,
    safe_divide,
)

MODELS = ("none", "elastic", "fluid_wc", "incompressible")
ELASTIC_MATERIALS = ("fixed_corotated", "neo_hookean")
# explicit Runge-Kutta steps of the incompressible particle advection, from diffrax
ADVECTION = {"euler": diffrax.Euler, "midpoint": diffrax.Midpoint, "heun": diffrax.Heun,
             "ralston": diffrax.Ralston, "bosh3": diffrax.Bosh3}


@dataclass(frozen=True)
class Physics:
    """Static choice of material model: ``model`` none | elastic | fluid_wc | incompressible and,
    for elastic, the ``material`` fixed_corotated | neo_hookean. For incompressible: the particle
    ``advection`` (a key of ADVECTION) and the pressure solve's relative ``pressure_tolerance`` (None:
    by the state's precision, ``fluid.pressure_tolerance``: 1e-8 float64, 1e-5 float32) and
    ``pressure_max_iterations``."""

    model: str = "none"
    material: str = "fixed_corotated"
    advection: str = "midpoint"
    pressure_tolerance: float | None = None
    pressure_max_iterations: int = 2000

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f'physics.model = "{self.model}": allowed: {", ".join(MODELS)}')
        if self.model == "elastic" and self.material not in ELASTIC_MATERIALS:
            raise ValueError(f'physics.material = "{self.material}": allowed: {", ".join(ELASTIC_MATERIALS)}')
        if self.advection not in ADVECTION:
            raise ValueError(f'physics.advection = "{self.advection}": allowed: {", ".join(ADVECTION)}')

    @property
    def constitutive(self) -> Material | None:
        """The energy-density model, or None for ``model = "none"`` and ``"incompressible"``."""
        if self.model in ("none", "incompressible"):
            return None
        return MATERIALS["fluid_wc" if self.model == "fluid_wc" else self.material]()


class Params(eqx.Module):
    """Every traced parameter of a step (vmap and grad reach them; new values never recompile).

    Attributes:
        gravity: (d,) acceleration, length/time^2.
        material: MaterialParams (E, nu, K).
        scheme: SchemeParams (flip_ratio).
    """

    gravity: Float[Array, " d"]
    material: MaterialParams = MaterialParams()
    scheme: SchemeParams = SchemeParams()


class State(eqx.Module):
    """The simulation state between steps.

    Attributes:
        particles: the material points.
        step: steps taken, () int.
        time: simulated time, ().
        out_of_domain: particles clamped back into the grid during the last step, () int (in a
            recorded state of ``time.diagnostics_every = k``: summed over the k steps since the
            previous record, ``simulate.advance_interval``).
        grid_kinetic_energy: sum_i 1/2 m_i |v_i|^2 of the last step's updated grid, () (float64
            when x64 is enabled).
        pressure: the last pressure solve's `fluid.PressureStats` (incompressible runs; else None;
            in a recorded state, the worst of the solves since the previous record).
    """

    particles: Particles
    step: Int[Array, ""]
    time: Float[Array, ""]
    out_of_domain: Int[Array, ""]
    grid_kinetic_energy: Float[Array, ""]
    pressure: fluid.PressureStats | None = None


def initial_state(particles: Particles, scheme: TransferScheme, grid: Grid,
                  physics: Physics | None = None, boundary: Boundary | None = None) -> State:
    """Step 0; its grid kinetic energy is that of the P2G of `particles` (to the MAC faces for
    the incompressible model, over the faces outside `boundary`'s wall layer, as every later
    step counts them). Where the scheme carries B_p = C_p D_p (the linear kernel) and
    `particles` lack it, it is filled from C with D_p at the current positions."""
    zero = jnp.zeros((), particles.x.dtype)
    count = jnp.zeros((), jnp.int32)
    if physics is not None and physics.model == "incompressible":
        mac = staggered.MACGrid(grid)
        particles = scheme.with_moment(particles, mac.inertia_rows(particles.x, scheme.kernel))
        thickness = 0 if boundary is None else wall_thickness(boundary)
        grid_ke = staggered.p2g(scheme, particles, mac).kinetic_energy(
            fluid.open_faces(fluid.solid_cells(mac, thickness)))
        return State(particles, count, zero, count, grid_ke, fluid.PressureStats.zero(particles.x.dtype))
    particles = scheme.with_moment(particles, inertia_diagonal(particles.x, grid, scheme.kernel)[:, None, :])
    return State(particles, count, zero, count, scheme.p2g_rows(to_rows(particles), grid).kinetic_energy())


def particle_stress(material: Material | None, particles: Particles, params: MaterialParams):
    """Kirchhoff stress of every particle, (d, d, n), of particles in the `to_rows` layout, or None
    without a material."""
    if material is None:
        return None
    return jax.vmap(material.kirchhoff_stress, in_axes=(-1, 0, None), out_axes=-1)(
        particles.F, particles.J, params)


def make_step(scheme: TransferScheme, physics: Physics, boundary: Boundary, grid: Grid,
              particle_axis: str | None = None):
    """A pure ``step(state, params, dt) -> state`` for this static configuration.

    The state keeps the public layout; the step computes in the component-major one
    (``particles.to_rows``, ``grid.GridRows``): one transpose of each particle field in and out,
    and in between only elementwise arithmetic on contiguous rows, flat scatters and gathers.

    `particle_axis` names the mesh axis the particles are split over when the step runs inside
    ``shard_map`` (`shard_particles`): the grid fields are summed over it, so every device holds
    the whole grid, and the clamp count too (collocated grid only)."""
    if physics.model == "incompressible":
        if particle_axis is not None:
            raise ValueError("particle sharding runs the collocated grid only, not physics.model = "
                             '"incompressible"')
        return make_incompressible_step(scheme, physics, boundary, grid)
    material = physics.constitutive
    tracks_J = material is not None and material.tracks == "J"  # fluid_wc; else J = det F
    mls = scheme.force_form == "mls"
    lo, hi = inside_bounds(grid, scheme.kernel)
    margin = 1e-3 * grid.dx  # clamp strictly inside [lo, hi), clear of rounding in floor(X - shift)
    lo, hi = lo + margin, hi - margin

    def step(state: State, params: Params, dt) -> State:
        p = to_rows(state.particles)
        dt = jnp.asarray(dt, p.x.dtype)
        st = stencil_rows(p.x, grid, scheme.kernel)
        with jax.named_scope("p2g"):
            tau = particle_stress(material, p, params.material)
            stress = None
            if mls and tau is not None:
                stress = mls_stress_momentum(tau, p.volume, dt, scheme.kernel, grid)
            before = scheme.p2g_rows(p, grid, params.scheme, st=st, extra_affine_momentum=stress,
                                     particle_axis=particle_axis)
        with jax.named_scope("grid_update"):
            gravity = jnp.asarray(params.gravity, p.x.dtype)
            acceleration = [jnp.broadcast_to(g, grid.shape) for g in gravity]
            if tau is not None and not mls:
                force = grid_force(st, tau, p.volume, grid)
                if particle_axis is not None:
                    force = jax.lax.psum(force, particle_axis)
                acceleration = [a + safe_divide(f, before.mass)
                                for a, f in zip(acceleration, force, strict=True)]
            velocity = jnp.stack([jnp.where(before.mass > 0, u + dt * a, 0.0)
                                  for u, a in zip(before.velocity, acceleration, strict=True)])
            after = GridRows(before.mass, boundary.apply(velocity, grid))
        with jax.named_scope("g2p"):
            moved = scheme.g2p_rows(p, before, after, grid, params.scheme, st=st)
            grad_v = moved.C if mls else gradient_of_interpolant(st, gather_from_nodes(after.velocity, st))
            F = p.F + dt * matmul(grad_v, p.F)  # (I + dt grad v) F
            J = p.J * (1 + dt * trace(grad_v)) if tracks_J else determinant(F)
        with jax.named_scope("advect"):
            x = p.x + dt * moved.v
            clamped = jnp.stack([jnp.clip(xa, float(lo[a]), float(hi[a])) for a, xa in enumerate(x)])
            moved_back = functools.reduce(jnp.logical_or, [c != xa for c, xa in zip(clamped, x, strict=True)])
            out = jnp.sum(moved_back).astype(jnp.int32)
            if particle_axis is not None:
                out = jax.lax.psum(out, particle_axis)
        particles = from_rows(moved.replace(x=clamped, F=F, J=J))
        return State(particles, state.step + 1, state.time + dt, out, after.kinetic_energy())

    return step



PARTICLE_AXIS = "particles"


def shard_particles(step_of_axis, devices, state: State):
    """A step over particles split evenly over `devices` (``jax.shard_map``): each device runs
    ``step_of_axis(PARTICLE_AXIS)`` (a `make_step` with that `particle_axis`) on its share,
    scattering into its own copy of the grid, and the copies are summed (``psum``): the
    per-thread grids of a CPU peer, or several GPUs. `state` gives the pytree structure (B
    present or not); the particle count must be a multiple of the device count."""
    n, count = state.particles.num, len(devices)
    if n % count:
        raise ValueError(f"{n} particles cannot be split evenly over {count} devices; choose a "
                         "device count that divides the particle count")
    mesh = jax.sharding.Mesh(np.asarray(devices), (PARTICLE_AXIS,))
    split, whole = jax.sharding.PartitionSpec(PARTICLE_AXIS), jax.sharding.PartitionSpec()
    specs = State(jax.tree.map(lambda _: split, state.particles), whole, whole, whole, whole, None)
    return jax.shard_map(step_of_axis(PARTICLE_AXIS), mesh=mesh, in_specs=(specs, whole, whole),
                         out_specs=specs)


def wall_thickness(boundary: Boundary) -> int:
    """Solid cells per side of an incompressible run's walls (0: only the domain edge)."""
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


def make_incompressible_step(scheme: TransferScheme, physics: Physics, boundary: Boundary, grid: Grid):
    """The MAC-grid step of ``physics.model = "incompressible"``: ``step(state, params, dt)``.

    After the projection the face velocity is extrapolated into air (`fluid.extrapolate_into_air`,
    as far as the kernel and the advection reach) and then reflected into the walls, so G2P and
    the advection read only projected velocities.

    Walls are ``boundary.thickness`` solid cells, free-slip (``boundary.kind = "slip"``) or
    no-slip (``"sticky"``), or just the domain edge (``"none"``, free-slip). Particles pushed into
    a wall by the advection are put back on its surface (the wall's position condition);
    `out_of_domain` counts only those clamped because their stencils would leave the grid."""
    mac = staggered.MACGrid(grid)
    thickness = wall_thickness(boundary)
    no_slip = boundary.kind == "sticky"
    solid = fluid.solid_cells(mac, thickness)
    faces = fluid.open_faces(solid)
    fit_lo, fit_hi, lo, hi = particle_bounds(mac, scheme.kernel, thickness)
    kernel = scheme.kernel
    layers = fluid.extrapolation_layers(kernel.order, grid.ndim)
    solver = ADVECTION[physics.advection]()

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
            tolerance = fluid.pressure_tolerance(physics.pressure_tolerance, p.x.dtype)
            velocity, stats = fluid.project(velocity, labels, faces, mac, dt, tolerance,
                                            physics.pressure_max_iterations)
            velocity = fluid.extrapolate_into_air(velocity, labels, faces, layers)
            velocity = fluid.extend_into_walls(velocity, thickness, no_slip)
        after = staggered.FaceState(before.mass, velocity)
        with jax.named_scope("g2p"):
            moved = from_rows(staggered.g2p_rows(scheme, rows, before, after, mac, params.scheme, stencils))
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
