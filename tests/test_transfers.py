"""Property tests of the transfers (docs/design.md §3): P2G and Δt = 0 round trips (P2G, then G2P
with before = after = the P2G grid) conserve what each scheme promises, APIC keeps affine fields,
empty nodes stay finite, and p2g / g2p compose with jit, vmap and grad.

Random clouds come from a hypothesis-drawn seed with fixed shapes; every jitted function is cached
per (scheme, grid) and guarded to trace once."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import GRIDS, primitives
from hypothesis import given
from hypothesis import strategies as st

import jaxapic
from jaxapic.rotation import skew

SEEDS = st.integers(0, 2**32 - 1)
TRIPS = 100
AFFINE_SCHEMES = ["apic", "rpic"]
PROJECTION_SCHEMES = ("pic", "rpic", "apic")  # G2P projects the grid field; one per P2G path


def params(flip_ratio=0.97):
    """SchemeParams with a float64 array leaf (a Python float would trace differently)."""
    return jaxapic.SchemeParams(flip_ratio=jnp.asarray(flip_ratio, jnp.float64))


def once(f):
    """jax.jit of f, failing if it is ever traced twice (fixed shapes, one compile)."""
    return jax.jit(eqx.debug.assert_max_traces(f, max_traces=1))


@functools.cache
def transfer_fns(scheme, grid):
    """Jitted (p2g, g2p) of `scheme` on `grid`."""
    return (once(lambda p, prm: scheme.p2g(p, grid, prm)),
            once(lambda p, before, after, prm: scheme.g2p(p, before, after, grid, prm)))


@functools.cache
def diagnostics_fns(kernel, grid):
    """Jitted (particle_diagnostics, grid_diagnostics) on `grid` with `kernel`, shared by every scheme:
    the particle diagnostics read no internal state (PolyPIC's higher modes), so it is left out and
    every scheme's particles have one pytree structure here."""
    particle = once(lambda p: jaxapic.particle_diagnostics(p, grid, kernel))
    return (lambda p: particle(p.replace(internal={})), once(lambda g: jaxapic.grid_diagnostics(g, grid)))


@functools.cache
def round_trips_fn(scheme, grid, count):
    """Jitted `count` Δt = 0 round trips in one lax.scan: (final particles, particle diagnostics
    after each trip, leading axis `count`)."""

    def trip(p, _):
        g = scheme.p2g(p, grid, params())
        q = scheme.g2p(p, g, g, grid, params())
        return q, jaxapic.particle_diagnostics(q, grid, scheme.kernel)

    return once(lambda p: jax.lax.scan(trip, p, None, length=count))


def round_trip(scheme, grid, p, prm=None):
    """One Δt = 0 round trip: (P2G grid, particles after G2P)."""
    p2g, g2p = transfer_fns(scheme, grid)
    prm = params() if prm is None else prm
    g = p2g(p, prm)
    return g, g2p(p, g, g, prm)


def kicked(g):
    """A stand-in grid update: add a uniform velocity to every node with mass."""
    dv = jnp.asarray([0.3, -0.7, 0.2][: g.velocity.shape[-1]])
    return jaxapic.GridState(g.mass, jnp.where(g.mass[..., None] > 0, g.velocity + dv, 0.0))


def energy(diag):
    """Kinetic energy including the affine part."""
    return diag["kinetic_energy"] + diag["affine_kinetic_energy"]


def momentum_scale(p, grid):
    """Tolerance scales of linear and angular momentum: sum_p m_p s_p and sum_p m_p s_p |x_p|,
    s_p = |v_p| + |C_p| dx."""
    m, x, v, C = (np.asarray(a) for a in (p.mass, p.x, p.v, p.C))
    speed = np.linalg.norm(v, axis=-1) + np.linalg.norm(C, axis=(-2, -1)) * grid.dx
    return np.sum(m * speed), np.sum(m * speed * np.linalg.norm(x, axis=-1))


def assert_close(actual, expected, scale, rel=1e-12):
    """|actual - expected| <= rel * scale elementwise."""
    np.testing.assert_allclose(actual, expected, rtol=0, atol=rel * scale)


# --- P2G ---------------------------------------------------------------------------------------


@given(seed=SEEDS)
def test_p2g_conserves_mass_and_momenta(scheme, grid, cloud, seed):
    """Grid mass, linear and angular momentum (about the origin) equal the particle totals, the
    particles' angular momentum counting the affine part m_p eps:(C_p D_p)^T. RPIC's C is
    projected to its skew part by `prepare`, PIC's and FLIP's to 0."""
    p = scheme.prepare(cloud(seed, grid, scheme.kernel))
    if scheme.affine != "none":
        assert np.abs(np.asarray(p.C)).max() > 0.1
    g, _ = round_trip(scheme, grid, p)
    pdiag, gdiag = diagnostics_fns(scheme.kernel, grid)
    dp, dg = pdiag(p), gdiag(g)
    P, L = momentum_scale(p, grid)
    assert_close(dg["mass"], dp["mass"], dp["mass"])
    assert_close(dg["linear_momentum"], dp["linear_momentum"], P)
    assert_close(dg["angular_momentum"], dp["angular_momentum"], L)


# --- Δt = 0 round trips ------------------------------------------------------------------------


@given(seed=SEEDS)
def test_round_trips_conserve_linear_momentum(scheme, grid, cloud, seed):
    """Linear momentum after one round trip (and for PIC, RPIC, APIC after each of TRIPS) equals
    the initial one."""
    p = scheme.prepare(cloud(seed, grid, scheme.kernel))
    pdiag, _ = diagnostics_fns(scheme.kernel, grid)
    P0 = pdiag(p)["linear_momentum"]
    P, _ = momentum_scale(p, grid)
    _, q = round_trip(scheme, grid, p)
    assert_close(pdiag(q)["linear_momentum"], P0, P)
    if scheme.name not in PROJECTION_SCHEMES:
        return
    _, history = round_trips_fn(scheme, grid, TRIPS)(p)
    assert_close(history["linear_momentum"], np.broadcast_to(P0, history["linear_momentum"].shape),
                 P)


@pytest.mark.parametrize("name", AFFINE_SCHEMES)
@given(seed=SEEDS)
def test_round_trips_conserve_angular_momentum(name, kernel, grid, cloud, seed):
    """APIC and RPIC keep angular momentum (affine part included) to 1e-12 relative over TRIPS
    round trips. The random cloud also spins about its centre, so |L| is never near 0."""
    scheme = jaxapic.make_scheme(name, kernel)
    p = cloud(seed, grid, kernel)
    spin = skew(jnp.asarray(10.0 if grid.ndim == 2 else [6.0, -8.0, 0.0]), grid.ndim)
    p = scheme.prepare(eqx.tree_at(lambda p: p.v, p, p.v + (p.x - p.x.mean(0)) @ spin.T))
    pdiag, _ = diagnostics_fns(kernel, grid)
    L0 = np.asarray(pdiag(p)["angular_momentum"])
    _, history = round_trips_fn(scheme, grid, TRIPS)(p)
    L = np.asarray(history["angular_momentum"])
    drift = np.linalg.norm(np.reshape(L - L0, (TRIPS, -1)), axis=-1)
    assert drift.max() <= 1e-12 * np.linalg.norm(L0), (drift.max(), L0)


def spinning_disk(grid, kernel, omega=2.0):
    """A rigidly spinning disk / ball (`sample_ball`) well inside the grid: v = omega x (x - c)
    about the grid centre c (about the z axis in 3D). Returns (particles, angular momentum)."""
    lo, hi = jaxapic.kernels.inside_bounds(grid, kernel)
    centre = 0.5 * (grid.lower + grid.upper)
    radius = 0.9 * float(np.min(np.minimum(centre - lo, hi - centre)))
    x, volume = jaxapic.sample_ball(centre, radius, grid.dx, ppc=2)
    x = np.asarray(x)
    assert np.all((x >= lo) & (x < hi))  # every stencil inside the grid
    W = omega * np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    W = W[: grid.ndim, : grid.ndim]
    v = (x - centre) @ W.T
    mass = 1000.0 * volume
    L = mass * np.sum(np.cross(np.pad(x, ((0, 0), (0, 3 - grid.ndim))),
                               np.pad(v, ((0, 0), (0, 3 - grid.ndim)))), axis=0)
    return jaxapic.make_particles(x, v, mass=mass, volume=volume), L


def test_pic_loses_angular_momentum_on_spinning_disk(kernel, grid):
    """PIC's G2P drops the rotation inside each stencil: a spinning disk loses more than 1e-3 of
    its angular momentum in 10 round trips, a little more in every trip."""
    scheme = jaxapic.make_scheme("pic", kernel)
    p, L0 = spinning_disk(grid, kernel)
    _, history = round_trips_fn(scheme, grid, 10)(p)
    L = np.reshape(np.asarray(history["angular_momentum"]), (10, -1))
    L0 = L0[2:] if grid.ndim == 2 else L0  # 2D: the z component
    kept = L @ L0 / np.dot(L0, L0)
    assert 1 - kept[-1] > 1e-3, kept
    assert np.all(np.diff(np.concatenate([[1.0], kept])) < 0), kept


@given(seed=SEEDS)
def test_flip_round_trip_is_identity(kernel, grid, cloud, seed):
    """FLIP at Δt = 0 returns the particle velocities bitwise unchanged, with C = 0."""
    scheme = jaxapic.make_scheme("flip", kernel)
    p = scheme.prepare(cloud(seed, grid, kernel, "grid"))
    _, q = round_trip(scheme, grid, p)
    np.testing.assert_array_equal(q.v, p.v)
    np.testing.assert_array_equal(q.C, 0.0)
    np.testing.assert_array_equal(q.x, p.x)


@given(seed=SEEDS)
def test_pic_flip_endpoints_are_pic_and_flip(kernel, grid, cloud, seed):
    """pic_flip with flip_ratio 0 equals PIC and with 1 equals FLIP, bitwise, at Δt = 0 and after
    a stand-in grid update (after != before)."""
    schemes = {n: jaxapic.make_scheme(n, kernel) for n in ("pic", "flip", "pic_flip")}
    p = schemes["pic"].prepare(cloud(seed, grid, kernel, "grid"))
    p2g, g2p = transfer_fns(schemes["pic_flip"], grid)
    for ratio, name in [(0.0, "pic"), (1.0, "flip")]:
        g = p2g(p, params(ratio))
        expected_g, _ = round_trip(schemes[name], grid, p)
        np.testing.assert_array_equal(g.mass, expected_g.mass)
        np.testing.assert_array_equal(g.velocity, expected_g.velocity)
        for after in (g, kicked(g)):
            q = g2p(p, g, after, params(ratio))
            expected = transfer_fns(schemes[name], grid)[1](p, g, after, params())
            np.testing.assert_array_equal(q.v, expected.v)
            np.testing.assert_array_equal(q.C, expected.C)


@given(seed=SEEDS)
def test_round_trips_never_gain_energy(scheme, grid, cloud, seed):
    """Kinetic energy with the affine part, 1/2 m (|v|^2 + tr(C D C^T)), never increases in a
    round trip (relative slack 1e-12): not in P2G (every scheme), nor after one trip (every scheme
    with ``never_gains_energy``; asflip's G2P keeps the sub-grid velocity and refits C besides), nor
    in any of TRIPS (PIC, RPIC, APIC). PIC's and APIC's G2P are weighted least-squares projections of
    the grid field (RPIC's too, onto rigid motions), FLIP is the identity and PIC/FLIP a convex
    blend of the two."""
    p = scheme.prepare(cloud(seed, grid, scheme.kernel))
    pdiag, gdiag = diagnostics_fns(scheme.kernel, grid)
    e0 = float(energy(pdiag(p)))
    g, q = round_trip(scheme, grid, p)
    slack = 1e-12 * e0
    e_grid, e1 = float(gdiag(g)["kinetic_energy"]), float(energy(pdiag(q)))
    assert e_grid <= e0 + slack and (e1 <= e0 + slack or not scheme.never_gains_energy)
    if scheme.name not in PROJECTION_SCHEMES:
        return
    assert e1 <= e_grid + slack  # G2P alone projects the grid field
    _, history = round_trips_fn(scheme, grid, TRIPS)(p)
    e = np.concatenate([[e0], np.asarray(energy(history))])
    assert np.all(np.diff(e) <= slack), np.diff(e).max()
    if scheme.name in ("pic", "apic"):
        assert e[-1] < e0 * (1 - 1e-6)  # and they do dissipate a random field


# --- exactness of APIC and RPIC ------------------------------------------------------------------


@given(seed=SEEDS)
def test_apic_reproduces_affine_field(kernel, grid, cloud, seed):
    """With v_p = A x_p + b and C_p = A, an APIC round trip returns v and C unchanged (1e-12) for
    every particle whose stencil lies inside the grid, and every node with mass gets A x_i + b."""
    scheme = jaxapic.make_scheme("apic", kernel)
    rng = np.random.default_rng(seed)
    A, b = rng.normal(size=(grid.ndim, grid.ndim)), rng.normal(size=grid.ndim)
    x = cloud(seed, grid, kernel, "grid").x
    p = jaxapic.make_particles(x, x @ A.T + b, mass=rng.uniform(0.5, 1.5, len(x)),
                               C=np.broadcast_to(A, (len(x),) + A.shape))
    lo, hi = jaxapic.kernels.inside_bounds(grid, kernel)
    inside = np.all((np.asarray(x) >= lo) & (np.asarray(x) < hi), axis=-1)  # = stencil_inside
    assert inside.sum() >= 4
    g, q = round_trip(scheme, grid, p)
    scale = np.abs(A).sum() * np.abs(np.asarray(grid.upper)).max() + np.abs(b).sum()
    assert_close(np.asarray(q.v)[inside], np.asarray(p.v)[inside], scale)
    assert_close(np.asarray(q.C)[inside], np.asarray(p.C)[inside], scale / grid.dx)
    has_mass = np.asarray(g.mass) > 0
    nodes = np.asarray(grid.node_positions(jnp.float64))
    assert_close(np.asarray(g.velocity)[has_mass], (nodes @ A.T + b)[has_mass], scale)


@pytest.mark.parametrize("name", AFFINE_SCHEMES)
@given(seed=SEEDS)
def test_rigid_rotation_is_reproduced(name, kernel, grid, cloud, seed):
    """v_p = omega x (x_p - c) with C_p = [omega]_x survives an APIC or RPIC round trip (1e-12):
    2D scalar omega, 3D vector omega, random centre c."""
    scheme = jaxapic.make_scheme(name, kernel)
    rng = np.random.default_rng(seed)
    omega = rng.normal(size=() if grid.ndim == 2 else (3,))
    centre = rng.uniform(grid.lower, grid.upper)
    W = np.asarray(skew(jnp.asarray(omega), grid.ndim))
    x = cloud(seed, grid, kernel).x
    C = np.broadcast_to(W, (len(x),) + W.shape)
    p = scheme.prepare(
        jaxapic.make_particles(x, (x - centre) @ W.T, mass=rng.uniform(0.5, 1.5, len(x)), C=C))
    _, q = round_trip(scheme, grid, p)
    scale = np.abs(omega).sum() * (np.abs(np.asarray(grid.upper - grid.lower)).max() + grid.dx)
    assert_close(q.v, p.v, scale)
    assert_close(q.C, p.C, scale / grid.dx)


# --- empty nodes, jit, vmap and grad -----------------------------------------------------------


@functools.cache
def p2g_grad_fn(scheme, grid):
    """Jitted gradient of the grid kinetic energy after P2G w.r.t. the whole particle state."""

    def grid_energy(p):
        g = scheme.p2g(p, grid, params())
        return 0.5 * jnp.sum(g.mass[..., None] * g.velocity**2) + jnp.sum(g.velocity**2)

    return once(jax.grad(grid_energy))


@given(seed=SEEDS)
def test_empty_nodes_have_zero_velocity(scheme, grid, cloud, seed):
    """Nodes with mass 0 get velocity 0 (never NaN) and G2P stays finite; so does the gradient
    through P2G (checked for PIC, RPIC, APIC, which cover the three P2G paths)."""
    p = scheme.prepare(cloud(seed, grid, scheme.kernel, "corner"))
    g, q = round_trip(scheme, grid, p)
    mass, velocity = np.asarray(g.mass), np.asarray(g.velocity)
    assert (mass == 0).sum() > grid.num_nodes // 2
    assert np.all(np.isfinite(velocity))
    np.testing.assert_array_equal(velocity[mass == 0], 0.0)
    assert np.all(np.isfinite(np.asarray(q.v))) and np.all(np.isfinite(np.asarray(q.C)))
    if scheme.name not in PROJECTION_SCHEMES:
        return
    grads = p2g_grad_fn(scheme, grid)(p)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(grads))


