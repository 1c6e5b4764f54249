"""jaxapic's mpm88 step written for Taichi's CPU backend (the peer of issue 7).

The algorithm is the 88-line MLS-MPM of Hu et al. 2018 as jaxapic runs it (``jaxapic.dynamics.collocated``
with configs/mpm88.toml), one Taichi kernel per step: a parallel loop clears the grid, then

    P2G   per particle: quadratic B-spline stencil from X = (x - origin) / dx, base = floor(X - 0.5);
          tau = J (K + (-K) / J) (jax.grad of K (J - 1 - log J), times J), Q = m C + (-4 dt / dx^2) V tau I;
          adds w m and w (m v + Q d) into the grid (d = x_i - x_p)
    grid  v = (m v)_i / m_i + dt g where m_i > 0 (else 0); "separate" walls: a component pointing into
          a wall (node index < b, or > n - b) is zeroed
    G2P   v_p = sum w v_i, C_p = (sum w v_i d^T) / (0.25 dx^2), J <- J (1 + dt tr C), x <- clamp(x + dt v)

Taichi has one runtime per process and its precision (``default_fp``, the type of every literal) is
global: instances of one dtype share it, and building an instance of the other dtype calls
``ti.reset()`` and re-initialises Taichi, which invalidates every earlier instance (using one then
raises RuntimeError). So one process can hold float32 instances or float64 instances, not both at once.

P2G comes in two forms (``p2g=``). "atomic" is mpm88's: one parallel particle loop with atomic adds.
On the CPU, Taichi's float atomics are compare-and-swap loops and dominate the step (32768 particles:
4.4 ms of 5.4 ms; the same loop with plain adds takes 0.67 ms). "chunked" gives each thread a
contiguous range of particles and its own copy of the grid, summed with plain adds, and the grid
update adds the copies; the sums then run in a different order (round-off: both stay within ~2e-14 of
jaxapic after 1000 float64 steps).
"""

from __future__ import annotations

import os

import numpy as np
import taichi as ti

from .common import particle_arrays, step_constants

P2G_MODES = ("atomic", "chunked")
SPLIT = 512  # loop iterations per chunk of the chunked P2G (see Mpm88._build_substep)
_RUNTIME = {"dtype": None, "generation": 0, "options": None}


def init_runtime(dtype, **options) -> int:
    """Make sure Taichi runs on the CPU with ``default_fp`` matching `dtype`; returns the runtime's
    generation (it changes whenever Taichi was reset). `options` go to ``ti.init`` (e.g.
    ``cpu_max_num_threads``, ``fast_math``); asking for other options than the live runtime's
    re-initialises it too."""
    dtype = np.dtype(dtype)
    options = dict(sorted(options.items()))
    if _RUNTIME["dtype"] == dtype and _RUNTIME["options"] == options:
        return _RUNTIME["generation"]
    if _RUNTIME["dtype"] is not None:
        ti.reset()
    real = {np.dtype(np.float32): ti.f32, np.dtype(np.float64): ti.f64}[dtype]
    ti.init(arch=ti.cpu, default_fp=real, log_level=ti.WARN, **options)
    _RUNTIME.update(dtype=dtype, generation=_RUNTIME["generation"] + 1, options=options)
    return _RUNTIME["generation"]


