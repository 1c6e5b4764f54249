"""Derivatives of a run's scalars with respect to config keys, initial state and parameters.

    f = objective_function(exp, wrt=["physics.youngs_modulus", "scene.velocity"], objective=...)
    value, grad = jax.value_and_grad(f)(initial_values(exp, f.wrt))

`objective_function` turns an `Experiment` into a pure function of the values of its traced keys
(`traced_keys`: dt, material constants, gravity, the FLIP ratio and scene velocities). The run
inside is one ``simulate.solve`` over all steps, a ``diffrax.diffeqsolve``; reverse mode goes
through ``diffrax.RecursiveCheckpointAdjoint(checkpoints=k)`` (memory of about k states),
forward mode (``jax.jvp``, ``jax.jacfwd``) through ``diffrax.ForwardMode()``. For derivatives with
respect to the initial particles themselves (x, v, C, F) use `run_objective`, a function of
(particles, params, dt).

Objectives (each the same number the run's output file holds):

    final_kinetic_energy     /diagnostics/kinetic_energy at the last step
    final_angular_momentum   /diagnostics/angular_momentum at the last step (3D: `component`, default z)
    final_center_of_mass     sum m x / sum m of /frames/x at the last frame, axis `component`
    target_positions         mean over particles of |x - target|^2 at the last step
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .config import SECTIONS
from .experiment import Experiment
from .options import ConfigError
from .particles import Particles
from .scenes import SCENES, build_scene, traced_value
from .simulate import NonFiniteError, observe, solve
from .step import Params, initial_state

OBJECTIVES = ("final_kinetic_energy", "final_angular_momentum", "final_center_of_mass", "target_positions")
PARAM_KEYS = {  # config key -> the Params leaf it sets
    "physics.youngs_modulus": lambda p: p.material.youngs_modulus,
    "physics.poisson_ratio": lambda p: p.material.poisson_ratio,
    "physics.bulk_modulus": lambda p: p.material.bulk_modulus,
    "physics.gravity": lambda p: p.gravity,
    "scheme.flip_ratio": lambda p: p.scheme.flip_ratio,
}


def traced_keys(exp: Experiment) -> list[str]:
    """Config keys of this experiment a gradient can be taken with respect to."""
    keys = [f"{s}.{k}" for s, opts in SECTIONS.items() for k, o in opts.items() if o.traced]
    scene = exp.config.scene.kind
    if scene != "file":
        keys += [f"scene.{k}" for k, o in SCENES[scene].options.items() if o.traced]
    return keys


def _check_objective(exp: Experiment, objective, component: int | None, target) -> None:
    d = exp.grid.ndim
    if callable(objective):
        return
    if objective not in OBJECTIVES:
        raise ConfigError(f'--objective "{objective}": allowed: {", ".join(OBJECTIVES)}')
    if objective == "final_center_of_mass" and component is None:
        raise ConfigError(f"--objective final_center_of_mass needs --component (0 to {d - 1})")
    limit = 3 if objective == "final_angular_momentum" else d
    if component is not None and not 0 <= component < limit:
        raise ConfigError(f"--component {component}: allowed 0 to {limit - 1} for {objective} in {d}D")
    if objective == "final_angular_momentum" and d == 2 and component not in (None, 2):
        raise ConfigError(f"--component {component}: 2D angular momentum is a scalar (the z component)")
    if objective == "target_positions":
        if target is None:
            raise ConfigError("--objective target_positions needs --target FILE.h5 (/particles/x)")
        if np.shape(target) != (exp.particles.num, d):
            raise ConfigError(f"--target: /particles/x has shape {np.shape(target)}; this run has "
                              f"{exp.particles.num} particles in {d}D")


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


def run_objective(exp: Experiment, objective, component=None, target=None,
                  adjoint: diffrax.AbstractAdjoint | None = None,
                  progress_meter: diffrax.AbstractProgressMeter | None = None) -> Callable:
    """f(particles, params, dt) -> the objective after ``exp.config.time.steps`` steps: differentiable
    in the initial particles (x, v, C, F, ...), every `Params` leaf and dt."""
    _check_objective(exp, objective, component, target)
    steps = exp.config.time.steps

    def f(particles: Particles, params: Params, dt):
        def value(state):
            diag = observe(state, params, dt, exp.grid, exp.scheme, exp.physics)
            return objective_value(objective, state, diag, component, target)

        state = initial_state(particles, exp.scheme, exp.grid, exp.physics, exp.boundary)
        if steps == 0:
            return value(state)
        return solve(state, params, dt, exp.scheme, exp.physics, exp.boundary, exp.grid, steps,
                     adjoint=adjoint, progress_meter=progress_meter, save=lambda s: s.time, final=value)[0]

    return f


def _check_wrt(exp: Experiment, wrt: list[str]) -> None:
    allowed = traced_keys(exp)
    for key in wrt:
        if key not in allowed:
            raise ConfigError(f"--wrt {key}: not a traced key of this config; allowed: {', '.join(allowed)}")
    if len(set(wrt)) != len(wrt):
        raise ConfigError(f"--wrt: a key is given twice ({', '.join(wrt)})")
    if not wrt:
        raise ConfigError("jaxapic grad needs at least one --wrt KEY")


def initial_values(exp: Experiment, wrt: list[str]) -> dict:
    """The values the config gives the keys `wrt`, as arrays of the run's precision."""
    _check_wrt(exp, wrt)
    dtype = exp.particles.x.dtype
    values = {}
    for key in wrt:
        if key == "time.dt":
            values[key] = jnp.asarray(exp.dt, dtype)
        elif key in PARAM_KEYS:
            values[key] = jnp.asarray(PARAM_KEYS[key](exp.params), dtype)
        else:
            name = key.split(".", 1)[1]
            values[key] = jnp.asarray(traced_value(exp.config.scene.kind, name, exp.config.scene.params,
                                                   exp.grid), dtype)
    return values