def by_name_and_dimension(default: set):
    """Every scheme x {2D, 3D} as (name, grid) parameters, those outside `default` slow."""
    return [pytest.param(name, GRIDS[d], id=f"{d}d-{name}",
                         marks=() if (name, d) in default else pytest.mark.slow)
            for name in jaxapic.SCHEMES for d in (2, 3)]


# op-by-op dispatch compiles every primitive (some 8 s a case, 17 s for polypic in 3D): apic in make
# test, the rest in test-all
@pytest.mark.parametrize("name, grid", by_name_and_dimension({("apic", 2)}))
def test_jit_matches_eager(name, grid, cloud):
    """p2g and g2p give the same result jitted and run op by op (quadratic kernel only: op-by-op
    dispatch compiles every primitive)."""
    scheme = jaxapic.make_scheme(name, "quadratic")
    p = scheme.prepare(cloud(0, grid, scheme.kernel))
    g_eager = scheme.p2g(p, grid, params())
    q_eager = scheme.g2p(p, g_eager, kicked(g_eager), grid, params())
    p2g, g2p = transfer_fns(scheme, grid)
    g = p2g(p, params())
    q = g2p(p, g, kicked(g), params())
    for actual, expected in [(g.mass, g_eager.mass), (g.velocity, g_eager.velocity),
                             (q.v, q_eager.v), (q.C, q_eager.C)]:
        np.testing.assert_allclose(actual, expected, rtol=1e-13, atol=1e-13)


