"""Materials against closed forms: the Lame parameters, the closest proper rotation, fixed-corotated
energy, first Piola stress and its derivative for inverted and degenerate F, neo-Hookean stress.

References are numpy transcriptions (an SVD with the smallest singular value's sign flipped when
det F < 0, Irving et al. 2004 / Stomakhin et al. 2012), computed apart from the library. Each jitted
function takes a batch of 8 F, so it compiles once per dimension.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxapic.materials import MATERIALS as REGISTERED
from jaxapic.materials import (
    FixedCorotated,
    MaterialParams,
    NeoHookean,
    WeaklyCompressibleFluid,
    lame_parameters,
    polar_rotation,
    signed_svd,
)

PARAMS = MaterialParams(1e4, 0.2, 400.0)
MU, LAM = 1e4 / 2.4, 2000 / 0.72  # E / (2 (1 + nu)), E nu / ((1 + nu) (1 - 2 nu)) by hand


def energy_of(material):
    return lambda F: material.energy_density(F, 1.0, PARAMS)


psi = jax.jit(jax.vmap(energy_of(FixedCorotated())))
piola = jax.jit(jax.vmap(jax.grad(energy_of(FixedCorotated()))))
piola_jvp = jax.jit(jax.vmap(lambda F, dF: jax.jvp(jax.grad(energy_of(FixedCorotated())), (F,), (dF,))[1]))
rotation = jax.jit(jax.vmap(polar_rotation))
rotation_jvp = jax.jit(jax.vmap(lambda F, dF: jax.jvp(polar_rotation, (F,), (dF,))[1]))
neo_hookean_piola = jax.jit(jax.vmap(jax.grad(energy_of(NeoHookean()))))


# --- numpy references ----------------------------------------------------------------------------


def random_rotations(rng, n: int, d: int) -> np.ndarray:
    """(n, d, d) random proper rotations (QR of a Gaussian, columns sign-fixed, det forced to +1)."""
    Q, R = np.linalg.qr(rng.normal(size=(n, d, d)))
    Q = Q * np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]
    Q[:, :, 0] *= np.linalg.det(Q)[:, None]
    return Q


def random_F(rng, n: int, d: int, inverted: bool) -> np.ndarray:
    """(n, d, d) Q1 diag(sigma) Q2 with well separated sigma in [0.4, 2] (the last negated if
    `inverted`), so the closest rotation is unique and smooth."""
    sigma = np.sort(rng.uniform(0.4, 2.0, (n, d)), axis=1)[:, ::-1] + np.arange(d)[::-1] * 0.2
    sigma[:, -1] *= -1 if inverted else 1
    return random_rotations(rng, n, d) @ (sigma[:, :, None] * random_rotations(rng, n, d))


def closest_rotation_reference(F: np.ndarray):
    """(R, signed sigma) for a batch: F = U diag(sigma) V^T, R = U D V^T with D = diag(1, .., det U V^T)."""
    U, sigma, Vt = np.linalg.svd(F)
    D = np.ones_like(sigma)
    D[:, -1] = np.linalg.det(U @ Vt)
    return U @ (D[:, :, None] * Vt), sigma * D


def cofactor(F: np.ndarray) -> np.ndarray:
    """d det F / dF for a batch (rows of the 3D cofactor are cross products of the other rows)."""
    if F.shape[-1] == 2:
        return np.stack([np.stack([F[:, 1, 1], -F[:, 1, 0]], -1), np.stack([-F[:, 0, 1], F[:, 0, 0]], -1)], 1)
    return np.stack([np.cross(F[:, (i + 1) % 3], F[:, (i + 2) % 3]) for i in range(3)], 1)


def fixed_corotated_reference(F: np.ndarray):
    """(psi, P): psi = mu sum (sigma_i - 1)^2 + lambda/2 (J - 1)^2 over the signed sigma,
    P = 2 mu (F - R) + lambda (J - 1) cof F."""
    R, sigma = closest_rotation_reference(F)
    J = np.prod(sigma, axis=1)
    energy = MU * np.sum((sigma - 1) ** 2, axis=1) + 0.5 * LAM * (J - 1) ** 2
    return energy, 2 * MU * (F - R) + LAM * (J - 1)[:, None, None] * cofactor(F)


# --- Lame parameters -----------------------------------------------------------------------------


def test_lame_parameters_match_hand_worked_numbers():
    """3D / plane strain: E = 1e4, nu = 0.2 -> mu = 1e4 / 2.4, lambda = 2000 / 0.72; E = 1,
    nu = 0.25 -> mu = lambda = 0.4 (plane stress would give lambda = 0.2667)."""
    np.testing.assert_allclose(lame_parameters(1e4, 0.2), (4166.666666666667, 2777.777777777778), rtol=1e-14)
    np.testing.assert_allclose(lame_parameters(1.0, 0.25), (0.4, 0.4), rtol=1e-14)


# --- the closest proper rotation -----------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
def test_rotation_is_the_closest_proper_one(d):
    """R is orthogonal with det R = +1 and equals the SVD reference, for det F > 0 and < 0."""
    rng = np.random.default_rng(d)
    F = np.concatenate([random_F(rng, 4, d, inverted) for inverted in (False, True)])
    R = np.asarray(rotation(F))
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(d), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-12)
    np.testing.assert_allclose(R, closest_rotation_reference(F)[0], atol=1e-10)


@pytest.mark.parametrize("d", [2, 3])
def test_rotation_jvp_matches_finite_differences_of_the_reference(d):
    """jax.jvp of R against central differences of the SVD reference, det F > 0 and < 0."""
    rng = np.random.default_rng(10 + d)
    F = np.concatenate([random_F(rng, 4, d, inverted) for inverted in (False, True)])
    dF, h = rng.normal(size=F.shape), 1e-6
    R_plus, R_minus = closest_rotation_reference(F + h * dF)[0], closest_rotation_reference(F - h * dF)[0]
    np.testing.assert_allclose(rotation_jvp(F, dF), (R_plus - R_minus) / (2 * h), atol=1e-7)


# --- the signed SVD of the elastoplastic materials (3D: one-sided Jacobi) -------------------------


def hard_svd_cases(rng) -> np.ndarray:
    """F where an SVD goes wrong: repeated singular values (I, -I, Q diag(2, 1, 1) Q', two equal and
    one inverted), nearly repeated, rank 2, rank 1, zero, and a condition number of 1e10."""
    Q = lambda: random_rotations(rng, 1, 3)[0]  # noqa: E731
    diagonals = [(1, 1, 1), (-1, -1, -1), (2, 1, 1), (1, 1, -1), (1 + 1e-9, 1, 1 - 1e-9), (1, 1, 1e-9),
                 (3, 0, 0), (0, 0, 0), (1e5, 1, 1e-5), (1, 0.5, 0)]
    rotated = [Q() @ np.diag(np.asarray(g, float)) @ Q() for g in diagonals]
    return np.stack([*rotated, np.eye(3), np.diag([2.0, 1, 1])])


def test_signed_svd_3d_is_lapacks_svd_with_proper_rotations():
    """`signed_svd` in 3D (Jacobi sweeps, no LAPACK) against numpy's SVD for 2000 random F (half
    inverted) and `hard_svd_cases`: F = U diag(sigma) V^T to 1e-14 of max |F|, U and V proper
    rotations to 1e-14, |sigma| numpy's to 1e-14 of sigma_1, sigma_1 >= sigma_2 >= |sigma_3| (to
    round-off where they are equal) and sigma_3 < 0 where det F < 0. Measured: 2.0e-15, 1.8e-15,
    1.0e-15. Two Jacobi sweeps instead of six leave F off by 5e-8 of max |F|."""
    rng = np.random.default_rng(7)
    F = np.concatenate([random_F(rng, 1000, 3, False), random_F(rng, 1000, 3, True),
                        rng.normal(size=(500, 3, 3)), hard_svd_cases(rng)])
    U, sigma, Vt = (np.asarray(a) for a in jax.jit(jax.vmap(signed_svd))(jnp.asarray(F)))
    scale = np.abs(F).max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(U * sigma[:, None, :] @ Vt - F) <= 1e-14 * np.maximum(scale, 1e-300))
    for M in (U, Vt):
        np.testing.assert_allclose(M @ np.swapaxes(M, 1, 2), np.broadcast_to(np.eye(3), M.shape), atol=1e-14)
        np.testing.assert_allclose(np.linalg.det(M), 1, atol=1e-14)
    reference = np.linalg.svd(F, compute_uv=False)
    assert np.all(np.abs(np.abs(sigma) - reference) <= 1e-14 * reference[:, :1])
    slack = 1e-15 * reference[:, 0]
    assert np.all(sigma[:, 0] >= sigma[:, 1] - slack) and np.all(sigma[:, 1] >= np.abs(sigma[:, 2]) - slack)
    det = np.linalg.det(F)
    decided = np.abs(det) > 1e-12 * reference[:, 0] ** 3
    assert np.all(np.sign(sigma[decided, 2]) == np.sign(det[decided]))


# --- fixed corotated -----------------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
def test_inverted_energy_matches_closed_form(d):
    """diag(1, .., 1, -0.5): mu 1.5^2 + lambda/2 1.5^2 = 12500 for E = 1e4, nu = 0.2, also under
    random proper rotations Q1 F Q2; random F of both signs of det match the reference."""
    rng = np.random.default_rng(20 + d)
    inverted = np.diag([1.0] * (d - 1) + [-0.5])
    Q1, Q2 = random_rotations(rng, 7, d), random_rotations(rng, 7, d)
    F = np.concatenate([inverted[None], Q1 @ inverted @ Q2])
    np.testing.assert_allclose(psi(F), 12500.0, rtol=1e-12)
    F = np.concatenate([random_F(rng, 4, d, inv) for inv in (False, True)])
    np.testing.assert_allclose(psi(F), fixed_corotated_reference(F)[0], rtol=1e-11)


@pytest.mark.parametrize("d", [2, 3])
def test_first_piola_and_its_derivative_match_closed_forms(d):
    """grad psi = 2 mu (F - R) + lambda (J - 1) cof F, and its jvp (the second derivative along dF)
    against central differences of that closed form, for random F with det > 0 and < 0."""
    rng = np.random.default_rng(30 + d)
    F = np.concatenate([random_F(rng, 4, d, inverted) for inverted in (False, True)])
    P = fixed_corotated_reference(F)[1]
    np.testing.assert_allclose(piola(F), P, rtol=1e-10, atol=1e-8 * MU)
    dF, h = rng.normal(size=F.shape), 1e-6
    dP = (fixed_corotated_reference(F + h * dF)[1] - fixed_corotated_reference(F - h * dF)[1]) / (2 * h)
    np.testing.assert_allclose(piola_jvp(F, dF), dP, rtol=1e-6, atol=1e-6 * MU)


def rotated_diagonals(diagonals: list[list[float]], seed: int) -> np.ndarray:
    """The 4 matrices F = diag(s) and Q1 F Q2 for random proper rotations Q1, Q2: a batch of 8."""
    F = np.stack([np.diag(np.asarray(s, float)) for s in diagonals])
    rng, d = np.random.default_rng(seed), F.shape[-1]
    return np.concatenate([F, random_rotations(rng, len(F), d) @ F @ random_rotations(rng, len(F), d)])


def degenerate_F(d: int) -> np.ndarray:
    """F = I, repeated singular values (2, 2, 1), det F = 0 (1, 1, 0), inverted with a repeated pair
    (2, 2, -1), and their rotations: R is unique."""
    diagonals = [[1, 1, 1], [2, 2, 1], [1, 1, 0], [2, 2, -1]] if d == 3 else [[1, 1], [2, 2], [1, 0], [2, -1]]
    return rotated_diagonals(diagonals, 40 + d)


@pytest.mark.parametrize("d", [2, 3])
def test_degenerate_F_give_finite_closed_form_values_and_derivatives(d):
    """At F = I, repeated singular values, det F = 0 and their rotations: psi and P equal the closed
    forms and the second derivative along random dF is finite (no SVD division by sigma_i - sigma_j,
    no solve in det's JVP)."""
    F = degenerate_F(d)
    energy, P = fixed_corotated_reference(F)
    np.testing.assert_allclose(psi(F), energy, rtol=1e-12, atol=1e-9 * MU)
    np.testing.assert_allclose(piola(F), P, rtol=1e-10, atol=1e-9 * MU)
    assert np.all(np.isfinite(piola_jvp(F, np.random.default_rng(d).normal(size=F.shape))))


@pytest.mark.parametrize("d", [2, 3])
def test_non_unique_rotations_give_the_closed_form_energy(d):
    """Where the closest rotation is not unique (inverted with sigma_2 = |sigma_3|: diag(1, 1, -1),
    -I, diag(2, 1, -1); rank 1) psi still equals the closed form, which only needs the singular
    values, and P and its derivative are finite. (A Horn shift too small to separate the bottom
    eigenvalue picks the farthest rotation at -I: psi 55556 instead of 22222.)"""
    diagonals = ([[1, 1, -1], [-1, -1, -1], [2, 1, -1], [1, 0, 0]] if d == 3
                 else [[1, -1], [2, -2], [1, 0], [0, 0]])
    F = rotated_diagonals(diagonals, 70 + d)
    np.testing.assert_allclose(psi(F), fixed_corotated_reference(F)[0], rtol=1e-12, atol=1e-9 * MU)
    assert np.all(np.isfinite(piola(F)))
    assert np.all(np.isfinite(piola_jvp(F, np.random.default_rng(d).normal(size=F.shape))))


@pytest.mark.parametrize("d", [2, 3])
def test_hessian_at_rest_is_the_linear_elasticity_tensor(d):
    """At F = I the second derivative along dF is that of linear elasticity, 2 mu sym dF + lambda tr dF I."""
    F = np.broadcast_to(np.eye(d), (8, d, d))
    dF = np.random.default_rng(60 + d).normal(size=F.shape)
    expected = MU * (dF + np.swapaxes(dF, 1, 2)) + LAM * np.trace(dF, axis1=1, axis2=2)[:, None, None] * F
    np.testing.assert_allclose(piola_jvp(F, dF), expected, rtol=1e-10, atol=1e-9 * MU)


# --- neo-Hookean ---------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
def test_neo_hookean_piola_matches_closed_form(d):
    """P = mu (F - F^-T) + lambda log J F^-T for random F with det F > 0."""
    F = random_F(np.random.default_rng(50 + d), 8, d, inverted=False)
    FinvT = np.swapaxes(np.linalg.inv(F), 1, 2)
    expected = MU * (F - FinvT) + LAM * np.log(np.linalg.det(F))[:, None, None] * FinvT
    np.testing.assert_allclose(neo_hookean_piola(F), expected, rtol=1e-10, atol=1e-10 * MU)


# --- every material: stress-free at rest, Kirchhoff stress tau = P F^T, fluid_wc's tau -------------

MATERIALS = {name: material() for name, material in REGISTERED.items()}  # every registered one
MODERATE = MaterialParams(jnp.asarray(1000.0), jnp.asarray(0.3), jnp.asarray(400.0))


@pytest.mark.parametrize("name", MATERIALS)
@pytest.mark.parametrize("d", [2, 3])
def test_stress_free_at_rest_with_finite_derivatives(name, d):
    """At F = I, J = 1 (and at repeated singular values) stress vanishes and its derivatives are
    finite: no SVD division by sigma_i - sigma_j."""
    m = MATERIALS[name]
    eye = jnp.eye(d)
    np.testing.assert_allclose(jax.jit(m.kirchhoff_stress)(eye, 1.0, MODERATE), 0, atol=1e-12)

    @jax.jit  # one compile (op by op, the 3D polar iteration took some 50 s)
    def derivatives(F):
        return (jax.jacfwd(lambda F: m.kirchhoff_stress(F, 1.0, MODERATE))(F),
                jax.grad(lambda F: m.energy_density(F, 1.0, MODERATE))(F))

    for F in (eye, jnp.diag(jnp.array([1.2, 1.2, 0.9][:d]))):
        dtau, dpsi = derivatives(F)
        assert np.all(np.isfinite(dtau)) and np.all(np.isfinite(dpsi))


@pytest.mark.parametrize("d", [2, 3])
def test_first_piola_matches_closed_forms(d):
    """dψ/dF and τ = P F^T of the corotated and neo-Hookean materials against their closed forms (each
    side jitted: op by op the 3D case compiled some 120 single-op programs)."""
    F = jnp.eye(d) + 0.2 * jax.random.normal(jax.random.key(7), (d, d))
    mu, lam = lame_parameters(MODERATE.youngs_modulus, MODERATE.poisson_ratio)

    @jax.jit
    def closed_forms(F):
        J, FinvT = jnp.linalg.det(F), jnp.linalg.inv(F).T
        return (2 * mu * (F - polar_rotation(F)) + lam * (J - 1) * J * FinvT,
                mu * (F - FinvT) + lam * jnp.log(J) * FinvT)

    for material, P in zip((FixedCorotated(), NeoHookean()), closed_forms(F), strict=True):
        dpsi = jax.jit(jax.grad(material.energy_density))(F, 1.0, MODERATE)
        np.testing.assert_allclose(dpsi, P, rtol=1e-10)
        np.testing.assert_allclose(jax.jit(material.kirchhoff_stress)(F, 1.0, MODERATE), P @ F.T, rtol=1e-10)
    tau = jax.jit(WeaklyCompressibleFluid().kirchhoff_stress)(F, 0.9, MODERATE)
    np.testing.assert_allclose(tau, 400.0 * (0.9 - 1) * np.eye(d), rtol=1e-12)
