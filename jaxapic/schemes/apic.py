"""APIC, the affine particle-in-cell transfer (Jiang et al. 2015, Sec. 5).

    P2G  (m v)_i = sum_p w_ip m_p (v_p + C_p d_ip)
    G2P  v_p = sum_i w_ip v~_i,  C_p = B_p D_p^-1,  B_p = sum_i w_ip v~_i d_ip^T

(for the linear kernel C_p = sum_i v~_i (grad w_ip)^T). Conserves angular momentum and keeps the
affine modes, so it is stable and nearly non-dissipative.
"""

from __future__ import annotations

from dataclasses import dataclass

from .base import TransferScheme, gather_from_nodes, interpolate, velocity_gradient


@dataclass(frozen=True)
class APIC(TransferScheme):
    name = "apic"
    affine = "full"

    def g2p_velocity(self, particles, st, before, after, params):
        v_nodes = gather_from_nodes(after.velocity, st)
        return interpolate(st, v_nodes), velocity_gradient(st, v_nodes, self.kernel)
