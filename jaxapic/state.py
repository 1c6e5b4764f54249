"""The traced pytrees of a simulation: the state between steps and the parameters of a step."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Float, Int

from .materials import MaterialParams
from .parameters import parameter
from .particles import Particles
from .physics.fluid import PressureStats
from .schemes import SchemeParams


class Params(eqx.Module):
    """Every traced parameter of a step (vmap and grad reach them; new values never recompile).

    Attributes:
        gravity: (d,) acceleration, length/time^2.
        material: MaterialParams (E, nu, K).
        scheme: SchemeParams (flip_ratio).
    """

    # *batch: () for one run, or the leading axes of a batch of runs that jax.vmap maps over
    gravity: Float[Array, "*batch d"] = parameter(None, "gravitational acceleration; default 0", "physics",
                                             kind="vector")
    material: MaterialParams = MaterialParams()
    scheme: SchemeParams = SchemeParams()


class State(eqx.Module):
    """The simulation state between steps.

    Attributes:
        particles: the material points.
        step: steps taken, () int.
        time: simulated time, ().
        out_of_domain: particles clamped back into the grid during the last step, () int (in a
            recorded state of a loop with ``diagnostics_every = k``: summed over the k steps since
            the previous record, ``loop.advance_interval``).
        grid_kinetic_energy: sum_i 1/2 m_i |v_i|^2 of the last step's updated grid, () (float64
            when x64 is enabled).
        pressure: the last pressure solve's `fluid.PressureStats` (the incompressible dynamics; else
            None; in a recorded state, the worst of the solves since the previous record).
    """

    particles: Particles
    # ints, but floats inside diffrax's loop, which promotes integer leaves (`loop.StepSolver`)
    step: Int[Array, ""] | Float[Array, ""]
    time: Float[Array, ""]
    out_of_domain: Int[Array, ""] | Float[Array, ""]
    grid_kinetic_energy: Float[Array, ""]
    pressure: PressureStats | None = None
