"""The interface every transfer scheme implements, and the stencil scatter/gather they share.

A scheme is a frozen (hashable, static) dataclass holding its kernel. All schemes have the
same two stages (DESIGN.md Sec. 3):

    p2g(particles, grid, params) -> GridState
    g2p(particles, before, after, grid, params) -> Particles

``before`` is the grid right after P2G, ``after`` the grid after the grid update (FLIP needs
both; the others read ``after`` only). P2G scatters every particle x stencil pair at once into
flat node indices, one scalar field at a time (mass, then each momentum component).

A scheme's G2P rule (`TransferScheme.g2p_velocity`) reads the grid only through a `GridSample`:
the interpolated velocity, its change, B_p and the rows of D_p. The collocated grid builds one
from a single stencil; the staggered MAC grid (``jaxapic.mac``) from one stencil per velocity
component, so every scheme runs on both grids with the same code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..grid import Grid, GridState
from ..kernels import QUADRATIC, Kernel, Stencil, stencil
from ..particles import Particles


class SchemeParams(eqx.Module):
    """Traced parameters of the transfers (vmap and grad reach them).

    Attributes:
        flip_ratio: the PIC/FLIP blend a in [0, 1] used by ``pic_flip`` (0 = PIC, 1 = FLIP).
    """

    flip_ratio: Float[Array, ""] | float = 0.97


def scatter_to_nodes(st: Stencil, values: Float[Array, "n s"], grid: Grid) -> Float[Array, "*shape"]:
    """Sum per-(particle, node) scalars into the grid: one flat scatter of n*s values."""
    flat = jnp.zeros(grid.num_nodes, values.dtype)
    flat = flat.at[st.flat.reshape(-1)].add(values.reshape(-1), mode="drop")
    return flat.reshape(grid.shape)


def scatter_vectors_to_nodes(st: Stencil, values: Float[Array, "n s d"], grid: Grid):
    """Sum per-(particle, node) vectors into the grid, (*shape, d): one flat scatter per component."""
    return jnp.stack([scatter_to_nodes(st, values[..., a], grid) for a in range(values.shape[-1])], -1)


def gather_from_nodes(field: Float[Array, "*shape d"], st: Stencil) -> Float[Array, "n s d"]:
    """The node values of a vector field at every stencil node, (n, s, d); 0 outside the grid."""
    d = field.shape[-1]
    return jnp.asarray(field).reshape(-1, d).at[st.flat].get(mode="fill", fill_value=0)


def interpolate(st: Stencil, v_nodes: Float[Array, "n s d"]) -> Float[Array, "n d"]:
    """sum_i w_ip v_i."""
    return jnp.einsum("ps,psa->pa", st.weight, v_nodes)


def affine_moment(st: Stencil, v_nodes: Float[Array, "n s d"]) -> Float[Array, "n d d"]:
    """B_p = sum_i w_ip v_i d_ip^T (Jiang et al. 2015, Eq. 8)."""
    return jnp.einsum("ps,psa,psb->pab", st.weight, v_nodes, st.dpos)


def gradient_of_interpolant(st: Stencil, v_nodes: Float[Array, "n s d"]) -> Float[Array, "n d d"]:
    """sum_i v_i (grad w_ip)^T: the gradient of the interpolated field at x_p (classical MPM)."""
    return jnp.einsum("psa,psb->pab", v_nodes, st.grad)


class GridSample:
    """What G2P reads from the grid at the particles, for velocity components that may each live on
    their own nodes (collocated: one block of d components; MAC: d blocks of one component).

    `blocks` is a list of (stencil, after, before): the stencil of the block's nodes and the node
    values of its k components gathered there, (n, s, k), after and before the grid update
    (`before` may be None where only the updated field is read: it is needed by `change` alone).
    """

    def __init__(self, blocks):
        self.blocks = blocks

    @classmethod
    def collocated(cls, st: Stencil, before: GridState, after: GridState) -> GridSample:
        return cls([(st, gather_from_nodes(after.velocity, st), gather_from_nodes(before.velocity, st))])

    def _rows(self, f, axis):
        return jnp.concatenate([f(st, after, before) for st, after, before in self.blocks], axis=axis)

    def velocity(self) -> Float[Array, "n d"]:
        """sum_i w_ip v~_i, the PIC velocity."""
        return self._rows(lambda st, after, before: interpolate(st, after), -1)

    def change(self) -> Float[Array, "n d"]:
        """sum_i w_ip (v~_i - v_i), FLIP's increment."""
        return self._rows(lambda st, after, before: interpolate(st, after - before), -1)

    def affine_moment(self) -> Float[Array, "n d d"]:
        """B_p, row a = sum_i w_iap v~_ia d_iap^T over component a's nodes."""
        return self._rows(lambda st, after, before: affine_moment(st, after), -2)

    def gradient(self) -> Float[Array, "n d d"]:
        """Row a = sum_i v~_ia (grad w_iap)^T: the gradient of the interpolated field."""
        return self._rows(lambda st, after, before: gradient_of_interpolant(st, after), -2)

    def inertia(self) -> Float[Array, "n d d"]:
        """Row a = the diagonal of D_p over component a's nodes."""
        def rows(st, after, before):
            n, d = st.inertia.shape
            return jnp.broadcast_to(st.inertia[:, None, :], (n, after.shape[-1], d))

        return self._rows(rows, -2)

    def velocity_gradient(self, kernel: Kernel) -> Float[Array, "n d d"]:
        """APIC's C_p = B_p D_p^-1 row by row (quadratic, cubic) or the gradient form (linear)."""
        if kernel.inverse_inertia is None:
            return self.gradient()
        return self.affine_moment() / self.inertia()


