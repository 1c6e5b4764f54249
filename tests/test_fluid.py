"""Incompressible liquids on the MAC grid: the transfers onto faces, the pressure projection, the
physics tests (hydrostatics, Taylor-Green, the Martin & Moyce dam break) and gradients."""

import functools
import runpy
import tomllib

import equinox as eqx
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxapic
from jaxapic import mac
from jaxapic.app.build import build
from jaxapic.app.cli import main
from jaxapic.app.config import load_config, to_toml
from jaxapic.app.grad import gradient, initial_values, objective_function
from jaxapic.dynamics import Incompressible
from jaxapic.gradients import central_differences, relative_error
from jaxapic.model import Model
from jaxapic.physics import fluid

MAC = {2: mac.MACGrid(jaxapic.Grid((14, 12), 0.1, (-0.3, 0.2))),
       3: mac.MACGrid(jaxapic.Grid((9, 8, 10), 0.1, (0.1, -0.2, 0.0)))}
NUM = {2: 60, 3: 80}
FLUID_SCHEMES = ("pic", "flip", "pic_flip", "rpic", "apic")
# every scheme with the quadratic kernel in 2D and 3D; the affine schemes with every kernel in 2D.
# `make test` keeps one case per distinct path (each case compiles its own round trip): P2G without an
# affine part and FLIP's identity (flip), APIC with the linear kernel's B_p and in 3D (the programs
# the affine-field test reuses), RPIC with a smooth kernel; the rest run under `make test-all`.
FAST_CASES = {("flip", "quadratic", 2), ("apic", "linear", 2), ("rpic", "cubic", 2), ("apic", "quadratic", 3)}
CASES = [(name, "quadratic", d) for d in (2, 3) for name in FLUID_SCHEMES]
CASES += [(name, kernel, 2) for name in ("rpic", "apic") for kernel in ("linear", "cubic")]
# each case's tests on one pytest-xdist worker (``--dist loadgroup``): the affine-field test reuses the
# round trip compiled there
CASES = [pytest.param(*case, marks=[pytest.mark.xdist_group("fluid-mac-{}-{}-{}".format(*case))]
                      + ([] if case in FAST_CASES else [pytest.mark.slow])) for case in CASES]


def cloud(d: int, kernel, seed: int):
    """Random particles whose stencils fit every face grid of MAC[d]."""
    rng = np.random.default_rng(seed)
    lo, hi = MAC[d].inside_bounds(kernel)
    n = NUM[d]
    return jaxapic.make_particles(rng.uniform(lo, hi, (n, d)), rng.normal(size=(n, d)),
                                  mass=rng.uniform(0.5, 1.5, n), volume=1.0, C=rng.normal(size=(n, d, d)))


_ROUND_TRIPS = {}


def round_trip(scheme, d):
    """Jitted (P2G to faces, G2P back) and the face totals, once per case."""
    key = (scheme, d)
    if key not in _ROUND_TRIPS:
        grid = MAC[d]

        def trip(p):
            faces = mac.p2g(scheme, p, grid)
            q = mac.g2p(scheme, p, faces, faces, grid)
            inertia = grid.inertia_rows(p.x, scheme.kernel)
            face_momentum = jnp.stack([jnp.sum(m * u)
                                       for m, u in zip(faces.mass, faces.velocity, strict=True)])
            return (q, jaxapic.particle_diagnostics(p, grid.grid, scheme.kernel, inertia),
                    jaxapic.particle_diagnostics(q, grid.grid, scheme.kernel, inertia),
                    sum(jnp.sum(m) for m in faces.mass) / d, face_momentum)

        _ROUND_TRIPS[key] = jax.jit(trip)
    return _ROUND_TRIPS[key]


@pytest.mark.parametrize("name, kernel, d", CASES)
@settings(max_examples=8)
@given(seed=st.integers(0, 2**31 - 1))
def test_mac_round_trip_conserves_mass_momentum_and_affine_angular_momentum(name, kernel, d, seed):
    """Delta t = 0 on the MAC grid: every face grid gets all the mass and its component of the
    momentum, G2P gives it back; APIC and RPIC also keep the angular momentum with the affine part
    (with each component's own D_p), for every kernel (Ding, Shinar & Schroeder 2020 for smooth
    ones); FLIP's round trip is the identity."""
    scheme = jaxapic.make_scheme(name, kernel)
    p = scheme.prepare(cloud(d, scheme.kernel, seed))
    q, before, after, face_mass, face_momentum = round_trip(scheme, d)(p)
    total = float(np.abs(p.mass).sum())
    np.testing.assert_allclose(face_mass, before["mass"], rtol=1e-12)
    np.testing.assert_allclose(face_momentum, before["linear_momentum"], atol=1e-12 * total)
    np.testing.assert_allclose(after["linear_momentum"], before["linear_momentum"], atol=1e-12 * total)
    if scheme.affine != "none":
        np.testing.assert_allclose(after["angular_momentum"], before["angular_momentum"], atol=1e-11 * total)
    if name == "flip":
        np.testing.assert_allclose(q.v, p.v, atol=1e-12)


