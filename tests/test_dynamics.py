"""The dynamics step: walls, MLS-MPM, advection, validated against analytic answers (the materials' own
checks are tests/test_materials.py)."""

from __future__ import annotations

import functools
from pathlib import Path

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DISKS32

from jaxapic import SCHEMES, Grid, make_particles, make_scheme, sample_ball
from jaxapic.app.build import build
from jaxapic.app.cli import main
from jaxapic.app.config import load_config
from jaxapic.diagnostics import momentum_scales, total_energy
from jaxapic.loop import solve
from jaxapic.materials import FixedCorotated, MaterialParams, WeaklyCompressibleFluid, lame_parameters
from jaxapic.model import Model
from jaxapic.physics.boundary import Boundary
from jaxapic.schemes import SchemeParams
from jaxapic.state import Params

PARAMS = MaterialParams(jnp.asarray(1000.0), jnp.asarray(0.3), jnp.asarray(400.0))


def experiment(config: str, *overrides: str):
    return build(load_config(f"configs/{config}.toml", list(overrides)))


# --- boundaries ----------------------------------------------------------------------------------


def test_walls_follow_the_mpm88_convention():
    """A wall of thickness b acts on node indices < b and > n - b along each axis."""
    grid = Grid((8, 8), 0.125)
    v = jnp.stack([jnp.full((8, 8), -1.0), jnp.full((8, 8), 1.0)], -1)  # left and up
    walls = {kind: jnp.moveaxis(Boundary(kind, 2).apply(jnp.moveaxis(v, -1, 0), grid), 0, -1)
             for kind in ("sticky", "slip", "separate")}  # apply takes component-major velocities
    sticky, slip, separate = walls["sticky"], walls["slip"], walls["separate"]
    assert np.all(sticky[:2] == 0) and np.all(sticky[7:] == 0) and np.all(sticky[:, 7] == 0)
    assert np.all(sticky[2:7, 2:7] == v[2:7, 2:7])
    assert np.all(slip[:2, :, 0] == 0) and np.all(slip[:2, 3, 1] == 1)  # tangential kept
    assert np.all(slip[7, :, 0] == 0) and np.all(slip[6, 3] == v[6, 3])  # index 6 = n - b: free
    # separate: only components into the wall go; v_x = -1 points into the low-x wall only
    assert np.all(separate[:2, 3, 0] == 0) and np.all(separate[7, 3, 0] == -1)
    assert np.all(separate[3, 7, 1] == 0) and np.all(separate[3, :2, 1] == 1)


# --- whole runs ----------------------------------------------------------------------------------


BAR_POISSON_RATIO = 0.3
BAR = ["grid.shape=[24,12]", "grid.dx=0.03125", f"physics.poisson_ratio={BAR_POISSON_RATIO}",
       "time.steps=500"]


@functools.cache
def bar_tip(scheme: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, u): the vibrating bar's mean tip position along x after every step (one compiled solve)."""
    exp = experiment("vibrating_bar", *BAR, f"scheme.name={scheme}")
    x0 = np.asarray(exp.particles.x)
    tip = np.nonzero(x0[:, 0] > x0[:, 0].max() - 0.5 * exp.grid.dx)[0]
    steps = exp.config.time.steps
    run = jax.jit(lambda state: solve(state, exp.params, exp.dt, exp.model, steps,
                                      save=lambda s: jnp.mean(s.particles.x[tip, 0]))[1])
    return np.arange(1, steps + 1) * exp.dt, np.asarray(run(exp.initial_state()))


