"""The interface every transfer scheme implements, and the stencil scatter/gather they share.

A scheme is a frozen (hashable, static) dataclass holding its kernel. All schemes have the
same two stages (docs/design.md §3):

    p2g(particles, grid, params) -> GridState
    g2p(particles, before, after, grid, params) -> Particles

``before`` is the grid right after P2G, ``after`` the grid after the grid update (FLIP needs
both; the others read ``after`` only). P2G scatters every particle x stencil pair at once into
flat node indices, one scalar field at a time (mass, then each momentum component).

Those two take and return the public layouts (particle axis first, velocity (*shape, d)); the
step computes in the component-major layout (``particles.to_rows``, ``grid.GridRows``) through
`TransferScheme.p2g_rows` / `g2p_rows`, where every per-particle and per-node quantity is a
contiguous row and all arithmetic is elementwise (Stencil's docstring says why).

A scheme's G2P rule (`TransferScheme.g2p_velocity`) reads the grid only through a `GridSample`:
the interpolated velocity (after and before the update), its change, B_p and the rows of D_p, all
component-major ((d, n), (d, d, n)), and, for schemes that project particle values through the
grid again (XPIC), the node grids and masses (`GridSample.project`). The collocated grid builds
one from a single stencil; the staggered MAC grid (``jaxapic.mac``) from one stencil per velocity
component, so every scheme runs on both grids with the same code.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..grid import Grid, GridRows, GridState
from ..kernels import QUADRATIC, Kernel, Stencil, stencil_rows, sum_over_nodes
from ..parameters import parameter
from ..particles import Particles, from_rows, to_rows
from ..rotation import components, entries


class SchemeParams(eqx.Module):
    """Traced parameters of the transfers (vmap and grad reach them).

    Attributes:
        flip_ratio: the PIC/FLIP blend a in [0, 1] used by ``pic_flip`` (0 = PIC, 1 = FLIP), and
            ``asflip``'s velocity adjustment alpha (0 = APIC).
    """

    # *batch: () for one run, or the leading axes of a batch of runs that jax.vmap maps over
    flip_ratio: Float[Array, "*batch"] | float = parameter(
        0.97, "PIC/FLIP blend a of pic_flip (0 = PIC, 1 = FLIP) and alpha of asflip (0 = APIC, 1 = AFLIP)",
        "scheme", minimum=0.0, maximum=1.0)


def scatter_to_nodes(st: Stencil, values: Float[Array, "s n"], grid: Grid) -> Float[Array, "*shape"]:
    """Sum per-(particle, node) scalars into the grid: one flat scatter of s*n values."""
    flat = jnp.zeros(grid.num_nodes, values.dtype)
    flat = flat.at[st.flat.reshape(-1)].add(values.reshape(-1), mode="drop")
    return flat.reshape(grid.shape)


def scatter_vectors_to_nodes(st: Stencil, values: Float[Array, "k s n"], grid: Grid):
    """Sum per-(particle, node) vectors, component-major (k, s, n), into the grid, component-major
    (k, *shape): one flat scatter of s*n values per component."""
    return jnp.stack([scatter_to_nodes(st, component, grid) for component in components(values)])


# the largest gathered block, k * s * n values in bytes, that `gather_from_nodes` fetches as one
# gather of k-vectors (below: k scalar gathers); about what stays in a core's L2 cache
VECTOR_GATHER_BYTES = 1 << 20


def gather_from_nodes(field: Float[Array, " k *shape"], st: Stencil) -> Float[Array, "k s n"]:
    """The node values of a k-component field (component-major) at every stencil node, (k, s, n);
    0 outside the grid. The field gets one 0 appended at flat index ``num_nodes`` (where `st.flat`
    puts the nodes outside the grid): every index is in bounds, so the gather needs no bounds
    checks (3-4% of a step of every scheme, mpm88 at 8192 particles, measured against
    ``mode="fill"``).

    For k > 1 components and up to `VECTOR_GATHER_BYTES` of gathered values, one gather of k-vectors
    from the field laid out node-major, (num_nodes + 1, k); else (the MAC grid's one-component face
    fields among them) one flat scalar gather per component. The same values
    either way. The vector gather ran the 8192-particle steps up to 15% faster (quadratic asflip;
    the gradients' mpm88 forward loop 0.75x the time) and the larger ones up to 9% slower (262144
    particles 1.05-1.07x, the 3D elastic block 1.04-1.09x): docs/performance.md."""
    k, (s, n) = field.shape[0], st.flat.shape
    if k > 1 and k * s * n * field.dtype.itemsize <= VECTOR_GATHER_BYTES:
        table = jnp.concatenate([field.reshape(k, -1), jnp.zeros((k, 1), field.dtype)], axis=1).T
        return jnp.moveaxis(table.at[st.flat].get(mode="promise_in_bounds"), -1, 0)

    def padded(u):
        return jnp.concatenate([u.reshape(-1), jnp.zeros(1, u.dtype)])

    return jnp.stack([padded(u).at[st.flat].get(mode="promise_in_bounds") for u in components(field)])


def interpolate(st: Stencil, v_nodes: Float[Array, "k s n"]) -> Float[Array, "k n"]:
    """sum_i w_ip v_i."""
    return sum_over_nodes(st.weight * v_nodes, st.support)


def affine_moment(st: Stencil, v_nodes: Float[Array, "k s n"]) -> Float[Array, "k d n"]:
    """B_p = sum_i w_ip v_i d_ip^T (Jiang et al. 2015, Eq. 8)."""
    weighted = st.weight * v_nodes  # (k, s, n)
    return sum_over_nodes(weighted[:, None] * st.dpos[None], st.support)


def gradient_of_interpolant(st: Stencil, v_nodes: Float[Array, "k s n"]) -> Float[Array, "k d n"]:
    """sum_i v_i (grad w_ip)^T: the gradient of the interpolated field at x_p (classical MPM)."""
    return sum_over_nodes(v_nodes[:, None] * st.grad[None], st.support)


def apply_matrix(A: Float[Array, "k d n"], vectors: Float[Array, "d s n"]) -> Float[Array, "k s n"]:
    """(A_p u_ip)_a = sum_b A_pab u_ipb for per-particle matrices A and per-(particle, node) vectors
    u (d_ip or grad w_ip), as elementwise sums over b (no batched small-matrix products)."""
    A, vectors = entries(A), components(vectors)
    return jnp.stack([sum(A[a][b] * vectors[b] for b in range(len(vectors))) for a in range(len(A))])


class GridSample:
    """What G2P reads from the grid at the particles, for velocity components that may each live on
    their own nodes (collocated: one block of d components; MAC: d blocks of one component).
    Everything it returns is component-major: vectors (d, n), matrices (d, d, n).

    `blocks` is a list of (stencil, after, before): the stencil of the block's nodes and its k
    velocity components on those nodes, (k, *shape), after and before the grid update (`before`
    may be None where only the updated field is read). Each field is gathered at the stencil
    nodes on its first use (`gathered`), so G2P gathers `before` only for the schemes that read it
    (`velocity_before`, `change`); `blend` reads a combination of the two through one gather.

    `nodes`, where given, is a list of (grid, node mass) per block: the block's node grid and its
    masses m_i after P2G, (*shape,). With them `project` maps per-particle values through the grid
    and back (the repeated projections of XPIC); `particle_axis` as in `p2g_scatter`.
    """

    def __init__(self, blocks, nodes=None, particle_axis: str | None = None):
        self.blocks = blocks
        self.nodes = nodes
        self.particle_axis = particle_axis
        self._gathered = {}

    @classmethod
    def collocated(cls, st: Stencil, before: GridRows, after: GridRows, grid: Grid | None = None,
                   particle_axis: str | None = None) -> GridSample:
        """The sample of one stencil; with `grid`, `project` works (node masses ``before.mass``)."""
        nodes = None if grid is None else [(grid, before.mass)]
        return cls([(st, after.velocity, before.velocity)], nodes, particle_axis)

    def gathered(self, field: str = "after") -> list:
        """Per block, (stencil, its `field`, "after" or "before" the update, at the stencil nodes,
        (k, s, n)); each field is gathered on its first use only."""
        if field not in self._gathered:
            position = self._given(field)
            self._gathered[field] = [(block[0], gather_from_nodes(block[position], block[0]))
                                     for block in self.blocks]
        return self._gathered[field]

    def _given(self, field: str) -> int:
        """The position of `field` in a block; ValueError if a block holds None there."""
        position = {"after": 1, "before": 2}[field]
        if any(block[position] is None for block in self.blocks):
            raise ValueError(f"GridSample: the grid velocity {field} the update is read, but a block "
                             "holds None for it")
        return position

    @property
    def ndim(self) -> int:
        return self.blocks[0][0].inertia.shape[0]

    def _rows(self, f, field: str = "after"):
        return jnp.concatenate([f(st, values) for st, values in self.gathered(field)], axis=0)

    def velocity(self) -> Float[Array, "d n"]:
        """sum_i w_ip v~_i, the PIC velocity."""
        return self._rows(interpolate)

    def velocity_before(self) -> Float[Array, "d n"]:
        """sum_i w_ip v_i, the grid velocity after P2G (before the update) at the particles."""
        return self._rows(interpolate, "before")

    def change(self) -> Float[Array, "d n"]:
        """sum_i w_ip (v~_i - v_i), FLIP's increment."""
        return jnp.concatenate([interpolate(st, after - before) for (st, after), (_, before)
                                in zip(self.gathered("after"), self.gathered("before"), strict=True)], axis=0)

    def blend(self, ratio) -> Float[Array, "d n"]:
        """sum_i w_ip (v~_i - a v_i) for a blend ratio a, the grid part of the PIC/FLIP blend
        (a (sum_i w_ip (v~_i - v_i)) + (1 - a) sum_i w_ip v~_i), through one gather of the
        combined node field instead of two (FLIP's step went from 1.2-1.3x PIC's to 1.1-1.16x with
        scalar gathers, 0.9-1.0x with the vector gathers: docs/performance.md)."""
        self._given("before")
        return jnp.concatenate([interpolate(st, gather_from_nodes(after - ratio * before, st))
                                for st, after, before in self.blocks], axis=0)

    def affine_moment(self) -> Float[Array, "d d n"]:
        """B_p, row a = sum_i w_iap v~_ia d_iap^T over component a's nodes."""
        return self._rows(affine_moment)

    def gradient(self) -> Float[Array, "d d n"]:
        """Row a = sum_i v~_ia (grad w_iap)^T: the gradient of the interpolated field."""
        return self._rows(gradient_of_interpolant)

    def inertia(self) -> Float[Array, "d d n"]:
        """Row a = the diagonal of D_p over component a's nodes."""
        return jnp.concatenate([jnp.broadcast_to(st.inertia, (len(after), *st.inertia.shape))
                                for st, after, _ in self.blocks], axis=0)

    def project(self, values: Float[Array, "d n"], mass: Float[Array, " n"]) -> Float[Array, "d n"]:
        """P u: per-particle values u (one row per velocity component) through P2G with masses
        `mass` onto each block's nodes, divided by the node masses m_i of P2G, and back,
        (P u)_p = sum_i w_ip (sum_q w_iq m_q u_q) / m_i; 0 from empty nodes. PIC's particle ->
        grid -> particle map (Hammerquist & Nairn 2017: S S^+). Needs `nodes`."""
        if self.nodes is None:
            raise ValueError("GridSample.project needs the node grids and masses (GridSample(nodes=...))")
        rows, start = [], 0
        for (st, after, _), (grid, node_mass) in zip(self.blocks, self.nodes, strict=True):
            u = values[start:start + len(after)]
            start += len(after)
            momentum = scatter_vectors_to_nodes(st, st.weight * (mass * u)[:, None, :], grid)
            if self.particle_axis is not None:
                momentum = jax.lax.psum(momentum, self.particle_axis)
            rows.append(interpolate(st, gather_from_nodes(safe_divide(momentum, node_mass), st)))
        return jnp.concatenate(rows, axis=0)

    def velocity_gradient(self, kernel: Kernel) -> Float[Array, "d d n"]:
        """APIC's C_p = B_p D_p^-1 row by row (quadratic, cubic) or the gradient form (linear)."""
        if kernel.inverse_inertia is None:
            return self.gradient()
        return self.affine_moment() / self.inertia()


