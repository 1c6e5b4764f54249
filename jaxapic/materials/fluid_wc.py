"""The weakly compressible fluid of the mpm88 example: psi(J) = K (J - 1 - log J), so the Kirchhoff
stress is tau = K (J - 1) I; J is tracked per particle (``tracks = "J"``)."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from .base import Material


@dataclass(frozen=True)
class WeaklyCompressibleFluid(Material):
    name = "fluid_wc"
    kind = "fluid"
    tracks = "J"

    def energy_density(self, F, J, params, internal=None):
        return params.bulk_modulus * (J - 1 - jnp.log(J))

    def wave_speed(self, params, density):
        """The sound speed sqrt(K / rho)."""
        return (params.bulk_modulus / density) ** 0.5
