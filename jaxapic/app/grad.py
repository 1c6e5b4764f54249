"""``jaxapic grad``: derivatives of a run's scalars with respect to config keys.

    f = objective_function(exp, wrt=["physics.youngs_modulus", "scene.velocity"], objective=...)
    value, grad = jax.value_and_grad(f)(initial_values(exp, f.wrt))

`objective_function` turns an `Experiment` into a pure function of the values of its traced keys
(`traced_keys`: dt, the declared parameters of the stages (``jaxapic.parameters``) and the scene
velocities), over the library's ``gradients.run_objective``. The command-line flags are checked
here, with the flag names in the errors. `gradient` keeps its compiled programs for the last few
configs, objectives and keys it was asked for: a second request (with new particles or a new target)
compiles nothing.
"""

from __future__ import annotations

import collections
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
from .config import PARAMETER_LEAVES, PARAMETERS, SECTIONS, holds, to_toml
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


def _objective_of_arguments(exp: Experiment, wrt: list[str], objective, component=None,
                            adjoint: diffrax.AbstractAdjoint | None = None,
                            progress_meter: diffrax.AbstractProgressMeter | None = None) -> Callable:
    """g(values, particles, params, dt, target) -> the objective of `objective_function`, with the
    experiment's particles, params, dt and the target as arguments rather than constants: one
    compiled program serves every experiment of the same config (`gradient`'s cache)."""
    scene_keys = [k for k in wrt if k.startswith("scene.")]
    config, model, steps = exp.config, exp.model, exp.config.time.steps

    def g(values: dict, particles, params, dt, target):
        dt = values.get("time.dt", dt)
        for key in wrt:
            if key in PARAMETER_LEAVES:
                params = _set_leaf(params, PARAMETER_LEAVES[key], values[key])
        if scene_keys:
            scene = {**config.scene.params, **{k.split(".", 1)[1]: values[k] for k in scene_keys}}
            particles = model.prepare(build_scene(config.scene.kind, scene, model.grid, config.precision,
                                                  config.seed))
        return run_objective(model, steps, objective, component, target, adjoint,
                             progress_meter)(particles, params, dt)

    return g


def objective_function(exp: Experiment, wrt: list[str], objective, component=None, target=None,
                       adjoint: diffrax.AbstractAdjoint | None = None,
                       progress_meter: diffrax.AbstractProgressMeter | None = None) -> Callable:
    """f(values: {key: array}) -> the objective, with each key in `wrt` set to its value and every
    other input as the config has it (see `initial_values`)."""
    _check_wrt(exp, wrt)
    _check_objective(exp, objective, component, target)
    g = _objective_of_arguments(exp, wrt, objective, component, adjoint, progress_meter)

    def f(values: dict):
        return g(values, exp.particles, exp.params, exp.dt, target)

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


# gradient's compiled programs, the most recently used last: a second request for the same config,
# objective and keys (`jaxapic grad` after the API, an experiment's new target) reuses them
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()
_PROGRAMS_KEPT = 8


def _gradient_programs(exp: Experiment, wrt: list[str], objective, component, mode: str,
                       checkpoints: int | None, progress: bool) -> tuple[Callable, Callable]:
    """(value_and_grad, objective), jitted functions of (values, particles, params, dt, target)
    (`_objective_of_arguments`), cached on what they are compiled from: the model, the config (the
    scene a ``scene.*`` key rebuilds, the step count), the objective, the keys and the mode."""
    key = (exp.model, to_toml(exp.config), objective, component, tuple(wrt), mode, checkpoints, progress)
    if key not in _PROGRAMS:
        meter = diffrax.TqdmProgressMeter() if progress else None
        adjoint = (diffrax.ForwardMode() if mode == "forward"
                   else diffrax.RecursiveCheckpointAdjoint(checkpoints))
        g = _objective_of_arguments(exp, wrt, objective, component, adjoint, meter)
        if mode == "reverse":
            value_and_grad = jax.jit(jax.value_and_grad(g))
        else:
            value_and_grad = jax.jit(lambda v, *a: (g(v, *a), jax.jacfwd(g)(v, *a)))
        plain = jax.jit(_objective_of_arguments(exp, wrt, objective, component))
        _PROGRAMS[key] = value_and_grad, plain
        while len(_PROGRAMS) > _PROGRAMS_KEPT:
            _PROGRAMS.popitem(last=False)
    _PROGRAMS.move_to_end(key)
    return _PROGRAMS[key]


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
    values = initial_values(exp, wrt)
    _check_objective(exp, objective, component, target)
    value_and_grad, plain = _gradient_programs(exp, wrt, objective, component, mode, checkpoints, progress)
    arguments = (exp.particles, exp.params, exp.dt, None if target is None else jnp.asarray(target))
    value, grads = value_and_grad(values, *arguments)
    name = getattr(objective, "__name__", objective)
    if not np.isfinite(float(value)):
        raise NonFiniteError(f"{name} is not finite ({float(value)}); run the config with jaxapic run "
                             "to see the step where it went")
    for key, g in grads.items():
        if not np.all(np.isfinite(np.asarray(g))):
            f = objective_function(exp, wrt, objective, component, target)
            where = locate_non_finite(jax.grad(f), values)
            raise NonFiniteError(f"d {name} / d {key} is not finite ({_plain(g)}); the forward value is "
                                 f"finite ({float(value):.6g}); jax_debug_nans: {where}")
    result = GradientResult(name, float(value), {k: _plain(g) for k, g in grads.items()})
    if check:
        fd = central_differences(lambda v: plain(v, *arguments), values)
        result.finite_difference = {k: _plain(v) for k, v in fd.items()}
        result.relative_error = {k: relative_error(grads[k], fd[k]) for k in fd}
    return result
