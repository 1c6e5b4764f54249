"""jaxapic's mpm88 step written for NVIDIA Warp on the CPU device (the peer of issue 7).

The same algorithm as ``taichi_mpm88`` (Hu et al. 2018, as ``jaxapic.dynamics.collocated`` runs it for
configs/mpm88.toml), as three Warp kernels launched per step on device "cpu": P2G over particles with
``wp.atomic_add`` into the grid, the grid update over nodes (gravity where m_i > 0, "separate" walls),
and G2P plus advection and the clamp over particles. The grid is cleared with ``array.zero_()``; the
launches are recorded once (``record_cmd=True``) and replayed, so a step makes no host copies and
little Python work. Warp runs CPU kernels serially (one thread), which is what its CPU backend offers.

Kernels are built per dtype (float32, float64) by `_kernels`; every literal is cast to that dtype,
since Warp's literals are float32 and it refuses mixed-precision arithmetic.
"""

import functools

import numpy as np
import warp as wp

from .common import particle_arrays, step_constants

DEVICE = "cpu"
wp.config.log_level = wp.LOG_WARNING  # no banner and no line per module load in the benchmark output


@functools.cache
def _kernels(dtype: np.dtype):
    """The (p2g, grid_update, g2p) kernels for float32 or float64."""
    real = wp.float32 if dtype == np.float32 else wp.float64
    vec2 = wp.types.vector(2, real)
    mat22 = wp.types.matrix((2, 2), real)
    mat32 = wp.types.matrix((3, 2), real)
    zero, half, one, three_halves, three_quarters = real(0.0), real(0.5), real(1.0), real(1.5), real(0.75)

    @wp.func
    def stencil(xp: vec2, origin: vec2, dx: real):
        """(first node (2,) int, f = X - first node (2,), weights (3, 2)) of the quadratic B-spline."""
        X = (xp - origin) / dx
        base = vec2(wp.floor(X[0] - half), wp.floor(X[1] - half))
        f = X - base
        a = vec2(three_halves, three_halves) - f
        b = f - vec2(one, one)
        c = f - vec2(half, half)
        w = mat32(half * (a[0] * a[0]), half * (a[1] * a[1]),
                  three_quarters - b[0] * b[0], three_quarters - b[1] * b[1],
                  half * (c[0] * c[0]), half * (c[1] * c[1]))
        return wp.vec2i(int(base[0]), int(base[1])), f, w

    @wp.kernel(module="unique")
    def p2g(x: wp.array(dtype=vec2), v: wp.array(dtype=vec2), C: wp.array(dtype=mat22),
            J: wp.array(dtype=real), mass: wp.array(dtype=real), volume: wp.array(dtype=real),
            grid_mass: wp.array2d(dtype=real), grid_momentum: wp.array2d(dtype=vec2),
            origin: vec2, dx: real, stress_scale: real, bulk_modulus: real, neg_bulk_modulus: real):
        p = wp.tid()
        cell, f, w = stencil(x[p], origin, dx)
        Jp = J[p]
        tau = Jp * (bulk_modulus + neg_bulk_modulus / Jp)
        stress = (stress_scale * volume[p]) * tau
        m = mass[p]
        Q = m * C[p]
        Q[0, 0] = Q[0, 0] + stress
        Q[1, 1] = Q[1, 1] + stress
        mv = m * v[p]
        for i in range(3):
            for j in range(3):
                d = (vec2(real(i), real(j)) - f) * dx
                weight = w[i, 0] * w[j, 1]
                momentum = mv + Q @ d
                wp.atomic_add(grid_momentum, cell[0] + i, cell[1] + j, weight * momentum)
                wp.atomic_add(grid_mass, cell[0] + i, cell[1] + j, weight * m)

    @wp.kernel(module="unique")
    def grid_update(grid_mass: wp.array2d(dtype=real), grid_momentum: wp.array2d(dtype=vec2),
                    dt_gravity: vec2, thickness: int):
        i, j = wp.tid()
        m = grid_mass[i, j]
        vel = vec2(zero, zero)
        if m > zero:
            vel = grid_momentum[i, j] / m + dt_gravity
            nx = grid_mass.shape[0]
            ny = grid_mass.shape[1]
            if (i < thickness and vel[0] < zero) or (i > nx - thickness and vel[0] > zero):
                vel[0] = zero
            if (j < thickness and vel[1] < zero) or (j > ny - thickness and vel[1] > zero):
                vel[1] = zero
        grid_momentum[i, j] = vel  # from here on the grid velocity

    @wp.kernel(module="unique")
    def g2p(x: wp.array(dtype=vec2), v: wp.array(dtype=vec2), C: wp.array(dtype=mat22),
            J: wp.array(dtype=real), grid_velocity: wp.array2d(dtype=vec2), origin: vec2, dx: real,
            dt: real, inertia: real, lo: vec2, hi: vec2):
        p = wp.tid()
        cell, f, w = stencil(x[p], origin, dx)
        new_v = vec2(zero, zero)
        B = mat22(zero, zero, zero, zero)
        for i in range(3):
            for j in range(3):
                d = (vec2(real(i), real(j)) - f) * dx
                weight = w[i, 0] * w[j, 1]
                node_v = grid_velocity[cell[0] + i, cell[1] + j]
                new_v = new_v + weight * node_v
                B = B + wp.outer(weight * node_v, d)
        Cp = B / inertia
        v[p] = new_v
        C[p] = Cp
        J[p] = J[p] * (one + dt * (Cp[0, 0] + Cp[1, 1]))
        moved = x[p] + dt * new_v
        x[p] = vec2(wp.min(hi[0], wp.max(lo[0], moved[0])), wp.min(hi[1], wp.max(lo[1], moved[1])))

    return real, vec2, mat22, p2g, grid_update, g2p


