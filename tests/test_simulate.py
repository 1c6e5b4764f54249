"""The time loop: frame bookkeeping, agreement with stepping by hand, no recompiles, early NaN stop.

The round trips of the loop, grid-energy and FLIP-ratio tests are one compiled loop (pic_flip with
the linear kernel, the ratio traced: 0 is PIC); the blow-up runs the program of test_sweep.py's
single runs (the 32 x 32 elastic disks) with another dt.
"""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DISKS32

import jaxapic.loop as simulate_module
from jaxapic import Grid, SchemeParams, make_particles, make_scheme, particle_diagnostics, sample_ball
from jaxapic.app.build import build, resolve_dt
from jaxapic.app.config import load_config
from jaxapic.loop import NonFiniteError, frame_steps, segment_lengths, simulate_round_trips
from jaxapic.materials import FixedCorotated, MaterialParams, WeaklyCompressibleFluid
from jaxapic.model import Model
from jaxapic.state import Params

GRID = Grid((16, 16), 1 / 16)


def disk(scheme):
    x, vol = sample_ball([0.5, 0.5], 0.25, GRID.dx, ppc=2, jitter=0.5, key=jax.random.key(3))
    v = jnp.stack([-(x[:, 1] - 0.5), x[:, 0] - 0.5], -1)
    return scheme.prepare(make_particles(x, v, mass=vol, volume=vol))


@pytest.mark.parametrize("steps, save_every, expected", [
    (7, 3, [0, 3, 6, 7]), (6, 3, [0, 3, 6]), (2, 5, [0, 2]), (0, 4, [0]), (1, 1, [0, 1]),
])
def test_frame_steps(steps, save_every, expected):
    assert frame_steps(steps, save_every).tolist() == expected


@pytest.mark.parametrize("start, steps, save_every, expected", [
    (0, 7, 3, [3, 3, 1]), (3, 7, 3, [3, 1]), (6, 7, 3, [1]), (7, 7, 3, []), (0, 0, 4, []), (0, 6, 3, [3, 3]),
])
def test_segment_lengths(start, steps, save_every, expected):
    assert segment_lengths(start, steps, save_every) == expected


@pytest.mark.parametrize("name, kernel", [("pic_flip", "linear"),
                                          pytest.param("pic", "quadratic", marks=pytest.mark.slow),
                                          pytest.param("apic", "quadratic", marks=pytest.mark.slow)])
