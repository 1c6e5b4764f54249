"""A simulation model: the static stages one step composes, as one frozen, hashable object.

    model = Model(APIC(QUADRATIC), Grid((128, 128), 1 / 128), material=FixedCorotated(),
                  walls=Boundary("sticky", 3))
    state = model.init(particles)
    state = jax.jit(model.step)(state, params, dt)
    diagnostics = model.observe(state, params, dt)

The stages: the transfer `scheme` (P2G / G2P and the position update), the `material` (energy
density, wave speed, return mapping; None for none), the `dynamics` (`Collocated` MPM, or
`Incompressible` on the MAC grid), the `walls` and the `grid`. Changing any of them recompiles;
the traced `Params`, dt and the state never do. The time loop (``jaxapic.loop``), sweeps and
gradients take a `Model`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .diagnostics import particle_diagnostics, subgrid_velocity
from .dynamics import Collocated, Dynamics
from .grid import Grid
from .materials import Material
from .particles import Particles
from .physics.boundary import Boundary
from .physics.stability import cfl_number
from .schemes import TransferScheme
from .state import Params, State

PARTICLE_AXIS = "particles"


@functools.partial(jax.jit, static_argnums=0)
def _initial_state(model: Model, particles: Particles) -> State:
    return model.dynamics.initial_state(model, particles)


@dataclass(frozen=True)
class Model:
    """The static configuration of a simulation (see the module docstring)."""

    scheme: TransferScheme
    grid: Grid
    material: Material | None = None
    dynamics: Dynamics = Collocated()
    walls: Boundary = Boundary()

    def __post_init__(self):
        if self.dynamics.staggered and not self.scheme.staggered:
            raise ValueError(f"{type(self.scheme).__name__} does not run on the MAC grid of "
                             f"{type(self.dynamics).__name__} (it carries no stress)")
        if self.material is not None and not self.dynamics.carries_stress:
            raise ValueError(f"{type(self.dynamics).__name__} dynamics carries no material "
                             f"(got {type(self.material).__name__})")

    def prepare(self, particles: Particles) -> Particles:
        """An initial state in the scheme's representation (``TransferScheme.prepare``, with the
        scheme's internal state) with the material's internal state (``Material.internal_state``),
        each entry where `particles` lack it."""
        particles = self.scheme.prepare(particles)
        if self.material is not None:
            particles = particles.with_internal_defaults(
                self.material.internal_state(particles.num, particles.ndim, particles.x.dtype))
        return particles

    def init(self, particles: Particles) -> State:
        """Step 0 of `particles` (public layout, from `prepare`). Where the scheme carries
        B_p = C_p D_p (the linear kernel) and `particles` lack it, it is filled from C with D_p at
        the current positions. Jitted with the model static: run op by op, its P2G compiled some
        sixty single-op programs per particle count (half the compile time of a short run)."""
        return _initial_state(self, particles)

    def step_function(self, particle_axis: str | None = None):
        """The pure ``step(state, params, dt) -> state``. `particle_axis` names the mesh axis the
        particles are split over inside ``shard_map`` (`sharded_step`; collocated dynamics)."""
        return self.dynamics.make_step(self, particle_axis)

    def step(self, state: State, params: Params, dt) -> State:
        """One step (pure; wrap it in ``jax.jit``)."""
        return self.step_function()(state, params, dt)

    def observe(self, state: State, params: Params, dt) -> dict:
        """Every diagnostic of a state (docs/design.md §4), accumulated in float64 when enabled."""
        p = state.particles
        diag = particle_diagnostics(p, self.grid, self.scheme.kernel, self.dynamics.inertia(self, p.x))
        wide = jnp.result_type(float)
        diag["grid_kinetic_energy"] = state.grid_kinetic_energy
        diag["subgrid_velocity"] = subgrid_velocity(p, self.grid, self.scheme, self.dynamics.staggered)
        gravity = jnp.asarray(params.gravity, wide)
        diag["potential_energy"] = -jnp.sum(p.mass.astype(wide) * (p.x.astype(wide) @ gravity))
        if self.material is not None:
            psi = jax.vmap(self.material.energy_density, in_axes=(0, 0, None, 0))(
                p.F, p.J, params.material, p.internal)
            diag["elastic_energy"] = jnp.sum(p.volume.astype(wide) * psi.astype(wide))
        diag["out_of_domain"] = state.out_of_domain.astype(wide)  # float: diffrax fills save buffers with inf
        speed = jnp.sqrt(jnp.max(jnp.sum(p.v.astype(wide) ** 2, axis=-1)))
        material_wide = jax.tree.map(lambda a: jnp.asarray(a, wide), params.material)
        diag["cfl"] = cfl_number(self.material, material_wide, p.mass.astype(wide), p.volume.astype(wide),
                                 speed, jnp.asarray(dt, wide), self.grid.dx)  # what the dt guard checks
        if state.pressure is not None:
            diag["pressure_iterations"] = state.pressure.iterations.astype(wide)
            diag["pressure_residual"] = state.pressure.residual.astype(wide)
            diag["pressure_converged"] = state.pressure.converged.astype(wide)
            diag["divergence"] = state.pressure.divergence.astype(wide)
        return diag

    def sharded_step(self, devices, state: State):
        """A step over particles split evenly over `devices` (``jax.shard_map``): each device runs
        ``step_function(PARTICLE_AXIS)`` on its share, scattering into its own copy of the grid, and
        the copies are summed (``psum``): the per-thread grids of a CPU peer, or several GPUs.
        `state` gives the pytree structure (B present or not); the particle count must be a
        multiple of the device count."""
        n, count = state.particles.num, len(devices)
        if n % count:
            raise ValueError(f"{n} particles cannot be split evenly over {count} devices; choose a "
                             "device count that divides the particle count")
        mesh = jax.sharding.Mesh(np.asarray(devices), (PARTICLE_AXIS,))
        split, whole = jax.sharding.PartitionSpec(PARTICLE_AXIS), jax.sharding.PartitionSpec()
        # the State of PartitionSpecs as a tree map, not State(...): its fields are annotated as arrays
        specs = jax.tree_util.tree_map_with_path(
            lambda path, _: split if path[0].name == "particles" else whole, state)
        return jax.shard_map(self.step_function(PARTICLE_AXIS), mesh=mesh, in_specs=(specs, whole, whole),
                             out_specs=specs)
