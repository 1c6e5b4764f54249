"""Compressible neo-Hookean elasticity: psi(F) = mu/2 (tr F^T F - d) - mu log J + lambda/2 (log J)^2."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ..rotation import determinant
from .base import Material, lame_parameters
from .fixed_corotated import elastic_wave_speed


@dataclass(frozen=True)
class NeoHookean(Material):
    """Undefined (NaN) for det F <= 0, so an inverted particle poisons the run; use fixed_corotated
    where inversion can happen."""

    name = "neo_hookean"
    kind = "elastic"

    def energy_density(self, F, J, params, internal=None):
        mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
        log_det = jnp.log(determinant(F))
        return 0.5 * mu * (jnp.sum(F * F) - F.shape[-1]) - mu * log_det + 0.5 * lam * log_det**2

    def wave_speed(self, params, density):
        return elastic_wave_speed(params, density)
