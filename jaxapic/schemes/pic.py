"""PIC, the particle-in-cell transfer (Harlow 1964): particles take the interpolated grid velocity.

    P2G  (m v)_i = sum_p w_ip m_p v_p        G2P  v_p = sum_i w_ip v~_i

Stable, but every round trip projects particle velocities onto what the grid can hold, so it
dissipates energy and angular momentum (Jiang et al. 2015, Sec. 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from .base import TransferScheme


@dataclass(frozen=True)
class PIC(TransferScheme):
    name = "pic"
    affine = "none"

    def g2p_velocity(self, particles, sample, params):
        return sample.velocity(), jnp.zeros_like(particles.C)
