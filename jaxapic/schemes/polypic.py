"""PolyPIC, the polynomial particle-in-cell transfer (Fu, Guo, Gast, Jiang & Teran 2017, *A Polynomial
Particle-In-Cell Method*, ACM Transactions on Graphics 36(6), 222, SIGGRAPH Asia).

Each particle carries, per velocity component, the coefficients c_p^r of r scalar polynomial modes
s^r(x - x_p), orthogonal under the kernel weights of its own stencil,
sum_i w_ip s^r(d_ip) s^t(d_ip) = 0 for r != t (d_ip = x_i - x_p). G2P projects the grid velocity
onto them (a weighted least-squares fit), P2G rasterises the particle's polynomial field:

    G2P  c_p^r = sum_i w_ip s^r(d_ip) v~_i / N_p^r,   N_p^r = sum_i w_ip s^r(d_ip)^2   (per component)
    P2G  (m v)_i = sum_p w_ip m_p sum_r c_p^r s^r(d_ip)

The constant mode s = 1 gives the PIC velocity v_p, the d linear modes s = (d_ip)_b give row by row
APIC's C_p = B_p D_p^-1 (B_p = sum_i w_ip v~_i d_ip^T, D_p = sum_i w_ip d_ip d_ip^T), so with
r = 1 + d modes per component PolyPIC is APIC, and v_p, C_p never depend on the higher modes (they
are orthogonal to these). The linear modes stay in ``Particles.C`` (the diagnostics, the affine
kinetic energy and the linear kernel's carried B_p = C_p D_p see them); the higher ones live in
``Particles.internal["polypic_modes"]``, (n, d, r - 1 - d) (`internal_state`; row a: component a),
in the order of `mode_indices` (the first 1 + d there are the constant and the linear modes).

**The modes.** The kernels are tensor products, w_ip = prod_a w_a(t_a) with t_a = (d_ip)_a, so the
products s^k = prod_a phi_{k_a}(t_a) of per-axis polynomials orthogonal under the 1D weights are
orthogonal under w_ip (the sum over the stencil factors into per-axis sums). On each axis the
q + 1 stencil nodes (q the kernel order) carry the monic orthogonal polynomials phi_0, ..., phi_q of
the discrete measure w_a, from its 1D weights by the three-term (Stieltjes) recurrence

    phi_{j+1} = (t - alpha_j) phi_j - beta_j phi_{j-1},   alpha_j = <t phi_j, phi_j> / N_j,
    beta_j = N_j / N_{j-1},   N_j = <phi_j, phi_j> = sum_k w_a(t_k) phi_j(t_k)^2

with the 1D moments mu_j = sum_k w_k t_k^j: mu_0 = 1 and mu_1 = 0 always, so phi_1 = t; quadratic:
phi_2 = t^2 - (mu_3 / mu_2) t - mu_2 (mu_2 = dx^2/4). The degree-q spline's moments up to mu_q are
constants (it reproduces polynomials of degree q) and the higher ones depend on the particle's
fractional position: the quadratic phi_2 moves with mu_3, the cubic phi_2 = t^2 - dx^2/3 does not
but its phi_3 does (mu_4, mu_5), and the norms N_j move with them (the linear kernel's
N_1 = f (1 - f) dx^2 too). A stencil of (q + 1)^d nodes holds exactly (q + 1)^d modes per
component, the full set (``modes = 0``): 3^d quadratic, 4^d cubic, 2^d linear.

G2P weighs node i of mode k by prod_a psi_{k_a}, psi_j = w phi_j / N_j. For the top degree j = q,
N_q -> 0 where a node's weight does (a quadratic particle midway between two nodes); w phi_q,
orthogonal to every lower polynomial on the q + 1 nodes, is a multiple of the q-th difference, so
psi_q = Delta^q / (q! dx^q) exactly (normalised as sum_k psi_q phi_q = 1), which is what is used:
never 0 / 0, and for the linear kernel psi_1 = dw/dt, APIC's gradient form. Both directions work
by sum factorisation, one axis at a time ((q + 1) (q + 1)^d products per axis instead of
(q + 1)^{2d}).

**Where P2G evaluates the modes.** G2P fits c_p^r at x_p^n; the particle then moves, and the next
P2G rasterises the same coefficients on the modes rebuilt at x_p^{n+1} (their alpha_j, beta_j
from the new fractional position), about the new position, just as APIC's P2G applies C_p about
x_p^{n+1}. The coefficients are not re-expressed: the old field re-expanded about the new centre
(or pulled back by (I + dt C_p)^-1, which some codes do) has constant and linear parts that
differ from v_p and C_p, and higher modes that are no longer orthogonal to 1 and d_ip under the
new weights. With the modes rebuilt, sum_i w_ip s^r = 0 and sum_i w_ip s^r d_ip = 0 for every higher
mode at the position where P2G evaluates it, so P2G keeps mass, linear momentum and angular momentum
L = sum_p m_p (x_p x v_p + eps:(C_p D_p)^T) exactly, at dt = 0 and over a whole step, as APIC
does. The price is in the energy: the particle's polynomial energy 1/2 m_p sum_r N_p^r |c_p^r|^2
counts the higher modes with norms N_p^r that depend on the position, so moving changes their
energy by a fraction of the order of the distance moved in cells, either way (the quadratic
kernel's N^top vanishes midway between two nodes), where APIC's affine energy (N = D_p constant for
the smooth kernels) does not change.

**Conservation at dt = 0** (``tests/test_polypic.py``): mass, linear and angular momentum to
round-off both ways; the kinetic energy 1/2 m_p sum_r N_p^r |c_p^r|^2 (all modes) never increases
(P2G averages, G2P is an orthogonal projection: Bessel); with the higher modes zero (a prepared
state) that is the affine energy the other schemes count (``never_gains_energy``). With the full set
the transfers are lossless in the paper's sense: G2P then P2G is the identity on the grid velocity
of every node with mass, so P2G then G2P is a projection whose rank, the modes a round trip keeps,
is the number of grid velocity values with mass (one particle alone gets its own coefficients
back).

Force form: classical ("gradient"); the MLS form's stress impulse (Hu et al. 2018) is derived for the
affine basis and needs C_p as the velocity gradient; the F update here uses the gradient of the
interpolant, as for APIC. Runs on the MAC grid, each component with the modes of its own face
stencil. With the linear kernel the particles carry B_p = C_p D_p as APIC does.
"""

