"""Incompressible liquids on the MAC grid: the transfers onto faces, the pressure projection, the
physics tests (hydrostatics, Taylor-Green, the Martin & Moyce dam break) and gradients."""

import runpy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxapic
from jaxapic import mac
from jaxapic.cli import main
from jaxapic.config import load_config, to_toml
from jaxapic.experiment import build
from jaxapic.gradients import gradient
from jaxapic.physics import fluid

MAC = {2: mac.MACGrid(jaxapic.Grid((14, 12), 0.1, (-0.3, 0.2))),
       3: mac.MACGrid(jaxapic.Grid((9, 8, 10), 0.1, (0.1, -0.2, 0.0)))}
NUM = {2: 60, 3: 80}
FLUID_SCHEMES = ("pic", "flip", "pic_flip", "rpic", "apic")
# every scheme with the quadratic kernel in 2D and 3D; the affine schemes with every kernel in 2D
CASES = [(name, "quadratic", d) for d in (2, 3) for name in FLUID_SCHEMES]
CASES += [(name, kernel, 2) for name in ("rpic", "apic") for kernel in ("linear", "cubic")]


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


@pytest.mark.parametrize("kernel", list(jaxapic.KERNELS))
@pytest.mark.parametrize("d", [2, 3])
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
    projected, stats = jax.jit(lambda u, labels: fluid.project(u, labels, faces, grid, 1.0, tolerance, 1000))(
        velocity, labels)
    assert bool(stats.converged) and 0 < int(stats.iterations) < 1000
    div = np.asarray(fluid.divergence(projected, grid.dx))[np.asarray(labels) == fluid.FLUID]
    scale = max(float(np.abs(u).max()) for u in projected) / grid.dx
    assert np.abs(div).max() < 10 * tolerance * scale * np.sqrt(div.size)
    for u, f in zip(projected, faces, strict=True):
        assert np.all(np.asarray(u)[~f] == 0)
    again, _ = fluid.project(projected, labels, faces, grid, 1.0, tolerance, 1000)
    for u, w in zip(projected, again, strict=True):
        np.testing.assert_allclose(w, u, atol=1e-8 * scale * grid.dx)