@functools.cache
def batched_fn(scheme, grid):
    """Jitted P2G then G2P (after = `kicked`), vmapped over a batch of particle velocities."""

    def trip(p, v):
        p = eqx.tree_at(lambda p: p.v, p, v)
        g = scheme.p2g(p, grid, params())
        return g, scheme.g2p(p, g, kicked(g), grid, params())

    return once(jax.vmap(trip, (None, 0)))


# vmap is JAX's: one scheme per P2G path (none, the affine part, PolyPIC's modes) in 2D in make test
@pytest.mark.parametrize("name, grid", by_name_and_dimension({(n, 2) for n in ("pic", "apic", "polypic")}))
def test_vmap_over_particle_velocities(name, grid, cloud):
    """p2g and g2p (quadratic kernel) vmapped over a batch of 3 velocity fields equal the unbatched
    transfers."""
    scheme = jaxapic.make_scheme(name, "quadratic")
    p = scheme.prepare(cloud(1, grid, scheme.kernel))
    vs = jnp.stack([p.v, -2.0 * p.v, p.v[::-1]])
    gb, qb = batched_fn(scheme, grid)(p, vs)
    p2g, g2p = transfer_fns(scheme, grid)
    for k, v in enumerate(vs):
        pk = eqx.tree_at(lambda p: p.v, p, v)
        g = p2g(pk, params())
        q = g2p(pk, g, kicked(g), params())
        for actual, expected in [(gb.mass[k], g.mass), (gb.velocity[k], g.velocity),
                                 (qb.v[k], q.v), (qb.C[k], q.C)]:
            np.testing.assert_allclose(actual, expected, rtol=1e-12, atol=1e-12)


