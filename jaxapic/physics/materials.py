"""Constitutive models, each defined by its energy density so stress comes from ``jax.grad``.

    fixed_corotated  psi(F) = mu |F - R|^2 + lambda/2 (J - 1)^2        (Stomakhin et al. 2012)
    neo_hookean      psi(F) = mu/2 (tr F^T F - d) - mu log J + lambda/2 (log J)^2
    fluid_wc         psi(J) = K (J - 1 - log J), so the Kirchhoff stress is tau = K (J - 1) I
                     (the weakly compressible fluid of the mpm88 example; J is tracked per particle)

Energies are per unit initial volume; the Kirchhoff stress is tau = P F^T = dpsi/dF F^T (elastic)
or J dpsi/dJ I (fluid). The rotation R of the polar decomposition F = R S comes from a scaled
Newton iteration (Higham 1986), not an SVD, so values and derivatives stay finite at F = I and at
repeated singular values, where SVD derivatives divide by sigma_i - sigma_j.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

POLAR_ITERATIONS = 12


def lame_parameters(youngs_modulus, poisson_ratio):
    """(mu, lambda) from Young's modulus E and Poisson's ratio nu."""
    mu = youngs_modulus / (2 * (1 + poisson_ratio))
    lam = youngs_modulus * poisson_ratio / ((1 + poisson_ratio) * (1 - 2 * poisson_ratio))
    return mu, lam


def polar_rotation(F: Float[Array, "d d"]) -> Float[Array, "d d"]:
    """R of the polar decomposition F = R S (R a rotation for det F > 0).

    2D: closed form, R = rotation by the angle of (F00 + F11, F10 - F01). 3D: the scaled Newton
    iteration X <- (g X + X^-T / g) / 2, g = (|X^-1| / |X|)^(1/2) (Frobenius norms; Higham 1986),
    which converges quadratically for det F != 0. Both are smooth at F = I and at repeated
    singular values."""
    if F.shape[-1] == 2:
        c, s = F[0, 0] + F[1, 1], F[1, 0] - F[0, 1]
        degenerate = c * c + s * s == 0  # F = [[a, b], [b, -a]]: any rotation is closest; take I
        norm = jnp.sqrt(jnp.where(degenerate, 1.0, c * c + s * s))
        c, s = jnp.where(degenerate, 1.0, c / norm), jnp.where(degenerate, 0.0, s / norm)
        return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])

    def body(_, X):
        Xinv_T = jnp.linalg.inv(X).T
        g = jnp.sqrt(jnp.linalg.norm(Xinv_T) / jnp.linalg.norm(X))
        return 0.5 * (g * X + Xinv_T / g)

    return jax.lax.fori_loop(0, POLAR_ITERATIONS, body, F)


class MaterialParams(eqx.Module):
    """Traced material constants (vmap and grad reach them).

    Attributes:
        youngs_modulus: E, stress units (elastic models).
        poisson_ratio: nu in (-1, 0.5) (elastic models).
        bulk_modulus: K, stress units (fluid_wc).
    """

    youngs_modulus: Float[Array, ""] | float = 1e4
    poisson_ratio: Float[Array, ""] | float = 0.2
    bulk_modulus: Float[Array, ""] | float = 400.0


@dataclass(frozen=True)
class Material:
    """A constitutive model; ``tracks`` says which particle field it reads ("F" or "J")."""

    name: ClassVar[str] = ""
    tracks: ClassVar[str] = "F"

    def energy_density(self, F, J, params: MaterialParams):
        """psi per unit initial volume of one particle (F (d, d), J ())."""
        raise NotImplementedError

    def kirchhoff_stress(self, F, J, params: MaterialParams):
        """tau (d, d) of one particle, from jax.grad of the energy density."""
        if self.tracks == "J":
            dpsi_dJ = jax.grad(self.energy_density, argnums=1)(F, J, params)
            return J * dpsi_dJ * jnp.eye(F.shape[-1], dtype=F.dtype)
        P = jax.grad(self.energy_density, argnums=0)(F, J, params)
        return P @ F.T


@dataclass(frozen=True)
class FixedCorotated(Material):
    name = "fixed_corotated"

    def energy_density(self, F, J, params):
        mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
        R = polar_rotation(F)
        det = jnp.linalg.det(F)
        return mu * jnp.sum((F - R) ** 2) + 0.5 * lam * (det - 1) ** 2


@dataclass(frozen=True)
class NeoHookean(Material):
    name = "neo_hookean"

    def energy_density(self, F, J, params):
        mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
        log_det = jnp.log(jnp.linalg.det(F))
        return 0.5 * mu * (jnp.sum(F * F) - F.shape[-1]) - mu * log_det + 0.5 * lam * log_det**2


@dataclass(frozen=True)
class WeaklyCompressibleFluid(Material):
    name = "fluid_wc"
    tracks = "J"

    def energy_density(self, F, J, params):
        return params.bulk_modulus * (J - 1 - jnp.log(J))


MATERIALS = {m.name: m for m in (FixedCorotated, NeoHookean, WeaklyCompressibleFluid)}
