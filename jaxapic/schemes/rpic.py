"""RPIC, rigid particle-in-cell (Jiang et al. 2015, Sec. 4): each particle also carries an angular
velocity omega_p, kept as the skew part of ``Particles.C`` (C_p = [omega_p]_x).

    P2G  (m v)_i = sum_p w_ip m_p (v_p + omega_p x d_ip)
    G2P  v_p = sum_i w_ip v~_i,  L_p = sum_i w_ip d_ip x v~_i,  omega_p = K_p^-1 L_p,
         K_p = tr(D_p) I - D_p

On the MAC grid (one stencil per velocity component) omega_p is the least-squares rigid fit to
the face velocities, with K_p built from each component's D_p (``rotation.rotational_inertia``).

With the linear kernel, whose D_p depends on the position, the particles also carry
B_p = [omega_p]_x D_p (its axial part is K_p omega_p = L_p) and the next P2G adds B_p grad w_ip, as
APIC does (``TransferScheme.carries_moment``).

Conserves angular momentum but still damps the non-rigid affine modes.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..rotation import axial, rotational_inertia, skew
from .base import TransferScheme, safe_divide


@dataclass(frozen=True)
class RPIC(TransferScheme):
    name = "rpic"
    affine = "rigid"

    def g2p_velocity(self, particles, sample, params):
        # K_p is diagonal (tensor-product kernels); it vanishes only where L_p does (the linear
        # kernel on grid lines), and there omega_p = 0.
        omega = safe_divide(axial(sample.affine_moment()), rotational_inertia(sample.inertia()))
        return sample.velocity(), skew(omega, sample.ndim)