from __future__ import annotations

import functools
import itertools
import math
import operator
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..kernels import Kernel, Stencil
from ..parameters import static_option
from ..particles import Particles
from ..rotation import components
from .apic import affine_fit
from .base import GridSample, TransferScheme

# the key of the higher modes' coefficients in Particles.internal
MODES_KEY = "polypic_modes"


@functools.cache
def mode_indices(order: int, ndim: int) -> tuple[tuple[int, ...], ...]:
    """The (order + 1)^ndim multi-indices k (mode s^k = prod_a phi_{k_a}(t_a)) in PolyPIC's order:
    by the largest per-axis degree, then the total degree, then x before y before z. The first
    1 + ndim are the constant and the linear modes (APIC); the first 2^ndim the multilinear ones
    (the linear kernel's full set)."""
    every = itertools.product(range(order + 1), repeat=ndim)
    return tuple(sorted(every, key=lambda k: (max(k), sum(k), tuple(-j for j in k))))


def _sum_rows(rows) -> Array:
    return functools.reduce(operator.add, rows)


def axis_polynomials(st: Stencil, kernel: Kernel) -> tuple[Float[Array, "j d k n"], Float[Array, "j d k n"]]:
    """(phi, psi) of a stencil (``Stencil``, rows layout) of `kernel`: phi[j, a] the orthogonal monic
    polynomial phi_j (j = 0..q) of axis a's 1D weights at its k = q + 1 stencil nodes and psi[j, a]
    its G2P dual (psi_j = w phi_j / N_j; the top degree Delta^q / (q! dx^q)), each (q + 1, d, k, n).
    The 1D offsets t are those of d_ip; the 1D weights those of the fractional position they give."""
    d, k = st.dpos.shape[0], st.support
    q, n = k - 1, st.weight.shape[-1]
    shape = (k,) * d + (n,)
    t = jnp.stack([st.dpos[a].reshape(shape)[tuple(slice(None) if b == a else 0 for b in range(d))]
                   for a in range(d)])  # (d, k, n): t_m = (m - f) dx
    t0, t1 = components(t, 1)[:2]
    w = kernel.weights_1d(-t0 / (t1 - t0), axis=1)  # (d, k, n)
    w_rows = components(w, 1)

    def inner(f, g):  # (d, 1, n); the rows through rotation.components (one stack in reverse mode)
        return _sum_rows([wm * fm * gm for wm, fm, gm in zip(w_rows, components(f, 1), components(g, 1),
                                                             strict=True)])[:, None]

    # phi_0 = 1 and phi_1 = t: the B-splines reproduce affine functions (mu_0 = 1, mu_1 = 0)
    norms, phi = [1.0], [jnp.ones_like(t), t]
    for j in range(1, q):
        norms.append(inner(phi[j], phi[j]))
        alpha, beta = inner(t * phi[j], phi[j]) / norms[j], norms[j] / norms[j - 1]
        phi.append((t - alpha) * phi[j] - beta * phi[j - 1])
    psi = [w * phi[j] / norms[j] for j in range(q)]
    difference = [(-1) ** (q - m) * math.comb(q, m) for m in range(k)]  # Delta^q
    scale = _sum_rows([dm * pm for dm, pm in zip(difference, components(phi[q], 1), strict=True)])  # q! dx^q
    psi.append(jnp.stack([difference[m] / scale for m in range(k)], axis=1))
    return jnp.stack(phi), jnp.stack(psi)


