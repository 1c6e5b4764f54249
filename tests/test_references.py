"""The elastic step and FLIP's G2P against independent float64 numpy transcriptions of the papers.

Elastic step, one per force form (Jiang et al. 2015, Alg. 1, with Stomakhin et al. 2013's grid
force; Hu et al. 2018 for MLS-MPM):

    P2G      m_i = sum_p w_ip m_p,  m_i v_i = sum_p w_ip (m_p v_p + Q_p d_ip)
    classical   Q_p = m_p C_p,                          v~_i = v_i - dt/m_i sum_p V_p tau_p grad w_ip
    MLS-MPM     Q_p = m_p C_p - dt V_p D_p^-1 tau_p,    v~_i = v_i
    G2P      v_p = sum_i w_ip v~_i,  C_p = B_p D_p^-1,  B_p = sum_i w_ip v~_i d_ip^T
             F_p <- (I + dt L_p) F_p,  L_p = sum_i v~_i grad w_ip^T (classical) or C_p (MLS-MPM)
             x_p <- x_p + dt v_p

with tau = P F^T from the closed-form first Piola stresses (J = det F):

    fixed-corotated  P = 2 mu (F - R) + lambda (J - 1) J F^-T     (R = U V^T from numpy's SVD)
    neo-Hookean      P = mu (F - F^-T) + lambda log(J) F^-T

FLIP / PIC-FLIP G2P (docs/design.md §3): v_p <- a (v_p + sum_i w_ip (v~_i - v_i)) + (1 - a) sum_i w_ip v~_i.

The B-spline weights here are the kernels' distance forms N(r), r = (x_p - x_i) / dx, not the
library's per-stencil polynomials.
"""

from __future__ import annotations

import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array, Float

import jaxapic
from jaxapic.grid import GridState
from jaxapic.materials import MATERIALS, MaterialParams, NeoHookean
from jaxapic.model import Model
from jaxapic.physics.boundary import Boundary
from jaxapic.schemes.base import SchemeParams
from jaxapic.state import Params

# --- the numpy reference ---------------------------------------------------------------------------


