"""Gradients: check_grads on the transfers and one step for every scheme, whole runs against central
finite differences, checkpointing, forward = reverse, the grad CLI, and finiteness at rest."""

from __future__ import annotations

import json

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DISKS32, primitives
from jax.test_util import check_grads

from jaxapic import SCHEMES, Grid, make_particles, make_scheme
from jaxapic.app.build import build
from jaxapic.app.cli import main
from jaxapic.app.config import load_config
from jaxapic.app.grad import _PROGRAMS as grad_programs
from jaxapic.app.grad import experiment_objective, gradient, initial_values
from jaxapic.app.options import ConfigError
from jaxapic.materials import MATERIALS, FixedCorotated, MaterialParams, WeaklyCompressibleFluid
from jaxapic.model import Model
from jaxapic.physics.boundary import Boundary
from jaxapic.state import Params

TINY = {2: Grid((8, 8), 0.125), 3: Grid((7, 7, 7), 1 / 7)}


def tiny_particles(d: int, n: int = 5, seed: int = 0):
    rng = np.random.default_rng(seed)
    F = np.eye(d) + 0.05 * rng.normal(size=(n, d, d))
    return make_particles(rng.uniform(0.4, 0.6, (n, d)), rng.normal(size=(n, d)),
                          mass=rng.uniform(0.5, 1.5, n), volume=np.full(n, 1e-2),
                          C=rng.normal(size=(n, d, d)), F=F, J=np.linalg.det(F))


# PolyPIC's modes take static multi-row slices of its stencil tables (13 pads in 2D): left out
NO_PAD = [pytest.param(name, 2, WeaklyCompressibleFluid(), id=f"{name}-2d")
          for name in SCHEMES if name != "polypic"]
NO_PAD += [pytest.param("apic", 2, FixedCorotated(), id="apic-2d-fixed_corotated"),
           pytest.param("apic", 3, FixedCorotated(), id="apic-3d-fixed_corotated"),
           pytest.param("mls_mpm", 3, WeaklyCompressibleFluid(), id="mls_mpm-3d")]


@pytest.mark.parametrize("name, d, material", NO_PAD)
def test_reverse_mode_of_a_step_pads_nothing(name, d, material):
    """The step takes its component rows apart with ``lax.unstack`` (``rotation.components``), so its
    reverse mode stacks their cotangents: it has no ``pad``. Each a[i] or iteration over a, in the
    transfers, the stencil, the walls (with friction) or a material, transposes to a pad of the whole
    array; XLA adds those up one at a time, and the mpm88 gradient took 1.7x as long with them
    (docs/performance.md)."""
    grid, scheme = TINY[d], make_scheme(name, "quadratic")
    p = scheme.prepare(tiny_particles(d))
    params = Params(gravity=jnp.zeros(d).at[1].set(-9.8),
                    material=MaterialParams(jnp.asarray(50.0), jnp.asarray(0.3)))
    model = Model(scheme, grid, material, walls=Boundary("separate", 2, friction=0.5))
    step, state = model.step_function(), model.init(p)

    def loss(x):
        moved = step(eqx.tree_at(lambda s: s.particles.x, state, x), params, 1e-3).particles
        return jnp.sum(moved.x ** 2) + jnp.sum(moved.v ** 2) + jnp.sum(moved.F ** 2)

    found = primitives(jax.make_jaxpr(jax.grad(loss))(p.x).jaxpr)
    assert found.get("pad", 0) == 0, found.get("pad")
    assert found.get("scatter-add", 0) > 0  # the reverse pass is there: the gathers' transposes


# make test: the two force forms in 2D (the affine P2G with the classical force, the MLS force); every
# scheme in 2D and 3D (FLIP's increment, PolyPIC's modes, ...) in make test-all
CHECK_GRADS_DEFAULT = {("apic", 2), ("mls_mpm", 2)}
CHECK_GRADS = [pytest.param(name, d, marks=[] if (name, d) in CHECK_GRADS_DEFAULT else [pytest.mark.slow])
               for name in SCHEMES for d in (2, 3)]


