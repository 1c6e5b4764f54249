"""The staggered MAC grid (Harlow & Welch 1965) and the particle transfers onto its faces.

The cells are the squares (cubes) between the nodes of a `Grid`: ``grid.shape - 1`` cells per
axis covering the same box, pressure at cell centres, velocity component a on the faces normal to
axis a. Each component's faces form a regular grid of their own (`MACGrid.face_grid`), so the
stencils, scatters and gathers of the collocated grid carry over unchanged: P2G scatters m_p and
m_p (v_pa + c_pa . d_iap) to component a's faces with its own stencil, and G2P hands every
scheme a `GridSample` with one block per component (Jiang et al. 2015, Sec. 6: c_pa =
sum_i grad w_iap v~_ia for the multilinear kernel, B_p D_p^-1 row by row for quadratic and cubic,
the smooth-kernel MAC APIC of Ding, Shinar & Schroeder 2020). With the multilinear kernel the
particles carry row a of B_p = C_p D_p from component a's fit and P2G applies it as
b_pa . grad w_iap, as on the collocated grid (``Particles.B``).
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .grid import Grid, GridRows
from .kernels import Kernel, Stencil, inertia_diagonal, inside_bounds, stencil_rows
from .particles import Particles, from_rows, to_rows
from .schemes.base import (
    GridSample,
    SchemeParams,
    TransferScheme,
    p2g_scatter,
)


@dataclass(frozen=True)
class MACGrid:
    """The MAC cells between the nodes of `grid` (static, hashable).

    Attributes:
        grid: the node grid; cell (i, j[, k]) spans nodes i..i+1 along each axis.
    """

    grid: Grid

    @property
    def ndim(self) -> int:
        return self.grid.ndim

    @property
    def dx(self) -> float:
        return self.grid.dx

    @property
    def cells(self) -> tuple[int, ...]:
        """Cells per axis, ``grid.shape - 1``."""
        return tuple(n - 1 for n in self.grid.shape)

    def face_grid(self, axis: int) -> Grid:
        """The faces normal to `axis` as a grid: nodes along `axis`, cell centres across it."""
        shape = tuple(n if a == axis else n - 1 for a, n in enumerate(self.grid.shape))
        origin = tuple(o if a == axis else o + 0.5 * self.dx for a, o in enumerate(self.grid.origin))
        return Grid(shape, self.dx, origin)

    @property
    def face_grids(self) -> tuple[Grid, ...]:
        return tuple(self.face_grid(a) for a in range(self.ndim))

    def stencils_rows(self, x: Float[Array, "d n"], kernel: Kernel) -> tuple[Stencil, ...]:
        """One stencil per velocity component, on that component's faces, of positions given
        component-major, (d, n)."""
        return tuple(stencil_rows(x, g, kernel) for g in self.face_grids)

    def inertia_rows(self, x: Float[Array, "n d"], kernel: Kernel) -> Float[Array, "n d d"]:
        """D_p per velocity component: row a is the diagonal of D_p on component a's faces."""
        return jnp.stack([inertia_diagonal(x, g, kernel) for g in self.face_grids], axis=-2)

    def inside_bounds(self, kernel: Kernel) -> tuple[np.ndarray, np.ndarray]:
        """[lo, hi) per axis of the positions whose stencils fit inside every face grid."""
        bounds = [inside_bounds(g, kernel) for g in self.face_grids]
        return np.max([b[0] for b in bounds], axis=0), np.min([b[1] for b in bounds], axis=0)