def _contract(T: Array, M: Array, axis: int) -> Array:
    """T with its `axis` (length M.shape[1]) replaced by one of length M.shape[0]:
    out_o = sum_i M[o, i] T_i, M (out, in, n) (n: T's last axis). One broadcast product and one sum
    (unrolled row sums compile 1.3-1.6x slower here, at the same speed)."""
    shape = [1] * (T.ndim + 1)
    shape[axis], shape[axis + 1], shape[-1] = M.shape
    return jnp.sum(jnp.expand_dims(T, axis) * M.reshape(shape), axis=axis + 1)


def fit_modes(st: Stencil, kernel: Kernel, v_nodes: Float[Array, "k s n"]) -> Float[Array, "k m n"]:
    """G2P of every mode, in the row-major order of the multi-indices k in {0..q}^d:
    c^k = sum_i prod_a psi_{k_a}(t_ia) v_i, (components, (q + 1)^d, n)."""
    d, support = st.dpos.shape[0], st.support
    comps, n = v_nodes.shape[0], v_nodes.shape[-1]
    _, psi = axis_polynomials(st, kernel)
    T = v_nodes.reshape((comps,) + (support,) * d + (n,))
    for a in range(d):
        T = _contract(T, psi[:, a], 1 + a)
    return T.reshape(comps, -1, n)


def rasterise_modes(st: Stencil, kernel: Kernel,
                    coefficients: Float[Array, "k m n"]) -> Float[Array, "k s n"]:
    """The polynomial field sum_k c^k prod_a phi_{k_a}(t_ia) at the stencil nodes, (components, s, n),
    of coefficients of every mode in the row-major order of k in {0..q}^d, (components, (q + 1)^d, n)."""
    d, support = st.dpos.shape[0], st.support
    comps, n = coefficients.shape[0], coefficients.shape[-1]
    phi, _ = axis_polynomials(st, kernel)
    T = coefficients.reshape((comps,) + (support,) * d + (n,))
    for a in range(d):
        T = _contract(T, jnp.swapaxes(phi[:, a], 0, 1), 1 + a)
    return T.reshape(comps, -1, n)


