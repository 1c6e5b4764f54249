"""MLS-MPM, the moving-least-squares material point method (Hu et al. 2018).

The transfers are APIC's (C_p = B_p D_p^-1); what differs is how stress reaches the grid: instead
of a separate force with kernel gradients, the stress impulse joins the affine momentum in P2G,

    (m v)_i = sum_p w_ip (m_p v_p + (m_p C_p - dt V_p D_p^-1 tau_p) d_ip)

and C_p doubles as the velocity gradient in F <- (I + dt C_p) F. It needs a kernel with constant
D_p (quadratic, cubic); with the linear kernel D_p is singular on grid lines.
"""

from __future__ import annotations

from dataclasses import dataclass

from .apic import affine_fit
from .base import TransferScheme


@dataclass(frozen=True)
class MLSMPM(TransferScheme):
    name = "mls_mpm"
    affine = "full"
    force_form = "mls"
    staggered = False

    def __post_init__(self):
        if self.kernel.inverse_inertia is None:
            raise ValueError(
                f'MLSMPM(kernel={self.kernel.name}): MLS-MPM needs a constant D_p; allowed kernels: '
                '"quadratic", "cubic"'
            )

    def g2p_velocity(self, particles, sample, params):
        return affine_fit(sample, self.kernel)