def safe_divide(num, den):
    """num / den where den > 0, else 0, with finite gradients everywhere."""
    positive = den > 0
    return jnp.where(positive, num / jnp.where(positive, den, 1), 0)


def p2g_scatter(st: Stencil, mass, v, affine_momentum, grid: Grid, moment_momentum=None) -> GridState:
    """Grid mass and velocity from per-particle mass (n,), velocity (n, d) and affine momenta (n, d, d)
    (each or None): (m v)_i = sum_p w_ip (m_p v_p + Q_p d_ip) + M_p grad w_ip, Q_p the
    `affine_momentum`, M_p the `moment_momentum` (m_p B_p of the linear kernel:
    w_ip D_p^-1 d_ip = grad w_ip per axis). Empty nodes get v = 0."""
    pair_momentum = mass[:, None, None] * v[:, None, :]  # (n, 1, d)
    if affine_momentum is not None:
        pair_momentum = pair_momentum + jnp.einsum("pab,psb->psa", affine_momentum, st.dpos)
    pair_momentum = st.weight[..., None] * pair_momentum
    if moment_momentum is not None:
        pair_momentum = pair_momentum + jnp.einsum("pab,psb->psa", moment_momentum, st.grad)
    node_mass = scatter_to_nodes(st, st.weight * mass[:, None], grid)
    momentum = scatter_vectors_to_nodes(st, pair_momentum, grid)
    return GridState(mass=node_mass, velocity=safe_divide(momentum, node_mass[..., None]))