# `make test`: the two cases whose round trips are compiled above (2D linear, 3D quadratic); the
# others (a compile each) run under `make test-all`
AFFINE_CASES = [pytest.param(d, k, marks=[pytest.mark.xdist_group(f"fluid-mac-apic-{k}-{d}")]
                             + ([] if (d, k) in {(2, "linear"), (3, "quadratic")} else [pytest.mark.slow]))
                for d in (2, 3) for k in jaxapic.KERNELS]


@pytest.mark.parametrize("d, kernel", AFFINE_CASES)
def test_mac_apic_keeps_an_affine_field_exactly(kernel, d):
    """v(x) = A x + b with C = A survives an APIC round trip on the faces exactly."""
    scheme = jaxapic.make_scheme("apic", kernel)
    rng = np.random.default_rng(d)
    A, b = rng.normal(size=(d, d)), rng.normal(size=d)
    p = cloud(d, scheme.kernel, 0)
    p = jaxapic.make_particles(p.x, p.x @ A.T + b, mass=p.mass, volume=1.0,
                               C=np.broadcast_to(A, (NUM[d], d, d)))
    q, *_ = round_trip(scheme, d)(p)
    np.testing.assert_allclose(q.v, p.v, atol=1e-11)
    np.testing.assert_allclose(q.C, p.C, atol=1e-10)


def pool(grid: mac.MACGrid, solid: np.ndarray, thickness: int, depth: int):
    """Labels: the lowest `depth` non-solid cell rows are fluid, the rest air."""
    rows = np.arange(grid.cells[1]).reshape((1, -1) + (1,) * (grid.ndim - 2))
    fluid_cells = (rows >= thickness) & (rows < thickness + depth) & ~solid
    return jnp.asarray(np.where(solid, fluid.SOLID, np.where(fluid_cells, fluid.FLUID, fluid.AIR)), jnp.int8)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("full", [False, True], ids=["free surface", "closed tank"])
def test_projection_leaves_no_divergence_in_fluid_cells(d, full):
    """After the projection |div u| dx / max|u| is at the CG tolerance in every fluid cell, closed
    faces carry no flow, and a second projection changes nothing; with and without air cells (a
    full, closed tank makes the Laplacian singular)."""
    grid = mac.MACGrid(jaxapic.Grid((17,) * d if d == 2 else (11,) * d, 0.05))
    solid = fluid.solid_cells(grid, 2)
    faces = fluid.open_faces(solid)
    labels = pool(grid, solid, 2, grid.cells[1] if full else 5)
    rng = np.random.default_rng(d)
    velocity = tuple(jnp.where(f, jnp.asarray(rng.normal(size=f.shape)), 0.0) for f in faces)
    tolerance = 1e-10
    project = jax.jit(lambda u, labels: fluid.project(u, labels, faces, grid, 1.0, tolerance, 1000))
    projected, stats = project(velocity, labels)
    assert bool(stats.converged) and 0 < int(stats.iterations) < 1000
    div = np.asarray(fluid.divergence(projected, grid.dx))[np.asarray(labels) == fluid.FLUID]
    scale = max(float(np.abs(u).max()) for u in projected) / grid.dx
    assert np.abs(div).max() < 10 * tolerance * scale * np.sqrt(div.size)
    for u, f in zip(projected, faces, strict=True):
        assert np.all(np.asarray(u)[~f] == 0)
    again, _ = project(projected, labels)  # the same program (run op by op it compiled every primitive)
    for u, w in zip(projected, again, strict=True):
        np.testing.assert_allclose(w, u, atol=1e-8 * scale * grid.dx)


