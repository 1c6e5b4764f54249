"""Throughput of one P2G -> G2P round trip per scheme x kernel, with compile time apart.

mls_mpm is left out: without stress its transfers are APIC's. Each case is jit-compiled once
(``lower().compile()``, timed separately), then run `--repeats`
times with ``block_until_ready``; the median is reported, with the ratio to PIC of the same
kernel and dimension measured in the same process.

    python benchmarks/transfer_throughput.py [--dim 2] [--cells 128] [--ppc 2] [--repeats 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from jaxapic import KERNELS, SCHEMES, Grid, SchemeParams, make_particles, make_scheme, sample_box


def round_trip(scheme, grid):
    def trip(p, params):
        g = scheme.p2g(p, grid, params)
        return scheme.g2p(p, g, g, grid, params)

    return jax.jit(trip)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dim", type=int, default=2, choices=(2, 3))
    parser.add_argument("--cells", type=int, default=128, help="grid nodes per axis")
    parser.add_argument("--ppc", type=int, default=2, help="particles per cell per axis")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--precision", default="float32", choices=("float32", "float64"))
    args = parser.parse_args(argv)
    if args.precision == "float64":
        jax.config.update("jax_enable_x64", True)

    n = args.cells
    grid = Grid((n,) * args.dim, 1.0 / n)
    x, vol = sample_box([0.1] * args.dim, [0.9] * args.dim, grid.dx, args.ppc, 0.5,
                        jax.random.key(0), args.precision)
    v = jax.random.normal(jax.random.key(1), x.shape, x.dtype)
    particles = make_particles(x, v, mass=vol, volume=vol)
    params = SchemeParams(flip_ratio=jnp.asarray(0.97, x.dtype))
    print(f"{jax.devices()[0].platform}, {args.dim}D grid {n}^{args.dim}, {x.shape[0]} particles, "
          f"{args.precision}, median of {args.repeats}")
    print(f"{'scheme':9s} {'kernel':10s} {'compile s':>9s} {'ms/trip':>9s} {'Mparticles/s':>13s} "
          f"{'vs pic':>7s}")
    for kernel in KERNELS:
        baseline = None
        for name in SCHEMES:
            if name == "mls_mpm":  # its round trip is APIC's; it differs only in the stress term
                continue
            scheme = make_scheme(name, kernel)
            p = scheme.prepare(particles)
            start = time.perf_counter()
            compiled = round_trip(scheme, grid).lower(p, params).compile()
            compile_s = time.perf_counter() - start
            jax.block_until_ready(compiled(p, params))
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                jax.block_until_ready(compiled(p, params))
                times.append(time.perf_counter() - start)
            median = statistics.median(times)
            baseline = baseline or median
            print(f"{name:9s} {kernel:10s} {compile_s:9.2f} {median * 1e3:9.2f} "
                  f"{x.shape[0] / median / 1e6:13.2f} {median / baseline:7.2f}")


if __name__ == "__main__":
    main()