class FaceState(eqx.Module):
    """Fields on the MAC faces, one entry per velocity component a.

    Attributes:
        mass: face masses m_ia, each of its face grid's shape (mass units).
        velocity: face velocities u_ia, same shapes (length/time); 0 where the mass is 0.
    """

    mass: tuple
    velocity: tuple

    def kinetic_energy(self, open_faces: tuple | None = None) -> Float[Array, ""]:
        """sum_a sum_i 1/2 m_ia u_ia^2 (``GridRows.kinetic_energy`` of each component), over
        the faces where `open_faces` (static bool masks, one per face grid: ``fluid.open_faces``)
        is set when given: the ghost values reflected into the wall layer are not the liquid's."""
        masks = (True,) * len(self.mass) if open_faces is None else open_faces
        return sum(GridRows(jnp.where(is_open, m, 0), u[None]).kinetic_energy()
                   for m, u, is_open in zip(self.mass, self.velocity, masks, strict=True))


def p2g(scheme: TransferScheme, particles: Particles, mac: MACGrid) -> FaceState:
    """Particle-to-face transfer of particles in the public layout (`p2g_rows`)."""
    rows = to_rows(particles)
    return p2g_rows(scheme, rows, mac, mac.stencils_rows(rows.x, scheme.kernel))


def p2g_rows(scheme: TransferScheme, particles: Particles, mac: MACGrid,
             stencils: tuple[Stencil, ...]) -> FaceState:
    """Particle-to-face transfer of particles in the `to_rows` layout: per component a,
    (m u)_ia = sum_p w_iap (m_p v_pa + (Q_p d_iap)_a) + (M_p grad w_iap)_a with the scheme's affine
    momenta (``TransferScheme.affine_momenta``), plus its ``mode_momentum`` on a's faces."""
    with jax.named_scope(f"{scheme.name}_mac_p2g"):
        affine, moment = scheme.affine_momenta(particles)
        row = lambda Q, a: None if Q is None else Q[a:a + 1]  # noqa: E731
        faces = [
            p2g_scatter(st, particles.mass, particles.v[a:a + 1], row(affine, a), g, row(moment, a),
                        mode_momentum=scheme.mode_momentum(particles, st, slice(a, a + 1)))
            for a, (st, g) in enumerate(zip(stencils, mac.face_grids, strict=True))
        ]
        return FaceState(tuple(f.mass for f in faces), tuple(f.velocity[0] for f in faces))


def face_sample(stencils: tuple[Stencil, ...], before: FaceState, after: FaceState,
                mac: MACGrid | None = None) -> GridSample:
    """The `GridSample` of the face velocities: one block per component (with `mac`, each block's
    face grid and P2G masses, for `GridSample.project`)."""
    nodes = None if mac is None else list(zip(mac.face_grids, before.mass, strict=True))
    return GridSample([(st, u[None], u0[None])
                       for st, u, u0 in zip(stencils, after.velocity, before.velocity, strict=True)], nodes)


def g2p(scheme: TransferScheme, particles: Particles, before: FaceState, after: FaceState, mac: MACGrid,
        params: SchemeParams | None = None) -> Particles:
    """Face-to-particle transfer with the scheme's own G2P rule, public layout (`g2p_rows`)."""
    rows = to_rows(particles)
    stencils = mac.stencils_rows(rows.x, scheme.kernel)
    return from_rows(g2p_rows(scheme, rows, before, after, mac, params, stencils))


def g2p_rows(scheme: TransferScheme, particles: Particles, before: FaceState, after: FaceState,
             mac: MACGrid, params: SchemeParams | None, stencils: tuple[Stencil, ...]) -> Particles:
    """Face-to-particle transfer of particles in the `to_rows` layout: new v (d, n) and C (d, d, n)
    (and B, ``TransferScheme.g2p_sample``)."""
    with jax.named_scope(f"{scheme.name}_mac_g2p"):
        return scheme.g2p_sample(particles, face_sample(stencils, before, after, mac), params)


def interpolate_velocity(velocity: tuple, x: Float[Array, "n d"], mac: MACGrid, kernel: Kernel):
    """The face velocity field at positions x, (n, d): component a interpolated from its faces."""
    stencils = mac.stencils_rows(x.T, kernel)
    return GridSample([(st, u[None], None)
                       for st, u in zip(stencils, velocity, strict=True)]).velocity().T