def test_extrapolation_fills_air_faces_layer_by_layer():
    """A field known (= 1) on the open faces touching one fluid cell: each pass fills the unknown
    open faces with a known neighbour along their face grid, so after L passes exactly the faces
    within L face-grid steps (Manhattan distance) of a known one are 1, the rest and the closed
    faces 0 (Bridson 2015, Sec. 4.4)."""
    grid = mac.MACGrid(jaxapic.Grid((12, 12), 0.1))
    solid = fluid.solid_cells(grid, 1)
    faces = fluid.open_faces(solid)
    labels = np.where(solid, fluid.SOLID, fluid.AIR)
    labels[5, 4] = fluid.FLUID
    velocity = tuple(jnp.where(f, 1.0, 0.0) for f in faces)
    layers = 2
    filled = jax.jit(lambda u, labels: fluid.extrapolate_into_air(u, labels, faces, layers))(
        velocity, jnp.asarray(labels, jnp.int8))
    for a, (u, is_open) in enumerate(zip(filled, faces, strict=True)):
        index = np.stack(np.meshgrid(*[np.arange(n) for n in is_open.shape], indexing="ij"), -1)
        known = np.array([[5, 4], [6, 4]] if a == 0 else [[5, 4], [5, 5]])  # the fluid cell's faces
        distance = np.min(np.abs(index[..., None, :] - known).sum(-1), axis=-1)
        np.testing.assert_array_equal(np.asarray(u), np.where(is_open & (distance <= layers), 1.0, 0.0))
    assert fluid.extrapolation_layers(2, 2) == 4 and fluid.extrapolation_layers(3, 3) == 9


def test_pressure_tolerance_has_one_default_for_library_and_configs():
    """`Incompressible()` leaves the tolerance to the precision and configs resolve it with the same
    function: 1e-8 in float64, 1e-5 in float32 (literal numbers, as docs/guide.md and config.py say)."""
    assert Incompressible().pressure_tolerance is None
    assert fluid.pressure_tolerance(None, jnp.float64) == 1e-8
    assert fluid.pressure_tolerance(None, "float32") == 1e-5
    assert fluid.pressure_tolerance(3e-7, jnp.float32) == 3e-7
    for precision, expected in (("float64", 1e-8), ("float32", 1e-5)):
        exp = experiment("hydrostatic_tank", f"precision={precision}", *SMALL_TANK_AT_REST)
        assert exp.model.dynamics.pressure_tolerance == expected
        assert fluid.pressure_tolerance(Incompressible().pressure_tolerance, precision) == expected
    given = experiment("hydrostatic_tank", "physics.pressure_tolerance=1e-9", *SMALL_TANK_AT_REST)
    assert given.model.dynamics.pressure_tolerance == 1e-9


@pytest.fixture(scope="module")
def closed_pool():
    """A 16 x 16-cell MAC grid with 2 wall cells, its open faces and a pool 5 cells deep."""
    grid = mac.MACGrid(jaxapic.Grid((17, 17), 0.05))
    solid = fluid.solid_cells(grid, 2)
    faces = fluid.open_faces(solid)
    return grid, faces, pool(grid, solid, 2, 5)


def test_an_adjoint_pressure_solve_that_does_not_converge_poisons_the_gradient(closed_pool):
    """Reverse mode through the projection solves L again for the cotangent. A divergence-free
    input makes the forward solve trivial (b = 0, converged in 0 iterations) while the cotangent of
    a generic objective needs many iterations: with 3 allowed the gradient must be NaN (as the
    forward solve's velocities would be), not a silently wrong finite number; with 1000 it is finite."""
    grid, faces, labels = closed_pool
    rng = np.random.default_rng(0)
    weights = tuple(jnp.asarray(rng.normal(size=f.shape)) for f in faces)

    def objective(u, max_iterations):
        projected, stats = fluid.project(u, labels, faces, grid, 1.0, 1e-10, max_iterations)
        return sum(jnp.sum(w * p) for w, p in zip(weights, projected, strict=True)), stats

    still = tuple(jnp.zeros(f.shape) for f in faces)
    gradient_and_stats = jax.jit(jax.grad(objective, has_aux=True))  # max_iterations traced: one compile
    for max_iterations, finite in ((3, False), (1000, True)):
        grad, stats = gradient_and_stats(still, max_iterations)
        assert bool(stats.converged) and int(stats.iterations) == 0
        assert all(bool(jnp.all(jnp.isfinite(g))) == finite for g in grad), max_iterations


