"""Grid forces from particle stress, in the two discretisations the schemes use.

Classical MPM (Sulsky et al. 1994; used with pic, flip, pic_flip, rpic, apic):

    f_i = - sum_p V_p tau_p grad w_ip                       (tau the Kirchhoff stress, V_p initial volume)

MLS-MPM (Hu et al. 2018, Eq. 16-17): the force enters P2G through the affine momentum,

    (m v)_i += sum_p w_ip (-dt V_p D_p^-1 tau_p) d_ip        (D_p^-1 = 4/dx^2 quadratic, 3/dx^2 cubic)
"""

from __future__ import annotations

from jaxtyping import Array, Float

from ..grid import Grid
from ..kernels import Kernel, Stencil
from ..schemes.base import apply_matrix, scatter_vectors_to_nodes


def grid_force(st: Stencil, tau: Float[Array, "d d n"], volume: Float[Array, " n"], grid: Grid):
    """Classical MPM nodal force f_i, component-major (d, *shape), from the Kirchhoff stresses
    tau (d, d, n) (component-major, ``particles.to_rows``)."""
    return scatter_vectors_to_nodes(st, apply_matrix(-volume * tau, st.grad), grid)


def mls_stress_momentum(tau: Float[Array, "d d n"], volume: Float[Array, " n"], dt, kernel: Kernel,
                        grid: Grid) -> Float[Array, "d d n"]:
    """The stress part of MLS-MPM's affine momentum, -dt V_p D_p^-1 tau_p, (d, d, n)."""
    inverse_inertia = kernel.inverse_inertia / grid.dx**2
    return -dt * inverse_inertia * volume * tau