def test_a_pressure_solve_that_does_not_converge_stops_the_run(tmp_path, capsys):
    code = main(["run", "configs/dam_break.toml", "--set", "physics.pressure_max_iterations=3",
                 "--set", "time.steps=5", "--out", str(tmp_path / "r.h5"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1
    assert "step 1 " in err and "the pressure solve did not converge" in err and "after 3 iterations" in err
    assert not (tmp_path / "r.h5").exists()


def experiment(config: str, *overrides: str):
    return build(load_config(f"configs/{config}.toml", list(overrides)))


@pytest.mark.parametrize("scheme", [pytest.param("pic", marks=pytest.mark.slow), "apic"])
def test_a_tank_at_rest_stays_at_rest(scheme):
    """Hydrostatic balance: 200 steps (t = 0.56) of a 12-cell-deep tank under gravity. Measured max
    particle speed: apic 1.1e-3, pic 0.9e-3, against g t = 5.5 without the pressure (FLIP's noise
    grows to 3.1e-2). The residue comes from the surface cells, where p = 0 sits half a cell above
    the liquid."""
    run = experiment("hydrostatic_tank", f"scheme.name={scheme}").run()
    speed = np.linalg.norm(run.frames["v"], axis=-1).max()
    assert run.diagnostics["step"][-1] == 200
    assert speed < 5e-3
    assert np.max(run.diagnostics["divergence"]) < 1e-8


def test_taylor_green_apic_keeps_far_more_energy_than_pic():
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


def test_dam_break_front_follows_martin_and_moyce():
    """configs/dam_break.toml at its resolution (128 x 64 cells, a = 24 cells, 4 particles per
    cell; pic_flip 0.97, no-slip walls): the surge front stays within 15% of Martin & Moyce (1952)
    for 1 < T < 3. Measured: +7.0%, +3.8%, +1.6% at T = 1.22, 2.00, 2.55. The other schemes
    (experiments/fluid_comparison.py), no-slip: flip +8.4/+6.1/+4.0%, rpic -0.6/-7.1/-11.3%,
    pic -4.8/-12.9/-18.1%, apic +12.9/+16.5/+19.7%; free-slip walls run ahead: pic_flip
    +15.4/+14.6/+13.0%, apic +17.5/+16.0/+13.9%, pic +5.4/+3.8/+2.8%."""
    exp = experiment("dam_break", "time.steps=310")
    run = exp.run()
    lib = fluid_comparison()
    written = {"frames": run.frames, "attrs": {"config": to_toml(exp.resolved_config)}}  # as in a file
    T, Z, reach = lib["surge_front"](written)
    errors = lib["front_errors"](T, Z, reach)
    window = (lib["MARTIN_MOYCE"][:, 0] > 1) & (lib["MARTIN_MOYCE"][:, 0] < 3)
    assert window.sum() == 3 and np.all(np.isfinite(errors[window]))
    assert np.all(np.abs(errors[window]) < 0.15), errors


@pytest.mark.slow  # ten compiled sweeps, about a minute; its front measurement runs in the test above
def test_fluid_comparison_quick_writes_its_figures(tmp_path):
    fluid_comparison()["main"](["--quick", "--quiet", "--out", str(tmp_path)])
    for name in ("dam_break_front.png", "dam_break_energy.png", "dam_break_snapshots.png",
                 "taylor_green_vortex_snapshots.png", "fluid_comparison.md", "dam_break.csv"):
        assert (tmp_path / name).stat().st_size > 0


SMALL_TANK = ["grid.shape=[17,17]", "grid.dx=0.0625", "time.steps=20"]


@pytest.mark.parametrize("config, overrides, wrt", [
    ("taylor_green_vortex", ["scene.lo=[0.125,0.125]", "scene.hi=[0.875,0.875]", "time.dt=0.02"],
     ["scene.amplitude", "time.dt"]),
    pytest.param("dam_break", ["grid.shape=[33,17]", "grid.dx=0.03125", "scene.lo=[0.0625,0.0625]",
                               "scene.size=[0.25,0.3]"], ["physics.gravity"], marks=pytest.mark.slow),
], ids=["taylor_green", "dam_break"])
def test_gradients_through_the_pressure_solve_match_finite_differences(config, overrides, wrt):
    """20 incompressible steps, reverse mode through custom_linear_solve (implicit differentiation
    of the CG solve), against central differences. Measured relative errors: 3e-12 (amplitude),
    1e-10 (dt), 6e-11 (gravity). The dam break is not differentiated by dt: changing dt moves
    particles across cell boundaries and the labels change, a jump finite differences see."""
    exp = experiment(config, *SMALL_TANK, *overrides)
    result = gradient(exp, "final_kinetic_energy", wrt, check=True)
    for key in wrt:
        assert np.all(np.abs(np.asarray(result.grad[key])) > 0), key
        assert result.relative_error[key] < 1e-6, (key, result.relative_error[key])


@pytest.mark.slow  # make test-all: keeps make test under its 10-minute budget
def test_incompressible_state_checkpoints_and_reports_the_solver(tmp_path):
    """The pressure stats are part of the State (checkpointed, restored) and of the output file."""
    out = tmp_path / "r.h5"
    args = ["run", "configs/sloshing_tank.toml", "--set", "time.steps=20", "--out", str(out), "--quiet"]
    assert main(args) == 0
    run = jaxapic.io.read_run(out)
    d = run["diagnostics"]
    assert np.all(d["pressure_converged"][1:] == 1) and np.all(d["pressure_iterations"][1:] > 0)
    assert np.all(d["pressure_residual"][1:] <= 1e-8)
    assert {"pressure/iterations", "pressure/residual", "pressure/converged"} <= set(run["state"])