def test_pic_flip_ratio_vmap_and_grad(kernel, grid, cloud):
    """vmap over SchemeParams.flip_ratio gives finite velocities that are PIC at 0 and FLIP at 1;
    the gradient of the particle kinetic energy w.r.t. the ratio is finite and matches central
    finite differences (the energy is quadratic in the ratio)."""
    scheme = jaxapic.make_scheme("pic_flip", kernel)
    p = scheme.prepare(cloud(2, grid, kernel))
    p2g, g2p = transfer_fns(scheme, grid)
    g = p2g(p, params())
    after = kicked(g)

    def v_of(ratio):
        return scheme.g2p(p, g, after, grid, jaxapic.SchemeParams(flip_ratio=ratio)).v

    def ke(ratio):
        return 0.5 * jnp.sum(p.mass * jnp.sum(v_of(ratio) ** 2, axis=-1))

    h = 1e-3

    @jax.jit
    def sweep(ratios):
        """Velocities, d KE / d ratio and KE at ratio +- h, vmapped over the ratios."""
        return (jax.vmap(v_of)(ratios), jax.vmap(jax.grad(ke))(ratios),
                jax.vmap(ke)(ratios + h), jax.vmap(ke)(ratios - h))

    ratios = jnp.asarray([0.0, 0.25, 0.97, 1.0])
    vs, grads, ke_plus, ke_minus = sweep(ratios)
    assert np.all(np.isfinite(np.asarray(vs))) and np.all(np.isfinite(np.asarray(grads)))
    for k, name in [(0, "pic"), (3, "flip")]:
        expected = transfer_fns(jaxapic.make_scheme(name, kernel), grid)[1](p, g, after, params())
        np.testing.assert_allclose(vs[k], expected.v, rtol=1e-13, atol=1e-13)
    assert not np.allclose(vs[0], vs[3])
    np.testing.assert_allclose(grads, (ke_plus - ke_minus) / (2 * h), rtol=1e-8, atol=1e-10)
    assert np.abs(np.asarray(grads)).max() > 1e-3