@pytest.mark.parametrize("name, d", CHECK_GRADS)
def test_check_grads_of_a_step(name, d):
    """fwd and rev, order 1, float64, against jax.test_util's finite differences: one elastic step
    with walls (P2G with the affine part, the grid force, gravity and walls, G2P, the F update and
    advection) by the particles' x, v, C and F, Young's modulus and dt, so the derivative of every
    stage is checked through the chain (one compile per scheme, not one per stage)."""
    grid, scheme = TINY[d], make_scheme(name, "quadratic")
    p = scheme.prepare(tiny_particles(d))
    params = Params(gravity=jnp.zeros(d).at[1].set(-9.8),
                    material=MaterialParams(jnp.asarray(50.0), jnp.asarray(0.3)))
    model = Model(scheme, grid, FixedCorotated(), walls=Boundary("slip", 2))
    step = model.step_function()
    state = model.init(p)

    def one_step(x, v, C, F, E, dt):
        q = scheme.prepare(eqx.tree_at(lambda q: (q.x, q.v, q.C, q.F), p, (x, v, C, F)))
        s = step(eqx.tree_at(lambda s: s.particles, state, q),
                 eqx.tree_at(lambda a: a.material.youngs_modulus, params, E), dt)
        return s.particles.x, s.particles.v, s.particles.C, s.particles.F

    args = (p.x, p.v, p.C, p.F, jnp.asarray(50.0), jnp.asarray(1e-3))
    check_grads(jax.jit(one_step), args, order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)


SMALL_DISKS = ["grid.shape=[32,32]", "grid.dx=0.03125", "scene.center_a=[0.34,0.5]",
               "scene.center_b=[0.66,0.5]", "scene.radius=0.14", "time.steps=60"]


def disks(*extra):
    return build(load_config("configs/colliding_disks.toml", [*SMALL_DISKS, *extra]))


# The whole run of make test's gradient tests: 60 apic steps through the disks' impact, the distance to
# target positions (the initial ones shifted by 0.01) by E, the disks' velocity and dt, reverse mode
# with 3 checkpoints. The CLI test runs the same programs (`jaxapic grad`: loaded from the persistent
# compilation cache, not compiled again).
WHOLE_RUN_WRT = ["physics.youngs_modulus", "scene.velocity", "time.dt"]
WHOLE_RUN_CHECKPOINTS = 3


def shifted_target(exp) -> np.ndarray:
    return np.asarray(exp.particles.x) + 0.01


def whole_run_gradient(exp, **options):
    """`gradient` of the distance to `shifted_target` by WHOLE_RUN_WRT (`options`: its mode, checkpoints,
    check)."""
    return gradient(exp, "target_positions", WHOLE_RUN_WRT, target=shifted_target(exp), **options)


@pytest.fixture(scope="module")
def whole_run():
    """(experiment, reverse mode with central differences) of the apic run above."""
    exp = disks("scheme.name=apic")
    return exp, whole_run_gradient(exp, checkpoints=WHOLE_RUN_CHECKPOINTS, check=True)


@pytest.fixture(scope="module")
def whole_run_forward(whole_run):
    """Forward mode through the run of `whole_run` (once for the three checkpoint counts)."""
    return whole_run_gradient(whole_run[0], mode="forward")


def check_against_central_differences(result):
    for key, err in result.relative_error.items():
        assert err < 1e-5, (key, result.grad[key], result.finite_difference[key])
    assert result.grad["physics.youngs_modulus"] != 0 and result.grad["time.dt"] != 0


# apic in make test (the schemes' own derivatives are check_grads' above); every scheme in test-all, apic
# last: the grad CLI test below reuses its programs, which gradient's cache of 8 must still hold
@pytest.mark.xdist_group("whole_run")  # the three tests of the `whole_run` fixture on one worker
@pytest.mark.parametrize("name", [pytest.param(n, marks=[] if n == "apic" else [pytest.mark.slow])
                                  for n in sorted(SCHEMES, key=lambda n: n == "apic")])
def test_whole_run_gradient_matches_central_differences(name, request):
    """60 steps through the impact, float64: by E, the disks' velocity and dt, error < 1e-5
    (measured for apic: 7e-10, 2.9e-9, 2.7e-9)."""
    if name == "apic":
        result = request.getfixturevalue("whole_run")[1]
    else:
        exp = disks(f"scheme.name={name}")
        result = whole_run_gradient(exp, checkpoints=WHOLE_RUN_CHECKPOINTS, check=True)
    check_against_central_differences(result)


