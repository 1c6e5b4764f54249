"""From a validated `Config` to a runnable experiment: grid, scheme, physics, walls, the initial
particles, the traced parameters and the time step (``time.dt = "auto"`` resolved, CFL-checked).

Everything here happens before any compute, so bad input fails fast with a `ConfigError`.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .config import Config
from .grid import Grid
from .mac import MACGrid
from .memory import check_fits, run_bytes
from .options import ConfigError
from .particles import Particles
from .physics import fluid
from .physics.boundary import Boundary
from .physics.materials import MaterialParams
from .physics.stability import free_fall_speed, resolve_dt
from .scenes import build_scene, check_initial_state
from .schemes import SchemeParams, TransferScheme, make_scheme
from .simulate import Run, frame_steps, simulate
from .step import Params, Physics, State, initial_state, particle_bounds, wall_thickness


@dataclass(frozen=True)
class Experiment:
    """Everything one run needs; `run()` executes it."""

    config: Config
    grid: Grid
    scheme: TransferScheme
    physics: Physics
    boundary: Boundary
    particles: Particles
    params: Params
    dt: float

    @property
    def resolved_config(self) -> Config:
        """The config with ``time.dt`` replaced by the dt actually used (for output files)."""
        return dataclasses.replace(self.config, time=dataclasses.replace(self.config.time, dt=self.dt))

    def initial_state(self) -> State:
        return initial_state(self.particles, self.scheme, self.grid, self.physics, self.boundary)

    @property
    def particle_devices(self) -> int:
        """How many devices a single run splits its particles over (``devices`` of the config):
        on the CPU the largest count <= ``devices`` (0: one per core) and <= ``jax.device_count()``
        that divides the particle count; 1 on a GPU (one device) and for the MAC grid."""
        if self.physics.model == "incompressible" or jax.default_backend() != "cpu":
            return 1
        count = min(self.config.devices or os.cpu_count() or 1, jax.device_count())
        while self.particles.num % count:
            count -= 1
        return count

    def run(self, steps: int | None = None, progress: bool = False) -> Run:
        steps = self.config.time.steps if steps is None else steps
        check_memory([self])
        t = self.config.time
        return simulate(self.scheme, self.physics, self.boundary, self.grid, self.particles, self.params,
                        self.dt, steps, t.save_every, progress=progress,
                        diagnostics_every=t.diagnostics_every, devices=self.particle_devices)


def check_memory(exps: list[Experiment], frames_held: bool = True) -> None:
    """Refuse (ConfigError), before compiling, a run or a sweep's batch of runs of one signature that
    would not fit in memory (`jaxapic.memory`); `frames_held`: every frame stays in memory (sweeps,
    `Experiment.run`), else one (``jaxapic run`` writes them as it goes)."""
    exp, t = exps[0], exps[0].config.time
    frames = len(frame_steps(t.steps, t.save_every)) if frames_held else 1
    parts = run_bytes(exp.grid.shape, exp.physics.model == "incompressible", exp.particles.num,
                      exp.scheme.kernel.support, np.dtype(exp.config.precision).itemsize, t.steps, frames)
    check_fits(parts, len(exps), f"grid.shape = {list(exp.grid.shape)}, {exp.particles.num} particles, "
                                 f"time.steps = {t.steps}, time.save_every = {t.save_every}")


def params_gravity(config: Config) -> tuple:
    """physics.gravity, zeros when absent."""
    g = config.physics.gravity
    return g if g is not None else (0.0,) * len(config.grid.shape)


def check_inside_walls(particles: Particles, grid: Grid, scheme: TransferScheme, boundary: Boundary,
                       source: str) -> None:
    """Incompressible runs keep the particles inside the wall layer; refuse a scene that starts in it."""
    thickness = wall_thickness(boundary)
    _, _, lo, hi = particle_bounds(MACGrid(grid), scheme.kernel, thickness)
    x = np.asarray(particles.x)
    outside = np.any((x < lo) | (x > hi), axis=-1)
    if outside.any():
        raise ConfigError(
            f"{source}: {int(outside.sum())} of {particles.num} particles start inside the walls or where "
            f"their {scheme.kernel.name} stencil leaves the MAC grid (first: particle "
            f"{int(np.argmax(outside))} at {x[np.argmax(outside)].tolist()}); allowed positions: "
            f"{lo.round(6).tolist()} <= x <= {hi.round(6).tolist()} per axis "
            f"(boundary.thickness = {thickness})"
        )


def make_params(config: Config, dtype) -> Params:
    """The traced parameters a config sets (gravity, material constants, flip ratio)."""
    ph = config.physics
    gravity = params_gravity(config)
    scalar = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return Params(
        gravity=jnp.asarray(gravity, dtype),
        material=MaterialParams(scalar(ph.youngs_modulus), scalar(ph.poisson_ratio), scalar(ph.bulk_modulus)),
        scheme=SchemeParams(scalar(config.scheme.flip_ratio)),
    )


def build(config: Config) -> Experiment:
    """Validate the scene against the grid and resolve dt; raises ConfigError on bad input."""
    if config.precision == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError('precision = "float64" needs 64-bit JAX: call '
                          'jax.config.update("jax_enable_x64", True) first (the jaxapic command does)')
    grid = config.make_grid()
    scheme = make_scheme(config.scheme.name, config.scheme.kernel)
    ph = config.physics
    tolerance = fluid.pressure_tolerance(ph.pressure_tolerance, config.precision)
    physics = Physics(ph.model, ph.material, ph.advection, tolerance, ph.pressure_max_iterations)
    boundary = Boundary(config.boundary.kind, config.boundary.thickness)
    particles = build_scene(config.scene.kind, config.scene.params, grid, config.precision, config.seed)
    source = f'scene.kind = "{config.scene.kind}"'
    if config.scene.kind == "file":
        source += f" ({config.scene.params['path']})"
    check_initial_state(particles, grid, scheme.kernel, source)
    fall_speed = 0.0
    if physics.model == "incompressible":
        check_inside_walls(particles, grid, scheme, boundary, source)
        fall_speed = free_fall_speed(params_gravity(config), grid.upper - grid.lower)
    params = make_params(config, config.precision)
    t = config.time
    dt = resolve_dt(t.dt, t.cfl, t.allow_unstable, physics.model, params.material, particles, grid.dx,
                    fall_speed)
    return Experiment(config, grid, scheme, physics, boundary, scheme.prepare(particles), params, dt)