# the node fields each scheme's G2P reads: the updated grid velocity, and FLIP's blend (one combined
# field), or with ASFLIP and XPIC the velocity before the update as well (XPIC's projections aside)
FIELDS_READ = {"pic": 1, "flip": 1, "pic_flip": 1, "apic": 1, "asflip": 2, "xpic": 2}


@pytest.mark.parametrize("name", FIELDS_READ)
def test_g2p_gathers_only_the_node_fields_its_rule_reads(name):
    """G2P gathers each node field it reads once and no other (``GridSample.gathered``, lazy): PIC,
    APIC and the FLIP blend (``GridSample.blend``, a v_p + sum_i w_ip (v~_i - a v_i)) one gather,
    ASFLIP two. A gather of the unused field, or a blend written as `change` plus `velocity`, adds
    one (FLIP's second gather made its step 1.2-1.3x PIC's, docs/performance.md)."""
    grid = jaxapic.Grid((8, 8), 0.125)
    scheme = jaxapic.make_scheme(name, "quadratic")
    p = scheme.prepare(jaxapic.make_particles(np.random.default_rng(0).uniform(0.3, 0.7, (6, 2)),
                                              np.zeros((6, 2)), mass=1.0, volume=1e-2))
    before = scheme.p2g(p, grid)
    jaxpr = jax.make_jaxpr(lambda q, b, a: scheme.g2p(q, b, a, grid, params()))(p, before, before).jaxpr
    # XPIC's projections gather inside a fori_loop: counted once, beside the two fields
    extra = 1 if name == "xpic" else 0
    assert primitives(jaxpr).get("gather", 0) == FIELDS_READ[name] + extra