def safe_divide(num, den):
    """num / den where den > 0, else 0, with finite gradients everywhere."""
    positive = den > 0
    return jnp.where(positive, num / jnp.where(positive, den, 1), 0)


def p2g_scatter(st: Stencil, mass, v, affine_momentum, grid: Grid, moment_momentum=None,
                particle_axis: str | None = None, mode_momentum=None) -> GridRows:
    """Grid mass and velocity from per-particle mass (n,), velocity (k, n) and affine momenta
    (k, d, n) (each or None): (m v)_i = sum_p w_ip (m_p v_p + Q_p d_ip) + M_p grad w_ip + P_ip, Q_p
    the `affine_momentum`, M_p the `moment_momentum` (m_p B_p of the linear kernel:
    w_ip D_p^-1 d_ip = grad w_ip per axis), P_ip the per-(particle, node) `mode_momentum` (k, s, n)
    (``TransferScheme.mode_momentum``). Empty nodes get v = 0. One flat scatter per field.

    With `particle_axis` (inside ``shard_map`` over the particles) each device scatters its own
    particles into its own copy of the grid and the node mass and momentum are summed over the
    devices (``psum``) before the division."""
    pair_momentum = (mass * v)[:, None, :]  # (k, 1, n)
    if affine_momentum is not None:
        pair_momentum = pair_momentum + apply_matrix(affine_momentum, st.dpos)
    pair_momentum = st.weight * pair_momentum
    if moment_momentum is not None:
        pair_momentum = pair_momentum + apply_matrix(moment_momentum, st.grad)
    if mode_momentum is not None:
        pair_momentum = pair_momentum + mode_momentum
    node_mass = scatter_to_nodes(st, st.weight * mass, grid)
    momentum = scatter_vectors_to_nodes(st, pair_momentum, grid)
    if particle_axis is not None:
        node_mass, momentum = jax.lax.psum((node_mass, momentum), particle_axis)
    return GridRows(mass=node_mass, velocity=safe_divide(momentum, node_mass))


