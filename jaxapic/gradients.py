"""Derivatives through whole simulations: objectives of a run's final state and the functions of
(particles, params, dt) that compute them.

    f = run_objective(model, steps=200, objective="final_kinetic_energy")
    value, grads = jax.value_and_grad(f, argnums=(0, 1, 2))(model.prepare(particles), params, dt)

The run inside is one ``loop.solve`` over all steps, a ``diffrax.diffeqsolve``; reverse mode goes
through ``diffrax.RecursiveCheckpointAdjoint(checkpoints=k)`` (memory of about k states), forward
mode (``jax.jvp``, ``jax.jacfwd``) through ``diffrax.ForwardMode()``. Derivatives with respect to
config keys (``jaxapic grad --wrt``) are built on this in ``jaxapic.app.grad``.

Objectives (each the same number the run's output file holds):

    final_kinetic_energy     /diagnostics/kinetic_energy at the last step
    final_angular_momentum   /diagnostics/angular_momentum at the last step (3D: `component`, default z)
    final_center_of_mass     sum m x / sum m of /frames/x at the last frame, axis `component`
    target_positions         mean over particles of |x - target|^2 at the last step
"""

from __future__ import annotations

from collections.abc import Callable

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .loop import solve
from .model import Model
from .particles import Particles
from .state import Params

OBJECTIVES = ("final_kinetic_energy", "final_angular_momentum", "final_center_of_mass", "target_positions")


def objective_value(objective, last, diagnostics: dict, component=None, target=None):
    """The scalar `objective` of a run's final state and its last diagnostics (name -> value);
    `objective` is a name of OBJECTIVES or a function (final state, last diagnostics) -> scalar."""
    if callable(objective):
        return objective(last, diagnostics)
    if objective == "final_kinetic_energy":
        return diagnostics["kinetic_energy"]
    if objective == "final_angular_momentum":
        L = diagnostics["angular_momentum"]
        return L if L.ndim == 0 else L[2 if component is None else component]
    p = last.particles
    if objective == "final_center_of_mass":
        return jnp.sum(p.mass * p.x[:, component]) / jnp.sum(p.mass)
    return jnp.mean(jnp.sum((p.x - jnp.asarray(target, p.x.dtype)) ** 2, axis=-1))


def run_objective(model: Model, steps: int, objective, component=None, target=None,
                  adjoint: diffrax.AbstractAdjoint | None = None,
                  progress_meter: diffrax.AbstractProgressMeter | None = None) -> Callable:
    """f(particles, params, dt) -> the objective after `steps` steps of `model` from `particles` (from
    ``model.prepare``): differentiable in the initial particles (x, v, C, F, ...), every `Params`
    leaf and dt. `objective` is a name of OBJECTIVES (`objective_value`) or a function."""
    if not callable(objective) and objective not in OBJECTIVES:
        raise ValueError(f"objective {objective!r}: allowed: {', '.join(OBJECTIVES)} or a function")

    def f(particles: Particles, params: Params, dt):
        def value(state):
            return objective_value(objective, state, model.observe(state, params, dt), component, target)

        state = model.init(particles)
        if steps == 0:
            return value(state)
        return solve(state, params, dt, model, steps, adjoint=adjoint, progress_meter=progress_meter,
                     save=lambda s: s.time, final=value)[0]

    return f


def locate_non_finite(fn: Callable, *args) -> str:
    """Where a NaN first arises in evaluating `fn(*args)` (its gradient, say), found by re-running it
    with ``jax_debug_nans``: the primitive that produced it and, when JAX's traceback reaches
    one, the innermost jaxapic source line."""
    import traceback

    previous = jax.config.jax_debug_nans
    jax.config.update("jax_debug_nans", True)
    try:
        jax.block_until_ready(fn(*args))
    except FloatingPointError as err:
        frames = [f for f in traceback.extract_tb(err.__traceback__)
                  if "/jaxapic/" in f.filename and f.name != "locate_non_finite"]
        where = str(err).splitlines()[0]
        if frames:
            f = frames[-1]
            where += f" ({f.filename.split('/jaxapic/')[-1]}:{f.lineno} in {f.name})"
        return where
    finally:
        jax.config.update("jax_debug_nans", previous)
    return "no NaN on re-running with jax_debug_nans (an inf, or a non-deterministic NaN)"


def central_differences(f: Callable, values: dict, rel_step: float | None = None) -> dict:
    """d f / d values by central differences, one component at a time, with a step of
    rel_step x max(|value|, |value|_max, 1e-12) (default: eps^(1/3) of the dtype)."""
    out = {}
    for key, v in values.items():
        v = jnp.asarray(v)
        step = rel_step or float(jnp.finfo(v.dtype).eps) ** (1 / 3)
        flat = v.reshape(-1)
        scale = float(jnp.max(jnp.abs(flat))) if flat.size else 1.0
        grads = []
        for i in range(flat.size):
            h = step * max(abs(float(flat[i])), scale, 1e-12)
            plus = {**values, key: flat.at[i].add(h).reshape(v.shape)}
            minus = {**values, key: flat.at[i].add(-h).reshape(v.shape)}
            grads.append((float(f(plus)) - float(f(minus))) / (2 * h))
        out[key] = np.asarray(grads).reshape(v.shape)
    return out


def relative_error(g, fd) -> float:
    """max_i |g_i - fd_i| / max(max_i |g_i|, max_i |fd_i|): relative to the size of the gradient, so a
    component that is zero up to round-off does not count as a 100% error."""
    g, fd = np.asarray(g, float), np.asarray(fd, float)
    scale = max(float(np.max(np.abs(g))), float(np.max(np.abs(fd))), 1e-300)
    return float(np.max(np.abs(g - fd))) / scale
