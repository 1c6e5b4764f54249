"""FLIP (Brackbill & Ruppel 1986; Brackbill 1988) and the PIC/FLIP blend.

FLIP adds the interpolated grid *change* to the particle's own velocity; the blend with ratio a is

    v_p = a (v_p + sum_i w_ip (v~_i - v_i)) + (1 - a) sum_i w_ip v~_i

with v_i the grid velocity after P2G and v~_i after the grid update. a = 1 is FLIP (energy kept,
noisy), a = 0 is PIC. The ratio is a traced parameter (``SchemeParams.flip_ratio``), so it can be
vmapped over and differentiated.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from .base import GridSample, TransferScheme


def blend_velocity(v, sample: GridSample, ratio):
    """The PIC/FLIP blend of ratio a of particle velocities v (d, n), rearranged as
    a v_p + sum_i w_ip (v~_i - a v_i) so that G2P gathers one node field (``GridSample.blend``);
    a = 1 is FLIP, a = 0 is exactly PIC."""
    return ratio * v + sample.blend(ratio)


@dataclass(frozen=True)
class FLIP(TransferScheme):
    name = "flip"
    affine = "none"

    def g2p_velocity(self, particles, sample, params):
        return blend_velocity(particles.v, sample, 1.0), jnp.zeros_like(particles.C)


@dataclass(frozen=True)
class PICFLIP(TransferScheme):
    name = "pic_flip"
    affine = "none"

    def g2p_velocity(self, particles, sample, params):
        ratio = jnp.asarray(params.flip_ratio, particles.v.dtype)
        return blend_velocity(particles.v, sample, ratio), jnp.zeros_like(particles.C)
