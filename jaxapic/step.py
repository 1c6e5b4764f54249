"""One simulation step as a single pure function: P2G -> grid update -> G2P -> advection.

    step = advect . g2p . grid_update . p2g            (Jiang et al. 2015, Alg. 1; Hu et al. 2018)

P2G scatters mass and momentum (with the scheme's affine part; for ``mls_mpm`` also the stress
impulse). The grid update adds the classical MPM stress force (every other scheme), gravity and
the wall condition. G2P gives new velocities and affine matrices; the velocity gradient updates
F <- (I + dt grad v) F and J <- (1 + dt tr grad v) J, and particles move x <- x + dt v. A particle
that would leave the region where its stencil fits inside the grid is clamped back and counted.

With ``physics.model = "none"``, no walls and dt = 0 a step is exactly one P2G -> G2P round trip.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .diagnostics import grid_kinetic_energy
from .grid import Grid, GridState
from .kernels import inside_bounds, stencil
from .particles import Particles
from .physics.boundary import Boundary
from .physics.forces import grid_force, mls_stress_momentum
from .physics.materials import MATERIALS, Material, MaterialParams
from .schemes.base import (
    SchemeParams,
    TransferScheme,
    gather_from_nodes,
    gradient_of_interpolant,
    safe_divide,
)

MODELS = ("none", "elastic", "fluid_wc")
ELASTIC_MATERIALS = ("fixed_corotated", "neo_hookean")


@dataclass(frozen=True)
class Physics:
    """Static choice of material model: ``model`` none | elastic | fluid_wc and, for elastic, the
    ``material`` fixed_corotated | neo_hookean."""

    model: str = "none"
    material: str = "fixed_corotated"

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f'physics.model = "{self.model}": allowed: {", ".join(MODELS)}')
        if self.model == "elastic" and self.material not in ELASTIC_MATERIALS:
            raise ValueError(f'physics.material = "{self.material}": allowed: {", ".join(ELASTIC_MATERIALS)}')

    @property
    def constitutive(self) -> Material | None:
        """The energy-density model, or None for ``model = "none"``."""
        if self.model == "none":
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
        out_of_domain: particles clamped back into the grid during the last step, () int.
        grid_kinetic_energy: sum_i 1/2 m_i |v_i|^2 of the last step's updated grid, () (float64
            when x64 is enabled).
    """

    particles: Particles
    step: Int[Array, ""]
    time: Float[Array, ""]
    out_of_domain: Int[Array, ""]
    grid_kinetic_energy: Float[Array, ""]


def initial_state(particles: Particles, scheme: TransferScheme, grid: Grid) -> State:
    """Step 0; its grid kinetic energy is that of the P2G of `particles`."""
    zero = jnp.zeros((), particles.x.dtype)
    grid_ke = grid_kinetic_energy(scheme.p2g(particles, grid))
    return State(particles, jnp.zeros((), jnp.int32), zero, jnp.zeros((), jnp.int32), grid_ke)


def particle_stress(material: Material | None, particles: Particles, params: MaterialParams):
    """Kirchhoff stress of every particle, (n, d, d), or None without a material."""
    if material is None:
        return None
    return jax.vmap(material.kirchhoff_stress, in_axes=(0, 0, None))(particles.F, particles.J, params)


def make_step(scheme: TransferScheme, physics: Physics, boundary: Boundary, grid: Grid):
    """A pure ``step(state, params, dt) -> state`` for this static configuration."""
    material = physics.constitutive
    mls = scheme.force_form == "mls"
    lo, hi = inside_bounds(grid, scheme.kernel)
    margin = 1e-3 * grid.dx  # clamp strictly inside [lo, hi), clear of rounding in floor(X - shift)
    lo, hi = lo + margin, hi - margin

    def step(state: State, params: Params, dt) -> State:
        p = state.particles
        dt = jnp.asarray(dt, p.x.dtype)
        st = stencil(p.x, grid, scheme.kernel)
        with jax.named_scope("p2g"):
            tau = particle_stress(material, p, params.material)
            stress = None
            if mls and tau is not None:
                stress = mls_stress_momentum(tau, p.volume, dt, scheme.kernel, grid)
            before = scheme.p2g(p, grid, params.scheme, st=st, extra_affine_momentum=stress)
        with jax.named_scope("grid_update"):
            acceleration = jnp.broadcast_to(jnp.asarray(params.gravity, p.x.dtype), before.velocity.shape)
            if tau is not None and not mls:
                acceleration = acceleration + safe_divide(grid_force(st, tau, p.volume, grid),
                                                          before.mass[..., None])
            velocity = jnp.where(before.mass[..., None] > 0, before.velocity + dt * acceleration, 0.0)
            after = GridState(before.mass, boundary.apply(velocity, grid))
        with jax.named_scope("g2p"):
            moved = scheme.g2p(p, before, after, grid, params.scheme, st=st)
            v, C = moved.v, moved.C
            grad_v = C if mls else gradient_of_interpolant(st, gather_from_nodes(after.velocity, st))
            eye = jnp.eye(grid.ndim, dtype=p.x.dtype)
            F = (eye + dt * grad_v) @ p.F
            J = p.J * (1 + dt * jnp.trace(grad_v, axis1=-2, axis2=-1))
        with jax.named_scope("advect"):
            x = p.x + dt * v
            clamped = jnp.clip(x, jnp.asarray(lo, x.dtype), jnp.asarray(hi, x.dtype))
            out = jnp.sum(jnp.any(clamped != x, axis=-1)).astype(jnp.int32)
        particles = eqx.tree_at(lambda q: (q.x, q.v, q.C, q.F, q.J), p, (clamped, v, C, F, J))
        return State(particles, state.step + 1, state.time + dt, out, grid_kinetic_energy(after))

    return step

