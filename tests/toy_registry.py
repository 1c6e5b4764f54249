"""A pytest plugin (``-p toy_registry``) that registers one new scheme (with a traced parameter of its
own) and one new material the way a contributor would, each one class (its file) plus one registry
line, for `test_registry.py` to check that every shared property test and the config, build and
gradient layers pick them up with no other change."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxapic.materials import MATERIALS, Material, lame_parameters
from jaxapic.materials.fixed_corotated import elastic_wave_speed
from jaxapic.parameters import parameter
from jaxapic.schemes import SCHEMES, SchemeParams, TransferScheme


class ToyParams(SchemeParams):
    """The toy's own traced parameter, declared in its file (``TransferScheme.params_type``)."""

    toy_gain: Float[Array, "*batch"] | float = parameter(1.0, "scale of the toy's G2P velocity", "scheme",
                                                         positive=True)


@dataclass(frozen=True)
class ToyPIC(TransferScheme):
    """PIC written anew, its G2P velocity scaled by `toy_gain` (1: exactly PIC)."""

    name = "toy_pic"
    params_type = ToyParams

    def g2p_velocity(self, particles, sample, params):
        # the shared property tests hand every scheme the base SchemeParams: there the gain is 1
        gain = jnp.asarray(getattr(params, "toy_gain", 1.0), particles.v.dtype)
        return gain * sample.velocity(), jnp.zeros_like(particles.C)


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
