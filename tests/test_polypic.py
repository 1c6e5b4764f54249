"""PolyPIC (jaxapic/schemes/polypic.py; Fu, Guo, Gast, Jiang & Teran 2017) against an independent float64
numpy transcription of the paper's transfers: the modes by a weighted Gram-Schmidt of the product
monomials over each particle's whole stencil (B-spline weights written from their definition),
G2P c^r = sum_i w s^r v_i / sum_i w (s^r)^2, P2G (m v)_i = sum_p w m_p sum_r c^r s^r. Then what a
Δt = 0 round trip keeps (mass, momenta, the polynomial energy never increasing), the lossless full
set (P2G after G2P is the identity on the grid, so a round trip is a projection that keeps one mode
per grid velocity value with mass), APIC at 1 + d modes (collocated and MAC), angular momentum over
elastic steps, the config key and the internal state.

Each case compiles one jitted round trip (P2G then G2P with before = after) and calls it many
times from Python (trips, the columns of the transfer Jacobian)."""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxapic
from jaxapic import mac as staggered
from jaxapic.app.config import ConfigError, parse_config
from jaxapic.app.runfiles import restore_state, state_arrays
from jaxapic.materials import MaterialParams, VonMises
from jaxapic.schemes import SchemeParams
from jaxapic.schemes.polypic import MODES_KEY, PolyPIC, mode_indices
from jaxapic.state import Params

# one pytest-xdist worker (make test's --dist loadgroup) runs this file's tests: they share cached
# programs and fixtures, which another worker would compile again
pytestmark = pytest.mark.xdist_group("polypic")

# (kernel, d, particles, grid); non-square grids with non-zero origins
CASES = {
    "cubic-2d": ("cubic", 2, 12, jaxapic.Grid((11, 10), 0.1, (-0.3, 0.2))),
    "quadratic-3d": ("quadratic", 3, 8, jaxapic.Grid((8, 7, 8), 0.125, (0.25, -0.5, 0.1))),
    "linear-2d": ("linear", 2, 12, jaxapic.Grid((9, 8), 0.1, (0.1, -0.2))),
}


# --- the numpy transcription ---------------------------------------------------------------------


def bspline(order: int, r: np.ndarray) -> np.ndarray:
    """The centred B-spline N(r) of `order`, r in grid units."""
    r = np.abs(r)
    if order == 1:
        return np.maximum(0.0, 1 - r)
    if order == 2:
        return np.where(r < 0.5, 0.75 - r**2, np.where(r < 1.5, 0.5 * (1.5 - r) ** 2, 0.0))
    return np.where(r < 1, 0.5 * r**3 - r**2 + 2 / 3, np.where(r < 2, (2 - r) ** 3 / 6, 0.0))


def paper_order(order: int, d: int) -> list[tuple[int, ...]]:
    """The mode order the scheme documents: largest per-axis degree, total degree, x before y."""
    modes = list(itertools.product(range(order + 1), repeat=d))
    return sorted(modes, key=lambda k: (max(k), sum(k), [-j for j in k]))


def reference_modes(x: np.ndarray, grid: jaxapic.Grid, order: int):
    """Per particle: (node multi-indices (s, d), weights (s,), modes S (s, R) in grid units in
    `paper_order`, norms N (R,)), S by weighted Gram-Schmidt (twice) of prod_a u_a^k_a,
    u = (x_i - x_p) / dx, over the particle's stencil (cached: Δt = 0 trips never move x)."""
    x = np.asarray(x, np.float64)
    return _reference_modes(x.tobytes(), x.shape, grid, order)


@functools.cache
def _reference_modes(key: bytes, shape: tuple, grid: jaxapic.Grid, order: int):
    x = np.frombuffer(key).reshape(shape)
    d = grid.ndim
    modes = paper_order(order, d)
    out = []
    for xp in x:
        X = (xp - np.asarray(grid.origin)) / grid.dx
        base = np.floor(X - (order - 1) / 2).astype(int)
        nodes = base + np.array(list(itertools.product(range(order + 1), repeat=d)))
        u = nodes - X
        w = np.prod(bspline(order, u), axis=1)
        S = np.stack([np.prod(u ** np.array(k), axis=1) for k in modes], axis=1)
        for r in range(S.shape[1]):
            for _ in range(2):
                for t in range(r):
                    S[:, r] -= np.sum(w * S[:, r] * S[:, t]) / np.sum(w * S[:, t] ** 2) * S[:, t]
        out.append((nodes, w, S, np.sum(w[:, None] * S**2, axis=0)))
    return out


