"""APIC, the affine particle-in-cell transfer (Jiang et al. 2015, Sec. 5).

    P2G  (m v)_i = sum_p w_ip m_p (v_p + C_p d_ip)
    G2P  v_p = sum_i w_ip v~_i,  C_p = B_p D_p^-1,  B_p = sum_i w_ip v~_i d_ip^T

(for the linear kernel C_p = sum_i v~_i (grad w_ip)^T; its D_p depends on the position, so the
particles also carry B_p = C_p D_p and the next P2G adds B_p grad w_ip instead of w_ip C_p d_ip,
Sec. 5.3). Conserves angular momentum and keeps the affine modes, so it is stable and nearly
non-dissipative.

On the MAC grid row a of C_p is the affine vector c_ap of velocity component a, from that
component's stencil (Jiang et al. 2015, Sec. 6); with smooth kernels it conserves angular momentum
(Ding, Shinar & Schroeder 2020).
"""

from __future__ import annotations

from dataclasses import dataclass

from .base import GridSample, TransferScheme


def affine_fit(sample: GridSample, kernel):
    """APIC's G2P: the interpolated velocity (d, n) and C_p = B_p D_p^-1 (d, d, n) (MLS-MPM's too)."""
    return sample.velocity(), sample.velocity_gradient(kernel)


@dataclass(frozen=True)
class APIC(TransferScheme):
    name = "apic"
    affine = "full"

    def g2p_velocity(self, particles, sample, params):
        return affine_fit(sample, self.kernel)
