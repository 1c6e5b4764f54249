"""The CFL guard: wave speeds of the materials and the time step they allow.

An explicit MPM step is stable while information crosses less than a cell per step,
(c + |v|_max) dt / dx < 1, with c the material's fastest wave speed: the P wave
sqrt((lambda + 2 mu) / rho) of an elastic solid, sqrt(K / rho) of the weakly compressible fluid.
``time.dt = "auto"`` takes dt = cfl * dx / (c + |v|_max) with the CFL number ``time.cfl``
(default 0.4, a safety factor of 2.5); a given dt whose CFL number exceeds 1 is rejected unless
``time.allow_unstable = true``. The run's ``cfl`` diagnostic is the same number, `cfl_number`,
evaluated on the state after every step.
"""

from __future__ import annotations

import math

import numpy as np
from jaxtyping import Array, Float

from ..materials import Material, MaterialParams

CFL_LIMIT = 1.0


def wave_speed(material: Material | None, params: MaterialParams, density):
    """Fastest wave speed of the material (``Material.wave_speed``; 0 without one), length/time."""
    return 0.0 if material is None else material.wave_speed(params, density)


def cfl_number(material: Material | None, params: MaterialParams, mass: Float[Array | np.ndarray, " n"],
               volume: Float[Array | np.ndarray, " n"], max_speed, dt, dx: float):
    """(c + max_speed) dt / dx with c the `wave_speed` at the lightest particle's density m / V (the
    lightest carries the fastest wave); both the guard and the ``cfl`` diagnostic use it."""
    density = (mass / volume).min()
    return (wave_speed(material, params, density) + max_speed) * dt / dx


def free_fall_speed(gravity, extent) -> float:
    """sqrt(2 |g| h): the speed reached falling the domain's height h along g (`extent`, (d,))."""
    g = np.asarray(gravity, float)
    return math.sqrt(2 * abs(float(np.asarray(extent, float) @ g)))