@dataclass(frozen=True)
class TransferScheme(ABC):
    """The interface of every transfer scheme (abstract; each concrete scheme is final).

    A new scheme is one file: a frozen dataclass subclassing this with its `g2p_velocity` (and,
    where it moves particles its own way, `update_positions`), and one line in the registry of
    ``schemes/__init__.py``. Its own traced parameters go in its ``params_type``, in the same file;
    its static options (array shapes, loop counts) are dataclass fields declared with
    ``parameters.static_option`` (each a ``scheme.<name>`` config key of the schemes that have it).

    Class attributes:
        name: the registry name (``scheme.name`` of a config).
        affine: what the scheme keeps in ``Particles.C``: "none" (always 0), "rigid" (the skew part,
            an angular velocity) or "full" (the whole affine matrix).
        force_form: how a step applies stress: "gradient" (classical MPM grid force with grad w)
            or "mls" (MLS-MPM, through the affine momentum in P2G).
        params_type: the pytree of its traced parameters: `SchemeParams`, or a subclass declared in the
            scheme's own file that adds `parameters.parameter` fields (each a ``scheme.<name>``
            config key of this scheme only).
        staggered: whether it also runs on the staggered MAC grid (``dynamics.Incompressible``,
            which carries no stress).
        never_gains_energy: whether a dt = 0 round trip (P2G, then G2P) never increases the kinetic
            energy with its affine part, 1/2 m_p (|v_p|^2 + tr(C_p D_p C_p^T)) (the property tests
            assert it where it is set).
    """

    kernel: Kernel = QUADRATIC
    name: ClassVar[str]
    affine: ClassVar[Literal["none", "rigid", "full"]] = "none"
    force_form: ClassVar[Literal["gradient", "mls"]] = "gradient"
    staggered: ClassVar[bool] = True
    never_gains_energy: ClassVar[bool] = True
    params_type: ClassVar[type[SchemeParams]] = SchemeParams

    def project_affine(self, C: Float[Array, "..."], axes: tuple[int, int] = (0, 1)) -> Float[Array, "..."]:
        """The part of C this scheme represents (used on initial states and in P2G); `axes` are C's
        matrix axes ((0, 1) component-major, (-2, -1) in the public layout)."""
        if self.affine == "none":
            return jnp.zeros_like(C)
        if self.affine == "rigid":
            return 0.5 * (C - jnp.swapaxes(C, *axes))
        return C

    def prepare(self, particles: Particles) -> Particles:
        """An initial state in this scheme's representation (C projected, see `project_affine`) with
        the scheme's `internal_state` entries that `particles` lack."""
        particles = eqx.tree_at(lambda p: p.C, particles, self.project_affine(particles.C, (-2, -1)))
        return particles.with_internal_defaults(
            self.internal_state(particles.num, particles.ndim, particles.x.dtype))

    def internal_state(self, num: int, ndim: int, dtype) -> dict[str, Array]:
        """The scheme's own per-particle state of a new run beyond v, C (and B), {name: (num, ...)},
        kept in ``Particles.internal`` beside a material's (PolyPIC's higher polynomial modes):
        none by default."""
        return {}

    def check_dimension(self, ndim: int) -> None:
        """Raise ValueError if this scheme's options do not fit dimension `ndim` (PolyPIC's mode
        count); every dimension fits by default."""
        del ndim

    def mode_momentum(self, particles: Particles, st: Stencil, rows: slice):
        """The per-(particle, node) momentum P2G adds to the velocity components `rows` (collocated:
        all; MAC: one per face grid) on their stencil `st` beyond w_ip m_p (v_p + C_p d_ip), (k, s, n),
        for particles in the `to_rows` layout; None (nothing) by default, PolyPIC's higher modes."""
        return None

    @property
    def carries_moment(self) -> bool:
        """Whether particles carry B_p = C_p D_p between steps (``Particles.B``): the affine schemes
        with the linear kernel, whose D_p depends on the position, so that the next P2G applies
        the B_p whose angular momentum G2P conserved (Jiang et al. 2015, Sec. 5.3)."""
        return self.affine != "none" and self.kernel.inverse_inertia is None

    def with_moment(self, particles: Particles, inertia: Float[Array, " n #d d"]) -> Particles:
        """`particles` (public layout) with ``B`` as this scheme keeps it: where carried, the given
        B or else C_p D_p from `inertia` (row a: the diagonal of D_p over component a's nodes);
        else None."""
        if not self.carries_moment:
            return particles.replace(B=None)
        if particles.B is not None:
            return particles
        return particles.replace(B=self.project_affine(particles.C, (-2, -1)) * inertia)

    def p2g(self, particles: Particles, grid: Grid, params: SchemeParams | None = None) -> GridState:
        """Particle-to-grid transfer: node mass and velocity (public layouts; `p2g_rows`)."""
        return self.p2g_rows(to_rows(particles), grid, params).state()

    def p2g_rows(self, particles: Particles, grid: Grid, params: SchemeParams | None = None, *,
                 st: Stencil | None = None, extra_affine_momentum=None,
                 particle_axis: str | None = None) -> GridRows:
        """P2G of particles in the `to_rows` layout. `st` reuses a stencil of ``particles.x``;
        `extra_affine_momentum` (d, d, n) joins the affine momentum m_p C_p (MLS-MPM's stress
        impulse, see ``physics.forces``); `particle_axis`: see `p2g_scatter`."""
        with jax.named_scope(f"{self.name}_p2g"):
            st = stencil_rows(particles.x, grid, self.kernel) if st is None else st
            affine, moment = self.affine_momenta(particles, extra_affine_momentum)
            return p2g_scatter(st, particles.mass, particles.v, affine, grid, moment, particle_axis,
                               self.mode_momentum(particles, st, slice(None)))

    def affine_momenta(self, particles: Particles, extra=None):
        """(Q_p, M_p), each (d, d, n) or None, of particles in the `to_rows` layout: P2G's affine
        momentum applied as w_ip Q_p d_ip and as M_p grad w_ip (`p2g_scatter`). Q_p = m_p C_p (the
        part this scheme represents) plus `extra`; where the particles carry B_p
        (``carries_moment``), M_p = m_p B_p takes the place of m_p C_p."""
        if self.affine == "none":
            return extra, None
        if self.carries_moment and particles.B is not None:
            return extra, particles.mass * particles.B
        own = particles.mass * self.project_affine(particles.C)
        return (own if extra is None else own + extra), None

    def g2p(self, particles: Particles, before: GridState, after: GridState, grid: Grid,
            params: SchemeParams | None = None) -> Particles:
        """Grid-to-particle transfer: new v and C (positions are advected by the step); public
        layouts (`g2p_rows`)."""
        moved = self.g2p_rows(to_rows(particles), before.rows(), after.rows(), grid, params)
        return from_rows(moved)

    def g2p_rows(self, particles: Particles, before: GridRows, after: GridRows, grid: Grid,
                 params: SchemeParams | None = None, *, st: Stencil | None = None) -> Particles:
        """G2P in the component-major layouts; `st` reuses a stencil of ``particles.x``."""
        with jax.named_scope(f"{self.name}_g2p"):
            st = stencil_rows(particles.x, grid, self.kernel) if st is None else st
            return self.g2p_sample(particles, GridSample.collocated(st, before, after, grid), params)

    def g2p_sample(self, particles: Particles, sample: GridSample, params: SchemeParams | None = None):
        """`particles` (`to_rows` layout) with the v and C of `g2p_velocity` and, where carried,
        B_p = C_p D_p with the D_p of this fit (``sample.inertia()``). B is updated only where
        `particles` already carry it (`with_moment`, ``Model.init``), so G2P keeps the
        pytree structure of its input (lax.scan carries); without it P2G falls back to m_p C_p at
        the current positions."""
        v, C = self.g2p_velocity(particles, sample, params or self.params_type())
        carried = self.carries_moment and particles.B is not None
        return particles.replace(v=v, C=C, B=C * sample.inertia() if carried else None)

    @abstractmethod
    def g2p_velocity(self, particles: Particles, sample: GridSample, params: SchemeParams):
        """New particle velocity (d, n) and affine matrix (d, d, n) from the grid `sample`, for
        particles in the `to_rows` layout; each scheme defines it."""

    def update_positions(self, particles: Particles, moved: Particles, sample: GridSample,
                         params: SchemeParams, dt) -> Float[Array, "d n"]:
        """The new positions (d, n) of the collocated step, from `particles` before G2P and `moved`
        after it and the deformation update (both `to_rows` layout; `moved` holds the new v, C and
        the F and J of the end of the step) and the grid `sample` G2P read: x + dt v by default."""
        return particles.x + dt * moved.v