@dataclass(frozen=True)
class PolyPIC(TransferScheme):
    """Attributes: modes: r, the polynomial modes per velocity component (static): 1 + d (APIC) up to
    the full set (q + 1)^d; 0 (the default) is the full set."""

    modes: int = static_option(0, "polypic's polynomial modes r per velocity component: 1 + d (= APIC) up "
                               "to the full set (kernel.support^d: 4 / 8 linear, 9 / 27 quadratic, 16 / 64 "
                               "cubic in 2D / 3D); 0 = the full set", "scheme", minimum=0)
    name = "polypic"
    affine = "full"

    def __post_init__(self):
        r = self.modes
        if isinstance(r, bool) or not isinstance(r, int) or r < 0:
            raise ValueError(f"PolyPIC(modes={r!r}): expected an integer >= 0 (0 = the full set)")

    def mode_count(self, ndim: int) -> int:
        """r in `ndim` dimensions; ValueError if `modes` is outside 1 + ndim .. (q + 1)^ndim."""
        full = self.kernel.support**ndim
        if self.modes and not 1 + ndim <= self.modes <= full:
            raise ValueError(
                f"PolyPIC(modes={self.modes}): PolyPIC.modes = {self.modes} in {ndim}D with the "
                f"{self.kernel.name} kernel; allowed: {1 + ndim} (1 + d, APIC's affine modes) to {full} "
                f"({self.kernel.support}^d, the full set), or 0 (the full set)")
        return self.modes or full

    def check_dimension(self, ndim: int) -> None:
        self.mode_count(ndim)

    def higher_modes(self, ndim: int) -> tuple[int, ...]:
        """The flat (row-major over {0..q}^d) indices of the modes kept beyond the affine ones, in
        `mode_indices` order: the columns of ``internal["polypic_modes"]``."""
        support = self.kernel.support
        kept = mode_indices(self.kernel.order, ndim)[1 + ndim:self.mode_count(ndim)]
        return tuple(sum(j * support ** (ndim - 1 - a) for a, j in enumerate(k)) for k in kept)

    def internal_state(self, num, ndim, dtype):
        count = len(self.higher_modes(ndim))
        return {MODES_KEY: jnp.zeros((num, ndim, count), dtype)} if count else {}

    def prepare(self, particles: Particles) -> Particles:
        particles = super().prepare(particles)
        held = particles.internal.get(MODES_KEY)
        expected = (particles.num, particles.ndim, len(self.higher_modes(particles.ndim)))
        if held is not None and tuple(held.shape) != expected:
            raise ValueError(f'PolyPIC(modes={self.modes}): particles.internal["{MODES_KEY}"] has shape '
                             f"{tuple(held.shape)}; these modes keep {expected} (n, d, modes - 1 - d)")
        return particles

    def g2p_velocity(self, particles, sample, params):
        """APIC's v_p and C_p (without higher modes these are the whole G2P)."""
        return affine_fit(sample, self.kernel)

    def g2p_sample(self, particles: Particles, sample: GridSample, params=None):
        """v_p, C_p (and B_p where carried) and the higher modes' coefficients c_p^r (d, r - 1 - d, n)
        of every velocity component, all from one projection onto every mode of its own block's
        stencil: the constant and linear ones are APIC's v_p and C_p (to round-off; the linear
        kernel's linear dual is its gradient form)."""
        d = sample.ndim
        higher = self.higher_modes(d)
        if not higher:
            return super().g2p_sample(particles, sample, params)
        support = self.kernel.support
        linear = np.asarray([support ** (d - 1 - b) for b in range(d)])  # the flat indices of t_b
        every = jnp.concatenate([fit_modes(st, self.kernel, after) for st, after in sample.gathered()])
        v, C = every[:, 0], every[:, linear]  # static takes
        carried = self.carries_moment and particles.B is not None
        return particles.replace(v=v, C=C, B=C * sample.inertia() if carried else None,
                                 internal={**particles.internal, MODES_KEY: every[:, np.asarray(higher)]})

    def mode_momentum(self, particles: Particles, st: Stencil, rows: slice):
        """w_ip m_p sum_r c_p^r s^r(d_ip) over the higher modes, the modes rebuilt at the particles'
        current positions; None where the particles hold none."""
        held = particles.internal.get(MODES_KEY)
        higher = self.higher_modes(st.dpos.shape[0])
        if held is None or not higher:
            return None
        coefficients = held[rows]  # (k, r - 1 - d, n)
        column = dict(zip(higher, range(len(higher)), strict=True))  # the others: the zero column
        index = np.asarray([column.get(j, len(higher)) for j in range(st.support ** st.dpos.shape[0])])
        every = jnp.concatenate([coefficients, jnp.zeros_like(coefficients[:, :1])], axis=1)[:, index]
        return st.weight * particles.mass * rasterise_modes(st, self.kernel, every)