def reference_coefficients(p, grid: jaxapic.Grid, order: int) -> np.ndarray:
    """Every particle's coefficients in grid velocity units (n, d, R) in `paper_order`: c^0 = v_p,
    the linear ones dx C_p (rows), the higher ones dx^|k| internal["polypic_modes"]."""
    n, d = p.x.shape
    modes = paper_order(order, d)
    c = np.zeros((n, d, len(modes)))
    c[:, :, 0] = p.v
    c[:, :, 1:1 + d] = np.asarray(p.C) * grid.dx
    if MODES_KEY in p.internal:
        held = np.asarray(p.internal[MODES_KEY])
        c[:, :, 1 + d:1 + d + held.shape[-1]] = held * grid.dx ** np.array([sum(k) for k in modes[1 + d:]])[
            :held.shape[-1]]
    return c


def reference_p2g(p, grid: jaxapic.Grid, order: int, count: int):
    """Node mass and velocity of the P2G with the first `count` modes."""
    m = np.zeros(grid.shape)
    mv = np.zeros((*grid.shape, grid.ndim))
    c = reference_coefficients(p, grid, order)[:, :, :count]
    for (nodes, w, S, _), mp, cp in zip(reference_modes(np.asarray(p.x), grid, order), np.asarray(p.mass), c,
                                        strict=True):
        for i, node in enumerate(map(tuple, nodes)):
            m[node] += w[i] * mp
            mv[node] += w[i] * mp * (cp @ S[i, :count])
    return m, np.divide(mv, m[..., None], out=np.zeros_like(mv), where=m[..., None] > 0)


def reference_g2p(x: np.ndarray, velocity: np.ndarray, grid: jaxapic.Grid, order: int) -> np.ndarray:
    """c^r = sum_i w S^r v_i / N^r per particle and component, (n, d, R), grid velocity units."""
    out = []
    for nodes, w, S, N in reference_modes(x, grid, order):
        v = np.stack([velocity[tuple(node)] for node in nodes])  # (s, d)
        out.append(((w[:, None] * S).T @ v / N[:, None]).T)
    return np.stack(out)


# --- the library's round trips ----------------------------------------------------------------------


def cloud(case: str, seed: int = 0):
    """Random particles inside the grid (every stencil inside) with v, C and every higher mode random,
    each mode O(1) in velocity units."""
    kernel, d, n, grid = CASES[case]
    scheme = jaxapic.make_scheme("polypic", kernel)
    rng = np.random.default_rng(seed)
    lo, hi = jaxapic.kernels.inside_bounds(grid, scheme.kernel)
    p = scheme.prepare(jaxapic.make_particles(rng.uniform(lo, lo + 0.45 * (hi - lo), (n, d)),
                                              rng.normal(size=(n, d)), mass=rng.uniform(0.5, 1.5, n),
                                              C=rng.normal(size=(n, d, d)) / grid.dx))
    degree = np.array([sum(k) for k in paper_order(scheme.kernel.order, d)[1 + d:]])
    modes = rng.normal(size=p.internal[MODES_KEY].shape) / grid.dx**degree
    return p.replace(internal={MODES_KEY: jnp.asarray(modes)})


@functools.cache
def trip_fn(case: str):
    """Jitted Δt = 0 round trip of polypic (full set) on the case's grid: (grid state, particles)."""
    kernel, _, _, grid = CASES[case]
    scheme = jaxapic.make_scheme("polypic", kernel)

    def trip(p):
        g = scheme.p2g(p, grid)
        return g, scheme.g2p(p, g, g, grid)

    return jax.jit(trip)


@functools.cache
def linear_model():
    """(model, jitted step) of the "linear-2d" case: the collocated dynamics, no material, no walls."""
    kernel, _, _, grid = CASES["linear-2d"]
    model = jaxapic.Model(jaxapic.make_scheme("polypic", kernel), grid, walls=jaxapic.Boundary("none"))
    return model, jax.jit(model.step_function())


def linear_state(p):
    """Step 0 of particles `p` as Model.init makes it (B_p = C_p D_p carried), without its eager P2G."""
    model, _ = linear_model()
    inertia = jaxapic.kernels.inertia_diagonal(p.x, model.grid, model.scheme.kernel)[:, None, :]
    count, zero = jnp.zeros((), jnp.int32), jnp.zeros(())
    return jaxapic.State(model.scheme.with_moment(model.prepare(p), inertia), count, zero, count, zero)


