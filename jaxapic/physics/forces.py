"""Grid forces from particle stress, in the two discretisations the schemes use.

Classical MPM (Sulsky et al. 1994; used with pic, flip, pic_flip, rpic, apic):

    f_i = - sum_p V_p tau_p grad w_ip                       (tau the Kirchhoff stress, V_p initial volume)

MLS-MPM (Hu et al. 2018, Eq. 16-17): the force enters P2G through the affine momentum,

    (m v)_i += sum_p w_ip (-dt V_p D_p^-1 tau_p) d_ip        (D_p^-1 = 4/dx^2 quadratic, 3/dx^2 cubic)
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ..grid import Grid
from ..kernels import Kernel, Stencil
from ..schemes.base import scatter_vectors_to_nodes


def grid_force(st: Stencil, tau: Float[Array, "n d d"], volume: Float[Array, " n"], grid: Grid):
    """Classical MPM nodal force f_i, (*shape, d)."""
    pair_force = -volume[:, None, None] * jnp.einsum("pab,psb->psa", tau, st.grad)
    return scatter_vectors_to_nodes(st, pair_force, grid)


def mls_stress_momentum(tau: Float[Array, "n d d"], volume: Float[Array, " n"], dt, kernel: Kernel,
                        grid: Grid) -> Float[Array, "n d d"]:
    """The stress part of MLS-MPM's affine momentum, -dt V_p D_p^-1 tau_p, (n, d, d)."""
    inverse_inertia = kernel.inverse_inertia / grid.dx**2
    return -dt * inverse_inertia * volume[:, None, None] * tau
