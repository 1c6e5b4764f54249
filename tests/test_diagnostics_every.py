"""``time.diagnostics_every``: records every k steps are exact, and nothing between them is lost.

The records of a k > 1 run equal those of the k = 1 run bit for bit (float64); ``out_of_domain``
sums the steps since the previous record, the pressure statistics keep their worst, a NaN that
appears and vanishes between records still stops the run, naming the record; forward-mode
derivatives run through a k > 1 loop; runs' loop records what the gradients' loop (diffrax) has
at the same steps. The k = 3 run is the program of test_cli.py's runs (the rotating disk on
16 x 16, frames every 6 steps) with other traced values.
"""

from __future__ import annotations

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxapic.loop as simulate_module
from jaxapic import Grid, make_particles, make_scheme
from jaxapic.app.build import build
from jaxapic.app.config import load_config
from jaxapic.app.plotting import record_axis
from jaxapic.app.runfiles import read_run, write_run
from jaxapic.diagnostics import subgrid_velocity
from jaxapic.loop import (
    NonFiniteError,
    RunCollector,
    advance_core,
    record_steps,
    run_segments,
    simulate,
    solve,
)
from jaxapic.model import Model
from jaxapic.physics.boundary import Boundary
from jaxapic.physics.fluid import PressureStats
from jaxapic.state import Params

STEPS, SAVE_EVERY, EVERY = 14, 6, 3  # segments 6, 6, 2: the last solver step is shorter than k


@pytest.mark.parametrize("first, length, every, expected", [
    (0, 6, 3, [3, 6]), (6, 2, 3, [8]), (10, 7, 5, [15, 17]), (0, 1, 4, [1]), (4, 4, 1, [5, 6, 7, 8]),
])
def test_record_steps(first, length, every, expected):
    assert record_steps(first, length, every).tolist() == expected


def test_plots_use_the_recorded_steps():
    """Records against time, or against step when time stands still (dt = 0)."""
    t, axis = record_axis({"time": np.array([0.0, 0.3, 0.6]), "step": np.array([0, 3, 6])})
    assert axis == "time" and t.tolist() == [0.0, 0.3, 0.6]
    t, axis = record_axis({"time": np.zeros(3), "step": np.array([0, 3, 6])})
    assert axis == "step" and t.tolist() == [0, 3, 6]


@pytest.fixture(scope="module")
def spinning():
    """A disk spinning fast enough (|v| up to 10) to fly apart off a 16^2 grid under gravity (no
    walls: particles get clamped), run with diagnostics every step and every EVERY steps."""
    config = load_config("configs/rotating_disk.toml", [
        "grid.shape=[16,16]", "grid.dx=0.0625", f"time.steps={STEPS}", f"time.save_every={SAVE_EVERY}",
        "scene.angular_velocity=40.0", "physics.gravity=[0,-9.8]", "time.dt=0.004"])
    exp = build(config)
    return {k: simulate(exp.model, exp.particles, exp.params, exp.dt, STEPS, SAVE_EVERY, diagnostics_every=k)
            for k in (1, EVERY)}