PARAMS = Params(jnp.zeros(2), MaterialParams(), SchemeParams(jnp.asarray(0.97)))


def linear_trip(p):
    """A Δt = 0 collocated step of the "linear-2d" case, one P2G -> G2P round trip: the state."""
    return linear_model()[1](linear_state(p), PARAMS, jnp.zeros(()))


def velocity_units(q, grid, order):
    """(n, d, R) coefficients of particles `q` in grid velocity units (see reference_coefficients)."""
    return reference_coefficients(q, grid, order)


@pytest.mark.parametrize("case", list(CASES))
def test_round_trip_matches_numpy_transcription(case):
    """P2G (node mass and velocity; for the linear kernel, run as a Δt = 0 step of the collocated
    dynamics, the grid kinetic energy) and G2P (v, C and every higher mode) equal the numpy
    transcription to 1e-12 of the velocity scale (2D cubic, 3D quadratic, 2D linear, full mode
    sets). The mode order is the one the scheme documents."""
    kernel, d, _, grid = CASES[case]
    order = jaxapic.get_kernel(kernel).order
    assert list(mode_indices(order, d)) == paper_order(order, d)
    p = cloud(case)
    m, v = reference_p2g(p, grid, order, (order + 1) ** d)
    scale = np.abs(reference_coefficients(p, grid, order)).sum(-1).max()
    if case == "linear-2d":
        state = linear_trip(p)
        q = state.particles
        energy = 0.5 * np.sum(m[..., None] * v**2)
        assert abs(float(state.grid_kinetic_energy) - energy) <= 1e-12 * energy
    else:
        g, q = trip_fn(case)(p)
        np.testing.assert_allclose(g.mass, m, rtol=0, atol=1e-12 * m.max())
        np.testing.assert_allclose(g.velocity, v, rtol=0, atol=1e-12 * scale)
    expected = reference_g2p(np.asarray(p.x), v, grid, order)
    got = velocity_units(q, grid, order)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)
    assert np.abs(expected[:, :, 1 + d:]).max() > 0.1 * scale  # the higher modes are exercised


def angular_momentum(p, grid, order, D=None) -> np.ndarray:
    """sum_p m_p (x_p x v_p + eps:(C_p D_p)^T) (3-vector) with D_p (n, d) from the numpy modes, or `D`."""
    d = grid.ndim
    x, v, m, C = (np.asarray(a) for a in (p.x, p.v, p.mass, p.C))
    if D is None:
        D = np.stack([N[1:1 + d] for *_, N in reference_modes(x, grid, order)]) * grid.dx**2
    B = C * D[:, None, :]
    pad = lambda a: np.pad(a, ((0, 0), (0, 3 - d)))  # noqa: E731
    spin = np.zeros((len(x), 3))
    spin[:, 2] = B[:, 1, 0] - B[:, 0, 1]
    if d == 3:
        spin[:, 0] = B[:, 2, 1] - B[:, 1, 2]
        spin[:, 1] = B[:, 0, 2] - B[:, 2, 0]
    return np.sum(m[:, None] * (np.cross(pad(x), pad(v)) + spin), axis=0)


def polynomial_energy(p, grid, order) -> float:
    """1/2 sum_p m_p sum_r N_p^r |c_p^r|^2 over every mode (numpy norms)."""
    norms = np.stack([N for *_, N in reference_modes(np.asarray(p.x), grid, order)])  # (n, R)
    c = reference_coefficients(p, grid, order)
    return 0.5 * float(np.sum(np.asarray(p.mass)[:, None, None] * norms[:, None, :] * c**2))


TRIPS = 30


