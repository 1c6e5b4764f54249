"""``jaxapic grad``: derivatives of a run's scalars with respect to config keys.

    f = objective_function(exp, wrt=["physics.youngs_modulus", "scene.velocity"], objective=...)
    value, grad = jax.value_and_grad(f)(initial_values(exp, f.wrt))

`objective_function` turns an `Experiment` into a pure function of the values of its traced keys
(`traced_keys`: dt, the declared parameters of the stages (``jaxapic.parameters``) and the scene
velocities), over the library's ``gradients.run_objective``. The command-line flags are checked
here, with the flag names in the errors.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..gradients import OBJECTIVES, central_differences, locate_non_finite, relative_error, run_objective
from ..loop import NonFiniteError
from .build import Experiment
from .config import PARAMETER_LEAVES, PARAMETERS, SECTIONS, holds
from .options import ConfigError
from .scenes import SCENES, build_scene, traced_value


def traced_keys(exp: Experiment) -> list[str]:
    """Config keys of this experiment a gradient can be taken with respect to (the declared parameters
    only where its stages hold them)."""
    keys = [f"{s}.{k}" for s, opts in SECTIONS.items() for k, o in opts.items() if o.traced
            and (f"{s}.{k}" not in PARAMETERS or holds(exp.params, PARAMETERS[f"{s}.{k}"][1]))]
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


def experiment_objective(exp: Experiment, objective, component=None, target=None,
                         adjoint: diffrax.AbstractAdjoint | None = None,
                         progress_meter: diffrax.AbstractProgressMeter | None = None) -> Callable:
    """f(particles, params, dt) -> the objective after ``exp.config.time.steps`` steps of the
    experiment's model (``gradients.run_objective``), the flags checked first."""
    _check_objective(exp, objective, component, target)
    return run_objective(exp.model, exp.config.time.steps, objective, component, target, adjoint,
                         progress_meter)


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
        elif key in PARAMETER_LEAVES:
            values[key] = jnp.asarray(PARAMETER_LEAVES[key](exp.params), dtype)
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
    inner = experiment_objective(exp, objective, component, target, adjoint, progress_meter)
    scene_keys = [k for k in wrt if k.startswith("scene.")]
    config = exp.config

    def f(values: dict):
        params, dt, particles = exp.params, values.get("time.dt", exp.dt), exp.particles
        for key in wrt:
            if key in PARAMETER_LEAVES:
                params = _set_leaf(params, PARAMETER_LEAVES[key], values[key])
        if scene_keys:
            scene = {**config.scene.params, **{k.split(".", 1)[1]: values[k] for k in scene_keys}}
            built = build_scene(config.scene.kind, scene, exp.grid, config.precision, config.seed)
            particles = exp.model.prepare(built)
        return inner(particles, params, dt)

    f.wrt = list(wrt)
    return f


def _set_leaf(tree, where: Callable, value):
    return eqx.tree_at(where, tree, jnp.asarray(value, where(tree).dtype))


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


def gradient(exp: Experiment, objective: str | Callable, wrt: list[str], component=None, target=None,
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