@pytest.mark.xdist_group("rotating16")  # the worker of test_cli.py's runs (make test's --dist loadgroup)
def test_records_equal_the_every_step_run_bit_for_bit(spinning):
    every, sparse = spinning[1], spinning[EVERY]
    recorded = sparse.diagnostics["step"]
    assert recorded.tolist() == [0, 3, 6, 9, 12, 14]
    np.testing.assert_array_equal(sparse.diagnostics["time"], every.diagnostics["time"][recorded])
    for name, values in every.diagnostics.items():
        if name != "out_of_domain":
            np.testing.assert_array_equal(sparse.diagnostics[name], values[recorded], err_msg=name)
    for name in ("x", "v", "C", "step"):
        np.testing.assert_array_equal(sparse.frames[name], every.frames[name], err_msg=name)
    for a, b in zip(*(jax.tree.leaves(run.state.particles) for run in (sparse, every)), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.xdist_group("rotating16")  # the worker of test_cli.py's runs (make test's --dist loadgroup)
def test_the_subgrid_velocity_is_recorded_and_written(spinning, tmp_path):
    """The last record is ``diagnostics.subgrid_velocity`` of the final state (its values: test_subgrid);
    run files hold it as recorded."""
    run = spinning[EVERY]
    recorded = run.diagnostics["subgrid_velocity"]
    assert recorded.dtype == np.float64 and recorded.shape == (6,)
    observe = jax.jit(subgrid_velocity, static_argnums=(1, 2))
    last = observe(run.particles, Grid((16, 16), 0.0625), make_scheme("apic"))
    np.testing.assert_allclose(recorded[-1], float(last), rtol=1e-12, atol=1e-15)
    write_run(tmp_path / "run.h5", run.diagnostics, run.frames, "", "test")
    np.testing.assert_array_equal(read_run(tmp_path / "run.h5")["diagnostics"]["subgrid_velocity"], recorded)


@pytest.mark.xdist_group("rotating16")  # the worker of test_cli.py's runs (make test's --dist loadgroup)
def test_out_of_domain_sums_the_steps_since_the_previous_record(spinning):
    clamped = spinning[1].diagnostics["out_of_domain"]
    recorded = spinning[EVERY].diagnostics["step"]
    assert np.count_nonzero(clamped[1:]) > 3  # the particles leave the grid
    since = [clamped[a + 1:b + 1].sum() for a, b in zip(recorded[:-1], recorded[1:], strict=True)]
    np.testing.assert_array_equal(spinning[EVERY].diagnostics["out_of_domain"], [0, *since])


# A stand-in step with scripted statistics (the new step's index n = state.step + 1): it clamps
# n particles when n is a multiple of 3, its pressure solve takes 10 (n mod 4) iterations to a
# residual 1e-9 (n mod 4) (both peak inside an interval of 4, not at its end) and fails at step
# gravity[1]; at step gravity[0] v and the grid's energy are NaN, and the next step recovers (v
# back to V0).
GRID = Grid((6, 6), 0.2)
V0 = np.full((4, 2), 0.25)


def scripted_step_function(model, particle_axis=None):
    def step(state, params, dt):
        n = state.step + 1
        nan_at, fail_at = params.gravity[0], params.gravity[1]
        v = jnp.where(n == nan_at, jnp.nan, jnp.asarray(V0))
        lap = (n % 4).astype(jnp.float64)
        pressure = PressureStats((10 * (n % 4)).astype(jnp.int32), 1e-9 * lap, n != fail_at, 1e-3 * lap)
        return dataclasses.replace(state, particles=state.particles.replace(v=v), step=n,
                                   time=state.time + dt, pressure=pressure,
                                   out_of_domain=jnp.where(n % 3 == 0, n, 0).astype(jnp.int32),
                                   grid_kinetic_energy=jnp.where(n == nan_at, jnp.nan, n).astype(jnp.float64))

    return step


@pytest.fixture(scope="module")
def scripted():
    """run(nan_at, fail_at, check_finite) -> Run of 10 scripted steps, frames every 8, records every
    4 (0, 4, 8, 10); one compile (of the scripted step, patched in for the call), cleared from the
    jit cache afterwards."""
    scheme = make_scheme("pic", "quadratic")
    x = np.array([[0.4, 0.4], [0.6, 0.5], [0.5, 0.7], [0.7, 0.6]])
    particles = scheme.prepare(make_particles(x, V0, mass=np.ones(4), volume=np.ones(4)))
    model = Model(scheme, GRID, walls=Boundary("none"))
    state = model.init(particles)
    state = dataclasses.replace(state, pressure=PressureStats.zero(jnp.float64))
    simulate_module._advance.clear_cache()

    def run(nan_at, fail_at, check_finite=False):
        collect = RunCollector()
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(Model, "step_function", scripted_step_function)
            last = run_segments(model, state, Params(gravity=jnp.asarray([nan_at, fail_at], jnp.float64)),
                                0.01, 10, 8, check_finite=check_finite, on_segment=collect,
                                diagnostics_every=4)
        return collect.run(last, 0.01, 10, 8)

    yield run
    simulate_module._advance.clear_cache()  # the scripted step must not serve later runs


def test_records_summarise_the_steps_between_them(scripted):
    d = scripted(nan_at=-1, fail_at=-1).diagnostics
    assert d["step"].tolist() == [0, 4, 8, 10]
    np.testing.assert_array_equal(d["out_of_domain"], [0, 3, 6, 9])  # n = 3 | 6 | 9, each in one interval
    np.testing.assert_array_equal(d["pressure_iterations"], [0, 30, 30, 20])  # max of n mod 4, not the last
    np.testing.assert_allclose(d["pressure_residual"], [0, 3e-9, 3e-9, 2e-9], rtol=1e-15)
    np.testing.assert_allclose(d["divergence"], [0, 3e-3, 3e-3, 2e-3], rtol=1e-15)
    np.testing.assert_array_equal(d["pressure_converged"], [1, 1, 1, 1])
    np.testing.assert_array_equal(d["grid_kinetic_energy"][1:], [4, 8, 10])  # the recorded state's own
    failed = scripted(nan_at=-1, fail_at=6).diagnostics
    np.testing.assert_array_equal(failed["pressure_converged"], [1, 1, 0, 1])  # step 6 failed, inside 5..8


def test_a_failed_pressure_solve_between_records_stops_the_run(scripted):
    with pytest.raises(NonFiniteError, match=r"step 8 .*did not converge.*recorded every 4 steps.*"
                                             r"arose in one of steps 5 to 8"):
        scripted(nan_at=-1, fail_at=7, check_finite=True)


def test_a_nan_that_vanishes_between_records_stops_the_run(scripted):
    """NaN in v and the grid after step 6 only (step 7 sets them again): the records at 4 and 8 hold
    finite states, yet the run stops at the record of step 8, which says where to look."""
    with pytest.raises(NonFiniteError, match=r"step 8 \(t = 0\.08\): grid_kinetic_energy is not finite.*"
                                             r"seen in the diagnostics recorded at step 8.*steps 5 to 8"):
        scripted(nan_at=6, fail_at=-1, check_finite=True)
    d = scripted(nan_at=6, fail_at=-1).diagnostics
    assert np.isfinite(d["kinetic_energy"]).all() and np.isnan(d["grid_kinetic_energy"][2])


def four_particles():
    """(model, state, params): 4 PIC particles (linear kernel) with velocity V0 under gravity g, no walls."""
    scheme = make_scheme("pic", "linear")
    x = np.array([[0.4, 0.4], [0.6, 0.5], [0.5, 0.7], [0.7, 0.6]])
    particles = scheme.prepare(make_particles(x, V0, mass=np.ones(4), volume=np.ones(4)))
    model = Model(scheme, GRID, walls=Boundary("none"))
    return model, model.init(particles), Params(gravity=jnp.asarray([0.0, -9.8]))


def kinetic_energy(state):
    return 0.5 * jnp.sum(state.particles.mass * jnp.sum(state.particles.v ** 2, -1))


EXPECTED = float(np.sum((V0 + 3 * 0.01 * np.array([0.0, -9.8])) @ (3 * np.array([0.0, -9.8]))))


def test_forward_mode_runs_through_a_k_loop():
    """d KE / d dt after 3 steps of `four_particles` in runs' loop with records every 2 steps
    (intervals of 2 and 1 steps), forward mode: the exact derivative of
    KE = 1/2 sum m |V0 + 3 g dt|^2 (PIC keeps a uniform field)."""
    model, state, params = four_particles()
    energy = lambda dt: kinetic_energy(advance_core(state, params, dt, model, 3, diagnostics_every=2)[0])  # noqa: E731
    np.testing.assert_allclose(float(jax.jit(jax.jacfwd(energy))(0.01)), EXPECTED, rtol=1e-12)


def test_runs_loop_records_what_the_gradient_loop_records():
    """Runs' loop (`advance_core`, a traced 7 of at most 10 steps, records every 3) against the loop
    gradients differentiate (`solve`, diffrax, a record every step): the records are the states after
    3, 6 and 7 steps (`record_steps`), their kinetic energy 1/2 sum m |V0 + n g dt|^2, every
    diagnostic and the final state as `solve` has them at those steps, to round-off (two programs),
    and the row past the last record inf. (Before runs' loop was `advance_core`, it was `solve` with
    k steps per solver step, and diffrax's ConstantStepSize spaced the steps evenly: 7 steps with
    k = 3 recorded the states after 3, 5 and 7 steps, labelled 3, 6 and 7.)"""
    model, state, params = four_particles()
    params = dataclasses.replace(params, gravity=jnp.asarray([1.5, -9.8]))

    def both(length):
        ours = advance_core(state, params, 0.01, model, length, max_steps=10, diagnostics_every=3)
        theirs = solve(state, params, 0.01, model, length, max_steps=10, adjoint=diffrax.ForwardMode())
        return ours, theirs

    (ours, our_records), (theirs, every_step) = jax.jit(both)(7)
    assert set(our_records) == set(every_step)
    recorded = record_steps(0, 7, 3)
    assert recorded.tolist() == [3, 6, 7]
    for name, values in our_records.items():
        assert values.shape[0] == 4, name
        np.testing.assert_allclose(values[:3], every_step[name][recorded - 1], rtol=1e-13, atol=1e-15,
                                   err_msg=name)
        assert np.isinf(values[3]).all(), name
    after = [0.5 * np.sum((V0 + n * 0.01 * np.array([1.5, -9.8])) ** 2) for n in recorded]  # PIC: uniform
    np.testing.assert_allclose(our_records["kinetic_energy"][:3], after, rtol=1e-12)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    # the state's own step counter at each record; an integer leaf's padding is its dtype's minimum
    steps = jax.jit(lambda n: advance_core(state, params, 0.01, model, n, max_steps=10, diagnostics_every=3,
                                           save=lambda s: s.step)[1])(7)
    assert np.asarray(steps).tolist() == [3, 6, 7, np.iinfo(np.asarray(steps).dtype).min]
