"""The SVD of a 3x3 matrix by one-sided Jacobi rotations (Hestenes 1958), in plain jnp arithmetic.

``jnp.linalg.svd`` on CPU is a LAPACK custom call. With particles over several host devices, a
step whose loop holds both that call and the grid's ``psum`` deadlocks in jaxlib 0.10.2 (from
about 4000 particles per device on 2 cores; `tests/test_plasticity.py` checks that the 3D
elastoplastic step lowers to no LAPACK call, `tests/test_materials.py` this SVD against numpy's).
This version is elementwise over any batch (``vmap``) and XLA fuses it like the rest of the step.

One-sided Jacobi: the columns a_p of A = F V are made orthogonal by plane rotations of column
pairs (p, q), each chosen so that a_p . a_q = 0 afterwards: with alpha = |a_p|^2, beta = |a_q|^2,
gamma = a_p . a_q, zeta = (beta - alpha) / (2 gamma), t = sign(zeta) / (|zeta| + sqrt(1 + zeta^2)),
c = 1 / sqrt(1 + t^2), s = c t (Hestenes 1958, *J. SIAM* 6; Demmel & Veselić 1992). V collects
the rotations; at convergence sigma_i = |a_i| and U's columns are a_i / sigma_i. For 3x3 the
cyclic sweeps converge quadratically: `SWEEPS` sweeps leave |a_p . a_q| at round-off of
|a_p| |a_q| for every F tested (random, repeated and zero singular values).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..rotation import cross, determinant, matmul

SWEEPS = 6
_PAIRS = ((0, 1), (0, 2), (1, 2))


def _dot(a, b):
    """a . b of two 3-vectors, entry by entry (under vmap XLA:CPU fuses it; a batched dot is slower)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _rotate(A: list, V: list, p: int, q: int) -> tuple[list, list]:
    """Columns p and q of A (list of 3 column vectors) and V rotated so that a_p . a_q = 0."""
    alpha, beta, gamma = _dot(A[p], A[p]), _dot(A[q], A[q]), _dot(A[p], A[q])
    # already orthogonal to round-off: no rotation (also keeps zeta finite)
    skip = jnp.abs(gamma) <= jnp.finfo(gamma.dtype).eps * jnp.sqrt(alpha * beta)
    zeta = (beta - alpha) / (2 * jnp.where(skip, 1.0, gamma))
    t = jnp.where(zeta >= 0, 1.0, -1.0) / (jnp.abs(zeta) + jnp.sqrt(1 + zeta * zeta))
    c = jnp.where(skip, 1.0, 1 / jnp.sqrt(1 + t * t))
    s = jnp.where(skip, 0.0, c * t)
    A, V = list(A), list(V)
    A[p], A[q] = c * A[p] - s * A[q], s * A[p] + c * A[q]
    V[p], V[q] = c * V[p] - s * V[q], s * V[p] + c * V[q]
    return A, V


def _unit_or_orthogonal(a: Float[Array, "3"], norm, u: Float[Array, "3"] | None):
    """a / norm, or where norm is round-off (a rank-deficient F) a unit vector orthogonal to u (or
    e_x when there is no u)."""
    tiny = norm <= jnp.finfo(a.dtype).tiny ** 0.5
    if u is None:
        fallback = jnp.eye(3, dtype=a.dtype)[0]
    else:  # u x e_k for the axis e_k least aligned with u
        e = jnp.eye(3, dtype=a.dtype)[jnp.argmin(jnp.abs(u))]
        w = cross(u, e)
        fallback = w / jnp.sqrt(_dot(w, w))
    return jnp.where(tiny, fallback, a / jnp.where(tiny, 1.0, norm))


def jacobi_signed_svd_3d(F: Float[Array, "3 3"]):
    """(U, sigma, V^T), F = U diag(sigma) V^T, det U = det V = +1, sigma_1 >= sigma_2 >= |sigma_3|,
    sigma_3 < 0 iff det F < 0 (the signed SVD of Irving et al. 2004)."""
    def sweep(_, AV):
        A, V = list(AV[0]), list(AV[1])
        for p, q in _PAIRS:
            A, V = _rotate(A, V, p, q)
        return jnp.stack(A), jnp.stack(V)

    # the columns of A = F V and of V as rows; a loop, not unrolled: XLA's fusion of unrolled sweeps
    # recomputes each sweep's inputs in every use (40x slower at 6 sweeps). V starts as I + 0 F, of
    # F's type under shard_map (its varying axes), as the loop's carry must be
    start = (F.T, jnp.eye(3, dtype=F.dtype) + 0 * F)
    A, V = (list(M) for M in jax.lax.fori_loop(0, SWEEPS, sweep, start))
    norms = [jnp.sqrt(_dot(a, a)) for a in A]
    # sort the columns by decreasing norm (a three-comparator network), swaps carried by V
    for p, q in ((0, 1), (1, 2), (0, 1)):
        swap = norms[p] < norms[q]
        A[p], A[q] = jnp.where(swap, A[q], A[p]), jnp.where(swap, A[p], A[q])
        V[p], V[q] = jnp.where(swap, V[q], V[p]), jnp.where(swap, V[p], V[q])
        norms[p], norms[q] = jnp.where(swap, norms[q], norms[p]), jnp.where(swap, norms[p], norms[q])
    V = jnp.stack(V, axis=1)
    V = V * jnp.where(determinant(V) < 0, jnp.array([1.0, 1.0, -1.0], F.dtype), 1.0)[None, :]  # proper
    u1 = _unit_or_orthogonal(A[0], norms[0], None)
    w = A[1] - _dot(A[1], u1) * u1
    u2 = _unit_or_orthogonal(w, jnp.sqrt(_dot(w, w)), u1)
    u3 = cross(u1, u2)
    # sigma_i = u_i . F v_i: the third carries the sign of det F
    FV = matmul(F, V)
    sigma = jnp.stack([_dot(u, FV[:, i]) for i, u in enumerate((u1, u2, u3))])
    return jnp.stack([u1, u2, u3], axis=1), sigma, V.T