class Mpm88:
    """The mpm88 step on Taichi fields (CPU).

    Args:
        x, v: positions and velocities, (n, 2) (length, length/time).
        C: affine velocity matrices, (n, 2, 2) (1/time).
        J: volume ratios, (n,).
        mass, volume: per particle, (n,) or scalars (mass, length^2).
        shape: grid nodes per axis, (2,); dx: node spacing; origin: position of node (0, 0).
        dt: time step; gravity: (2,); bulk_modulus: K of the fluid; thickness: wall thickness b.
        dtype: np.float32 or np.float64 (see the module docstring: one precision per process).
        p2g: "atomic" (mpm88's way: one parallel particle loop, atomic adds into the grid) or "chunked"
            (the particles split into `chunks` contiguous ranges, one per thread, each summed with
            plain adds into its own copy of the grid; the grid update adds the copies up).
        chunks: for "chunked"; default: Taichi's CPU thread count (``cpu_max_num_threads``, else all cores).
        ti_options: extra ``ti.init`` options (re-initialise Taichi if they differ from the live ones).
    """

    def __init__(self, x, v, C, J, mass, volume, *, shape, dx, dt, gravity, bulk_modulus, thickness=3,
                 origin=(0.0, 0.0), dtype=np.float64, p2g="atomic", chunks=None, ti_options=None):
        if p2g not in P2G_MODES:
            raise ValueError(f"p2g = {p2g!r}: allowed: {', '.join(P2G_MODES)}")
        self.dtype = np.dtype(dtype)
        self.generation = init_runtime(self.dtype, **(ti_options or {}))
        k = step_constants(shape, dx, dt, gravity, bulk_modulus, thickness, origin, self.dtype)
        self.constants = k
        arrays = particle_arrays(x, v, C, J, mass, volume, self.dtype)
        self.num = n = arrays[0].shape[0]
        real = ti.f32 if self.dtype == np.float32 else ti.f64
        self.x = ti.Vector.field(2, real, n)
        self.v = ti.Vector.field(2, real, n)
        self.C = ti.Matrix.field(2, 2, real, n)
        self.J = ti.field(real, n)
        self.mass = ti.field(real, n)
        self.volume = ti.field(real, n)
        self.grid_mass = ti.field(real, k.shape)
        self.grid_v = ti.Vector.field(2, real, k.shape)
        self.p2g = p2g
        self.chunks = 1 if p2g == "atomic" else int(chunks or (ti_options or {}).get("cpu_max_num_threads")
                                                     or os.cpu_count() or 1)
        part_shape = (self.chunks, *k.shape) if p2g == "chunked" else (1, 1, 1)
        self._part_mass = ti.field(real, part_shape)
        self._part_v = ti.Vector.field(2, real, part_shape)
        self.mass.from_numpy(arrays[4])
        self.volume.from_numpy(arrays[5])
        self.load(*arrays[:4])
        self._substep = self._build_substep()

    def _build_substep(self):
        """The step kernel; the constants are Python floats the closure captures, which Taichi
        compiles in as literals of ``default_fp``."""
        k = self.constants
        dx, dt, inertia, thickness = k.dx, k.dt, k.inertia, k.thickness
        bulk_modulus, neg_bulk_modulus, stress_scale = k.bulk_modulus, k.neg_bulk_modulus, k.stress_scale
        origin_x, origin_y = k.origin
        lo_x, lo_y = k.lo
        hi_x, hi_y = k.hi
        dtg_x, dtg_y = k.dt_gravity
        nx, ny = k.shape
        n, chunks, atomic = self.num, self.chunks, self.p2g == "atomic"
        per_chunk = -(-n // chunks)
        per_split = -(-per_chunk // SPLIT)
        x, v, C, J, mass, volume = self.x, self.v, self.C, self.J, self.mass, self.volume
        grid_mass, grid_v = self.grid_mass, self.grid_v  # atomic P2G sums into these
        part_mass, part_v = self._part_mass, self._part_v  # chunked P2G: one grid per chunk

        @ti.func
        def stencil(xp):
            """(first node, f = X - first node, 3 x 2 weights) of the quadratic B-spline at xp."""
            X = (xp - ti.Vector([origin_x, origin_y])) / dx
            base = ti.floor(X - 0.5)
            f = X - base
            a, b, c = 1.5 - f, f - 1.0, f - 0.5
            w = ti.Matrix.rows([0.5 * (a * a), 0.75 - b * b, 0.5 * (c * c)])
            return ti.cast(base, ti.i32), f, w

        @ti.func
        def scatter(p, chunk):
            """Add particle p's mass and MLS momentum to the grid (atomic) or to its chunk's grid."""
            cell, f, w = stencil(x[p])
            Jp = J[p]
            tau = Jp * (bulk_modulus + neg_bulk_modulus / Jp)
            stress = (stress_scale * volume[p]) * tau
            m = mass[p]
            Q = m * C[p]
            Q[0, 0] += stress
            Q[1, 1] += stress
            mv = m * v[p]
            for i, j in ti.static(ti.ndrange(3, 3)):
                d = (ti.Vector([i, j]) - f) * dx
                weight = w[i, 0] * w[j, 1]
                momentum = weight * (mv + Q @ d)
                if ti.static(atomic):
                    grid_v[cell + ti.Vector([i, j])] += momentum
                    grid_mass[cell + ti.Vector([i, j])] += weight * m
                else:  # this chunk's own grid: plain adds, no atomics
                    node = ti.Vector([chunk, cell[0] + i, cell[1] + j])
                    part_v[node] = part_v[node] + momentum
                    part_mass[node] = part_mass[node] + weight * m

        @ti.kernel
        def substep():
            if ti.static(atomic):
                for I in ti.grouped(grid_mass):
                    grid_mass[I] = 0.0
                    grid_v[I] = ti.Vector([0.0, 0.0])
                for p in x:  # P2G, parallel with atomic adds (as mpm88)
                    scatter(p, 0)
            else:
                for I in ti.grouped(part_mass):
                    part_mass[I] = 0.0
                    part_v[I] = ti.Vector([0.0, 0.0])
                # P2G: chunk c is the iterations [c SPLIT, (c + 1) SPLIT), one block of block_dim = SPLIT
                # iterations, which Taichi's CPU runtime runs on one thread in order (a loop of only
                # `chunks` iterations would run serially: Taichi 1.7 keeps short range-fors on one thread)
                ti.loop_config(block_dim=SPLIT)
                for t in range(chunks * SPLIT):
                    chunk = t // SPLIT
                    first = chunk * per_chunk + (t % SPLIT) * per_split
                    last = ti.min(first + per_split, ti.min((chunk + 1) * per_chunk, n))
                    for p in range(first, last):
                        scatter(p, chunk)
            for i, j in grid_mass:  # grid update: momentum -> velocity, gravity, walls
                m = grid_mass[i, j]
                momentum = grid_v[i, j]
                if ti.static(not atomic):
                    m = part_mass[0, i, j]
                    momentum = part_v[0, i, j]
                    for c in ti.static(range(1, chunks)):
                        m += part_mass[c, i, j]
                        momentum += part_v[c, i, j]
                vel = ti.Vector([0.0, 0.0])
                if m > 0:
                    vel = momentum / m + ti.Vector([dtg_x, dtg_y])
                    if (i < thickness and vel[0] < 0) or (i > nx - thickness and vel[0] > 0):
                        vel[0] = 0.0
                    if (j < thickness and vel[1] < 0) or (j > ny - thickness and vel[1] > 0):
                        vel[1] = 0.0
                grid_v[i, j] = vel
            for p in x:  # G2P, J, advection and the clamp
                cell, f, w = stencil(x[p])
                new_v = ti.Vector([0.0, 0.0])
                B = ti.Matrix([[0.0, 0.0], [0.0, 0.0]])
                for i, j in ti.static(ti.ndrange(3, 3)):
                    d = (ti.Vector([i, j]) - f) * dx
                    weight = w[i, 0] * w[j, 1]
                    node_v = grid_v[cell + ti.Vector([i, j])]
                    new_v += weight * node_v
                    B += (weight * node_v).outer_product(d)
                Cp = B / inertia
                v[p] = new_v
                C[p] = Cp
                J[p] = J[p] * (1.0 + dt * (Cp[0, 0] + Cp[1, 1]))
                moved = x[p] + dt * new_v
                x[p] = ti.Vector([ti.min(hi_x, ti.max(lo_x, moved[0])), ti.min(hi_y, ti.max(lo_y, moved[1]))])

        return substep

    def _check_alive(self):
        if self.generation != _RUNTIME["generation"]:
            raise RuntimeError("this Taichi Mpm88 instance belongs to a Taichi runtime that was reset "
                               "(an instance of another dtype or ti_options was built since); rebuild it")

    def step(self, steps: int = 1) -> None:
        """Advance `steps` steps; returns once Taichi has finished them (``ti.sync``)."""
        self._check_alive()
        for _ in range(steps):
            self._substep()
        ti.sync()

    def load(self, x, v, C, J) -> None:
        """Set the particle state: x, v (n, 2), C (n, 2, 2), J (n,) (mass and volume stay)."""
        self._check_alive()
        for field, values in zip((self.x, self.v, self.C, self.J), (x, v, C, J), strict=True):
            field.from_numpy(np.ascontiguousarray(values, self.dtype))
        ti.sync()

    def state(self) -> dict[str, np.ndarray]:
        """Host copies: x, v (n, 2), C (n, 2, 2), J (n,)."""
        self._check_alive()
        return {name: getattr(self, name).to_numpy() for name in ("x", "v", "C", "J")}
