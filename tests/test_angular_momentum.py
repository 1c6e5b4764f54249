"""Angular momentum at dt > 0: every affine scheme x kernel x dimension, elastic forces off and on.

A spinning, shearing, slowly translating disk (ball) in the middle of the grid, no walls, no
gravity, 100 steps. P2G -> grid update -> G2P -> advection conserves L exactly when the next P2G
carries the B_p = C_p D_p that G2P produced (Jiang et al. 2015, Sec. 5.3); with the linear kernel
D_p depends on the position, so carrying C_p alone and re-multiplying by D_p at the new position
drifts by ~1e-4. The classical grid force conserves L too (symmetric Kirchhoff stress; the
stencil is inside the grid), and so does MLS-MPM's stress impulse (D_p constant).

References: the initial particle angular momentum and a numpy transcription of Jiang et al.'s
particle angular momentum sum_p m_p (x_p x v_p + eps:(C_p D_p)^T), D_p = diag(f (1 - f)) dx^2
(linear), dx^2/4 (quadratic), dx^2/3 (cubic) at the position where C_p was fitted.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import GRIDS

from jaxapic import KERNELS, make_particles, make_scheme, sample_ball
from jaxapic import mac as staggered
from jaxapic.diagnostics import grid_diagnostics, momentum_scales, particle_diagnostics
from jaxapic.dynamics import Incompressible
from jaxapic.materials import FixedCorotated, MaterialParams
from jaxapic.model import Model
from jaxapic.physics.boundary import Boundary
from jaxapic.state import Params

# one pytest-xdist worker (make test's --dist loadgroup) runs this file's tests: they share cached
# programs and fixtures, which another worker would compile again
pytestmark = pytest.mark.xdist_group("angular_momentum")

STEPS, DT = 100, 2e-3
TOLERANCE = 1e-13  # relative to momentum_scales "L"
# Young's moduli of one batch (one compile): 0 is elastic forces off, 5 on. Soft, so that the
# linear kernel's nearly empty edge nodes (grad w_ip does not vanish with w_ip) get no runaway
# force: E = 100 blows APIC + linear up in 2D within 40 steps, with or without this fix.
YOUNGS = (0.0, 5.0)
# physics.model "elastic" for every case, "none" (no stress at all) for the linear kernel. The
# default suite runs the linear kernel (where the bug was: apic in 2D and 3D, rpic in 2D), one "none"
# run and two smooth-kernel cases; the rest, whose transfers this fix leaves unchanged, run in
# `make test-all`.
CASES = [(s, k, d, model) for s in ("apic", "rpic", "mls_mpm") for k in KERNELS for d in (2, 3)
         for model in ("none", "elastic") if not (s == "mls_mpm" and k == "linear")
         and (model == "elastic" or k == "linear")]
DEFAULT_CASES = {("apic", "linear", 2, "none"), ("apic", "linear", 2, "elastic"),
                 ("apic", "linear", 3, "elastic"), ("rpic", "linear", 2, "elastic"),
                 ("apic", "cubic", 2, "elastic"),
                 ("mls_mpm", "cubic", 2, "elastic")}


def spinning_ball(d: int):
    """A disk (ball) of radius 3 (2D) or 2 (3D) cells at the grid's centre, v = A (x - c) + u with A
    a rotation plus a shear, C = A; it moves less than a cell in STEPS * DT."""
    grid = GRIDS[d]
    centre = 0.5 * (grid.lower + grid.upper)
    x, vol = sample_ball(centre, (3 if d == 2 else 2) * grid.dx, grid.dx, ppc=2, jitter=0.6,
                         key=jax.random.key(d))
    rng = np.random.default_rng(d)
    shear = 0.3 * rng.normal(size=(d, d))
    spin = np.array([[0, -2.0], [2.0, 0]]) if d == 2 else np.array([[0, -2, 1], [2, 0, -1.5], [-1, 1.5, 0]])
    A = spin + 0.5 * (shear + shear.T)
    v = (np.asarray(x) - centre) @ A.T + 0.2 * grid.dx / (STEPS * DT) * rng.normal(size=d)
    return make_particles(x, v, mass=vol, volume=vol, C=np.broadcast_to(A, (len(x), d, d)))


@functools.cache
def trajectory(scheme_name: str, kernel: str, d: int, model: str) -> dict[str, np.ndarray]:
    """One jitted scan of STEPS steps, vmapped over YOUNGS for the elastic model (a batch of one for
    "none"): per run and step (before it) L of the grid after a P2G of the particles, L from
    `particle_diagnostics`, x, v, C and the clamp count, each with leading axes (runs, STEPS); the
    final F and J (runs, ...)."""
    scheme, grid = make_scheme(scheme_name, kernel), GRIDS[d]
    material = FixedCorotated() if model == "elastic" else None
    simulation = Model(scheme, grid, material, walls=Boundary("none"))
    step = simulation.step_function()
    particles = scheme.prepare(spinning_ball(d))
    start = simulation.init(particles)

    def run(youngs_modulus):
        params = Params(gravity=jnp.zeros(d), material=MaterialParams(youngs_modulus, 0.3))

        def body(state, _):
            p = state.particles
            row = {"grid_L": grid_diagnostics(scheme.p2g(p, grid), grid)["angular_momentum"],
                   "particle_L": particle_diagnostics(p, grid, scheme.kernel)["angular_momentum"],
                   "x": p.x, "v": p.v, "C": p.C}
            state = step(state, params, DT)
            return state, {**row, "out": state.out_of_domain}

        final, rows = jax.lax.scan(body, start, None, STEPS)
        return {**rows, "F": final.particles.F, "J": final.particles.J}

    youngs = jnp.asarray(YOUNGS if model == "elastic" else YOUNGS[:1])
    rows = jax.jit(jax.vmap(run))(youngs)
    return {**{k: np.asarray(a) for k, a in rows.items()},
            "mass": np.asarray(particles.mass), "scale": momentum_scales(particles)["L"]}


def inertia_reference(x: np.ndarray, kernel: str, d: int) -> np.ndarray:
    """Diagonal of D_p = sum_i w_ip d_ip d_ip^T for tensor-product B-splines, (..., d)."""
    grid = GRIDS[d]
    if kernel != "linear":
        return np.full(x.shape, grid.dx**2 / (4 if kernel == "quadratic" else 3))
    f = (x - np.asarray(grid.origin)) / grid.dx % 1.0
    return f * (1 - f) * grid.dx**2


def angular_momentum_reference(x, v, C, m, kernel: str, d: int) -> np.ndarray:
    """sum_p m_p (x_p x v_p + eps:B_p^T), B_p = C_p D_p(x where C_p was fitted: the previous step's
    position, the initial one for step 0), per step, from (T, n, ...) arrays: (T,) 2D, (T, 3) 3D."""
    fitted_at = np.concatenate([x[:1], x[:-1]])
    B = C * inertia_reference(fitted_at, kernel, d)[..., None, :]
    if d == 2:
        own = x[..., 0] * v[..., 1] - x[..., 1] * v[..., 0]
        affine = B[..., 1, 0] - B[..., 0, 1]
    else:
        own = np.cross(x, v)
        affine = np.stack([B[..., 2, 1] - B[..., 1, 2], B[..., 0, 2] - B[..., 2, 0],
                           B[..., 1, 0] - B[..., 0, 1]], -1)
    weights = m if d == 2 else m[:, None]
    return np.sum(weights * (own + affine), axis=1)


def drifts(t: dict, kernel: str, d: int) -> dict[str, np.ndarray]:
    """Per run, the largest relative |L - L_0| of the grid after P2G, |L_particles - L_grid| of
    `particle_diagnostics` and of the numpy reference, over all steps."""
    scale, out = t["scale"], {"grid": [], "particles": [], "reference": []}
    for r in range(len(t["grid_L"])):
        grid_L = t["grid_L"][r]
        reference = angular_momentum_reference(t["x"][r], t["v"][r], t["C"][r], t["mass"], kernel, d)
        out["grid"].append(np.abs(grid_L - grid_L[0]).max() / scale)
        out["particles"].append(np.abs(t["particle_L"][r] - grid_L).max() / scale)
        out["reference"].append(np.abs(reference - grid_L).max() / scale)
    return {k: np.array(a) for k, a in out.items()}


@pytest.mark.parametrize("scheme_name, kernel, d, model", [
    pytest.param(*c, id="-".join(map(str, c)), marks=() if c in DEFAULT_CASES else pytest.mark.slow)
    for c in CASES])
def test_angular_momentum_is_conserved_at_positive_dt(scheme_name, kernel, d, model):
    """The grid after every P2G holds the initial L, and so do the particles (library and numpy)."""
    t = trajectory(scheme_name, kernel, d, model)
    assert np.all(t["out"] == 0), "the ball must stay where every stencil fits inside the grid"
    assert t["scale"] > 0 and np.abs(t["C"][:, -1]).max() > 0.1
    for name, drift in drifts(t, kernel, d).items():
        assert np.all(drift <= TOLERANCE), (name, drift)
    if model == "elastic":  # the forces did act: the run with E > 0 ends with other velocities
        assert np.abs(t["v"][1, -1] - t["v"][0, -1]).max() > 1e-3


@pytest.mark.parametrize("d", [2, pytest.param(3, marks=pytest.mark.slow)])  # 3D: test-all
def test_elastic_particles_keep_J_equal_to_det_F(d):
    """J is det F after 100 steps (the tracked J <- (1 + dt tr grad v) J differs by ~1e-3 here);
    the weakly compressible fluid's tracked J is checked by the mpm88 reference in test_dynamics."""
    t = trajectory("apic", "linear", d, "elastic")  # shared with the L test
    np.testing.assert_allclose(t["J"], np.linalg.det(t["F"]), rtol=1e-13)
    assert np.abs(t["J"] - 1).max() > 1e-2  # the ball was compressed and stretched


