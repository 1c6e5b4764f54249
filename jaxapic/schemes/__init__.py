"""Transfer schemes, all with the interface of `TransferScheme` (see ``base.py``)."""

from __future__ import annotations

from ..kernels import Kernel, get_kernel
from .apic import APIC as APIC
from .base import SchemeParams as SchemeParams
from .base import TransferScheme as TransferScheme
from .flip import FLIP as FLIP
from .flip import PICFLIP as PICFLIP
from .mls import MLSMPM as MLSMPM
from .pic import PIC as PIC
from .rpic import RPIC as RPIC

SCHEMES: dict[str, type[TransferScheme]] = {s.name: s for s in (PIC, FLIP, PICFLIP, RPIC, APIC, MLSMPM)}


def make_scheme(name: str, kernel: str | Kernel = "quadratic") -> TransferScheme:
    """The scheme called `name` ("pic", "flip", "pic_flip", "rpic", "apic", "mls_mpm") with `kernel`."""
    if name not in SCHEMES:
        raise ValueError(f"unknown scheme {name!r}; allowed: {', '.join(SCHEMES)}")
    return SCHEMES[name](get_kernel(kernel))
