"""Time loops: whole runs compiled as nested ``lax.scan``s, recording diagnostics every step and
particle frames every ``save_every`` steps (and at the last step).

`record` is generic over the step; `simulate_round_trips` drives it with the Delta t = 0 step of
``step.make_round_trip``, the pure-transfer experiment (Jiang et al. 2015, Sec. 7).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .diagnostics import grid_diagnostics, particle_diagnostics
from .grid import Grid, GridState
from .particles import Particles
from .schemes import SchemeParams, TransferScheme
from .step import make_round_trip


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


def _observe(particles: Particles, grid_state: GridState, grid: Grid, scheme: TransferScheme):
    diag = particle_diagnostics(particles, grid, scheme.kernel)
    diag["grid_kinetic_energy"] = grid_diagnostics(grid_state, grid)["kinetic_energy"]
    return diag


def _frame(particles: Particles):
    return {"x": particles.x, "v": particles.v, "C": particles.C}


@partial(jax.jit, static_argnames=("scheme", "grid", "steps", "save_every"))
def _round_trips(particles, params, scheme, grid, steps, save_every):
    trip = make_round_trip(scheme, grid)
    first = _observe(particles, scheme.p2g(particles, grid, params), grid, scheme)
    if steps == 0:
        return particles, *(jax.tree.map(lambda a: a[None], t) for t in (first, _frame(particles)))
    last, obs, frames = record(
        lambda p: trip(p, params), partial(_observe, grid=grid, scheme=scheme), _frame,
        particles, steps, save_every,
    )
    prepend = lambda a0, a: jnp.concatenate([a0[None], a])  # noqa: E731
    return last, jax.tree.map(prepend, first, obs), jax.tree.map(prepend, _frame(particles), frames)


def simulate_round_trips(scheme: TransferScheme, grid: Grid, particles: Particles, steps: int,
                         save_every: int | None = None, params: SchemeParams | None = None) -> Run:
    """`steps` Delta t = 0 round trips (P2G then G2P, grid update = identity) in one jit.

    `particles` should come from ``scheme.prepare``. Diagnostics: time and step, particle mass,
    linear_momentum, angular_momentum, kinetic_energy, affine_kinetic_energy, and
    grid_kinetic_energy (of the grid each state was transferred from; of P2G for step 0).
    """
    save_every = save_every or max(steps, 1)
    params = params if params is not None else SchemeParams()
    last, obs, frames = _round_trips(particles, params, scheme, grid, steps, save_every)
    diagnostics = {"time": np.zeros(steps + 1), "step": np.arange(steps + 1)}
    diagnostics.update({k: np.asarray(v) for k, v in obs.items()})
    saved = frame_steps(steps, save_every)
    frames = {"step": saved, "time": np.zeros(saved.size),
              **{k: np.asarray(v) for k, v in frames.items()}}
    return Run(last, diagnostics, frames)