def bspline(order: int, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N(r), N'(r)) of the B-spline of `order` (1 linear, 2 quadratic, 3 cubic), r in grid units."""
    a, sign = np.abs(r), np.sign(r)
    if order == 1:
        inside = a < 1
        return np.where(inside, 1 - a, 0.0), np.where(inside, -sign, 0.0)
    if order == 2:
        near, far = a < 0.5, (a >= 0.5) & (a < 1.5)
        value = np.where(near, 0.75 - a**2, np.where(far, 0.5 * (1.5 - a) ** 2, 0.0))
        slope = np.where(near, -2 * a, np.where(far, -(1.5 - a), 0.0))
        return value, sign * slope
    near, far = a < 1, (a >= 1) & (a < 2)
    value = np.where(near, 0.5 * a**3 - a**2 + 2 / 3, np.where(far, (2 - a) ** 3 / 6, 0.0))
    slope = np.where(near, 1.5 * a**2 - 2 * a, np.where(far, -0.5 * (2 - a) ** 2, 0.0))
    return value, sign * slope


class NumpyStencil:
    """The (order + 1)^d nodes around each particle: `nodes` [(n, d) int] and per node the weight
    w (n,), its gradient (n, d) and d_ip = x_i - x_p (n, d); D_p^-1 = `inverse_inertia` I."""

    def __init__(self, x: np.ndarray, order: int, dx: float, origin: np.ndarray):
        X = (x - origin) / dx
        first = np.floor(X - (order - 1) / 2).astype(int)
        self.nodes, self.weight, self.grad, self.dpos = [], [], [], []
        for offset in itertools.product(range(order + 1), repeat=x.shape[1]):
            node = first + np.array(offset)
            N, dN = bspline(order, X - node)  # (n, d) per axis
            others = [np.prod(np.delete(N, a, axis=1), axis=1) for a in range(x.shape[1])]  # prod_{b != a}
            grad = dN * np.stack(others, axis=1)
            self.nodes.append(node)
            self.weight.append(np.prod(N, axis=1))
            self.grad.append(grad / dx)
            self.dpos.append((node - X) * dx)
        self.inverse_inertia = {2: 4.0, 3: 3.0}.get(order, np.nan) / dx**2

    def pairs(self):
        return zip(self.nodes, self.weight, self.grad, self.dpos, strict=True)

    def scatter(self, shape, values):
        """sum over the stencil of per-node values [(n, k)] into a (*shape, k) grid."""
        flat = np.concatenate([np.ravel_multi_index(tuple(node.T), shape) for node in self.nodes])
        values = np.concatenate(values)
        size = int(np.prod(shape))
        return np.stack([np.bincount(flat, values[:, k], size) for k in range(values.shape[1])], -1).reshape(
            *shape, -1)

    def gather(self, field):
        """The node values of `field` (*shape, k) at every stencil node, [(n, k)]."""
        return [field[tuple(node.T)] for node in self.nodes]


def lame(E, nu):
    """Lame constants (3D; 2D plane strain), mu = E / (2 (1 + nu)), lambda = E nu / ((1 + nu)(1 - 2 nu))."""
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def first_piola(material: str, F: np.ndarray, E: float, nu: float) -> np.ndarray:
    """P(F) of every particle, (n, d, d), from the closed forms in the module docstring."""
    mu, lam = lame(E, nu)
    J = np.linalg.det(F)[:, None, None]
    F_inv_T = np.swapaxes(np.linalg.inv(F), 1, 2)
    if material == "neo_hookean":
        return mu * (F - F_inv_T) + lam * np.log(J) * F_inv_T
    U, _, Vt = np.linalg.svd(F)
    flip = np.linalg.det(U) * np.linalg.det(Vt) < 0  # reflection: flip the last singular pair
    U[flip, :, -1] *= -1
    return 2 * mu * (F - U @ Vt) + lam * (J - 1) * J * F_inv_T


def reference_elastic(x, v, C, F, mass, volume, grid: jaxapic.Grid, order: int, force_form: str,
                      material: str, E: float, nu: float, dt: float, steps: int):
    """`steps` elastic steps with no walls and no gravity, numpy float64. Returns (x, v, C, F)."""
    origin = np.asarray(grid.origin)
    for _ in range(steps):
        st = NumpyStencil(x, order, grid.dx, origin)
        tau = first_piola(material, F, E, nu) @ np.swapaxes(F, 1, 2)
        Q = mass[:, None, None] * C
        if force_form == "mls":
            Q = Q - dt * volume[:, None, None] * st.inverse_inertia * tau
        nodal = st.scatter(grid.shape, [
            np.column_stack([w * mass, w[:, None] * (mass[:, None] * v + np.einsum("pab,pb->pa", Q, dp))])
            for _, w, _, dp in st.pairs()])
        node_mass, momentum = nodal[..., 0], nodal[..., 1:]
        has_mass = node_mass > 0
        grid_v = np.zeros_like(momentum)
        grid_v[has_mass] = momentum[has_mass] / node_mass[has_mass][:, None]
        if force_form == "gradient":
            force = st.scatter(grid.shape, [-volume[:, None] * np.einsum("pab,pb->pa", tau, g)
                                            for _, _, g, _ in st.pairs()])
            grid_v[has_mass] += dt * force[has_mass] / node_mass[has_mass][:, None]
        v, B, grad_v = np.zeros_like(v), np.zeros_like(C), np.zeros_like(C)
        for vi, (_, w, g, dp) in zip(st.gather(grid_v), st.pairs(), strict=True):
            v += w[:, None] * vi
            B += w[:, None, None] * vi[:, :, None] * dp[:, None, :]
            grad_v += vi[:, :, None] * g[:, None, :]
        C = B * st.inverse_inertia
        velocity_gradient = C if force_form == "mls" else grad_v
        F = (np.eye(x.shape[1]) + dt * velocity_gradient) @ F
        x = x + dt * v
    return x, v, C, F


# --- the elastic step ------------------------------------------------------------------------------

# A disk (2D) / ball (3D) spun, sheared and compressed: v = (W + S)(x - centre), W skew, S symmetric
# and traceful (1/time). E = 1, nu = 0.3, density 1: wave speed sqrt((lambda + 2 mu) / rho) = 1.16, so
# dt = 3e-3 (2D, dx = 1/16) and 4e-3 (3D, dx = 1/12) are CFL numbers of about 0.06.
VELOCITY_GRADIENT = {
    2: np.array([[-0.5, -0.7], [1.1, -0.1]]),
    3: np.array([[-0.4, -0.6, 0.3], [0.8, 0.1, -0.5], [0.1, 0.7, -0.3]]),
}
YOUNGS_MODULUS, POISSON_RATIO = 1.0, 0.3
ELASTIC_GRIDS = {2: jaxapic.Grid((16, 16), 1 / 16, (-0.4, 0.1)),
                 3: jaxapic.Grid((12, 12, 12), 1 / 12, (0.2, -0.3, 0.0))}
STEPS = {2: 300, 3: 100}
DT = {2: 3e-3, 3: 4e-3}


def deformed_body(d: int) -> jaxapic.Particles:
    """A jittered lattice (2 (2D) / 1.5 (3D) per dx per axis) in a disk / ball of radius 0.2 at the
    grid centre, density 1, with v = A (x - centre) and C = A, A = VELOCITY_GRADIENT[d]."""
    grid = ELASTIC_GRIDS[d]
    centre = 0.5 * (grid.lower + grid.upper)
    h = grid.dx / 2 if d == 2 else grid.dx / 1.5
    lattice = np.stack(np.meshgrid(*[np.arange(-0.2, 0.2 + h / 2, h)] * d, indexing="ij"), -1).reshape(-1, d)
    lattice = lattice[np.linalg.norm(lattice, axis=1) <= 0.2]
    rel = lattice + np.random.default_rng(d).uniform(-0.2 * h, 0.2 * h, lattice.shape)
    A = VELOCITY_GRADIENT[d]
    return jaxapic.make_particles(centre + rel, rel @ A.T, mass=h**d, volume=h**d,
                                  C=np.broadcast_to(A, (len(rel), d, d)))


def run_jaxapic(scheme_name: str, kernel: str, material: str, particles: jaxapic.Particles):
    """x, v, C, F after STEPS[d] steps of jaxapic's step (no walls, no gravity), one jit."""
    d = particles.x.shape[1]
    grid, scheme = ELASTIC_GRIDS[d], jaxapic.make_scheme(scheme_name, jaxapic.get_kernel(kernel))
    model = Model(scheme, grid, MATERIALS[material](), walls=Boundary("none"))
    step = model.step_function()
    params = Params(jnp.zeros(d), MaterialParams(jnp.asarray(YOUNGS_MODULUS), jnp.asarray(POISSON_RATIO)))

    @jax.jit
    def run(particles):
        state = model.init(scheme.prepare(particles))
        state = jax.lax.fori_loop(0, STEPS[d], lambda _, s: step(s, params, DT[d]), state)
        return state.particles, state.out_of_domain

    p, out = run(particles)
    assert out == 0
    return tuple(np.asarray(a) for a in (p.x, p.v, p.C, p.F))


# 2D: both force forms x both materials, and MLS-MPM with the cubic kernel; 3D: each force form and
# each material once.
ELASTIC_CASES = [
    *[(2, s, "quadratic", m) for s in ("apic", "mls_mpm") for m in ("fixed_corotated", "neo_hookean")],
    (2, "mls_mpm", "cubic", "neo_hookean"),
    (3, "apic", "quadratic", "fixed_corotated"),
    (3, "mls_mpm", "quadratic", "neo_hookean"),
]


@pytest.mark.parametrize(("d", "scheme_name", "kernel", "material"), ELASTIC_CASES)
def test_elastic_step_matches_the_numpy_transcription(d, scheme_name, kernel, material):
    """Positions (relative to the grid size), velocities, C and F after 300 (2D) / 100 (3D) steps
    agree with the papers' equations; the body really deformed, and no particle inverted."""
    body = deformed_body(d)
    grid = ELASTIC_GRIDS[d]
    x, v, C, F = run_jaxapic(scheme_name, kernel, material, body)
    force_form = "mls" if scheme_name == "mls_mpm" else "gradient"
    ref = reference_elastic(*(np.asarray(a, np.float64) for a in (body.x, body.v, body.C, body.F, body.mass,
                                                                   body.volume)),
                            grid, jaxapic.get_kernel(kernel).order, force_form, material,
                            YOUNGS_MODULUS, POISSON_RATIO, DT[d], STEPS[d])
    size = np.max(grid.upper - grid.lower)
    np.testing.assert_allclose(x / size, ref[0] / size, rtol=0, atol=1e-10)
    np.testing.assert_allclose(F, ref[3], rtol=0, atol=1e-10)
    np.testing.assert_allclose(v, ref[1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(C, ref[2], rtol=0, atol=1e-9)
    strain = np.linalg.svd(ref[3], compute_uv=False)
    assert np.abs(strain - 1).max() > 0.02 and np.linalg.det(ref[3]).min() > 0  # deformed, not inverted


# --- FLIP and PIC/FLIP G2P after a non-uniform grid update -----------------------------------------

FLIP_SCHEMES = {"flip": 1.0, "pic_flip": 0.7}  # the ratio a each uses given flip_ratio = 0.7


def reference_flip_g2p(x, v, grid: jaxapic.Grid, order: int, before, after, ratio: float):
    """a (v_p + sum_i w_ip (v~_i - v_i)) + (1 - a) sum_i w_ip v~_i, (n, d)."""
    st = NumpyStencil(x, order, grid.dx, np.asarray(grid.origin))
    pairs = list(zip(st.weight, st.gather(after), st.gather(before), strict=True))
    pic = sum(w[:, None] * vi for w, vi, _ in pairs)
    change = sum(w[:, None] * (vi - vi0) for w, vi, vi0 in pairs)
    return ratio * (v + change) + (1 - ratio) * pic


@partial(jax.jit, static_argnums=(2, 3))
def flip_g2p_after_update(particles: jaxapic.Particles, change: Float[Array, "*shape d"], grid: jaxapic.Grid,
                          kernel: jaxapic.Kernel):
    """(before, after, {scheme: G2P particles}): P2G, then after = before + `change` on the nodes
    with mass, then every FLIP_SCHEMES' G2P with flip_ratio = 0.7; one compile per grid."""
    before = jaxapic.make_scheme("flip", kernel).p2g(particles, grid)
    after = GridState(before.mass, jnp.where(before.mass[..., None] > 0, before.velocity + change, 0.0))
    moved = {name: jaxapic.make_scheme(name, kernel).g2p(particles, before, after, grid, SchemeParams(0.7))
             for name in FLIP_SCHEMES}
    return before, after, moved


def test_flip_g2p_after_a_non_uniform_update_matches_numpy(grid, cloud):
    """FLIP's and PIC/FLIP's G2P, with a random change of the grid velocity from node to node,
    equal the blend formula to 1e-12 (quadratic kernel; FLIP ignores flip_ratio); C stays 0."""
    kernel = jaxapic.get_kernel("quadratic")
    particles = cloud(grid.ndim, grid, kernel)
    change = np.random.default_rng(grid.ndim).normal(size=(*grid.shape, grid.ndim))
    before, after, moved = flip_g2p_after_update(particles, change, grid, kernel)
    x, v = np.asarray(particles.x), np.asarray(particles.v)
    assert np.abs(np.asarray(after.velocity - before.velocity)).max() > 1  # the update is not small
    for name, ratio in FLIP_SCHEMES.items():
        expected = reference_flip_g2p(x, v, grid, kernel.order, np.asarray(before.velocity),
                                      np.asarray(after.velocity), ratio)
        np.testing.assert_allclose(np.asarray(moved[name].v), expected, rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_array_equal(np.asarray(moved[name].C), 0.0)


# --- PIC/FLIP free fall ----------------------------------------------------------------------------


def test_pic_flip_free_fall_follows_the_integrated_trajectory():
    """An elastic (neo-Hookean) block at rest shape with uniform v0 falls freely under pic_flip
    (a = 0.7): every particle has v_n = v0 + n dt g and, moving with the new velocity,
    x_n = x_0 + n dt v0 + n (n + 1) / 2 dt^2 g (symplectic Euler), to 1e-12, for 40 steps."""
    dt, steps, g, v0 = 2e-3, 40, np.array([0.0, -9.8]), np.array([0.3, -1.0])
    grid = ELASTIC_GRIDS[2]
    scheme = jaxapic.make_scheme("pic_flip", jaxapic.get_kernel("quadratic"))
    model = Model(scheme, grid, NeoHookean(), walls=Boundary("none"))
    step = model.step_function()
    params = Params(jnp.asarray(g), MaterialParams(jnp.asarray(YOUNGS_MODULUS), jnp.asarray(POISSON_RATIO)),
                    SchemeParams(0.7))
    lattice = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 8), np.linspace(0.1, 0.25, 6), indexing="ij"), -1)
    x0 = 0.5 * (grid.lower + grid.upper) + lattice.reshape(-1, 2)
    block = jaxapic.make_particles(x0, np.broadcast_to(v0, x0.shape), mass=1e-3, volume=1e-3)

    @jax.jit
    def trajectory(particles):
        def advance(state, _):
            state = step(state, params, dt)
            return state, (state.particles.x, state.particles.v, state.out_of_domain)

        return jax.lax.scan(advance, model.init(particles), length=steps)[1]

    x, v, out = (np.asarray(a) for a in trajectory(block))
    n = np.arange(1, steps + 1)[:, None, None]
    np.testing.assert_array_equal(out, 0)
    np.testing.assert_allclose(v, np.broadcast_to(v0 + n * dt * g, v.shape), rtol=0, atol=1e-12)
    np.testing.assert_allclose(x, x0 + n * dt * v0 + n * (n + 1) / 2 * dt**2 * g, rtol=0, atol=1e-12)
