"""The collocated MPM step: P2G -> grid update -> G2P -> F update and return mapping -> positions.

    step = advect . g2p . grid_update . p2g            (Jiang et al. 2015, Alg. 1; Hu et al. 2018)

P2G scatters mass and momentum (with the scheme's affine part; for ``mls_mpm`` also the stress
impulse). The grid update adds the classical MPM stress force (every other scheme), gravity and
the wall condition. G2P gives new velocities and affine matrices; the velocity gradient updates
F <- (I + dt grad v) F, the material's return mapping projects F (plasticity), J = det F of the
projected F (a material that reads J alone, ``tracks = "J"``, integrates J <- (1 + dt tr grad v) J
instead), and the scheme moves the particles (``TransferScheme.update_positions``, x + dt v by
default). A particle that would leave the region where its stencil fits inside the grid is clamped back and
counted.

Without a material, walls or gravity and with dt = 0 a step is exactly one P2G -> G2P round trip.

The step computes in the component-major layout (``particles.to_rows``, ``grid.GridRows``): one
transpose of each particle field in and out, and in between only elementwise arithmetic on
contiguous rows, flat scatters and gathers (docs/performance.md).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ..grid import GridRows
from ..kernels import inertia_diagonal, inside_bounds, stencil_rows
from ..particles import Particles, from_rows, to_rows
from ..physics.forces import grid_force, mls_stress_momentum
from ..rotation import components, determinant, matmul, trace
from ..schemes.base import GridSample, safe_divide
from ..state import Params, State
from .base import Dynamics


def particle_stress(material, particles: Particles, params):
    """Kirchhoff stress of every particle, (d, d, n), of particles in the `to_rows` layout, or None
    without a material."""
    if material is None:
        return None
    return jax.vmap(material.kirchhoff_stress, in_axes=(-1, 0, None, -1), out_axes=-1)(
        particles.F, particles.J, params, particles.internal)


def return_mapping(material, F, internal: dict, params):
    """The material's plastic projection of every particle: (F (d, d, n), internal), rows layout."""
    if material is None:
        return F, internal
    return jax.vmap(material.return_mapping, in_axes=(-1, -1, None), out_axes=-1)(F, internal, params)


@dataclass(frozen=True)
class Collocated(Dynamics):
    """MPM on the grid nodes: stress (a `Material`), gravity and walls act on the node velocities."""

    name = "collocated"
    staggered = False
    carries_stress = True

    def initial_state(self, model, particles: Particles) -> State:
        scheme, grid = model.scheme, model.grid
        inertia = inertia_diagonal(particles.x, grid, scheme.kernel)[:, None, :]
        particles = scheme.with_moment(particles, inertia)
        zero, count = jnp.zeros((), particles.x.dtype), jnp.zeros((), jnp.int32)
        grid_ke = scheme.p2g_rows(to_rows(particles), grid).kinetic_energy()
        return State(particles, count, zero, count, grid_ke)

    def make_step(self, model, particle_axis: str | None = None):
        """`particle_axis` names the mesh axis the particles are split over inside ``shard_map``: the
        grid fields are summed over it, so every device holds the whole grid, and the clamp count too."""
        scheme, material, boundary, grid = model.scheme, model.material, model.walls, model.grid
        tracks_J = material is not None and material.tracks == "J"  # else J = det F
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
                acceleration = [jnp.broadcast_to(g, grid.shape) for g in components(gravity)]
                if tau is not None and not mls:
                    force = grid_force(st, tau, p.volume, grid)
                    if particle_axis is not None:
                        force = jax.lax.psum(force, particle_axis)
                    acceleration = [a + safe_divide(f, before.mass)
                                    for a, f in zip(acceleration, components(force), strict=True)]
                velocity = jnp.stack([jnp.where(before.mass > 0, u + dt * a, 0.0) for u, a in
                                      zip(components(before.velocity), acceleration, strict=True)])
                after = GridRows(before.mass, boundary.apply(velocity, grid))
            with jax.named_scope("g2p"):
                sample = GridSample.collocated(st, before, after, grid, particle_axis)
                moved = scheme.g2p_sample(p, sample, params.scheme)
                if mls:
                    grad_v = moved.C
                else:
                    grad_v = sample.gradient()
                F = p.F + dt * matmul(grad_v, p.F)  # (I + dt grad v) F
                # moved.internal: the scheme's G2P state (PolyPIC's modes) beside the material's
                F, internal = return_mapping(material, F, moved.internal, params.material)
                # after the return mapping: J = det of the projected (elastic) F of a plastic material
                J = p.J * (1 + dt * trace(grad_v)) if tracks_J else determinant(F)
            moved = moved.replace(F=F, J=J, internal=internal)
            with jax.named_scope("advect"):
                x = components(scheme.update_positions(p, moved, sample, params.scheme, dt))
                clamped = [jnp.clip(xa, float(lo[a]), float(hi[a])) for a, xa in enumerate(x)]
                moved_back = functools.reduce(jnp.logical_or,
                                              [c != xa for c, xa in zip(clamped, x, strict=True)])
                out = jnp.sum(moved_back).astype(jnp.int32)
                if particle_axis is not None:
                    out = jax.lax.psum(out, particle_axis)
            particles = from_rows(moved.replace(x=jnp.stack(clamped)))
            return State(particles, state.step + 1, state.time + dt, out, after.kinetic_energy())

        return step