@pytest.mark.parametrize("case", ["cubic-2d", "quadratic-3d"])
def test_round_trips_conserve_and_are_lossless(case):
    """Over TRIPS Δt = 0 round trips from random v, C and higher modes: mass and linear momentum to
    round-off; angular momentum (Fu et al.'s proof: the higher modes are orthogonal to 1 and d_ip)
    to 1e-12; the polynomial energy 1/2 m_p sum_r N_p^r |c_p^r|^2 never increases, and the first trip
    loses some. With the full set P2G after G2P is the identity on the grid (lossless): the second
    trip's grid equals the first's and its particles the first trip's (a round trip is a projection)."""
    kernel, d, _, grid = CASES[case]
    order = jaxapic.get_kernel(kernel).order
    p = cloud(case, seed=1)
    trip = trip_fn(case)
    mass0 = float(np.sum(p.mass))
    P0 = np.sum(np.asarray(p.mass)[:, None] * np.asarray(p.v), axis=0)
    L0, E0 = angular_momentum(p, grid, order), polynomial_energy(p, grid, order)
    scale = float(np.sum(np.asarray(p.mass) * np.abs(reference_coefficients(p, grid, order)).sum((1, 2))))
    energies, grids, states = [E0], [], []
    q = p
    for _ in range(TRIPS):
        g, q = trip(q)
        grids.append(g)
        states.append(q)
        assert abs(float(np.sum(g.mass)) - mass0) <= 1e-13 * mass0
        np.testing.assert_allclose(np.sum(np.asarray(q.mass)[:, None] * np.asarray(q.v), axis=0), P0,
                                   rtol=0, atol=1e-13 * scale)
        L = angular_momentum(q, grid, order)
        assert np.abs(L - L0).max() <= 1e-12 * np.abs(L0).max(), (L, L0)
        energies.append(polynomial_energy(q, grid, order))
    assert np.all(np.diff(energies) <= 1e-12 * E0), np.diff(energies).max() / E0
    assert energies[1] < (1 - 1e-3) * E0  # random modes do not all fit one grid field
    has_mass = np.asarray(grids[0].mass) > 0
    velocities = [np.asarray(g.velocity)[has_mass] for g in grids[:2]]
    np.testing.assert_allclose(velocities[1], velocities[0], rtol=0, atol=1e-12 * scale / mass0)
    for field in ("v", "C"):
        np.testing.assert_allclose(getattr(states[1], field), getattr(states[0], field), rtol=0,
                                   atol=1e-12 * scale / mass0 / grid.dx)
    a, b = (velocity_units(s, grid, order) for s in states[:2])
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-11 * scale / mass0)


def test_lone_particle_gets_its_coefficients_back():
    """One particle alone: P2G of its polynomial field, then G2P, returns every coefficient (full set,
    2D cubic and 3D quadratic)."""
    for case in ("cubic-2d", "quadratic-3d"):
        kernel, d, _, grid = CASES[case]
        p = cloud(case, seed=2)
        lone = p.replace(mass=p.mass.at[1:].set(1e-300))  # the others weigh nothing
        _, q = trip_fn(case)(lone)
        order = jaxapic.get_kernel(kernel).order
        got, want = velocity_units(q, grid, order)[0], velocity_units(lone, grid, order)[0]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * np.abs(want).max())


def test_transfer_jacobian_keeps_one_mode_per_grid_value():
    """The Δt = 0 round trip is linear in (v, C, higher modes); with the full set its Jacobian (the
    trip applied to every unit vector) is a projection: its eigenvalues are 0 or 1, and it keeps
    (eigenvalue 1) exactly d x (nodes with mass) modes of the n d (q + 1)^d: one per grid velocity
    value, since P2G after G2P is the identity on the grid. 2D linear (4 modes per component), as Δt = 0
    steps of the collocated dynamics."""
    case = "linear-2d"
    kernel, d, n, grid = CASES[case]
    order = 1
    p = cloud(case, seed=3)
    R = (order + 1) ** d
    degree = grid.dx ** np.array([sum(k) for k in paper_order(order, d)])

    def particles_of(c):  # (n, d, R) in velocity units -> particles
        c = c / degree
        return p.replace(v=jnp.asarray(c[:, :, 0]), C=jnp.asarray(c[:, :, 1:1 + d]),
                         internal={MODES_KEY: jnp.asarray(c[:, :, 1 + d:])})

    size = n * d * R
    columns = [velocity_units(linear_trip(particles_of(e.reshape(n, d, R))).particles, grid, order).ravel()
               for e in np.eye(size)]
    J = np.stack(columns, axis=1)
    eig = np.abs(np.linalg.eigvals(J))
    nodes = int(np.sum(reference_p2g(p, grid, order, R)[0] > 0))
    assert np.all((eig < 1e-9) | (np.abs(eig - 1) < 1e-9)), np.sort(eig)
    assert int(np.sum(eig > 0.5)) == d * nodes < size, (int(np.sum(eig > 0.5)), d * nodes, size)
    np.testing.assert_allclose(J @ J, J, rtol=0, atol=1e-10)


