"""Small-matrix algebra of the particles in 2D and 3D: cross products, angular velocities,
determinants and products; the one place the code branches on d.

Components lead: a vector is (d, ...) and a matrix (d, d, ...), any batch axes (particles) after
them, so one particle's (d,) / (d, d) and the component-major rows of the step, (d, n) /
(d, d, n), go through the same code as elementwise arithmetic on contiguous rows.

In 2D an angular quantity is a scalar (the z component); in 3D a 3-vector. With the matrix
convention B = sum_i w_ip v_i d_ip^T used throughout (B[a, b] = v_a d_b),
``axial(B) = sum_i w_ip d_ip x v_i``: 2D ``B[1, 0] - B[0, 1]``, 3D ``eps_kab B[b, a]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def components(a: Float[Array, "d ..."], axis: int = 0) -> tuple[Array, ...]:
    """a[0], a[1], ... along `axis` (the leading one by default), through ``lax.unstack``. The same
    slices in the forward pass; in reverse mode its transpose is one stack, where that of each
    a[i] (or of iterating over a) is a pad to a's whole shape, which XLA then adds up one pad at a
    time. Every row the step takes apart goes through here (docs/performance.md: the mpm88 gradient
    took 0.59x the time)."""
    return jax.lax.unstack(a, axis % a.ndim)


def entries(M: Float[Array, "d k ..."]) -> tuple[tuple[Array, ...], ...]:
    """M[i, j] of a component-major matrix as a tuple of rows, each a tuple (`components`)."""
    return tuple(components(row) for row in components(M))


def cross(a: Float[Array, "d ..."], b: Float[Array, "d ..."]) -> Float[Array, "..."]:
    """a x b: a scalar per pair in 2D, shape (...,); a vector in 3D, shape (3, ...)."""
    a, b = components(a), components(b)
    if len(a) == 2:
        return a[0] * b[1] - a[1] * b[0]
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def axial(M: Float[Array, "d d ..."]) -> Float[Array, "..."]:
    """The angular part eps:M^T of a matrix M: axial(v d^T) = d x v. 2D (...,), 3D (3, ...)."""
    M = entries(M)
    if len(M) == 2:
        return M[1][0] - M[0][1]
    return jnp.stack([M[2][1] - M[1][2], M[0][2] - M[2][0], M[1][0] - M[0][1]])


def skew(omega: Float[Array, "..."], ndim: int) -> Float[Array, "d d ..."]:
    """The matrix [omega]_x with [omega]_x r = omega x r (2D: omega is a scalar per particle)."""
    omega = jnp.asarray(omega)
    if ndim == 2:
        z = jnp.zeros_like(omega)
        return jnp.stack([jnp.stack([z, -omega]), jnp.stack([omega, z])])
    wx, wy, wz = components(omega)
    z = jnp.zeros_like(wx)
    return jnp.stack([jnp.stack([z, -wz, wy]), jnp.stack([wz, z, -wx]), jnp.stack([-wy, wx, z])])


def rotational_inertia(inertia: Float[Array, "d d ..."]) -> Float[Array, "..."]:
    """K, the normal matrix of the least-squares fit of a rotation omega x d to the velocity
    components, from ``inertia[a, c]`` = D_cc of component a's nodes (rows all equal on a
    collocated grid, where K = tr(D) I - D). K is diagonal: 2D returns K_zz (...,), 3D the diagonal
    (3, ...), K_b = sum over a != b of D_cc of component a, c the third axis."""
    D = entries(inertia)
    if len(D) == 2:
        return D[0][1] + D[1][0]
    return jnp.stack([D[1][2] + D[2][1], D[0][2] + D[2][0], D[0][1] + D[1][0]])


def determinant(M: Float[Array, "d d ..."]) -> Float[Array, "..."]:
    """det M by cofactor expansion (2D ad - bc, 3D the triple product of the rows): polynomial, so
    its derivatives stay finite where M is singular (unlike the LU solve of jnp.linalg.det's)."""
    rows = components(M)
    M = tuple(components(row) for row in rows)
    if len(M) == 2:
        return M[0][0] * M[1][1] - M[0][1] * M[1][0]
    cofactors = components(cross(rows[1], rows[2]))
    return sum(M[0][a] * cofactors[a] for a in range(3))


def trace(M: Float[Array, "d d ..."]) -> Float[Array, "..."]:
    """tr M."""
    M = entries(M)
    return sum(M[a][a] for a in range(len(M)))


def matmul(A: Float[Array, "d k ..."], B: Float[Array, "k e ..."]) -> Float[Array, "d e ..."]:
    """A @ B entry by entry, elementwise over any batch axes: XLA:CPU fuses it into one loop (its
    batched dot for 2x2 / 3x3 blocks is many times slower)."""
    A, B = entries(A), entries(B)
    return jnp.stack([jnp.stack([sum(A[i][m] * B[m][j] for m in range(len(B))) for j in range(len(B[0]))])
                      for i in range(len(A))])
