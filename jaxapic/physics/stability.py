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

import jax
import numpy as np
from jaxtyping import Array, Float

from ..options import ConfigError
from .materials import MaterialParams, lame_parameters

CFL_LIMIT = 1.0


def wave_speed(model: str, params: MaterialParams, density):
    """Fastest wave speed of the material (0 without one), length/time. Written with ``** 0.5`` so
    that `density` and `params` may be numbers (the guard, in float64) or traced arrays (the
    ``cfl`` diagnostic)."""
    if model == "elastic":
        mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
        return ((lam + 2 * mu) / density) ** 0.5
    if model == "fluid_wc":
        return (params.bulk_modulus / density) ** 0.5
    return 0.0


def cfl_number(model: str, params: MaterialParams, mass: Float[Array, " n"], volume: Float[Array, " n"],
               max_speed, dt, dx: float):
    """(c + max_speed) dt / dx with c the `wave_speed` at the lightest particle's density m / V (the
    lightest carries the fastest wave); both the guard and the ``cfl`` diagnostic use it."""
    density = (mass / volume).min()
    return (wave_speed(model, params, density) + max_speed) * dt / dx


def free_fall_speed(gravity, extent) -> float:
    """sqrt(2 |g| h): the speed reached falling the domain's height h along g (`extent`, (d,))."""
    g = np.asarray(gravity, float)
    return math.sqrt(2 * abs(float(np.asarray(extent, float) @ g)))


def resolve_dt(dt, cfl: float, allow_unstable: bool, model: str, params: MaterialParams,
               particles, dx: float, fall_speed: float = 0.0) -> float:
    """The time step to use: `dt` checked against the CFL limit, or chosen when dt == "auto".

    An incompressible liquid has no wave speed to resolve; its speed bound is the larger of the
    initial speeds and `fall_speed` (`free_fall_speed` of the domain), since it speeds up as it
    falls and dt is fixed for the run."""
    mass, volume = np.asarray(particles.mass, float), np.asarray(particles.volume, float)
    v_max = max(float(np.max(np.linalg.norm(np.asarray(particles.v), axis=-1))), fall_speed)
    material = jax.tree.map(float, params)  # host floats: the guard's arithmetic is float64
    c = float(cfl_number(model, material, mass, volume, 0.0, 1.0, 1.0))  # (c + 0) x 1 / 1
    speed = c + v_max
    if dt == "auto":
        if speed == 0:
            raise ConfigError('time.dt = "auto": nothing moves (no material, no initial velocity); '
                              "give time.dt as a number")
        return cfl * dx / speed
    number = float(cfl_number(model, material, mass, volume, v_max, dt, dx))
    if number > CFL_LIMIT and not allow_unstable:
        raise ConfigError(
            f"time.dt = {dt!r}: CFL number (wave speed {c:.4g} + max speed {v_max:.4g}) x dt / dx = "
            f"{number:.3g} > {CFL_LIMIT}; allowed: dt <= {CFL_LIMIT * dx / speed:.4g} "
            '(or time.dt = "auto", or time.allow_unstable = true)'
        )
    return float(dt)