# --- APIC at 1 + d modes, collocated and MAC ------------------------------------------------------------


@functools.cache
def affine_fns(kernel: str, grid: jaxapic.Grid, on_mac: bool):
    """Jitted round trips of apic and polypic with 1 + d modes (one compile): ((g, q) apic, polypic)."""
    d = grid.ndim
    schemes = (jaxapic.make_scheme("apic", kernel), PolyPIC(jaxapic.get_kernel(kernel), modes=1 + d))
    mac = staggered.MACGrid(grid)

    def trip(s, p):
        if on_mac:
            g = staggered.p2g(s, p, mac)
            return g, staggered.g2p(s, p, g, g, mac)
        g = s.p2g(p, grid)
        return g, s.g2p(p, g, jaxapic.GridState(g.mass, g.velocity + 0.3), grid)

    return jax.jit(lambda p: [trip(s, p) for s in schemes])


@pytest.mark.parametrize("kernel, on_mac", [("linear", False), ("quadratic", True)], ids=["collocated-linear",
                                                                                             "mac-quadratic"])
def test_affine_mode_count_is_apic(kernel, on_mac):
    """polypic with modes = 1 + d is APIC to round-off: P2G and G2P (v, C) on the collocated grid (after
    a stand-in grid update) and on the MAC faces, with no internal state."""
    _, d, n, grid = CASES["linear-2d"]
    rng = np.random.default_rng(4)
    scheme = PolyPIC(jaxapic.get_kernel(kernel), modes=1 + d)
    lo, hi = staggered.MACGrid(grid).inside_bounds(scheme.kernel)
    p = scheme.prepare(jaxapic.make_particles(rng.uniform(lo, hi, (n, d)), rng.normal(size=(n, d)),
                                              mass=rng.uniform(0.5, 1.5, n), C=rng.normal(size=(n, d, d))))
    assert not p.internal and scheme.internal_state(n, d, jnp.float64) == {}
    (ga, qa), (gp, qp) = affine_fns(kernel, grid, on_mac)(p)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gp), strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-14 * np.abs(a).max())
    for field in ("v", "C"):
        a, b = getattr(qa, field), getattr(qp, field)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-14 * np.abs(a).max())


# --- Δt > 0: the modes rebuilt where the particles moved keep the momenta -----------------------------


def test_moving_particles_keep_momenta():
    """Library steps P2G -> G2P -> x += Δt v (2D cubic, random higher modes, the particles move up to
    1/4 cell a step, 8 steps): P2G with the modes rebuilt at the new positions keeps linear and angular
    momentum to 1e-12 (numpy, D_p = dx^2 / 3), as APIC does."""
    case = "cubic-2d"
    kernel, d, _, grid = CASES[case]
    p = cloud(case, seed=7)
    lo, hi = jaxapic.kernels.inside_bounds(grid, jaxapic.get_kernel(kernel))
    p = p.replace(x=p.x + 0.3 * (hi - lo))  # the middle of the grid: every stencil stays inside
    dt = 0.25 * grid.dx / np.abs(np.asarray(p.v)).max()
    D = np.full((len(p.x), d), grid.dx**2 / 3)  # cubic
    P0, L0 = np.sum(np.asarray(p.mass)[:, None] * np.asarray(p.v), 0), angular_momentum(p, grid, 3, D)
    start = np.asarray(p.x)
    for _ in range(8):
        _, q = trip_fn(case)(p)
        p = q.replace(x=q.x + dt * q.v)
        assert np.all((np.asarray(p.x) >= lo) & (np.asarray(p.x) < hi))  # every stencil inside
        np.testing.assert_allclose(np.sum(np.asarray(p.mass)[:, None] * np.asarray(p.v), 0), P0, rtol=0,
                                   atol=1e-13 * np.abs(P0).sum())
        np.testing.assert_allclose(angular_momentum(p, grid, 3, D), L0, rtol=0, atol=1e-12 * np.abs(L0).max())
    assert np.median(np.linalg.norm(np.asarray(p.x) - start, axis=-1)) > 0.3 * grid.dx  # the modes changed


