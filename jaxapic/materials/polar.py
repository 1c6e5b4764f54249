"""The closest proper rotation R to a deformation gradient F (the polar decomposition F = R S), finite
with finite derivatives everywhere, for the corotated energy densities.

In 2D by a closed form; in 3D as the top eigenvector of Horn's 4x4 quaternion matrix (Horn 1987)
with a custom JVP, not an SVD, so values and derivatives stay finite at F = I, at repeated singular
values (where SVD derivatives divide by sigma_i - sigma_j) and at det F = 0; det R = +1 also for
inverted F, det F < 0 (Irving et al. 2004).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..rotation import axial, entries, skew

ROTATION_SQUARINGS = 14  # power 2^14 of the shifted Horn matrix; see closest_rotation_3d


def _horn_matrix(F: Float[Array, "3 3"]) -> Float[Array, "4 4"]:
    """The symmetric K with q^T K q = tr(R(q)^T F) for quaternions q = (w, x, y, z) (Horn 1987)."""
    (a, b, c), (d, e, f), (g, h, i) = F
    return jnp.stack([jnp.stack([a + e + i, h - f, c - g, d - b]),
                      jnp.stack([h - f, a - e - i, b + d, c + g]),
                      jnp.stack([c - g, b + d, e - a - i, f + h]),
                      jnp.stack([d - b, c + g, f + h, i - a - e])])


def _quaternion_rotation(q: Float[Array, "4"]) -> Float[Array, "3 3"]:
    """The rotation of the unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q
    return jnp.stack([jnp.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)]),
                      jnp.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)]),
                      jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])])


@jax.custom_jvp
def closest_rotation_3d(F: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """The proper rotation R maximising tr(R^T F) (F = U S V^T with the smallest singular value's
    sign flipped when det F < 0, R = U V^T, det U = det V = +1; Irving et al. 2004).

    Branch-free (Horn 1987): R = R(q) for the top eigenvector q of the 4x4 Horn matrix K(F), whose
    eigenvalues are sigma_1 + sigma_2 + sigma_3, sigma_1 - sigma_2 - sigma_3, ... over the signed
    singular values. With F scaled to |F| = 1, B = K + I has the top eigenvalue largest in
    magnitude (the shift 1 exceeds |sigma_3| <= 1 / sqrt(3) by a margin, which keeps the bottom
    eigenvalue away even for F = -I); squaring B `ROTATION_SQUARINGS` times (normalised
    by its trace) leaves B ~ q q^T, and its column of largest diagonal gives q. A unit quaternion
    always gives a proper rotation; where the closest one is not unique (inverted, two equal
    smallest |sigma|) it returns one of them. Derivatives: the custom JVP below."""
    norm = jnp.sqrt(jnp.sum(F * F))
    B = _horn_matrix(F / jnp.where(norm > 0, norm, 1)) + jnp.eye(4, dtype=F.dtype)

    def square(_, B):  # B B entry by entry: under vmap, elementwise over particles (XLA's batched
        # dot and broadcast-sum are 20x and 4x slower for 4x4 blocks on CPU)
        rows = [[sum(B[i, k] * B[k, j] for k in range(4)) for j in range(4)] for i in range(4)]
        B = jnp.stack([jnp.stack(row) for row in rows])
        return B / jnp.trace(B)

    B = jax.lax.fori_loop(0, ROTATION_SQUARINGS, square, B)
    q = B[:, jnp.argmax(jnp.diagonal(B))]
    return _quaternion_rotation(q / jnp.linalg.norm(q))


@closest_rotation_3d.defjvp
def _closest_rotation_3d_jvp(primals, tangents):
    """R^T dR = [w]_x with ((tr S) I - S) w = axial(A - A^T), S = R^T F, A = R^T dF: the tangent of
    R^T F = S symmetric, by [w]_x S + S [w]_x = [((tr S) I - S) w]_x. (tr S) I - S is positive
    semidefinite, singular only where R is not unique; there w = 0."""
    (F,), (dF,) = primals, tangents
    R = closest_rotation_3d(F)
    S = R.T @ F
    M = jnp.trace(S) * jnp.eye(3, dtype=F.dtype) - 0.5 * (S + S.T)
    cofactor_M = jnp.stack([jnp.cross(M[1], M[2]), jnp.cross(M[2], M[0]), jnp.cross(M[0], M[1])])
    det_M = jnp.dot(M[0], cofactor_M[0])
    singular = det_M <= jnp.finfo(F.dtype).eps * jnp.trace(M) ** 3
    A = R.T @ dF
    w = cofactor_M.T @ axial(A) / jnp.where(singular, 1, det_M)  # axial(A) = axial part of A - A^T
    return R, R @ skew(jnp.where(singular, 0, w), 3)


def polar_rotation(F: Float[Array, "d d"]) -> Float[Array, "d d"]:
    """The closest proper rotation R to F (det R = +1, F = R S with S symmetric; for det F < 0, S has
    one negative eigenvalue, the smallest in magnitude). Finite, with finite derivatives, at F = I,
    repeated singular values and det F = 0; differentiable wherever R is unique.

    2D: closed form, R = rotation by the angle of (F00 + F11, F10 - F01). 3D: `closest_rotation_3d`."""
    if F.shape[-1] == 2:
        (f00, f01), (f10, f11) = entries(F)
        c, s = f00 + f11, f10 - f01
        degenerate = c * c + s * s == 0  # F = [[a, b], [b, -a]]: any rotation is closest; take I
        norm = jnp.sqrt(jnp.where(degenerate, 1.0, c * c + s * s))
        c, s = jnp.where(degenerate, 1.0, c / norm), jnp.where(degenerate, 0.0, s / norm)
        return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    return closest_rotation_3d(F)