def zero_crossings(t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Times where u - mean(u) changes sign, linearly interpolated."""
    u = u - u.mean()
    i = np.nonzero(np.diff(np.sign(u)) != 0)[0]
    return t[i] - u[i] * (t[i + 1] - t[i]) / (u[i + 1] - u[i])


@pytest.mark.xdist_group("bar")  # with the amplitude test: one bar_tip("apic") run
def test_vibrating_bar_period_matches_the_plane_strain_strip():
    """The first axial mode of a fixed-free bar has period T = 4 L / c. The bar is a thin strip of
    a plane-strain body: free to contract across its width, not along z, so sigma_yy = 0 and
    eps_zz = 0 give sigma_xx = E / (1 - nu^2) eps_xx and c = sqrt(E / ((1 - nu^2) rho)).
    With nu = 0.3 that is 4.8% faster than sqrt(E / rho), what the plane-stress Lame
    lambda = E nu / ((1 + nu)(1 - nu)) gives the strip (4 mu (lambda + mu) / (lambda + 2 mu) = E),
    and 10% slower than the laterally confined P wave sqrt((lambda + 2 mu) / rho): the 1.5% band
    rules both out. (With the config's nu = 0 all three agree, so the test sets nu = 0.3.)
    Measured (apic, dx = L / 16, 2.7 periods): +0.6%."""
    t, u = bar_tip("apic")
    crossings = zero_crossings(t, u)
    assert len(crossings) >= 5
    period = 2 * np.mean(np.diff(crossings))
    c = np.sqrt(1e4 / ((1 - BAR_POISSON_RATIO**2) * 1.0))
    expected = 4 * 0.5 / c
    assert abs(period - expected) / expected < 0.015, (period, expected)


@pytest.mark.xdist_group("bar")
def test_vibrating_bar_keeps_its_amplitude_with_apic_not_pic():
    """Half the tip's peak-to-peak motion over the second full period, relative to the first:
    APIC keeps >= 90% (measured 0.991) while PIC's transfers damp the mode (measured 0.77), and so
    does APIC with its affine term dropped (0.77: it is PIC)."""
    kept = {}
    for scheme in ("apic", "pic"):
        t, u = bar_tip(scheme)
        crossings = zero_crossings(t, u)
        periods = [(t >= a) & (t < b) for a, b in zip(crossings[:-2:2], crossings[2::2], strict=True)]
        amplitude = [np.ptp(u[window]) / 2 for window in periods]
        assert len(amplitude) >= 2
        kept[scheme] = amplitude[-1] / amplitude[0]
    assert kept["apic"] >= 0.9 and kept["pic"] < 0.9, kept


# An elastic disk (ball) in free space, no walls: it spins, shears and compresses
# (v = u + A (x - c), C = A), fixed-corotated with nu = 0.3, c dt / dx = 0.37, 100 steps; every
# scheme, kernel and dimension appears (apic with both smooth kernels, rpic and mls_mpm with the
# cubic one: tests/test_angular_momentum.py has every affine scheme x kernel), each run
# with and without gravity in one vmapped compile. The linear-kernel affine L is
# tests/test_angular_momentum.py's. FLIP and PIC/FLIP with the linear kernel are left out: with
# elastic forces they blow up here within 60-80 steps (the linear kernel's cell-crossing noise,
# undamped).
FREE_CASES = [("pic", "linear", 2), ("flip", "cubic", 2), ("pic_flip", "quadratic", 2),
              ("apic", "quadratic", 2), ("apic", "cubic", 2), ("rpic", "cubic", 2), ("mls_mpm", "cubic", 2),
              ("pic", "linear", 3), ("apic", "quadratic", 3), ("mls_mpm", "cubic", 3)]
AFFINE = ("apic", "rpic", "mls_mpm")
# make test: one case per force form and velocity update (PIC with the linear kernel, FLIP, the blend,
# APIC, MLS-MPM) in 2D and APIC in 3D; every case in make test-all
# make test: PIC with the linear kernel (the dissipative reference), APIC in 2D and 3D (the classical
# force with the affine P2G), MLS-MPM with the cubic kernel (its stress impulse); FLIP's increment is
# free fall's and the numpy G2P reference's (test_references); the other cases in make test-all
FREE_DEFAULT = [("pic", "linear", 2), ("apic", "quadratic", 2), ("mls_mpm", "cubic", 2),
                ("apic", "quadratic", 3)]
FREE_PARAMS = [pytest.param(c, id="{}-{}-{}d".format(*c), marks=() if c in FREE_DEFAULT else pytest.mark.slow)
               for c in FREE_CASES]
FREE_STEPS = 100
FREE_GRAVITY = {2: (0.3, -1.0), 3: (0.3, -1.0, 0.5)}  # oblique: an axis mix-up shows
VELOCITY_GRADIENT = {2: [[-0.3, -1.6], [2.4, 0.1]],  # spin 2, shear 0.4, compression -0.2
                     3: [[-0.3, -1.6, 0.4], [2.4, 0.1, -0.6], [-0.2, 1.2, -0.2]]}


def free_body(d: int):
    """(grid, particles, dt): a disk of radius 4 cells on 16^2 (a ball of 1.6 cells on 8^3) at the
    centre, mass = volume (rho = 1), moving with 0.1 along every axis plus VELOCITY_GRADIENT."""
    grid = Grid((16,) * 2, 1 / 16) if d == 2 else Grid((8,) * 3, 1 / 8)
    centre = np.full(d, 0.5)
    x, vol = sample_ball(centre, 0.25 if d == 2 else 0.2, grid.dx, ppc=2)
    A = np.asarray(VELOCITY_GRADIENT[d])
    v = 0.1 + (np.asarray(x) - centre) @ A.T
    particles = make_particles(x, v, mass=vol, volume=vol, C=np.broadcast_to(A, (len(x), d, d)))
    mu, lam = lame_parameters(1000.0, 0.3)
    return grid, particles, 0.37 * grid.dx / np.sqrt(lam + 2 * mu)


@functools.cache
def free_run(scheme_name: str, kernel: str, d: int) -> dict[str, np.ndarray]:
    """The diagnostics of `observe` for the initial state and after every step, each
    (2, FREE_STEPS + 1, ...): row 0 without gravity, row 1 with FREE_GRAVITY; also "t", "g", "M"
    and "scale" = sum_p m_p |v_p| + M |g| t_end."""
    grid, particles, dt = free_body(d)
    model = Model(make_scheme(scheme_name, kernel), grid, FixedCorotated(), walls=Boundary("none"))
    particles = model.prepare(particles)
    gravity = np.stack([np.zeros(d), FREE_GRAVITY[d]])
    material = MaterialParams(*(jnp.full(2, value) for value in (1000.0, 0.3, 400.0)))
    params = Params(jnp.asarray(gravity), material, SchemeParams(jnp.full(2, 0.97)))
    state = model.init(particles)
    step = model.step_function()

    def run(params):
        # a scan of the step and `observe` (the run loop, `solve`, compiles about half again as long;
        # test_simulate checks it against stepping by hand)
        def one(s, _):
            s = step(s, params, dt)
            return s, model.observe(s, params, dt)

        first = model.observe(state, params, dt)
        rest = jax.lax.scan(one, state, None, length=FREE_STEPS)[1]
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)

    diagnostics = jax.tree.map(np.asarray, jax.jit(jax.vmap(run))(params))
    M, t = float(np.sum(particles.mass)), np.arange(FREE_STEPS + 1) * dt
    scale = momentum_scales(particles)["P"] + M * np.linalg.norm(gravity[1]) * t[-1]
    return {**diagnostics, "t": t, "g": gravity, "M": M, "scale": scale}


@pytest.mark.xdist_group("free_body")  # one worker runs each free_run once for the three tests
@pytest.mark.parametrize("case", FREE_PARAMS)
def test_free_body_momentum_is_p0_plus_m_g_t(case):
    """Internal forces sum to zero on the grid (sum_i grad w_ip = 0; MLS: sum_i w_ip (x_i - x_p)
    = 0) and the transfers keep momentum, so P(t) = P0 + M g t to round-off (1e-13 of the
    momentum scale; measured <= 6.4e-15), without and with gravity. Rules out gravity applied
    twice (error 0.15 of the scale) and FLIP's increment with the wrong sign (P0 - M g t, and
    the body blows up: particles are clamped)."""
    r = free_run(*case)
    assert np.all(r["out_of_domain"] == 0)  # no clamping: nothing outside the physics acts
    assert np.all(r["mass"] == r["mass"][:, :1])
    P = r["linear_momentum"]
    expected = P[:, :1] + r["M"] * r["g"][:, None, :] * r["t"][None, :, None]
    assert np.max(np.abs(P - expected)) < 1e-13 * r["scale"], np.max(np.abs(P - expected)) / r["scale"]


def relative_angular_momentum_drift(r: dict) -> float:
    """max_t |L(t) - L(0)| / |L(0)| of the run without gravity."""
    L = r["angular_momentum"][0].reshape(FREE_STEPS + 1, -1)
    return float(np.max(np.linalg.norm(L - L[0], axis=-1)) / np.linalg.norm(L[0]))


@pytest.mark.xdist_group("free_body")
@pytest.mark.parametrize("cases", [pytest.param(FREE_DEFAULT, id="default"),
                                   pytest.param(FREE_CASES, id="all", marks=pytest.mark.slow)])
def test_spinning_disk_keeps_angular_momentum_with_affine_schemes(cases):
    """Affine schemes with the quadratic and cubic kernels keep the spinning, deforming elastic
    body's L to <= 1e-12 relative over 100 steps (measured <= 2.4e-14; the classical force and
    MLS-MPM's stress impulse are torque-free for a symmetric Kirchhoff stress), while PIC loses
    > 1% (measured 0.99 and 1.0 with the linear kernel in 2D and 3D); APIC with its affine term
    dropped loses 0.99."""
    drift = {case: relative_angular_momentum_drift(free_run(*case)) for case in cases}
    for (scheme, kernel, d), value in drift.items():
        if scheme in AFFINE:
            assert value <= 1e-12, (scheme, kernel, d, value)
    assert all(value > 1e-2 for (scheme, _, _), value in drift.items() if scheme == "pic"), drift


@pytest.mark.xdist_group("free_body")  # one worker runs each free_run once for the three tests
@pytest.mark.parametrize("case", FREE_PARAMS)
def test_free_body_energy_budget(case):
    """E = kinetic + affine kinetic + elastic + potential, with gravity, no walls, relative to the
    initial kinetic energy K0 (the potential's datum is arbitrary). The explicit step's O(dt)
    error stays bounded and the transfers only dissipate (P2G and G2P are weighted averages, so by
    Jensen's inequality neither adds kinetic energy): E <= E0 + 2% K0 throughout (measured
    <= 0.3% in 2D, 0.9% in 3D; a grid force of the wrong sign or FLIP's increment with the wrong
    sign make it grow). PIC, which drops every non-constant mode at G2P, loses >= 50% (measured
    87% 2D, 76% 3D, linear kernel) and never gains in a step beyond round-off; the affine schemes
    and FLIP keep >= 92% (measured losses 1.8-5.1%), which APIC with its affine term dropped
    (loss 88% in 2D) does not; PIC/FLIP 0.97 lies between (measured loss 32%: 5% to 50%)."""
    r = free_run(*case)
    E = total_energy({k: v[1] for k, v in r.items() if k.endswith("_energy")})
    K0 = r["kinetic_energy"][1, 0] + r["affine_kinetic_energy"][1, 0]
    excess = (E - E[0]) / K0
    assert excess.max() <= 0.02, excess.max()
    if case[0] == "pic":
        assert np.diff(E).max() <= 1e-12 * K0, np.diff(E).max() / K0
        assert excess[-1] <= -0.5, excess[-1]
    elif case[0] == "pic_flip":
        assert -0.5 < excess[-1] < -0.05, excess[-1]
    else:
        assert excess.min() >= -0.08, excess.min()


SMALL_DISKS = ["grid.shape=[32,32]", "grid.dx=0.03125", "scene.center_a=[0.34,0.5]",
               "scene.center_b=[0.66,0.5]", "scene.radius=0.14", "scene.velocity=[2.0,0.3]",
               "time.steps=120"]


# every scheme keeps momentum in the free-body runs above; through an impact, flip (the noisiest)
# and mls_mpm (the other force form) in make test, every scheme in make test-all
IMPACT_SCHEMES = ("flip", "mls_mpm")


@pytest.mark.parametrize("scheme", [pytest.param(n, marks=[] if n in IMPACT_SCHEMES else pytest.mark.slow)
                                    for n in SCHEMES])
def test_colliding_disks_conserve_mass_and_momentum_every_step(scheme):
    """No gravity, no walls: internal forces sum to zero on the grid, so momentum is conserved to
    round-off at every step, through the impact."""
    run = experiment("colliding_disks", *SMALL_DISKS, f"scheme.name={scheme}",
                     "time.diagnostics_every=1").run()
    d = run.diagnostics
    assert d["out_of_domain"].sum() == 0
    scale = np.sum(np.asarray(run.particles.mass)) * 2.0
    np.testing.assert_array_equal(d["mass"], d["mass"][0])
    assert np.max(np.abs(d["linear_momentum"] - d["linear_momentum"][0])) < 1e-13 * scale
    assert d["elastic_energy"].max() > 1e-3 * d["kinetic_energy"][0]  # they did collide


# flip in make test (its increment's sign); apic, pic and mls_mpm in test-all (the free bodies'
# P = P0 + M g t covers their gravity)
@pytest.mark.parametrize("scheme", ["flip", *(pytest.param(n, marks=pytest.mark.slow)
                                              for n in ("apic", "pic", "mls_mpm"))])
def test_free_fall_accelerates_the_centre_of_mass_at_g(scheme):
    dt = 2e-4
    exp = experiment("falling_block", "boundary.kind=none", f"time.dt={dt}", "time.steps=40",
                     "time.save_every=1", f"scheme.name={scheme}")
    run = exp.run()
    m = np.asarray(run.particles.mass)
    com = np.einsum("p,fpd->fd", m, run.frames["x"]) / m.sum()
    acceleration = np.diff(com, 2, axis=0) / dt**2
    np.testing.assert_allclose(acceleration, np.broadcast_to([0.0, -9.8], acceleration.shape), atol=1e-6)
    np.testing.assert_array_equal(run.diagnostics["mass"], run.diagnostics["mass"][0])


@functools.cache
def leaving_the_grid():
    """(experiment, run) of a block flying out of a grid with an awkward origin and spacing, no walls."""
    exp = experiment("falling_block", "boundary.kind=none", "physics.model=none", "grid.shape=[32,32]",
                     "grid.dx=0.07", "grid.origin=[-1.3,-1.3]", "scene.lo=[-0.5,-0.5]", "scene.hi=[0.2,0.2]",
                     "time.dt=0.015", "time.steps=80", "scene.velocity=[-3.0,-3.0]")
    return exp, exp.run()


@pytest.mark.xdist_group("leaving_the_grid")  # with the test below: one run
def test_particles_leaving_the_grid_are_clamped_and_counted():
    exp, run = leaving_the_grid()
    counts = run.diagnostics["out_of_domain"]
    assert counts[0] == 0 and counts.sum() > 0
    lo = exp.grid.lower + 0.5 * exp.grid.dx
    assert np.all(np.asarray(run.particles.x) >= lo)


# conftest's DISKS32: the program of test_sweep.py's runs, loaded from the tests' compilation cache
RUN_DISKS = [*DISKS32, "time.steps=60"]


@pytest.mark.xdist_group("disks32")
def test_same_config_and_seed_give_identical_files(tmp_path):
    args = ["run", "configs/colliding_disks.toml", *sum((["--set", s] for s in RUN_DISKS), [])]
    assert main([*args, "--out", str(tmp_path / "a.h5")]) == 0
    assert main([*args, "--out", str(tmp_path / "b.h5")]) == 0
    with h5py.File(tmp_path / "a.h5") as a, h5py.File(tmp_path / "b.h5") as b:
        for group in ("diagnostics", "frames"):
            for name in a[group]:
                np.testing.assert_array_equal(a[group][name][()], b[group][name][()])


# 512 particles of configs/mpm88.toml, one frame at the end: the float64 run loop is the reference test's
MPM88_SMALL = ["scene.count=512", "time.save_every=900"]


@pytest.mark.xdist_group("mpm88")  # with the reference test below: its float64 program
def test_mpm88_float32_agrees_with_float64():
    runs = {p: experiment("mpm88", *MPM88_SMALL, f"precision={p}", "time.steps=100").run()
            for p in ("float32", "float64")}
    x32, x64 = (runs[p].frames["x"][-1] for p in ("float32", "float64"))
    assert x32.dtype == np.float32
    assert np.max(np.abs(x32 - x64)) < 1e-4  # about 1% of a cell (dx = 1/128)
    k32, k64 = (runs[p].diagnostics["kinetic_energy"] for p in ("float32", "float64"))
    np.testing.assert_allclose(k32, k64, rtol=1e-3)


def test_new_parameter_values_do_not_recompile():
    exp = experiment("colliding_disks", *SMALL_DISKS)
    step = exp.model.step_function()
    traced = jax.jit(eqx.debug.assert_max_traces(step, max_traces=1))
    state = exp.model.init(exp.particles)
    for E, dt, g in ((1e3, 1e-4, 0.0), (2e3, 2e-4, -9.8), (5e2, 5e-5, 1.0)):
        params = eqx.tree_at(lambda p: (p.material.youngs_modulus, p.gravity), exp.params,
                             (jnp.asarray(E), jnp.asarray([0.0, g])))
        traced(state, params, jnp.asarray(dt))


def test_non_finite_run_is_an_error_naming_the_step(tmp_path, capsys):
    out = tmp_path / "nan.h5"
    code = main(["run", "configs/mpm88.toml", "--set", "time.dt=0.05", "--set", "time.allow_unstable=true",
                 "--set", "time.steps=40", "--set", "scene.count=256", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "is not finite" in err and "step " in err, err
    assert not out.exists()


@pytest.mark.parametrize("override, message", [
    ("physics.youngs_modulus=0", "physics.youngs_modulus = 0: expected a number > 0"),
    ("physics.youngs_modulus=-5", "physics.youngs_modulus = -5"),
    ("physics.bulk_modulus=0", "physics.bulk_modulus = 0"),
    ("physics.poisson_ratio=0.5", "physics.poisson_ratio = 0.5: expected a number in (-1, 0.5)"),
    ("physics.poisson_ratio=-1", "physics.poisson_ratio = -1"),
    ("physics.material=jelly", 'physics.material = "jelly": expected one of "fixed_corotated"'),
    ("boundary.kind=bouncy", 'boundary.kind = "bouncy": expected one of "none", "sticky"'),
    ("time.dt=0.01", "CFL number"),
    ("scheme.kernel=linear", "MLS-MPM needs a constant D_p"),
])
def test_bad_dynamics_input(tmp_path, capsys, override, message):
    out = tmp_path / "bad.h5"
    overrides = [override] if override.startswith("scheme") else [override, "scheme.name=apic"]
    if override.startswith("scheme"):
        overrides.append("scheme.name=mls_mpm")
    code = main(["run", "configs/colliding_disks.toml", *sum((["--set", s] for s in overrides), []),
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert not out.exists()


def test_auto_dt_follows_the_cfl_number():
    exp = experiment("colliding_disks")
    mu, lam = lame_parameters(1000.0, 0.3)
    c = np.sqrt((lam + 2 * mu) / 1.0)
    assert exp.dt == pytest.approx(0.4 * exp.grid.dx / (c + 0.5))


CONFIGS = sorted(Path("configs").glob("*.toml"))


# make test runs a few steps of two small scenes (every config is validated by test_config; 2D and 3D,
# collocated and MAC runs are other tests'); every config in make test-all
RUN_DEFAULT = {"falling_block"}  # the 3D elastic block through the run loop; the rest in test-all


@pytest.mark.parametrize("path", [p if p.stem in RUN_DEFAULT else pytest.param(p, marks=pytest.mark.slow)
                                  for p in CONFIGS], ids=lambda p: p.stem)
def test_every_config_runs_a_few_steps(path):
    exp = build(load_config(path, ["time.steps=3", "time.diagnostics_every=1"]))
    run = exp.run()
    assert run.diagnostics["mass"].shape == (4,), path
    assert all(np.all(np.isfinite(v)) for v in run.diagnostics.values()), path


def test_make_particles_defaults_are_at_rest():
    p = make_particles(np.zeros((3, 2)))
    np.testing.assert_array_equal(p.F, np.broadcast_to(np.eye(2), (3, 2, 2)))
    np.testing.assert_array_equal(p.J, 1.0)


def mpm88_reference(x, v, steps, n_grid=128, dt=2e-4, E=400.0, gravity=9.8, bound=3):
    """The published mpm88 algorithm (Hu et al. 2018), written out with numpy: MLS-MPM, quadratic
    kernel, weakly compressible fluid, separating walls. Returns (x, v, C, J)."""
    dx = 1.0 / n_grid
    p_vol = (dx * 0.5) ** 2
    p_mass = p_vol * 1.0
    n = x.shape[0]
    C, J = np.zeros((n, 2, 2)), np.ones(n)
    offsets = [(i, j) for i in range(3) for j in range(3)]
    for _ in range(steps):
        base = (x / dx - 0.5).astype(int)
        fx = x / dx - base
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
        stress = -dt * 4 * E * p_vol * (J - 1) / dx**2
        affine = stress[:, None, None] * np.eye(2) + p_mass * C
        grid_v, grid_m = np.zeros((n_grid, n_grid, 2)), np.zeros((n_grid, n_grid))
        for i, j in offsets:
            dpos = (np.array([i, j]) - fx) * dx
            weight = w[i][:, 0] * w[j][:, 1]
            node = (base[:, 0] + i, base[:, 1] + j)
            np.add.at(grid_v, node, weight[:, None] * (p_mass * v + np.einsum("pab,pb->pa", affine, dpos)))
            np.add.at(grid_m, node, weight * p_mass)
        has = grid_m > 0
        grid_v[has] /= grid_m[has][:, None]
        grid_v[has, 1] -= dt * gravity
        idx = np.arange(n_grid)
        for a, index in ((0, idx[:, None]), (1, idx[None, :])):
            va = grid_v[..., a]
            va[np.broadcast_to((index < bound), va.shape) & (va < 0)] = 0
            va[np.broadcast_to((index > n_grid - bound), va.shape) & (va > 0)] = 0
        new_v, new_C = np.zeros_like(v), np.zeros_like(C)
        for i, j in offsets:
            dpos = (np.array([i, j]) - fx) * dx
            weight = w[i][:, 0] * w[j][:, 1]
            g_v = grid_v[base[:, 0] + i, base[:, 1] + j]
            new_v += weight[:, None] * g_v
            new_C += 4 * weight[:, None, None] * np.einsum("pa,pb->pab", g_v, dpos) / dx**2
        v, C = new_v, new_C
        x = x + dt * v
        J = J * (1 + dt * np.trace(new_C, axis1=1, axis2=2))
    return x, v, C, J


@pytest.mark.xdist_group("mpm88")
def test_mpm88_config_reproduces_the_published_algorithm():
    """configs/mpm88.toml is mpm88 step for step: same particles, same 900 steps, same state."""
    steps = 900
    exp = experiment("mpm88", *MPM88_SMALL, f"time.steps={steps}")
    x0, v0 = (np.asarray(a) for a in (exp.particles.x, exp.particles.v))
    run = exp.run()
    x, v, C, J = mpm88_reference(x0, v0, steps)
    np.testing.assert_allclose(np.asarray(run.particles.x), x, atol=1e-12)
    np.testing.assert_allclose(np.asarray(run.particles.v), v, atol=1e-10)
    np.testing.assert_allclose(np.asarray(run.particles.C), C, atol=1e-7)
    np.testing.assert_allclose(np.asarray(run.particles.J), J, atol=1e-12)
    assert np.abs(v - v0).max() > 1.0  # it hit the floor: the walls and the fluid were exercised


def test_cfl_guard_uses_the_fastest_wave():
    """The lightest particles carry the fastest wave: dt = "auto" and the guard use min density."""
    from jaxapic.app.build import resolve_dt

    p = make_particles(np.zeros((2, 2)), mass=np.array([1.0, 1000.0]), volume=1.0)
    model = Model(make_scheme("apic", "quadratic"), Grid((8, 8), 0.01), WeaklyCompressibleFluid())
    params = Params(jnp.zeros(2), PARAMS)
    dt = resolve_dt("auto", 0.4, False, model, params, p)
    assert dt == pytest.approx(0.4 * 0.01 / np.sqrt(400.0 / 1.0))
    with pytest.raises(ValueError, match="CFL number"):
        resolve_dt(2 * 0.01 / 20.0, 0.4, False, model, params, p)


@pytest.mark.xdist_group("leaving_the_grid")
def test_clamped_particles_stay_valid_initial_states():
    """After clamping, every particle still passes the initial-state check (no stencil node
    outside the grid through rounding), on a grid with an awkward origin and spacing."""
    from jaxapic.app.scenes import check_initial_state

    exp, run = leaving_the_grid()
    assert run.diagnostics["out_of_domain"].sum() > 0
    check_initial_state(run.particles, exp.grid, exp.scheme.kernel, "final state")


@pytest.mark.xdist_group("disks32")
def test_stored_config_records_the_dt_used(tmp_path):
    out = tmp_path / "auto.h5"
    assert main(["run", "configs/colliding_disks.toml", *sum((["--set", s] for s in RUN_DISKS), []),
                 "--set", "time.steps=2", "--out", str(out)]) == 0
    with h5py.File(out) as f:
        path = tmp_path / "stored.toml"
        path.write_text(f.attrs["config"])
        stored = load_config(path)
        assert isinstance(stored.time.dt, float) and stored.time.dt > 0
        assert f["diagnostics/step"][1] > 0  # the first record after step 0 (every k steps)
        assert f["diagnostics/time"][1] == pytest.approx(f["diagnostics/step"][1] * stored.time.dt)