# make test-all: forward mode's compile of this run takes 8 s (make test checks forward mode through runs'
# loop in test_diagnostics_every.py and through the objective in test_registry.py; the checkpointed reverse
# mode against central differences above)
@pytest.mark.slow
@pytest.mark.parametrize("checkpoints", [WHOLE_RUN_CHECKPOINTS, 4, 60])
@pytest.mark.xdist_group("whole_run")
def test_checkpointing_and_forward_mode_give_the_same_gradient(whole_run, whole_run_forward, checkpoints):
    """Reverse mode through the 60 steps with `checkpoints` checkpoints (3 or 4: steps are recomputed;
    60: every step stored) equals forward mode, which stores nothing, to 1e-11 (measured with 3:
    <= 1e-15 of each gradient's largest component)."""
    (exp, reverse), forward = whole_run, whole_run_forward
    if checkpoints != WHOLE_RUN_CHECKPOINTS:
        reverse = whole_run_gradient(exp, checkpoints=checkpoints)
    np.testing.assert_allclose(reverse.value, forward.value, rtol=1e-13)
    for key in WHOLE_RUN_WRT:
        np.testing.assert_allclose(reverse.grad[key], forward.grad[key], rtol=1e-11, atol=1e-15, err_msg=key)


@pytest.mark.slow  # make test-all: the parameters' gradients above take the same path through the loop
def test_gradient_with_respect_to_the_initial_particles():
    """run_objective differentiates by every particle field; check one direction of x, v, C and F."""
    exp = disks("time.steps=20")
    f = jax.jit(experiment_objective(exp, "final_kinetic_energy"))
    p = exp.particles
    g = jax.grad(f)(p, exp.params, exp.dt)
    rng = np.random.default_rng(0)
    for field in ("x", "v", "C", "F"):
        direction = jnp.asarray(rng.normal(size=getattr(p, field).shape))
        h = 1e-6
        shifted = [eqx.tree_at(lambda q, field=field: getattr(q, field), p,
                               getattr(p, field) + s * h * direction) for s in (1, -1)]
        fd = (f(shifted[0], exp.params, exp.dt) - f(shifted[1], exp.params, exp.dt)) / (2 * h)
        np.testing.assert_allclose(jnp.sum(getattr(g, field) * direction), fd, rtol=1e-6, atol=1e-10,
                                   err_msg=field)


# conftest's DISKS32: the program of test_sweep.py's runs
OBJECTIVE_RUN = [*DISKS32, "time.steps=30"]


@pytest.mark.xdist_group("disks32")  # the CLI run loads test_sweep.py's compiled loop
def test_objectives_are_the_numbers_of_the_output_file(tmp_path):
    out = tmp_path / "run.h5"
    sets = [a for s in OBJECTIVE_RUN for a in ("--set", s)]
    assert main(["run", "configs/colliding_disks.toml", *sets, "--out", str(out), "--quiet"]) == 0
    exp = build(load_config("configs/colliding_disks.toml", OBJECTIVE_RUN))
    with h5py.File(out) as f:
        ke, L = f["diagnostics/kinetic_energy"][-1], f["diagnostics/angular_momentum"][-1]
        x, m = f["frames/x"][-1], f["state/particles/mass"][()]
    com = np.sum(m * x[:, 1]) / np.sum(m)
    cases = [("final_kinetic_energy", ke, None), ("final_angular_momentum", L, None),
             ("final_center_of_mass", com, 1)]
    objectives = [experiment_objective(exp, objective, component) for objective, _, component in cases]
    # the three objectives in one compiled function (one compile, not three)
    got = jax.jit(lambda *args: [f(*args) for f in objectives])(exp.particles, exp.params, exp.dt)
    for (objective, want, _), value in zip(cases, got, strict=True):
        np.testing.assert_allclose(value, want, rtol=1e-12, atol=1e-15, err_msg=objective)