def test_face_kinetic_energy_counts_only_open_faces(closed_pool):
    """After `extend_into_walls` the wall layer holds ghost velocities (here non-zero, with mass on
    every face): the kinetic energy sums 1/2 m u^2 over the open faces only."""
    grid, faces, _ = closed_pool
    rng = np.random.default_rng(1)
    mass = tuple(rng.uniform(0.5, 1.5, f.shape) for f in faces)
    velocity = jax.jit(lambda u: fluid.extend_into_walls(u, 2, no_slip=True))(
        tuple(jnp.asarray(np.where(f, rng.normal(size=f.shape), 0.0)) for f in faces))
    assert all(np.any(np.asarray(u)[~f] != 0) for u, f in zip(velocity, faces, strict=True))  # ghosts
    expected = sum(0.5 * np.sum((m * np.asarray(u) ** 2)[f])
                   for m, u, f in zip(mass, velocity, faces, strict=True))
    state = mac.FaceState(tuple(jnp.asarray(m) for m in mass), velocity)
    np.testing.assert_allclose(jax.jit(lambda s: s.kinetic_energy(faces))(state), expected, rtol=1e-13)


def experiment(config: str, *overrides: str):
    return build(load_config(f"configs/{config}.toml", list(overrides)))


@functools.partial(jax.jit, static_argnums=0)
def advance(model: Model, state, params, dt, steps):
    """`steps` steps of `model` from `state`, a plain loop of the step (no diagnostics): `steps`, `dt`
    and `params` are traced, so one compile per model (and particle count) serves every test that
    runs it, whatever their lengths and time steps."""
    step = model.step_function()
    return jax.lax.fori_loop(0, steps, lambda i, s: step(s, params, dt), state)


def scan_steps(exp, steps: int, record):
    """(the state after `steps` steps of `exp`, ``record(state)`` after each step, stacked): one jitted
    scan of the step, with no diagnostics or frames (the run loop's program is twice as large)."""
    step = exp.model.step_function()

    def one(state, _):
        state = step(state, exp.params, exp.dt)
        return state, record(state)

    return jax.jit(lambda s: jax.lax.scan(one, s, None, length=steps))(exp.initial_state())


# 16 x 16 cells with 2 wall cells: the Taylor-Green box is the 12 x 12 cells inside (576 particles),
# Euler advection (a smaller program than the default midpoint; what these tests check is in the
# transfers and the walls); the no-slip test and the energy test run the same pic program
SMALL_TAYLOR_GREEN = ["grid.shape=[17,17]", "grid.dx=0.0625", "scene.lo=[0.125,0.125]",
                      "scene.hi=[0.875,0.875]", "physics.advection=euler"]


@pytest.mark.xdist_group("fluid-taylor-green")  # with the energy test: one pic program
def test_no_slip_walls_hold_back_the_tangential_velocity_free_slip_ones_keep_it():
    """The Taylor-Green field u = U (sin kx cos ky, -cos kx sin ky) in a closed box (12 x 12 cells
    inside 2 wall cells) runs along the bottom wall with u_x = U sin kx. One pic step (dt = 1e-6):
    for the particles a quarter cell above the wall the quadratic stencil puts w = (1.5 - 0.75)^2 / 2
    = 0.28125 on the ghost face row inside the wall, which reflection makes +u (free slip, even) or
    -u (no slip, odd). So v_x / u_x(x_p) is the transfer's smoothing s (measured 0.87) with free
    slip and s (1 - 2 w) = 0.38 with no slip; a no-slip flag that is ignored gives 0.87 there."""
    ratios = {}
    for kind in ("slip", "sticky"):
        e = experiment("taylor_green_vortex", "scheme.name=pic", *SMALL_TAYLOR_GREEN, f"boundary.kind={kind}")
        state = advance(e.model, e.initial_state(), e.params, 1e-6, 1)
        v0, v = np.asarray(e.particles.v), np.asarray(state.particles.v)
        near = np.isclose(np.asarray(e.particles.x)[:, 1], 0.125 + 0.25 * 0.0625) & (np.abs(v0[:, 0]) > 0.5)
        assert near.sum() >= 8
        ratios[kind] = v[near, 0] / v0[near, 0]
    assert np.all((ratios["slip"] > 0.8) & (ratios["slip"] < 1.0)), ratios["slip"]
    ghost_weight = 0.5 * (1.5 - 0.75) ** 2
    np.testing.assert_allclose(ratios["sticky"], ratios["slip"] * (1 - 2 * ghost_weight), atol=0.05)


# the gradient's dam break: 32 x 16 cells, a column 8 cells wide and 9.6 high (304 particles)
SMALL_DAM_BREAK = ["grid.shape=[33,17]", "grid.dx=0.03125", "scene.lo=[0.0625,0.0625]",
                   "scene.size=[0.25,0.3]"]


