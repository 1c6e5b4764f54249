"""A pytest plugin (``-p toy_registry``) that registers one new scheme and one new material the way a
contributor would, a class each plus one registry line, for `test_registry.py` to check that every
shared property test picks them up with no other change."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from jaxapic.materials import MATERIALS, Material, lame_parameters
from jaxapic.materials.fixed_corotated import elastic_wave_speed
from jaxapic.schemes import SCHEMES, TransferScheme


@dataclass(frozen=True)
class ToyPIC(TransferScheme):
    """PIC written anew: the interpolated velocity, no affine part."""

    name = "toy_pic"

    def g2p_velocity(self, particles, sample, params):
        return sample.velocity(), jnp.zeros_like(particles.C)


@dataclass(frozen=True)
class ToyStVenantKirchhoff(Material):
    """psi = mu |E|^2 + lambda/2 (tr E)^2, E = (F^T F - I) / 2."""

    name = "toy_stvk"
    kind = "elastic"

    def energy_density(self, F, J, params, internal=None):
        mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
        E = 0.5 * (F.T @ F - jnp.eye(F.shape[-1], dtype=F.dtype))
        return mu * jnp.sum(E * E) + 0.5 * lam * jnp.trace(E) ** 2

    def wave_speed(self, params, density):
        return elastic_wave_speed(params, density)


SCHEMES[ToyPIC.name] = ToyPIC
MATERIALS[ToyStVenantKirchhoff.name] = ToyStVenantKirchhoff