@dataclass(frozen=True)
class TransferScheme:
    """Base of all transfer schemes.

    Class attributes:
        name: the config name (``scheme.name``).
        affine: what the scheme keeps in ``Particles.C``: "none" (always 0), "rigid" (the skew part,
            an angular velocity) or "full" (the whole affine matrix).
        force_form: how a step applies stress: "gradient" (classical MPM grid force with grad w)
            or "mls" (MLS-MPM, through the affine momentum in P2G).
    """

    kernel: Kernel = QUADRATIC
    name: ClassVar[str] = ""
    affine: ClassVar[str] = "none"
    force_form: ClassVar[str] = "gradient"

    def project_affine(self, C: Float[Array, "n d d"]) -> Float[Array, "n d d"]:
        """The part of C this scheme represents (used on initial states and in P2G)."""
        if self.affine == "none":
            return jnp.zeros_like(C)
        if self.affine == "rigid":
            return 0.5 * (C - jnp.swapaxes(C, -1, -2))
        return C

    def prepare(self, particles: Particles) -> Particles:
        """An initial state in this scheme's representation (C projected, see `project_affine`)."""
        return eqx.tree_at(lambda p: p.C, particles, self.project_affine(particles.C))

    @property
    def carries_moment(self) -> bool:
        """Whether particles carry B_p = C_p D_p between steps (``Particles.B``): the affine schemes
        with the linear kernel, whose D_p depends on the position, so that the next P2G applies
        the B_p whose angular momentum G2P conserved (Jiang et al. 2015, Sec. 5.3)."""
        return self.affine != "none" and self.kernel.inverse_inertia is None

    def with_moment(self, particles: Particles, inertia: Float[Array, "n d d"]) -> Particles:
        """`particles` with ``B`` as this scheme keeps it: where carried, the given B or else
        C_p D_p from `inertia` (row a: the diagonal of D_p over component a's nodes); else None."""
        if not self.carries_moment:
            return particles.replace(B=None)
        if particles.B is not None:
            return particles
        return particles.replace(B=self.project_affine(particles.C) * inertia)

    def stencil(self, particles: Particles, grid: Grid) -> Stencil:
        return stencil(particles.x, grid, self.kernel)

    def p2g(self, particles: Particles, grid: Grid, params: SchemeParams | None = None, *,
            st: Stencil | None = None, extra_affine_momentum=None) -> GridState:
        """Particle-to-grid transfer: node mass and velocity.

        `st` reuses a stencil of ``particles.x``; `extra_affine_momentum` (n, d, d) joins the
        affine momentum m_p C_p (MLS-MPM's stress impulse, see ``physics.forces``)."""
        with jax.named_scope(f"{self.name}_p2g"):
            st = self.stencil(particles, grid) if st is None else st
            affine, moment = self.affine_momenta(particles, extra_affine_momentum)
            return p2g_scatter(st, particles.mass, particles.v, affine, grid, moment)

    def affine_momenta(self, particles: Particles, extra=None):
        """(Q_p, M_p), each (n, d, d) or None: P2G's affine momentum applied as w_ip Q_p d_ip and as
        M_p grad w_ip (`p2g_scatter`). Q_p = m_p C_p (the part this scheme represents) plus `extra`;
        where the particles carry B_p (``carries_moment``), M_p = m_p B_p takes the place of m_p C_p."""
        if self.affine == "none":
            return extra, None
        if self.carries_moment and particles.B is not None:
            return extra, particles.mass[:, None, None] * particles.B
        own = particles.mass[:, None, None] * self.project_affine(particles.C)
        return (own if extra is None else own + extra), None

    def g2p(self, particles: Particles, before: GridState, after: GridState, grid: Grid,
            params: SchemeParams | None = None, *, st: Stencil | None = None) -> Particles:
        """Grid-to-particle transfer: new v and C (positions are advected by the step)."""
        with jax.named_scope(f"{self.name}_g2p"):
            st = self.stencil(particles, grid) if st is None else st
            return self.g2p_sample(particles, GridSample.collocated(st, before, after), params)

    def g2p_sample(self, particles: Particles, sample: GridSample, params: SchemeParams | None = None):
        """`particles` with the v and C of `g2p_velocity` and, where carried, B_p = C_p D_p with the
        D_p of this fit (``sample.inertia()``). B is updated only where `particles` already carry
        it (`with_moment`, `step.initial_state`), so G2P keeps the pytree structure of its input
        (lax.scan carries); without it P2G falls back to m_p C_p at the current positions."""
        v, C = self.g2p_velocity(particles, sample, params or SchemeParams())
        carried = self.carries_moment and particles.B is not None
        return particles.replace(v=v, C=C, B=C * sample.inertia() if carried else None)

    def g2p_velocity(self, particles: Particles, sample: GridSample, params: SchemeParams):
        """New particle velocity (n, d) and affine matrix (n, d, d) from the grid `sample`; each
        scheme defines it."""
        raise NotImplementedError
