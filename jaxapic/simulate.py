"""Time loops: whole runs compiled as nested ``lax.scan``s, recording diagnostics every step and
particle frames every ``save_every`` steps (and at the last step).

`record` is generic over the step; `simulate` drives it with ``step.make_step``, and
`simulate_round_trips` is the Delta t = 0 special case (no material, no walls), the pure-transfer
experiment of Jiang et al. 2015, Sec. 7.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .diagnostics import particle_diagnostics
from .grid import Grid
from .particles import Particles
from .physics.boundary import Boundary
from .physics.materials import MaterialParams
from .schemes import SchemeParams, TransferScheme
from .step import Params, Physics, State, initial_state, make_step


class NonFiniteError(RuntimeError):
    """A run produced NaN or inf; the message names the first step and quantity."""


def first_non_finite(diagnostics: dict) -> tuple[int, str] | None:
    """(step, name) of the earliest non-finite diagnostic, or None."""
    worst = None
    for name, values in diagnostics.items():
        values = np.asarray(values, float)
        bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
        if bad.any() and (worst is None or int(np.argmax(bad)) < worst[0]):
            worst = (int(np.argmax(bad)), name)
    return worst


class Run(NamedTuple):
    """The result of a run.

    Attributes:
        particles: the final state.
        diagnostics: name -> (T, ...) array, T = steps + 1 (the initial state first).
        frames: name -> (F, ...) array: step, time, x, v, C.
    """

    particles: Particles
    diagnostics: dict
    frames: dict


def frame_steps(steps: int, save_every: int) -> np.ndarray:
    """Steps at which frames are saved: 0, save_every, 2 save_every, ..., and always `steps`."""
    saved = list(range(0, steps + 1, save_every))
    if saved[-1] != steps:
        saved.append(steps)
    return np.asarray(saved)


def record(step: Callable, observe: Callable, frame: Callable, state, steps: int, save_every: int):
    """Run `steps` steps in one compiled loop.

    step(state) -> (state, aux); observe(state, aux) -> pytree recorded after every step;
    frame(state) -> pytree recorded after each chunk of `save_every` steps and after the last.
    Returns (state, observations with leading axis `steps`, frames with one entry per chunk).
    Needs steps >= 1.
    """

    def one(state, _):
        state, aux = step(state)
        return state, observe(state, aux)

    def chunk(length, state, _):
        state, obs = jax.lax.scan(one, state, None, length)
        return state, (obs, frame(state))

    full, tail = divmod(steps, save_every)
    parts = []
    if full:
        state, (obs, frames) = jax.lax.scan(partial(chunk, save_every), state, None, full)
        obs = jax.tree.map(lambda a: a.reshape(full * save_every, *a.shape[2:]), obs)
        parts.append((obs, frames))
    if tail:
        state, (obs, frames) = chunk(tail, state, None)
        parts.append((obs, jax.tree.map(lambda a: a[None], frames)))
    obs, frames = (jax.tree.map(lambda *a: jnp.concatenate(a), *xs) for xs in zip(*parts, strict=True))
    return state, obs, frames


def observe(state: State, params: Params, dt, grid: Grid, scheme: TransferScheme, physics: Physics):
    """Every diagnostic of a state (DESIGN.md Sec. 4), accumulated in float64 when enabled."""
    p = state.particles
    diag = particle_diagnostics(p, grid, scheme.kernel)
    wide = jnp.result_type(float)
    diag["grid_kinetic_energy"] = state.grid_kinetic_energy
    gravity = jnp.asarray(params.gravity, wide)
    diag["potential_energy"] = -jnp.sum(p.mass.astype(wide) * (p.x.astype(wide) @ gravity))
    material = physics.constitutive
    if material is not None:
        psi = jax.vmap(material.energy_density, in_axes=(0, 0, None))(p.F, p.J, params.material)
        diag["elastic_energy"] = jnp.sum(p.volume.astype(wide) * psi.astype(wide))
    diag["out_of_domain"] = state.out_of_domain
    speed = jnp.sqrt(jnp.max(jnp.sum(p.v.astype(wide) ** 2, axis=-1)))
    diag["cfl"] = speed * jnp.asarray(dt, wide) / grid.dx
    return diag


def _frame(state: State):
    p = state.particles
    return {"x": p.x, "v": p.v, "C": p.C}


STATIC = ("scheme", "physics", "boundary", "grid", "steps", "save_every")


def simulate_core(state, params, dt, scheme, physics, boundary, grid, steps, save_every):
    """The traceable body of `simulate`: (final state, observations (T, ...), frames (F, ...))."""
    step = make_step(scheme, physics, boundary, grid)
    look = partial(observe, params=params, dt=dt, grid=grid, scheme=scheme, physics=physics)
    first = look(state)
    if steps == 0:
        return state, *(jax.tree.map(lambda a: a[None], t) for t in (first, _frame(state)))
    last, obs, frames = record(lambda s: (step(s, params, dt), None), lambda s, _: look(s), _frame,
                               state, steps, save_every)
    prepend = lambda a0, a: jnp.concatenate([a0[None], a])  # noqa: E731
    return last, jax.tree.map(prepend, first, obs), jax.tree.map(prepend, _frame(state), frames)


_simulate = jax.jit(simulate_core, static_argnames=STATIC)


def assemble_run(last: State, obs: dict, frames: dict, dt: float, steps: int, save_every: int,
                 check_finite: bool = True) -> Run:
    """Host-side `Run` from the outputs of `simulate_core` (one run, no batch axis)."""
    dt = float(dt)
    diagnostics = {"time": np.arange(steps + 1) * dt, "step": np.arange(steps + 1)}
    diagnostics.update({k: np.asarray(v) for k, v in obs.items()})
    bad = first_non_finite(diagnostics) if check_finite else None
    if bad is not None:
        raise NonFiniteError(f"step {bad[0]} (t = {bad[0] * dt:.6g}): {bad[1]} is not finite (NaN or inf)")
    saved = frame_steps(steps, save_every)
    frames = {"step": saved, "time": saved * dt, **{k: np.asarray(v) for k, v in frames.items()}}
    return Run(last.particles, diagnostics, frames)


def simulate(scheme: TransferScheme, physics: Physics, boundary: Boundary, grid: Grid,
             particles: Particles, params: Params, dt, steps: int, save_every: int | None = None,
             check_finite: bool = True) -> Run:
    """Run `steps` steps of ``make_step(scheme, physics, boundary, grid)`` in one jit.

    `particles` should come from ``scheme.prepare``. `params` and `dt` are traced: new values reuse
    the compiled loop. Diagnostics, each (steps + 1, ...): time, step, mass, linear_momentum,
    angular_momentum, kinetic_energy, affine_kinetic_energy, grid_kinetic_energy (of the updated
    grid each state came from; step 0: the P2G of the initial state), potential_energy
    (-sum m g.x), elastic_energy (with a material), out_of_domain (particles clamped in that step)
    and cfl (max |v| dt / dx). With `check_finite` a NaN or inf in any diagnostic (they cover x, v,
    C, F and J) raises NonFiniteError naming the first step and quantity.
    """
    save_every = save_every or max(steps, 1)
    state = initial_state(particles, scheme, grid)
    last, obs, frames = _simulate(state, params, dt, scheme, physics, boundary, grid, steps, save_every)
    return assemble_run(last, obs, frames, dt, steps, save_every, check_finite)


def simulate_round_trips(scheme: TransferScheme, grid: Grid, particles: Particles, steps: int,
                         save_every: int | None = None, params: SchemeParams | None = None) -> Run:
    """`steps` Delta t = 0 round trips (P2G then G2P, nothing in between): `simulate` with no
    material, no walls, no gravity and dt = 0."""
    full = Params(gravity=jnp.zeros(grid.ndim, particles.x.dtype), material=MaterialParams(),
                  scheme=params if params is not None else SchemeParams())
    return simulate(scheme, Physics("none"), Boundary("none"), grid, particles, full, 0.0, steps, save_every)
