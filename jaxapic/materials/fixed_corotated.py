"""Fixed corotated elasticity (Stomakhin et al. 2012): psi(F) = mu |F - R|^2 + lambda/2 (J - 1)^2,
R the closest proper rotation to F (``materials.polar``)."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..rotation import determinant
from .base import Material, lame_parameters
from .polar import polar_rotation


def elastic_wave_speed(params, density):
    """The P-wave speed sqrt((lambda + 2 mu) / rho) of an isotropic elastic solid."""
    mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
    return ((lam + 2 * mu) / density) ** 0.5


@dataclass(frozen=True)
class FixedCorotated(Material):
    """Defined for every F, inverted (det F <= 0) included, where it pushes back towards det F = 1."""

    name = "fixed_corotated"
    kind = "elastic"

    def energy_density(self, F, J, params, internal=None):
        mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
        R = polar_rotation(F)
        return mu * jnp.sum((F - R) ** 2) + 0.5 * lam * (determinant(F) - 1) ** 2

    def wave_speed(self, params, density):
        return elastic_wave_speed(params, density)