def test_collocated_step_carries_the_modes():
    """The collocated dynamics (no material, no walls, no gravity; 2D linear, whose particles carry
    B_p = C_p D_p): 6 steps at Δt > 0 keep linear and angular momentum (numpy, with the carried
    B_p) to 1e-12 and carry live higher modes from step to step (a Δt = 0 step is the round trip:
    test_round_trip_matches_numpy_transcription)."""
    case = "linear-2d"
    _, d, _, grid = CASES[case]
    p = cloud(case, seed=8)
    lo, hi = jaxapic.kernels.inside_bounds(grid, jaxapic.get_kernel("linear"))
    p = p.replace(x=p.x + 0.3 * (hi - lo))
    state, step = linear_state(p), linear_model()[1]

    def momenta(p):
        m, x, v, B = (np.asarray(a) for a in (p.mass, p.x, p.v, p.B))
        L = m * (x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0] + B[:, 1, 0] - B[:, 0, 1])
        return np.sum(m[:, None] * v, axis=0), np.sum(L)

    P0, L0 = momenta(state.particles)
    dt = jnp.asarray(0.25 * grid.dx / np.abs(np.asarray(p.v)).max())  # as linear_trip's: one compile
    modes = [np.asarray(p.internal[MODES_KEY])]
    for _ in range(6):
        state = step(state, PARAMS, dt)
        P, L = momenta(state.particles)
        np.testing.assert_allclose(P, P0, rtol=0, atol=1e-13 * np.abs(P0).sum())
        assert abs(L - L0) <= 1e-12 * abs(L0)
        modes.append(np.asarray(state.particles.internal[MODES_KEY]))
    assert int(state.out_of_domain) == 0
    assert min(np.abs(b - a).max() for a, b in itertools.pairwise(modes)) > 1e-3 * np.abs(modes[0]).max()


# --- the config key, the internal state, checkpoints ----------------------------------------------------


def test_modes_config_key():
    """scheme.modes: default 0 (the full set), validated with the dimension and kernel (key, value and
    range in the message), a static option of polypic only."""
    base = {"scheme": {"name": "polypic"}, "grid": {"shape": [16, 16]}}
    config = parse_config(base)
    assert config.scheme.modes == 0
    assert jaxapic.make_scheme("polypic", "quadratic").mode_count(2) == 9
    with pytest.raises(ConfigError, match=r"scheme\.modes = 12 in 2D .* allowed: 3 .* to 9"):
        parse_config({**base, "scheme": {"name": "polypic", "modes": 12}})
    with pytest.raises(ConfigError, match=r"scheme\.modes = 3 in 3D .*cubic.* allowed: 4 .* to 64"):
        parse_config({"scheme": {"name": "polypic", "modes": 3, "kernel": "cubic"},
                      "grid": {"shape": [8] * 3}})
    with pytest.raises(ConfigError, match=r"scheme\.modes = 5: a static option of scheme\.name = 'polypic'"):
        parse_config({**base, "scheme": {"name": "apic", "modes": 5}})
    with pytest.raises(ValueError, match="modes"):
        PolyPIC(modes=-1)


def test_internal_state_beside_a_materials_and_checkpoints():
    """Model.prepare gives the scheme's modes and the material's state; a wrong-shaped modes array is
    refused; a checkpoint's arrays (state_arrays) name the modes and restore them bit for bit."""
    scheme = jaxapic.make_scheme("polypic", "quadratic")
    grid = jaxapic.Grid((8, 8), 0.125)
    x = np.random.default_rng(5).uniform(0.3, 0.7, (6, 2))
    model = jaxapic.Model(scheme, grid, VonMises())
    p = model.prepare(jaxapic.make_particles(x))
    assert set(p.internal) == {MODES_KEY, "plastic_strain"}
    assert p.internal[MODES_KEY].shape == (6, 2, 6)
    with pytest.raises(ValueError, match=r"polypic_modes.*\(6, 2, 6\)"):
        scheme.prepare(p.replace(internal={MODES_KEY: jnp.zeros((6, 2, 5))}))
    modes = np.random.default_rng(6).normal(size=(6, 2, 6))
    zero = jnp.zeros(())
    template = jaxapic.State(p, jnp.zeros((), jnp.int32), zero, jnp.zeros((), jnp.int32), zero)
    arrays = state_arrays(template)
    assert arrays[f"particles/internal/{MODES_KEY}"].shape == (6, 2, 6)
    arrays[f"particles/internal/{MODES_KEY}"] = modes  # a checkpoint of a later state
    restored = restore_state(template, arrays)
    np.testing.assert_array_equal(restored.particles.internal[MODES_KEY], modes)
