"""What the elastoplastic materials share: the signed SVD of F, maps of its singular values with
derivatives that stay finite at repeated singular values, and Hencky (log-strain) elasticity.

Hencky elasticity (Klár et al. 2016, *Drucker-Prager Elastoplasticity for Sand Animation*: the
St. Venant-Kirchhoff energy in the log strain), over the singular values sigma_i of F, eps_i = log sigma_i:

    psi(F) = mu sum_i eps_i^2 + lambda/2 (sum_i eps_i)^2
    tau = U diag(tau_i) U^T,  tau_i = 2 mu eps_i + lambda sum_k eps_k       (Kirchhoff, principal form)
    P = U diag(tau_i / sigma_i) V^T                                         (first Piola, tau = P F^T)

The signed SVD F = U diag(sigma) V^T has det U = det V = +1 and sigma_1 >= ... >= |sigma_d|, the
last negative when det F < 0 (Irving et al. 2004): 2D in closed form (the polar rotation of F,
then the symmetric 2x2 eigenproblem), 3D by one-sided Jacobi rotations (`jacobi_svd`: no LAPACK call,
which deadlocks beside a psum over several host devices). Log strains
floor sigma at `SIGMA_FLOOR`, so an inverted or collapsed F gives a finite (strongly compressed)
strain; the return mappings always hand back positive singular values.

**Derivatives (the choice).** A return mapping and the stress are maps of the singular values,
G(F) = U diag(g(sigma)) V^T with g symmetric in its arguments (permuting sigma permutes g). The
SVD's own derivative divides by sigma_i - sigma_j and is NaN at repeated singular values (F = I, a
uniaxial stretch), so `singular_value_map` has a custom JVP that never differentiates the SVD:
with M = U^T dF V (derived from dF = dU S V^T + U dS V^T + U S dV^T with U^T dU, V^T dV skew),

    U^T dG V = diag(J_g diag(M)) + A o (M + M^T)/2 + B o (M - M^T)/2      (A, B off the diagonal)
    A_ij = (g_i - g_j) / (sigma_i - sigma_j),   B_ij = (g_i + g_j) / (sigma_i + sigma_j)

Where sigma_i and sigma_j agree to sqrt(eps) relative, A_ij is its limit dg_i/dsigma_i -
dg_i/dsigma_j (exact for a symmetric g; J_g from ``jax.jacfwd`` of g, a d x d matrix), so nothing
divides by their difference. B's denominator vanishes only where two singular values are zero or
sum to zero (an inverted F with sigma_i = -sigma_j), where G has no derivative at all; it is
bounded below by SIGMA_FLOOR there, so derivatives stay finite, also as det F -> 0 through one
singular value. Parameters of g (E, the friction angle, internal state) enter on the diagonal,
through the same ``jax.jacfwd``. The JVP is linear in the tangents, so reverse mode
(``jax.grad``, what simulation gradients use) comes from its transpose.

In 2D everything is written with F = R S (R the closest rotation) and K = V diag(1, -1) V^T, not
with U and V: S = mean(sigma) I + (sigma_1 - sigma_2)/2 K, G = R (mean(g) I + (g_1 - g_2)/2 K), and
the JVP above with N = R^T dF becomes R X, X = mean(dg) I + (dg_1 - dg_2 - A_12 tr(K N))/2 K +
A_12 (sym N - tr(N)/2 I) + B_12 skew N. At repeated singular values K is round-off (and XLA may
evaluate it differently for each of its uses), but it only ever multiplies a difference that
vanishes there, so U and V can never disagree.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..rotation import matmul
from .base import Material, lame_parameters
from .fixed_corotated import elastic_wave_speed
from .jacobi_svd import jacobi_signed_svd_3d

SIGMA_FLOOR = 1e-6  # log strains read max(sigma, SIGMA_FLOOR); B's denominators are at least this


def _polar_eigen_2d(F: Float[Array, "2 2"]):
    """The 2x2 F as R S: (R (2, 2), sigma (2,), K (2, 2)) with R the closest rotation (as
    ``polar.polar_rotation``), S = V diag(sigma) V^T = (sigma_1 + sigma_2)/2 I + (sigma_1 - sigma_2)/2 K
    its symmetric part, K = V diag(1, -1) V^T = [[cos 2phi, sin 2phi], [sin 2phi, -cos 2phi]] for
    V the rotation by phi. sigma_2 = det F / sigma_1 when sigma_1 > 0 (free of cancellation).

    K is ill-determined where sigma_1 = sigma_2 (and XLA may evaluate its round-off-sized inputs
    afresh, differently, for each use), so maps are built from R and K, in which K always appears
    times a difference that vanishes there, never from U and V separately."""
    a, b, c, d = F[0, 0], F[0, 1], F[1, 0], F[1, 1]
    x, y = a + d, c - b  # R = rotation by the angle of (x, y)
    n2 = x * x + y * y
    degenerate = n2 == 0  # F = [[a, b], [b, -a]]: every rotation is as close; take I
    n = jnp.sqrt(jnp.where(degenerate, 1.0, n2))
    cr, sr = jnp.where(degenerate, 1.0, x / n), jnp.where(degenerate, 0.0, y / n)
    p, r = cr * a + sr * c, cr * d - sr * b  # S = R^T F
    q = 0.5 * ((cr * b + sr * d) + (cr * c - sr * a))
    half = 0.5 * (p - r)
    h = jnp.sqrt(half * half + q * q)
    s1 = 0.5 * (p + r) + h
    s2 = jnp.where(s1 > 0, (a * d - b * c) / jnp.where(s1 > 0, s1, 1.0), 0.5 * (p + r) - h)
    spread = h > 0
    hs = jnp.where(spread, h, 1.0)
    c2, s2phi = jnp.where(spread, half / hs, 1.0), jnp.where(spread, q / hs, 0.0)
    R = jnp.stack([jnp.stack([cr, -sr]), jnp.stack([sr, cr])])
    K = jnp.stack([jnp.stack([c2, s2phi]), jnp.stack([s2phi, -c2])])
    return R, jnp.stack([s1, s2]), K


def signed_svd(F: Float[Array, "d d"]) -> tuple[Float[Array, "d d"], Float[Array, " d"], Float[Array, "d d"]]:
    """(U, sigma, V^T) with F = U diag(sigma) V^T, det U = det V = +1, sigma_1 >= ... >= |sigma_d|
    (sigma_d < 0 iff det F < 0).

    2D: from `_polar_eigen_2d`, V = rotation by phi by the half-angle formulas, U = R V. 3D:
    one-sided Jacobi (`jacobi_svd`), not LAPACK."""
    if F.shape[-1] == 2:
        R, sigma, K = _polar_eigen_2d(F)
        c2, s2 = K[0, 0], K[0, 1]
        big = jnp.sqrt(0.5 * (1 + jnp.abs(c2)))  # the larger of cos phi >= 0 and |sin phi|
        other = 0.5 * s2 / big
        cv = jnp.where(c2 >= 0, big, jnp.abs(other))
        sv = jnp.where(c2 >= 0, other, jnp.where(s2 >= 0, big, -big))
        Vt = jnp.stack([jnp.stack([cv, sv]), jnp.stack([-sv, cv])])
        return matmul(R, Vt.T), sigma, Vt
    return jacobi_signed_svd_3d(F)


def _scale_columns(U: Float[Array, "d d"], g: Float[Array, " d"], Vt: Float[Array, "d d"]):
    """U diag(g) V^T entry by entry."""
    return matmul(U * g[None, :], Vt)


def _combine_2d(R: Float[Array, "2 2"], K: Float[Array, "2 2"], mean, half):
    """R (mean I + half K) entry by entry: U diag(mean + half, mean - half) V^T in 2D."""
    eye = jnp.eye(2, dtype=R.dtype)
    return matmul(R, mean * eye + half * K)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def singular_value_map(g: Callable, F: Float[Array, "d d"], *args):
    """(U diag(g_sigma) V^T, aux) with (g_sigma (d,), aux) = g(sigma, *args) over the signed singular
    values of F (`signed_svd`); `g` a module-level function, symmetric in sigma, `aux` one scalar,
    symmetric in sigma (a return mapping's new internal state). Differentiable in F and `args` with
    finite derivatives at repeated singular values (the module docstring)."""
    if F.shape[-1] == 2:
        R, sigma, K = _polar_eigen_2d(F)
        g_sigma, aux = g(sigma, *args)
        return _combine_2d(R, K, 0.5 * (g_sigma[0] + g_sigma[1]), 0.5 * (g_sigma[0] - g_sigma[1])), aux
    U, sigma, Vt = signed_svd(F)
    g_sigma, aux = g(sigma, *args)
    return _scale_columns(U, g_sigma, Vt), aux


def _g_and_derivatives(g: Callable, sigma, args, dsigma, dargs):
    """(g_sigma, aux), their tangents along (dsigma, dargs), and J_g = d g_sigma / d sigma (d, d):
    one batched forward pass (``jax.jacfwd`` over sigma and every argument)."""
    primals = (sigma, *args)
    jacobians, (g_sigma, aux) = jax.jacfwd(lambda *p: (g(*p), g(*p)), argnums=tuple(range(len(primals))),
                                           has_aux=True)(*primals)
    tangents = (dsigma, *dargs)
    dg_sigma, daux = (sum(jnp.tensordot(J, t, axes=jnp.ndim(t)) for J, t in zip(Js, tangents, strict=True))
                      for Js in jacobians)
    return (g_sigma, aux), (dg_sigma, daux), jacobians[0][0]


def _divided_differences(sigma, g_sigma, Jg):
    """(A, B) (d, d): A_ij = (g_i - g_j) / (sigma_i - sigma_j), its limit dg_i/dsigma_i - dg_i/dsigma_j
    where sigma_i, sigma_j agree to sqrt(eps); B_ij = (g_i + g_j) / (sigma_i + sigma_j), the
    denominator at least SIGMA_FLOOR in magnitude."""
    si, sj = sigma[:, None], sigma[None, :]
    gi, gj = g_sigma[:, None], g_sigma[None, :]
    eps = jnp.finfo(sigma.dtype).eps
    close = jnp.abs(si - sj) <= jnp.sqrt(eps) * (jnp.abs(si) + jnp.abs(sj))
    A = jnp.where(close, jnp.diagonal(Jg)[:, None] - Jg, (gi - gj) / jnp.where(close, 1.0, si - sj))
    total = si + sj
    B = (gi + gj) / jnp.where(jnp.abs(total) >= SIGMA_FLOOR, total, SIGMA_FLOOR)
    return A, B


@singular_value_map.defjvp
def _singular_value_map_jvp(g, primals, tangents):
    F, *args = primals
    dF, *dargs = tangents
    if F.shape[-1] == 2:
        # the 3D formula with U = R V, M = V^T N V, N = R^T dF, written with K: skew(M) = skew(N),
        # V offdiag(sym M) V^T = sym N - tr(N)/2 I - tr(K N)/2 K, V diag(x) V^T = mean(x) I + (x_1 - x_2)/2 K
        R, sigma, K = _polar_eigen_2d(F)
        N = matmul(R.T, dF)
        trace_N, trace_KN = N[0, 0] + N[1, 1], jnp.sum(K * N)
        dsigma = 0.5 * jnp.stack([trace_N + trace_KN, trace_N - trace_KN])
        (g_sigma, aux), (dg, daux), Jg = _g_and_derivatives(g, sigma, args, dsigma, dargs)
        A, B = _divided_differences(sigma, g_sigma, Jg)
        a, b = A[0, 1], B[0, 1]
        eye = jnp.eye(2, dtype=F.dtype)
        X = (0.5 * (dg[0] + dg[1]) * eye + 0.5 * (dg[0] - dg[1] - a * trace_KN) * K
             + a * (0.5 * (N + N.T) - 0.5 * trace_N * eye) + b * 0.5 * (N - N.T))
        G = _combine_2d(R, K, 0.5 * (g_sigma[0] + g_sigma[1]), 0.5 * (g_sigma[0] - g_sigma[1]))
        return (G, aux), (matmul(R, X), daux)
    U, sigma, Vt = signed_svd(F)
    M = U.T @ dF @ Vt.T  # dot products here: fewer ops to compile than entry by entry
    (g_sigma, aux), (dg, daux), Jg = _g_and_derivatives(g, sigma, args, jnp.diagonal(M), dargs)
    A, B = _divided_differences(sigma, g_sigma, Jg)
    off = 1.0 - jnp.eye(3, dtype=F.dtype)
    dG = jnp.diag(dg) + off * (A * 0.5 * (M + M.T) + B * 0.5 * (M - M.T))
    return (_scale_columns(U, g_sigma, Vt), aux), (U @ dG @ Vt, daux)


def _identity(sigma: Float[Array, " d"]):
    return sigma, sigma


def singular_values(F: Float[Array, "d d"]) -> Float[Array, " d"]:
    """The signed singular values of F (`signed_svd`), d sigma_i = (U^T dF V)_ii: finite derivatives
    at repeated singular values (a symmetric function of them, such as an energy, is smooth)."""
    return singular_value_map(_identity, F)[1]


def log_strain(sigma: Float[Array, " d"]) -> Float[Array, " d"]:
    """The principal Hencky strains log max(sigma_i, SIGMA_FLOOR)."""
    return jnp.log(jnp.maximum(sigma, SIGMA_FLOOR))


def deviator(eps: Float[Array, " d"]) -> tuple[Float[Array, " d"], Float[Array, ""]]:
    """(eps - tr(eps)/d, |eps - tr(eps)/d|) with the norm's derivative finite (0) where it vanishes."""
    dev = eps - jnp.mean(eps)
    square = jnp.sum(dev * dev)
    positive = square > 0
    return dev, jnp.where(positive, jnp.sqrt(jnp.where(positive, square, 1.0)), 0.0)


def _hencky_piola(sigma: Float[Array, " d"], mu: Float[ArrayLike, ""], lam: Float[ArrayLike, ""]):
    """Principal first Piola stresses tau_i / sigma_i of Hencky elasticity (aux: tr eps)."""
    eps = log_strain(sigma)
    tau = 2 * mu * eps + lam * jnp.sum(eps)
    return tau / jnp.maximum(sigma, SIGMA_FLOOR), jnp.sum(eps)


@jax.jit
def hencky_energy_density(F: Float[Array, "d d"], params) -> Float[Array, ""]:
    """psi = mu |log sigma|^2 + lambda/2 (tr log sigma)^2 per unit initial volume, from E and nu."""
    mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
    eps = log_strain(singular_values(F))
    return mu * jnp.sum(eps * eps) + 0.5 * lam * jnp.sum(eps) ** 2


@jax.jit
def hencky_kirchhoff_stress(F: Float[Array, "d d"], params) -> Float[Array, "d d"]:
    """tau = P F^T = U diag(2 mu eps_i + lambda tr eps) U^T (`singular_value_map` of the principal
    first Piola stresses, so its derivatives stay finite at repeated singular values)."""
    mu, lam = lame_parameters(params.youngs_modulus, params.poisson_ratio)
    dtype = F.dtype
    P, _ = singular_value_map(_hencky_piola, F, jnp.asarray(mu, dtype), jnp.asarray(lam, dtype))
    return matmul(P, F.T)


@dataclass(frozen=True)
class HenckyElastoplastic(Material):
    """What the Hencky plastic materials share (abstract: each adds its return mapping, internal
    state and constants): the Hencky energy and Kirchhoff stress of the elastic part F_E, and the
    elastic P-wave speed."""

    kind = "elastoplastic"

    def energy_density(self, F, J, params, internal=None):
        return hencky_energy_density(F, params)

    def kirchhoff_stress(self, F, J, params, internal=None):
        return hencky_kirchhoff_stress(F, params)

    def wave_speed(self, params, density):
        return elastic_wave_speed(params, density)
