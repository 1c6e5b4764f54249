"""Constitutive models, one file each, all with the interface of `Material` (``base.py``).

    fixed_corotated  psi(F) = mu |F - R|^2 + lambda/2 (J - 1)^2        (Stomakhin et al. 2012)
    neo_hookean      psi(F) = mu/2 (tr F^T F - d) - mu log J + lambda/2 (log J)^2
    fluid_wc         psi(J) = K (J - 1 - log J)                        (tau = K (J - 1) I)
    drucker_prager   sand: Hencky elasticity in a Drucker-Prager cone   (Klár et al. 2016)
    snow             fixed corotated, hardened, clamped singular values (Stomakhin et al. 2013)
    von_mises        Hencky elasticity, J2 radial return                (metal-like)

A new material: one file here and one entry in `MATERIALS`.
"""

from __future__ import annotations

from .base import Material as Material
from .base import MaterialParams as MaterialParams
from .base import lame_parameters as lame_parameters
from .drucker_prager import DruckerPrager as DruckerPrager
from .drucker_prager import DruckerPragerParams as DruckerPragerParams
from .fixed_corotated import FixedCorotated as FixedCorotated
from .fluid_wc import WeaklyCompressibleFluid as WeaklyCompressibleFluid
from .hencky import signed_svd as signed_svd
from .neo_hookean import NeoHookean as NeoHookean
from .polar import closest_rotation_3d as closest_rotation_3d
from .polar import polar_rotation as polar_rotation
from .snow import Snow as Snow
from .snow import SnowParams as SnowParams
from .von_mises import VonMises as VonMises
from .von_mises import VonMisesParams as VonMisesParams

MATERIALS: dict[str, type[Material]] = {
    m.name: m for m in (FixedCorotated, NeoHookean, WeaklyCompressibleFluid, DruckerPrager, Snow, VonMises)
}


def material_names(kind: str) -> tuple[str, ...]:
    """The registered materials of `kind` ("elastic", "elastoplastic" or "fluid")."""
    return tuple(name for name, m in MATERIALS.items() if m.kind == kind)