def test_loop_matches_stepping_by_hand(name, kernel):
    """Five round trips of the loop equal five by hand (pic_flip at a FLIP ratio of 0.7: the loop of
    the two tests below; pic and apic, another compile each, in make test-all)."""
    scheme = make_scheme(name, kernel)
    p = disk(scheme)
    params = SchemeParams(flip_ratio=jnp.asarray(0.7))
    run = simulate_round_trips(scheme, GRID, p, steps=5, save_every=2, params=params)
    trip = jax.jit(lambda p: scheme.g2p(p, g := scheme.p2g(p, GRID, params), g, GRID, params))
    for _ in range(5):
        p = trip(p)
    np.testing.assert_allclose(run.particles.v, p.v, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(run.frames["v"][-1], p.v, rtol=1e-12, atol=1e-15)
    final = jax.jit(particle_diagnostics, static_argnums=(1, 2))(p, GRID, scheme.kernel)
    np.testing.assert_allclose(run.diagnostics["kinetic_energy"][-1], final["kinetic_energy"], rtol=1e-12)
    assert run.frames["x"].shape == (4, p.num, 2) and run.diagnostics["mass"].shape == (6,)


def test_grid_kinetic_energy_is_the_transfer_grid():
    """Step 0 holds the KE of the initial P2G; it bounds the particle energy for PIC from below
    before G2P and from above after it (PIC round trips never add energy). PIC as pic_flip at a
    FLIP ratio of 0 (exactly PIC): the loop of the tests above and below."""
    scheme = make_scheme("pic_flip", "linear")
    run = simulate_round_trips(scheme, GRID, disk(scheme), steps=5, save_every=2,
                               params=SchemeParams(flip_ratio=jnp.asarray(0.0)))
    d = run.diagnostics
    assert np.all(d["grid_kinetic_energy"] <= d["kinetic_energy"][:1] * (1 + 1e-12))
    assert np.all(d["kinetic_energy"][1:] <= d["grid_kinetic_energy"][1:] * (1 + 1e-12))
    assert d["grid_kinetic_energy"][0] > d["kinetic_energy"][1]


def test_new_flip_ratio_does_not_recompile(monkeypatch):
    """Three flip ratios, one trace each of the transfer (a fresh function object) and of the run's
    loop (its jit cache cleared first): a count of 0 from a cache hit fails too."""
    scheme = make_scheme("pic_flip", "linear")
    p = disk(scheme)
    counted = eqx.debug.assert_max_traces(max_traces=1)(
        lambda p, params: scheme.g2p(p, g := scheme.p2g(p, GRID, params), g, GRID, params))
    trip = jax.jit(counted)
    for ratio in (0.0, 0.5, 0.97):
        trip(p, SchemeParams(flip_ratio=jnp.asarray(ratio)))
    assert eqx.debug.get_num_traces(counted) == 1
    traces = []
    real_step_function = Model.step_function
    monkeypatch.setattr(Model, "step_function", lambda *a: (traces.append(1), real_step_function(*a))[1])
    simulate_module._advance.clear_cache()
    runs = [simulate_round_trips(scheme, GRID, p, 2, params=SchemeParams(jnp.asarray(a)))
            for a in (0.1, 0.9, 0.3)]  # frames every 2 steps: the loop of the tests above
    assert len(traces) == 1  # traced once here, and one compile serves every ratio
    assert not np.allclose(runs[0].particles.v, runs[1].particles.v)


# test_sweep.py's disks: frames every 10 steps, diagnostics every 5
DISKS = DISKS32


@pytest.mark.xdist_group("disks32")  # the worker of test_sweep.py's runs (make test's --dist loadgroup)
def test_nan_stops_the_run_at_the_end_of_its_frame_interval(monkeypatch):
    """Elastic disks with a dt far above the CFL limit blow up; the run stops at the end of the
    frame interval where the first NaN / inf appeared instead of finishing its 5000 steps."""
    exp = build(load_config("configs/colliding_disks.toml", [*DISKS, "time.steps=5000", "time.dt=0.05",
                                                            "time.allow_unstable=true"]))
    lengths = []
    real_advance = simulate_module._advance
    monkeypatch.setattr(simulate_module, "_advance",
                        lambda *a: (lengths.append(int(a[4])), real_advance(*a))[1])  # a[4]: the length
    with pytest.raises(NonFiniteError, match=r"step (\d+) .*not finite") as err:
        exp.run()
    failed_at = int(re.search(r"step (\d+)", str(err.value)).group(1))
    assert 0 < failed_at <= sum(lengths) < 5000
    assert failed_at > sum(lengths[:-1])  # inside the last segment run


@pytest.mark.parametrize("physics_model, wave_speed", [
    # E = 1e4, nu = 0.3: mu = E / 2.6, lambda = 0.3 E / (1.3 x 0.4); c = sqrt((lambda + 2 mu) / rho), rho = 2
    ("elastic", np.sqrt((1e4 * 0.3 / (1.3 * 0.4) + 2 * 1e4 / 2.6) / 2.0)),
    ("fluid_wc", np.sqrt(400.0 / 2.0)),  # K = 400: c = sqrt(K / rho)
])
def test_cfl_diagnostic_includes_the_wave_speed(physics_model, wave_speed):
    """The ``cfl`` diagnostic is (c + max |v|) dt / dx with the material's wave speed c, by hand, and
    the same number the dt guard uses: dt = "auto" with time.cfl = 0.4 records exactly 0.4."""
    scheme = make_scheme("apic", "quadratic")
    p = disk(scheme)
    p = eqx.tree_at(lambda q: q.mass, p, 2.0 * p.volume)
    params = Params(gravity=jnp.zeros(2), material=MaterialParams(jnp.asarray(1e4), jnp.asarray(0.3)))
    material = {"elastic": FixedCorotated(), "fluid_wc": WeaklyCompressibleFluid()}[physics_model]
    model = Model(scheme, GRID, material)
    state = model.init(p)
    max_speed = np.max(np.linalg.norm(np.asarray(p.v), axis=-1))
    dt = 1e-4
    observe = jax.jit(model.observe)  # one program, not the diagnostics op by op
    cfl = observe(state, params, dt)["cfl"]
    np.testing.assert_allclose(cfl, (wave_speed + max_speed) * dt / GRID.dx, rtol=1e-13)
    auto = resolve_dt("auto", 0.4, False, model, params, p)
    np.testing.assert_allclose(observe(state, params, auto)["cfl"], 0.4, rtol=1e-14)