class Mpm88:
    """The mpm88 step on Warp arrays (device "cpu").

    Args:
        x, v: positions and velocities, (n, 2) (length, length/time).
        C: affine velocity matrices, (n, 2, 2) (1/time).
        J: volume ratios, (n,).
        mass, volume: per particle, (n,) or scalars (mass, length^2).
        shape: grid nodes per axis, (2,); dx: node spacing; origin: position of node (0, 0).
        dt: time step; gravity: (2,); bulk_modulus: K of the fluid; thickness: wall thickness b.
        dtype: np.float32 or np.float64 (instances of both may live in one process).
    """

    def __init__(self, x, v, C, J, mass, volume, *, shape, dx, dt, gravity, bulk_modulus, thickness=3,
                 origin=(0.0, 0.0), dtype=np.float64):
        wp.init()
        self.dtype = np.dtype(dtype)
        k = step_constants(shape, dx, dt, gravity, bulk_modulus, thickness, origin, self.dtype)
        self.constants = k
        real, vec2, mat22, p2g, grid_update, g2p = _kernels(self.dtype)
        x, v, C, J, mass, volume = particle_arrays(x, v, C, J, mass, volume, self.dtype)
        self.num = n = x.shape[0]
        array = functools.partial(wp.array, device=DEVICE)
        self.x, self.v = array(x, dtype=vec2), array(v, dtype=vec2)
        self.C, self.J = array(C, dtype=mat22), array(J, dtype=real)
        self.mass, self.volume = array(mass, dtype=real), array(volume, dtype=real)
        self.grid_mass = wp.zeros(k.shape, dtype=real, device=DEVICE)
        self.grid_momentum = wp.zeros(k.shape, dtype=vec2, device=DEVICE)
        origin = vec2(*k.origin)
        launch = functools.partial(wp.launch, device=DEVICE, record_cmd=True)
        self._launches = (
            launch(p2g, dim=n, inputs=[self.x, self.v, self.C, self.J, self.mass, self.volume,
                                       self.grid_mass, self.grid_momentum, origin, real(k.dx),
                                       real(k.stress_scale), real(k.bulk_modulus), real(k.neg_bulk_modulus)]),
            launch(grid_update, dim=k.shape, inputs=[self.grid_mass, self.grid_momentum,
                                                     vec2(*k.dt_gravity), k.thickness]),
            launch(g2p, dim=n, inputs=[self.x, self.v, self.C, self.J, self.grid_momentum, origin,
                                       real(k.dx), real(k.dt), real(k.inertia), vec2(*k.lo), vec2(*k.hi)]),
        )
        wp.synchronize_device(DEVICE)

    def step(self, steps: int = 1) -> None:
        """Advance `steps` steps; returns once Warp has finished them (``wp.synchronize_device``)."""
        p2g, grid_update, g2p = self._launches
        for _ in range(steps):
            self.grid_mass.zero_()
            self.grid_momentum.zero_()
            p2g.launch()
            grid_update.launch()
            g2p.launch()
        wp.synchronize_device(DEVICE)

    def load(self, x, v, C, J) -> None:
        """Set the particle state: x, v (n, 2), C (n, 2, 2), J (n,) (mass and volume stay)."""
        for array, values in zip((self.x, self.v, self.C, self.J), (x, v, C, J), strict=True):
            array.assign(np.ascontiguousarray(values, self.dtype))
        wp.synchronize_device(DEVICE)

    def state(self) -> dict[str, np.ndarray]:
        """Host copies: x, v (n, 2), C (n, 2, 2), J (n,)."""
        wp.synchronize_device(DEVICE)
        return {"x": self.x.numpy().copy(), "v": self.v.numpy().copy(), "C": self.C.numpy().copy(),
                "J": self.J.numpy().copy()}