@pytest.mark.xdist_group("whole_run")
def test_grad_cli_prints_json_matching_the_api(whole_run, tmp_path, capsys):
    """`jaxapic grad` with a target file, checkpoints and --check prints the API's value, gradient and
    central differences (the whole run above), with the programs the API compiled (`gradient`'s cache:
    the CLI's experiment is another object with the same config; its particles and target are
    arguments of the programs, not constants)."""
    exp, api = whole_run
    target = tmp_path / "target.h5"
    with h5py.File(target, "w") as f:
        f["/particles/x"] = shifted_target(exp)
        f["/particles/v"] = np.zeros_like(np.asarray(exp.particles.x))
        f["/particles/mass"] = np.asarray(exp.particles.mass)
        f["/particles/volume"] = np.asarray(exp.particles.volume)
    sets = [a for s in [*SMALL_DISKS, "scheme.name=apic"] for a in ("--set", s)]
    wrt = [a for key in WHOLE_RUN_WRT for a in ("--wrt", key)]
    cached = list(grad_programs)
    code = main(["grad", "configs/colliding_disks.toml", *sets, "--objective", "target_positions", "--target",
                 str(target), *wrt, "--checkpoints", str(WHOLE_RUN_CHECKPOINTS), "--check"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == {"objective", "value", "grad", "finite_difference", "relative_error"}
    assert printed["objective"] == "target_positions"
    np.testing.assert_allclose(printed["value"], api.value, rtol=1e-13)
    for key in WHOLE_RUN_WRT:
        np.testing.assert_allclose(printed["grad"][key], api.grad[key], rtol=1e-12, err_msg=key)
        np.testing.assert_allclose(printed["finite_difference"][key], api.finite_difference[key], rtol=1e-12)
    assert max(printed["relative_error"].values()) < 1e-5
    assert set(grad_programs) == set(cached)  # the API's compiled programs, reused: none compiled


@pytest.mark.parametrize("args, message", [
    (["--objective", "final_speed", "--wrt", "time.dt"], '--objective "final_speed": allowed'),
    (["--objective", "final_kinetic_energy", "--wrt", "grid.dx"], "--wrt grid.dx: not a traced key"),
    (["--objective", "final_kinetic_energy"], "needs at least one --wrt"),
    (["--objective", "final_center_of_mass", "--wrt", "time.dt"], "needs --component"),
    (["--objective", "target_positions", "--wrt", "time.dt"], "needs --target"),
    (["--objective", "final_kinetic_energy", "--wrt", "time.dt", "--checkpoints", "0"], "--checkpoints 0"),
])
def test_bad_grad_requests_are_clear_errors(capsys, args, message):
    sets = [a for s in [*SMALL_DISKS, "time.steps=2"] for a in ("--set", s)]
    assert main(["grad", "configs/colliding_disks.toml", *sets, *args]) == 2
    err = capsys.readouterr().err
    assert message in err, err


# every material, wall kind, force form (classical MPM with apic, MLS with mls_mpm) and F (the identity,
# a uniform stretch) in 2D; the corotated materials with repeated singular values in 3D, one case per
# force form (each case is a compile of a 10-step gradient: a covering set, not the full product)
AT_REST = [("elastic", "fixed_corotated", "slip", 1.0, 2, "apic"),
           ("elastic", "neo_hookean", "sticky", 1.5, 2, "mls_mpm"),
           ("fluid_wc", "fixed_corotated", "separate", 1.5, 2, "apic"),
           ("elastic", "fixed_corotated", "sticky", 1.5, 3, "mls_mpm"),
           ("elastic", "neo_hookean", "separate", 1.5, 3, "apic")]
# make test: the classical force (apic) on a solid with free-slip walls and on the fluid with separate
# walls; the MLS force, sticky walls and the 3D cases (about 30 s each) in make test-all
AT_REST_SLOW = AT_REST[1:2] + AT_REST[3:]


@pytest.mark.parametrize("model, material, boundary, stretch, d, name",
                         [pytest.param(*case, id="{}-{}-{}-F={}I-{}d-{}".format(*case),
                                       marks=[pytest.mark.slow] if case in AT_REST_SLOW else [])
                          for case in AT_REST])
def test_gradients_at_rest_are_finite(model, material, boundary, stretch, d, name):
    """A block at rest (F = I, or a uniform stretch: repeated singular values) resting on a wall:
    the gradient of a 10-step run by every particle field and parameter is finite, for every
    material, wall kind and both force forms (classical MPM with apic, MLS with mls_mpm)."""
    grid = TINY[d]
    scheme = make_scheme(name, "quadratic")
    p = tiny_particles(d, n=6, seed=d)
    F = jnp.broadcast_to(stretch * jnp.eye(d), p.F.shape)
    p = eqx.tree_at(lambda q: (q.x, q.v, q.C, q.F, q.J), p,
                    (jnp.clip(p.x, 0.4, 0.6).at[:, 1].set(0.3), jnp.zeros_like(p.v), jnp.zeros_like(p.C),
                     F, jnp.full(p.J.shape, stretch ** d)))
    constitutive = WeaklyCompressibleFluid() if model == "fluid_wc" else MATERIALS[material]()
    stages = Model(scheme, grid, constitutive, walls=Boundary(boundary, 3))
    step = stages.step_function()
    params = Params(gravity=jnp.zeros(d).at[1].set(-9.8),
                    material=MaterialParams(jnp.asarray(50.0), jnp.asarray(0.3), jnp.asarray(40.0)))

    def loss(particles, params):
        s = stages.init(particles)
        s = jax.lax.fori_loop(0, 10, lambda _, s: step(s, params, 1e-3), s)
        return jnp.sum(s.particles.x ** 2) + jnp.sum(s.particles.v ** 2) + jnp.sum(s.particles.F)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(p, params)
    for leaf in jax.tree.leaves(grads):
        assert np.all(np.isfinite(leaf)), (d, model, material, boundary)


def test_wrt_validation_names_the_allowed_keys():
    with pytest.raises(ConfigError, match="allowed: .*scheme.flip_ratio.*scene.velocity"):
        initial_values(disks(), ["scene.radius"])


def _experiment(name):
    import runpy

    return runpy.run_path(f"experiments/{name}.py", run_name="experiment")


@pytest.mark.slow  # about 150 s (two workers): make test-all
def test_inverse_youngs_modulus_converges(tmp_path):
    """The coarse bar: from E/2 to within 1% of E in at most 200 Adam iterations (measured: 35)."""
    history = _experiment("inverse_youngs_modulus")["main"](["--quick", "--out", str(tmp_path)])
    assert history[-1]["relative error"] < 0.01 and history[-1]["iteration"] <= 200
    assert history[0]["relative error"] == pytest.approx(0.5)
    assert (tmp_path / "inverse_youngs_modulus.png").exists()


@pytest.mark.slow
def test_inverse_youngs_modulus_converges_at_full_resolution(tmp_path):
    history = _experiment("inverse_youngs_modulus")["main"](["--out", str(tmp_path)])
    assert history[-1]["relative error"] < 0.01 and history[-1]["iteration"] <= 200


@pytest.mark.slow  # make test-all
def test_optimized_initial_velocity_is_the_ballistic_answer(tmp_path):
    result = _experiment("optimize_initial_velocity")["main"](["--out", str(tmp_path), "--steps", "120"])
    assert result["distance"] < 1e-10
    np.testing.assert_allclose(result["velocity"], result["analytic"], rtol=1e-9)


@pytest.mark.slow
def test_gradient_noise_runs(tmp_path):
    rows = _experiment("gradient_noise")["main"](["--out", str(tmp_path), "--seeds", "3", "--steps", "20"])
    # every scheme of the registry, two parameters each (written when there were five schemes: 10)
    assert len(rows) == 2 * len(SCHEMES) and all(np.isfinite(r["mean"]) for r in rows)


@pytest.mark.slow  # about 23 s: locating the NaN re-runs the gradient op by op
def test_a_non_finite_gradient_is_reported_with_where_it_arose():
    """sqrt of a quantity that is exactly 0 has an infinite derivative; times a zero tangent that is
    NaN. The error names the objective's key and a source line, it is not zeroed. (PIC without a
    material: locating the NaN re-runs the gradient op by op, whose cost grows with the program.)"""
    from jaxapic.loop import NonFiniteError

    exp = disks("time.steps=1", "physics.model=none", "scheme.name=pic")

    def degenerate(last, diagnostics):
        return jnp.sqrt(diagnostics["kinetic_energy"] - diagnostics["kinetic_energy"])

    with pytest.raises(NonFiniteError, match=r"d degenerate / d time.dt is not finite .*"
                                             r"jax_debug_nans: invalid value \(nan\) encountered in"):
        gradient(exp, degenerate, ["time.dt"])