def face_angular_momentum(faces: staggered.FaceState, mac: staggered.MACGrid) -> np.ndarray:
    """sum_a sum_i x_ia x (m_ia u_ia e_a) over the faces of every component, in numpy."""
    total = 0.0
    for a, (m, u) in enumerate(zip(faces.mass, faces.velocity, strict=True)):
        x = np.asarray(mac.face_grid(a).node_positions()).reshape(-1, mac.ndim)
        p = np.zeros_like(x)
        p[:, a] = (np.asarray(m) * np.asarray(u)).reshape(-1)
        total = total + np.sum(x[:, 0] * p[:, 1] - x[:, 1] * p[:, 0] if mac.ndim == 2 else np.cross(x, p), 0)
    return total


@pytest.mark.parametrize("scheme_name, d", [("apic", 2), pytest.param("rpic", 3, marks=pytest.mark.slow),
                                           pytest.param("rpic", 2, marks=pytest.mark.slow),
                                           pytest.param("apic", 3, marks=pytest.mark.slow)])
def test_mac_linear_kernel_keeps_angular_momentum_after_a_move(scheme_name, d):
    """On the MAC grid too: P2G -> G2P -> a move of ~0.3 cells -> P2G keeps the face L (the second
    P2G applies the B_p of G2P's fit, each component's row from its own stencil)."""
    scheme, mac = make_scheme(scheme_name, "linear"), staggered.MACGrid(GRIDS[d])
    particles = scheme.prepare(spinning_ball(d))
    particles = Model(scheme, GRIDS[d], dynamics=Incompressible()).init(particles).particles

    def moved_round_trip(p):
        first = staggered.p2g(scheme, p, mac)
        q = staggered.g2p(scheme, p, first, first, mac)
        return first, staggered.p2g(scheme, eqx.tree_at(lambda r: r.x, q, q.x + 20 * DT * q.v), mac)

    first, second = jax.jit(moved_round_trip)(particles)
    drift = face_angular_momentum(second, mac) - face_angular_momentum(first, mac)
    assert np.abs(drift).max() <= TOLERANCE * momentum_scales(particles)["L"]
