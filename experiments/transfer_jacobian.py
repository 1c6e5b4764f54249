"""The Jacobian of one Delta t = 0 round trip, d (v, C, modes)_out / d (v, C, modes)_in, and its spectrum.

On a small disk, for every transfer scheme but mls_mpm (at Delta t = 0 its transfer is APIC's;
quadratic kernel, 2D; pic_flip and asflip at flip ratio 0.97): the map (v_p, C_p, the scheme's
per-particle modes) -> P2G -> G2P -> (v_p', C_p', modes') is linear, so its Jacobian
(``jax.jacfwd``) is the transfer itself. The modes are a scheme's internal state
(``Particles.internal``: PolyPIC's higher polynomial modes); for the other schemes the state is
(v, C). Its eigenvalues show the mechanism of dissipation: PIC projects (eigenvalues in [0, 1];
whatever the grid cannot hold is lost each trip), FLIP is the identity on v, APIC keeps the affine
modes as well (more eigenvalues at 1), RPIC keeps the rotational part of C only. PolyPIC with the
full mode set is lossless: G2P then P2G gives the grid field back, so it keeps one mode per grid
degree of freedom under the particles' stencils, d x (the nodes they touch), printed alongside.
Writes transfer_jacobian.png (|eigenvalue| against mode, sorted) and transfer_jacobian.md/.csv
(dimension, modes kept with |eigenvalue| > 0.999, trace / dimension).

    python experiments/transfer_jacobian.py --out results/transfer_jacobian
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxapic import SCHEMES as ALL_SCHEMES  # noqa: E402
from jaxapic import Grid, SchemeParams, make_particles, make_scheme, sample_ball  # noqa: E402
from jaxapic.app.reports import markdown_table, save_figure, write_csv, write_text  # noqa: E402

SCHEMES = tuple(name for name in ALL_SCHEMES if name != "mls_mpm")


def round_trip_jacobian(name: str, grid: Grid, particles, flip_ratio=0.97) -> np.ndarray:
    """d z_out / d z_in of one P2G -> G2P trip, z = (v, C, the scheme's internal state) flattened:
    (m, m) with m = n (d + d^2) + the internal state's size; v comes first (n d entries)."""
    scheme = make_scheme(name, "quadratic")
    p = scheme.prepare(particles)
    params = SchemeParams(jnp.asarray(flip_ratio))
    z0, unravel = ravel_pytree((p.v, p.C, p.internal))

    def trip(z):
        q = scheme.prepare(eqx.tree_at(lambda q: (q.v, q.C, q.internal), p, unravel(z)))
        g = scheme.p2g(q, grid, params)
        out = scheme.g2p(q, g, g, grid, params)
        return ravel_pytree((out.v, out.C, out.internal))[0]

    return np.asarray(jax.jit(jax.jacfwd(trip))(z0))  # one compile (op by op: hundreds)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/transfer_jacobian")
    parser.add_argument("--cells", type=int, default=12, help="grid nodes per axis")
    args = parser.parse_args(argv)
    grid = Grid((args.cells, args.cells), 1.0 / args.cells)
    x, vol = sample_ball([0.5, 0.5], 0.2, grid.dx, ppc=2, jitter=0.5, key=jax.random.key(0))
    particles = make_particles(x, jnp.zeros_like(x), mass=vol, volume=vol)
    n, d = x.shape
    # quadratic B-spline stencils: 3 nodes per axis from floor(x / dx - 1/2)
    base = np.floor(np.asarray(x) / grid.dx - 0.5).astype(int)
    touched = len({(b[0] + i, b[1] + j) for b in base for i in range(3) for j in range(3)})
    print(f"{n} particles; their stencils cover {touched} nodes: {d * touched} grid velocity dofs")
    rows, spectra = [], {}
    for name in SCHEMES:
        J = round_trip_jacobian(name, grid, particles)
        eig = np.sort(np.abs(np.linalg.eigvals(J)))[::-1]
        eig_v = np.sort(np.abs(np.linalg.eigvals(J[: n * d, : n * d])))[::-1]
        spectra[name] = eig
        rows.append({"scheme": name, "dimension": J.shape[0], "kept (|λ| > 0.999)": int(np.sum(eig > 0.999)),
                     "kept, velocity block": int(np.sum(eig_v > 0.999)),
                     "trace / dimension": float(np.trace(J) / J.shape[0]), "grid dofs touched": d * touched})
        print(f"{name:9s} modes kept {rows[-1]['kept (|λ| > 0.999)']:4d} of {J.shape[0]} "
              f"(velocity block {rows[-1]['kept, velocity block']} of {n * d}), "
              f"trace/dim {rows[-1]['trace / dimension']:.3f}", flush=True)
    out = Path(args.out)
    write_csv(out / "transfer_jacobian.csv", rows)
    write_text(out / "transfer_jacobian.md", markdown_table(
        ["scheme", "dim (v, C, modes)", "modes kept", "of velocity block", "trace / dim"],
        [[r["scheme"], r["dimension"], r["kept (|λ| > 0.999)"], r["kept, velocity block"],
          f"{r['trace / dimension']:.3f}"] for r in rows]))
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, eig in spectra.items():
        ax.plot(np.arange(len(eig)) / len(eig), eig, lw=2, label=name)
    ax.axvline(n * d / len(eig), color="k", lw=0.8, ls=":")
    ax.text(n * d / len(eig), 0.5, "  n d (velocity dofs)", fontsize=8)
    ax.set(xlabel="mode (sorted), fraction of n (d + d²)", ylabel="|eigenvalue|",
           title=f"one Δt = 0 round trip on a disk of {n} particles ({args.cells}² grid)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, out / "transfer_jacobian.png")
    print(f"wrote {out}/transfer_jacobian.png, .md and .csv")
    return rows


if __name__ == "__main__":
    main()