def objective_function(exp: Experiment, wrt: list[str], objective, component=None, target=None,
                       adjoint: diffrax.AbstractAdjoint | None = None,
                       progress_meter: diffrax.AbstractProgressMeter | None = None) -> Callable:
    """f(values: {key: array}) -> the objective, with each key in `wrt` set to its value and every
    other input as the config has it (see `initial_values`)."""
    _check_wrt(exp, wrt)
    inner = run_objective(exp, objective, component, target, adjoint, progress_meter)
    scene_keys = [k for k in wrt if k.startswith("scene.")]
    config = exp.config

    def f(values: dict):
        params, dt, particles = exp.params, values.get("time.dt", exp.dt), exp.particles
        for key in wrt:
            if key in PARAM_KEYS:
                params = _set_leaf(params, PARAM_KEYS[key], values[key])
        if scene_keys:
            scene = {**config.scene.params, **{k.split(".", 1)[1]: values[k] for k in scene_keys}}
            built = build_scene(config.scene.kind, scene, exp.grid, config.precision, config.seed)
            particles = exp.scheme.prepare(built)
        return inner(particles, params, dt)

    f.wrt = list(wrt)
    return f


def _set_leaf(tree, where: Callable, value):
    return eqx.tree_at(where, tree, jnp.asarray(value, where(tree).dtype))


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


@dataclasses.dataclass
class GradientResult:
    objective: str
    value: float
    grad: dict  # key -> float or list
    finite_difference: dict | None = None
    relative_error: dict | None = None

    def as_json(self) -> dict:
        out = {"objective": self.objective, "value": self.value, "grad": self.grad}
        if self.finite_difference is not None:
            out["finite_difference"] = self.finite_difference
            out["relative_error"] = self.relative_error
        return out


def _plain(a) -> float | list:
    a = np.asarray(a, float)
    return float(a) if a.ndim == 0 else a.tolist()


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


def gradient(exp: Experiment, objective: str, wrt: list[str], component=None, target=None,
             checkpoints: int | None = None, mode: str = "reverse", check: bool = False,
             progress: bool = False) -> GradientResult:
    """Value and gradient of `objective` with respect to the config keys `wrt` (reverse mode through
    ``RecursiveCheckpointAdjoint(checkpoints)``, or forward mode); with `check` also central finite
    differences and their `relative_error`.
    Raises NonFiniteError naming where a NaN arose."""
    if mode not in ("reverse", "forward"):
        raise ConfigError(f'--mode "{mode}": allowed: reverse, forward')
    if checkpoints is not None and checkpoints < 1:
        raise ConfigError(f"--checkpoints {checkpoints}: expected an integer >= 1")
    meter = diffrax.TqdmProgressMeter() if progress else None
    adjoint = diffrax.ForwardMode() if mode == "forward" else diffrax.RecursiveCheckpointAdjoint(checkpoints)
    values = initial_values(exp, wrt)
    f = objective_function(exp, wrt, objective, component, target, adjoint, meter)
    if mode == "reverse":
        value_and_grad = jax.jit(jax.value_and_grad(f))
    else:
        value_and_grad = jax.jit(lambda v: (f(v), jax.jacfwd(f)(v)))
    value, grads = value_and_grad(values)
    name = getattr(objective, "__name__", objective)
    if not np.isfinite(float(value)):
        raise NonFiniteError(f"{name} is not finite ({float(value)}); run the config with jaxapic run "
                             "to see the step where it went")
    for key, g in grads.items():
        if not np.all(np.isfinite(np.asarray(g))):
            where = locate_non_finite(jax.grad(f), values)
            raise NonFiniteError(f"d {name} / d {key} is not finite ({_plain(g)}); the forward value is "
                                 f"finite ({float(value):.6g}); jax_debug_nans: {where}")
    result = GradientResult(name, float(value), {k: _plain(g) for k, g in grads.items()})
    if check:
        fd = central_differences(jax.jit(objective_function(exp, wrt, objective, component, target)), values)
        result.finite_difference = {k: _plain(v) for k, v in fd.items()}
        result.relative_error = {k: relative_error(grads[k], fd[k]) for k in fd}
    return result