def test_a_pressure_solve_that_does_not_converge_stops_the_run(tmp_path, capsys):
    """A CG that stops at its iteration limit (3) before the tolerance makes `jaxapic run` exit with
    status 1, naming the step and the config keys to change, and write no file (the linear kernel
    and Euler advection: the smallest 2D run loop to compile)."""
    settings = [*SMALL_DAM_BREAK, "scheme.kernel=linear", "physics.advection=euler",
                "physics.pressure_max_iterations=3", "time.steps=5", "time.diagnostics_every=1"]
    code = main(["run", "configs/dam_break.toml", *(a for s in settings for a in ("--set", s)),
                 "--out", str(tmp_path / "r.h5"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1
    assert "step 1 " in err and "the pressure solve did not converge" in err and "after 3 iterations" in err
    assert "see physics.pressure_tolerance and physics.pressure_max_iterations" in err  # the config's keys
    assert not (tmp_path / "r.h5").exists()


SMALL_TANK_AT_REST = ["grid.shape=[17,17]", "grid.dx=0.0625", "boundary.thickness=1", "scene.hi=[0.9375,0.5]"]


def test_a_tank_at_rest_stays_at_rest_for_every_scheme():
    """Hydrostatic balance, every scheme: a 14 x 7-cell tank (16 x 16 cells, free-slip walls) under
    gravity, 60 steps (t = 0.34), one jit over the five runs (it compiles in about twice the time of
    one, not five times: separate jits cost more). The particles' max speed stays at round-off
    relative to g t: measured 0.4e-10 (pic, rpic) to 1.2e-10 (flip). Without the extrapolation into
    air (surface stencils reading faces between two air cells, which keep their P2G value plus
    dt g) it was 5e-4 (pic, rpic, apic), 2.9e-3 (pic_flip), 5.9e-3 (flip). The step is built from
    the library's `Incompressible` defaults (but Euler advection, a smaller program; nothing moves):
    its pressure tolerance must be float64's 1e-8."""
    exps = [experiment("hydrostatic_tank", f"scheme.name={name}", *SMALL_TANK_AT_REST)
            for name in FLUID_SCHEMES]
    steps = 60

    def run_all():
        speeds, residuals = [], []
        for e in exps:
            model = Model(e.scheme, e.grid, dynamics=Incompressible(advection="euler"), walls=e.model.walls)
            step = model.step_function()
            state = model.init(e.particles)
            state = jax.lax.fori_loop(0, steps, lambda i, s, e=e, step=step: step(s, e.params, e.dt), state)
            speeds.append(jnp.max(jnp.linalg.norm(state.particles.v, axis=-1)) / (9.8 * state.time))
            residuals.append(state.pressure.residual)
        return jnp.stack(speeds), jnp.stack(residuals)

    relative_speed, residual = jax.jit(run_all)()
    assert np.all(np.asarray(relative_speed) <= 1e-8), dict(zip(FLUID_SCHEMES, relative_speed, strict=True))
    assert np.all(np.asarray(residual) <= 1e-8), residual


THREE_D_TANK = ["grid.shape=[9,9,9]", "grid.dx=0.125", "grid.origin=[0,0,0]", "boundary.thickness=1",
                "physics.gravity=[0,-9.8,0]", "scene.lo=[0.125,0.125,0.125]", "scene.hi=[0.875,0.5,0.875]"]


def test_a_3d_tank_at_rest_stays_at_rest():
    """The same balance in 3D (apic, a 6 x 3 x 6-cell tank in 8^3 cells, 30 steps, Euler advection:
    a smaller program than the default midpoint), one scan of the step: the 3D step, extrapolation
    and PCG. Max speed / (g t) measured 3.1e-11, every solve converged, max |div u| dt 3.7e-11.
    Without the extrapolation into air it is 1.2e-3 (the linear kernel's stencil reads no face
    between two air cells at rest, so it would not show). The config's midpoint advection through
    the run loop: the slow test below."""
    exp = experiment("hydrostatic_tank", *THREE_D_TANK, "physics.advection=euler")
    state, (converged, divergence) = scan_steps(exp, 30, lambda s: (s.pressure.converged,
                                                                    s.pressure.divergence))
    assert np.max(np.linalg.norm(np.asarray(state.particles.v), axis=-1)) / (9.8 * float(state.time)) <= 1e-8
    assert np.all(np.asarray(converged)) and np.max(np.asarray(divergence)) <= 1e-9


@pytest.mark.slow  # the 3D run loop compiles for about a minute; the test above runs in `make test`
def test_a_3d_tank_at_rest_stays_at_rest_through_the_run_loop():
    """The same balance in 3D (apic, a 6 x 3 x 6-cell tank in 8^3 cells, 30 steps), through
    `jaxapic.experiment`'s run loop: the 3D incompressible step, extrapolation and PCG included."""
    exp = experiment("hydrostatic_tank", *THREE_D_TANK, "time.steps=30", "time.save_every=30")
    run = exp.run()
    v, t = run.frames["v"][-1], run.diagnostics["time"][-1]
    assert np.max(np.linalg.norm(v, axis=-1)) / (9.8 * t) <= 1e-8
    assert np.all(run.diagnostics["pressure_converged"][1:] == 1)
    assert np.max(run.diagnostics["divergence"]) <= 1e-9


def kinetic_energy(particles, dx: float) -> float:
    """1/2 sum m_p (|v_p|^2 + tr(C_p D_p C_p^T)) in float64 numpy, D_p = dx^2 / 4 I (the quadratic
    kernel's, the same for every face grid; docs/design.md §3)."""
    m, v, C = (np.asarray(a, float) for a in (particles.mass, particles.v, particles.C))
    return 0.5 * float(np.sum(m * (np.sum(v**2, -1) + dx**2 / 4 * np.sum(C**2, (-2, -1)))))


@pytest.mark.xdist_group("fluid-taylor-green")
def test_taylor_green_apic_keeps_far_more_energy_than_pic():
    """The inviscid Taylor-Green vortex in a closed free-slip box of 12 x 12 cells (16 x 16 with the
    walls, Euler advection), t = 1 (39 steps of the config's dt = 0.0254). KE(t) / KE(0) with the
    affine part: measured apic 0.28, pic 2.0e-5 (and flip 0.41, pic_flip 0.32, rpic 0.0027). An
    APIC that loses its affine part (C left out of P2G or not fitted in G2P) is PIC or worse; the
    32 x 32 and 64 x 64 numbers: the slow test below."""
    kept = {}
    for scheme in ("pic", "apic"):
        e = experiment("taylor_green_vortex", f"scheme.name={scheme}", *SMALL_TAYLOR_GREEN)
        start = e.initial_state()
        state = advance(e.model, start, e.params, e.dt, round(1 / e.dt))
        kept[scheme] = kinetic_energy(state.particles, e.grid.dx) / kinetic_energy(start.particles, e.grid.dx)
    assert kept["apic"] > 0.15 and kept["pic"] < 1e-3, kept


@pytest.mark.slow  # two compiled run loops at 32 x 32; the 16 x 16 test above runs in `make test`
def test_taylor_green_apic_keeps_far_more_energy_than_pic_at_32_cells():
    """The inviscid Taylor-Green vortex in a closed free-slip box, 32 x 32 cells, 80 steps of
    dt = 0.0125 (t = 1). Measured KE(t) / KE(0): apic 0.69, pic 0.016 (the 64 x 64 config, 160
    steps: apic 0.826, flip 0.813, pic_flip 0.768, rpic 0.357, pic 0.154)."""
    small = ["grid.shape=[33,33]", "grid.dx=0.03125", "scene.lo=[0.0625,0.0625]", "scene.hi=[0.9375,0.9375]",
             "time.steps=80", "time.save_every=80"]
    kept = {}
    for scheme in ("pic", "apic"):
        d = experiment("taylor_green_vortex", f"scheme.name={scheme}", *small).run().diagnostics
        ke = d["kinetic_energy"] + d["affine_kinetic_energy"]
        kept[scheme] = ke[-1] / ke[0]
    assert kept["apic"] > 0.5 and kept["pic"] < 0.1


def fluid_comparison():
    return runpy.run_path("experiments/fluid_comparison.py", run_name="experiment")


# configs/dam_break.toml at half its resolution: 64 x 32 cells, a = 12 cells (1152 particles)
HALF_DAM_BREAK = ["grid.shape=[65,33]", "grid.dx=0.015625", "scene.lo=[0.03125,0.03125]"]


def dam_break_front(exp, steps: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(T, Z, reach) of `exp`'s surge front at every step 0..`steps` (experiments/fluid_comparison.py's
    T = t sqrt(2 g / a), Z = (max_p x_p - wall) / a), from `scan_steps` recording max_p x_p."""
    _, front = scan_steps(exp, steps, lambda s: jnp.max(s.particles.x[:, 0]))
    a, wall, g, reach = fluid_comparison()["column_scales"](tomllib.loads(to_toml(exp.resolved_config)))
    x = np.concatenate([[np.max(np.asarray(exp.particles.x)[:, 0])], np.asarray(front)])
    return np.arange(steps + 1) * exp.dt * np.sqrt(2 * g / a), (x - wall) / a, reach


def test_dam_break_front_follows_martin_and_moyce():
    """configs/dam_break.toml at half its resolution (64 x 32 cells, a = 12 cells, 4 particles per
    cell; pic_flip 0.97, no-slip walls), 100 steps (T = 2.04): the surge front, taken at every step,
    stays within 6% of Martin & Moyce (1952) at T = 1.22 and 2.00. Measured +0.3%, -3.6% (and -5.8%
    at T = 2.55, 130 steps). What the band rules out (same resolution, same times), each at both
    times: free-slip walls (sticky acting as slip) +8.3/+10.1%, FLIP with free slip +9.3/+11.3%,
    and, no-slip, PIC -10.9/-21.4%, RPIC -7.2/-15.5%. At this resolution it does not tell pic_flip
    from APIC (+4.5/+3.5%) or FLIP (+1.0/-1.6%); the full resolution's test (slow, below) tells
    APIC apart."""
    exp = experiment("dam_break", *HALF_DAM_BREAK)
    T, Z, reach = dam_break_front(exp, 100)
    lib = fluid_comparison()
    errors = lib["front_errors"](T, Z, reach)
    window = (lib["MARTIN_MOYCE"][:, 0] > 1) & (lib["MARTIN_MOYCE"][:, 0] < T[-1])
    assert window.sum() == 2 and np.all(np.isfinite(errors[window]))
    assert np.all(np.abs(errors[window]) < 0.06), errors


@pytest.mark.slow  # 310 steps at 128 x 64 cells through the run loop; the half resolution runs above
def test_dam_break_front_follows_martin_and_moyce_at_full_resolution():
    """configs/dam_break.toml at its resolution (128 x 64 cells, a = 24 cells, 4 particles per
    cell; pic_flip 0.97, no-slip walls): the surge front stays within 10% of Martin & Moyce (1952)
    at T = 1.22, 2.00, 2.55. Measured (experiments/fluid_comparison.py, after the extrapolation into
    air): +7.1%, +3.9%, +1.6%. What the band rules out (same command, same times): the same run with
    free-slip walls (sticky acting as slip) +14.9/+14.2/+12.8% (the 15% band of before let it
    through), FLIP with free slip +16.0/+15.0/+13.6%, and, no-slip, PIC -4.8/-12.8/-18.0%, RPIC
    -0.8/-7.5/-11.8%, APIC +11.8/+10.7/+9.5%. It does not tell pic_flip from flip (+8.5/+6.1/+4.2%)."""
    exp = experiment("dam_break", "time.steps=310")
    run = exp.run()
    lib = fluid_comparison()
    written = {"frames": run.frames, "attrs": {"config": to_toml(exp.resolved_config)}}  # as in a file
    T, Z, reach = lib["surge_front"](written)
    errors = lib["front_errors"](T, Z, reach)
    window = (lib["MARTIN_MOYCE"][:, 0] > 1) & (lib["MARTIN_MOYCE"][:, 0] < 3)
    assert window.sum() == 3 and np.all(np.isfinite(errors[window]))
    assert np.all(np.abs(errors[window]) < 0.10), errors


@pytest.mark.slow  # ten compiled sweeps, about a minute; the dam break tests above measure its front
def test_fluid_comparison_quick_writes_its_figures(tmp_path):
    fluid_comparison()["main"](["--quick", "--quiet", "--out", str(tmp_path)])
    for name in ("dam_break_front.png", "dam_break_energy.png", "dam_break_snapshots.png",
                 "taylor_green_vortex_snapshots.png", "fluid_comparison.md", "dam_break.csv"):
        assert (tmp_path / name).stat().st_size > 0


def test_the_gravity_gradient_through_the_pressure_solve_matches_finite_differences():
    """d KE(t) / d g after 20 incompressible steps of the dam break (SMALL_DAM_BREAK, pic_flip,
    no-slip walls, Euler advection: a smaller program), reverse mode through a plain loop of the step
    and so through custom_linear_solve (the implicit differentiation of the CG solve: the adjoint
    solves L again), against central differences to 1e-9 relative (h = 3e-6 relative; why: the slow
    test below). Measured 8.8e-11. The differences evaluate the same compiled program's value: one
    compile. The app's `gradient` (diffrax's checkpointed adjoint), midpoint advection and the
    Taylor-Green scene's amplitude and dt: the slow test below."""
    exp = experiment("dam_break", *SMALL_DAM_BREAK, "physics.advection=euler")
    step = exp.model.step_function()

    def final_kinetic_energy(gravity):
        params = eqx.tree_at(lambda p: p.gravity, exp.params, gravity)
        state = jax.lax.fori_loop(0, 20, lambda i, s: step(s, params, exp.dt), exp.model.init(exp.particles))
        p = state.particles
        return 0.5 * jnp.sum(p.mass * jnp.sum(p.v**2, axis=-1))

    value_and_grad = jax.jit(jax.value_and_grad(final_kinetic_energy))
    gravity = exp.params.gravity
    grad = value_and_grad(gravity)[1]
    reference = central_differences(lambda v: value_and_grad(v["g"])[0], {"g": gravity}, rel_step=3e-6)["g"]
    assert np.all(np.abs(np.asarray(grad)) > 0), grad
    error = relative_error(grad, reference)
    assert error < 1e-9, error


SMALL_TANK = ["grid.shape=[17,17]", "grid.dx=0.0625", "time.steps=20"]


@pytest.mark.slow  # a reverse-mode and a forward compile each; the gravity gradient above runs in `make test`
@pytest.mark.parametrize("config, overrides, wrt", [
    ("taylor_green_vortex", ["scene.lo=[0.125,0.125]", "scene.hi=[0.875,0.875]", "time.dt=0.02"],
     ["scene.amplitude", "time.dt"]),
    ("dam_break", ["grid.shape=[33,17]", "grid.dx=0.03125", "scene.lo=[0.0625,0.0625]",
                   "scene.size=[0.25,0.3]"], ["physics.gravity"]),
], ids=["taylor_green", "dam_break"])
def test_gradients_through_the_pressure_solve_match_finite_differences(config, overrides, wrt):
    """20 incompressible steps, reverse mode through custom_linear_solve (implicit differentiation
    of the CG solve), against central differences to 1e-9 relative. Their error is c h^2 down to a
    relative step h of about 3e-6, round-off below (measured for dt: 4.6e-7 at 1e-4, 3.4e-9 at 1e-5,
    1.0e-10 at 3e-6, 6.8e-10 at 1e-6; the default eps^(1/3) = 6e-6 gives 7.8e-10), so h = 3e-6.
    Measured relative errors there: 1.5e-11 (amplitude), 1.0e-10 (dt). The dam break is not
    differentiated by dt: changing dt moves particles across cell boundaries and the labels change,
    a jump finite differences see."""
    exp = experiment(config, *SMALL_TANK, *overrides)
    result = gradient(exp, "final_kinetic_energy", wrt)
    f, values = jax.jit(objective_function(exp, wrt, "final_kinetic_energy")), initial_values(exp, wrt)
    reference = central_differences(f, values, rel_step=3e-6)
    for key in wrt:
        assert np.all(np.abs(np.asarray(result.grad[key])) > 0), key
        error = relative_error(result.grad[key], reference[key])
        assert error < 1e-9, (key, error)


def test_incompressible_state_carries_the_solver_stats_and_runs_are_deterministic(tmp_path):
    """The pressure stats are part of the State (written to the file's /state) and of the
    diagnostics, and two identical runs give identical files (checkpoint and resume of an
    incompressible run: tests/test_resume.py)."""
    args = ["run", "configs/sloshing_tank.toml", "--set", "grid.shape=[33,17]", "--set", "grid.dx=0.03125",
            "--set", "time.steps=20", "--set", "time.save_every=10", "--quiet"]
    out = tmp_path / "a.h5"
    assert main([*args, "--out", str(out)]) == 0
    run = jaxapic.app.runfiles.read_run(out)
    d = run["diagnostics"]
    assert np.all(d["pressure_converged"][1:] == 1) and np.all(d["pressure_iterations"][1:] > 0)
    assert np.all(d["pressure_residual"][1:] <= 1e-8)
    assert {"pressure/iterations", "pressure/residual", "pressure/converged"} <= set(run["state"])
    assert main([*args, "--out", str(tmp_path / "b.h5")]) == 0
    with h5py.File(tmp_path / "a.h5") as a, h5py.File(tmp_path / "b.h5") as b:
        for group in ("diagnostics", "frames"):
            for name in a[group]:
                np.testing.assert_array_equal(a[group][name][()], b[group][name][()])