@pytest.mark.parametrize("d", [2, 3])
def test_vector_and_scalar_gathers_fetch_the_same_values(d, monkeypatch):
    """`gather_from_nodes` fetches a field as one gather of k-vectors up to VECTOR_GATHER_BYTES of
    values and as k scalar gathers above: both give the same (k, s, n) values, 0 at the nodes
    outside the grid."""
    from jaxapic.kernels import stencil_rows
    from jaxapic.schemes import base

    grid = jaxapic.Grid((6,) * d, 1 / 6)
    rng = np.random.default_rng(d)
    x = jnp.asarray(rng.uniform(-0.1, 1.1, (d, 40)))  # some stencils reach past the grid
    st = stencil_rows(x, grid, jaxapic.KERNELS["quadratic"])
    field = jnp.asarray(rng.normal(size=(d, *grid.shape)))
    vector = base.gather_from_nodes(field, st)
    monkeypatch.setattr(base, "VECTOR_GATHER_BYTES", 0)
    scalar = base.gather_from_nodes(field, st)
    np.testing.assert_array_equal(vector, scalar)
    outside = np.asarray(st.flat) == grid.num_nodes
    assert outside.any() and np.all(np.asarray(scalar)[:, outside] == 0)
    flat = np.asarray(field).reshape(d, -1)
    inside = ~outside
    np.testing.assert_array_equal(np.asarray(scalar)[:, inside], flat[:, np.asarray(st.flat)[inside]])
