"""Cross products, angular velocities and determinants in 2D and 3D: the one place the code branches
on d.

In 2D an angular quantity is a scalar (the z component); in 3D a 3-vector. With the matrix
convention B = sum_i w_ip v_i d_ip^T used throughout (B[a, b] = v_a d_b),
``axial(B) = sum_i w_ip d_ip x v_i``: 2D ``B[1, 0] - B[0, 1]``, 3D ``eps_kab B[b, a]``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def cross(a: Float[Array, "... d"], b: Float[Array, "... d"]) -> Float[Array, "..."]:
    """a x b: a scalar per pair in 2D, shape (...,); a vector in 3D, shape (..., 3)."""
    if a.shape[-1] == 2:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return jnp.cross(a, b)


def axial(M: Float[Array, "... d d"]) -> Float[Array, "..."]:
    """The angular part eps:M^T of a matrix M: axial(v d^T) = d x v. 2D (...,), 3D (..., 3)."""
    if M.shape[-1] == 2:
        return M[..., 1, 0] - M[..., 0, 1]
    return jnp.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]],
        axis=-1,
    )


def skew(omega: Float[Array, "..."], ndim: int) -> Float[Array, "... d d"]:
    """The matrix [omega]_x with [omega]_x r = omega x r (2D: omega is a scalar per particle)."""
    z = jnp.zeros_like(omega[..., 0] if ndim == 3 else omega)
    if ndim == 2:
        return jnp.stack([jnp.stack([z, -omega], -1), jnp.stack([omega, z], -1)], -2)
    wx, wy, wz = omega[..., 0], omega[..., 1], omega[..., 2]
    return jnp.stack(
        [jnp.stack([z, -wz, wy], -1), jnp.stack([wz, z, -wx], -1), jnp.stack([-wy, wx, z], -1)], -2
    )


def rotational_inertia(inertia: Float[Array, "... d d"]) -> Float[Array, "..."]:
    """K, the normal matrix of the least-squares fit of a rotation omega x d to the velocity
    components, from ``inertia[..., a, c]`` = D_cc of component a's nodes (rows all equal on a
    collocated grid, where K = tr(D) I - D). K is diagonal: 2D returns K_zz (...,), 3D the diagonal
    (..., 3), K_b = sum over a != b of D_cc of component a, c the third axis."""
    if inertia.shape[-1] == 2:
        return inertia[..., 0, 1] + inertia[..., 1, 0]
    D = inertia
    return jnp.stack([D[..., 1, 2] + D[..., 2, 1], D[..., 0, 2] + D[..., 2, 0],
                      D[..., 0, 1] + D[..., 1, 0]], -1)


def determinant(M: Float[Array, "... d d"]) -> Float[Array, "..."]:
    """det M by cofactor expansion (2D ad - bc, 3D the triple product of the rows): polynomial, so
    its derivatives stay finite where M is singular (unlike the LU solve of jnp.linalg.det's)."""
    if M.shape[-1] == 2:
        return M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    return jnp.sum(M[..., 0, :] * jnp.cross(M[..., 1, :], M[..., 2, :]), axis=-1)
