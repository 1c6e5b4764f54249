"""How a step goes through the grid: `Collocated` MPM on the nodes, `Incompressible` liquids on the
MAC grid (``base.Dynamics`` is the interface)."""

from .base import Dynamics as Dynamics
from .collocated import Collocated as Collocated
from .incompressible import ADVECTION as ADVECTION
from .incompressible import Incompressible as Incompressible
from .incompressible import particle_bounds as particle_bounds
from .incompressible import wall_thickness as wall_thickness

DYNAMICS: dict[str, type[Dynamics]] = {d.name: d for d in (Collocated, Incompressible)}
