"""What a transfer alone conserves: Delta t = 0 round trips for every scheme x kernel x dimension.

Each run transfers particles to the grid and back (P2G -> G2P, no grid update) 100 times on a
rigidly rotating disk (3D: a ball spinning about a tilted axis) and on one period of the
Taylor-Green vortex field, and reports the change after 1 and after 100 trips of

    mass               |M_n - M_0| / M_0
    linear momentum    |P_n - P_0| / sum_p m_p |v_p|
    angular momentum   |L_n - L_0| / sum_p m_p |x_p - x_cm| |v_p|   (L about the origin, affine part in)
    energy             (E_n - E_0) / E_0,  E = sum_p 1/2 m_p (|v_p|^2 + tr(C_p D_p C_p^T))

(momenta are normalised by scales of the initial state, since both fields have P = 0 and the
Taylor-Green field has L = 0; for the rigid disk the L scale is |L_0| less its affine part).
Writes conservation.md, conservation.csv and conservation.png
(2D, quadratic kernel, rotating disk: L and E against the number of trips).

    python experiments/conservation_table.py --out results/conservation [--quick]

``--schemes``, ``--kernels`` and ``--trips`` narrow or shorten the table (the test suite's smoke run).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxapic import KERNELS, SCHEMES  # noqa: E402
from jaxapic.app.build import build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.app.options import ConfigError, name_list  # noqa: E402
from jaxapic.app.plotting import scheme_style  # noqa: E402
from jaxapic.app.reports import markdown_table, save_figure, write_csv, write_text  # noqa: E402
from jaxapic.diagnostics import momentum_scales  # noqa: E402

TRIPS = 100
# The scenes, as --set overrides of the default config, per dimension.
SCENES = {
    2: {
        "rotating disk": ["grid.shape=[32,32]", "grid.dx=0.03125", "scene.kind=rotating_disk",
                          "scene.radius=0.3", "scene.angular_velocity=1.0", "scene.jitter=0.5"],
        "Taylor-Green": ["grid.shape=[32,32]", "grid.dx=0.03125", "scene.kind=taylor_green",
                         "scene.lo=[0.125,0.125]", "scene.hi=[0.875,0.875]", "scene.jitter=0.5"],
    },
    3: {
        "rotating ball": ["grid.shape=[16,16,16]", "grid.dx=0.0625", "grid.origin=[0,0,0]",
                          "scene.kind=rotating_disk", "scene.radius=0.3",
                          "scene.angular_velocity=[0.0,0.6,0.8]", "scene.jitter=0.5"],
        "Taylor-Green": ["grid.shape=[16,16,16]", "grid.dx=0.0625", "grid.origin=[0,0,0]",
                         "scene.kind=taylor_green", "scene.lo=[0.125,0.125,0.125]",
                         "scene.hi=[0.875,0.875,0.875]", "scene.jitter=0.5"],
    },
}
COLUMNS = ("mass", "linear momentum", "angular momentum", "energy")


def changes(d: dict, scales: dict, n: int) -> dict[str, float]:
    """The four relative changes between step 0 and step n of a run's diagnostics."""
    energy = d["kinetic_energy"] + d["affine_kinetic_energy"]
    P, L = d["linear_momentum"], d["angular_momentum"].reshape(len(energy), -1)
    return {
        "mass": abs(d["mass"][n] - d["mass"][0]) / d["mass"][0],
        "linear momentum": np.linalg.norm(P[n] - P[0]) / scales["P"],
        "angular momentum": np.linalg.norm(L[n] - L[0]) / scales["L"],
        "energy": (energy[n] - energy[0]) / energy[0],
    }


def run_one(scheme_name: str, kernel: str, overrides: list[str], trips: int = TRIPS):
    """`trips` round trips of one scheme and kernel: (diagnostics of every trip, momentum scales,
    particle count)."""
    exp = build(load_config(None, overrides + [f"scheme.name={scheme_name}", f"scheme.kernel={kernel}",
                                               f"time.steps={trips}", f"time.save_every={trips}",
                                               "time.diagnostics_every=1"]))
    return exp.run().diagnostics, momentum_scales(exp.particles), exp.particles.num


def fmt(value: float, signed: bool = False) -> str:
    return "0" if value == 0 else (f"{value:+.1e}" if signed else f"{value:.1e}")


def summary_table(rows: list[dict], dims, schemes, kernels, trips: int = TRIPS) -> list[str]:
    """One line per scheme x kernel: angular momentum and energy change after all trips."""
    cols = [(d, scene, c) for d in dims for scene in SCENES[d]
            for c in (("angular momentum", "energy") if scene.startswith("rotating") else ("energy",))]
    head = [f"{d}D {scene}: {'ΔL' if c == 'angular momentum' else 'ΔE'}" for d, scene, c in cols]
    final = {(r["dim"], r["scene"], r["scheme"], r["kernel"]): r for r in rows if r["trips"] == trips}
    body = [[name, kernel, *(fmt(final[d, scene, name, kernel][c], c == "energy") for d, scene, c in cols)]
            for name in schemes for kernel in kernels]
    return markdown_table(["scheme", "kernel", *head], body, left=2)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/conservation", help="output folder")
    parser.add_argument("--quick", action="store_true", help="2D only (the make demo run)")
    transfer_schemes = [n for n in SCHEMES if n != "mls_mpm"]  # at dt = 0 mls_mpm is APIC
    parser.add_argument("--schemes", default=",".join(transfer_schemes), help="comma-separated schemes")
    parser.add_argument("--kernels", default=",".join(KERNELS), help="comma-separated kernels")
    parser.add_argument("--trips", type=int, default=TRIPS, help="round trips per run (>= 1)")
    args = parser.parse_args(argv)
    try:
        schemes = name_list("--schemes", args.schemes, transfer_schemes)
        kernels = name_list("--kernels", args.kernels, KERNELS)
    except ConfigError as e:
        parser.error(str(e))
    if args.trips < 1:
        parser.error(f"--trips {args.trips}: expected an integer >= 1")
    out, trips = Path(args.out), args.trips
    dims = (2,) if args.quick else (2, 3)

    rows, curves = [], {}
    start = time.perf_counter()
    for d in dims:
        for scene, overrides in SCENES[d].items():
            for name in schemes:
                for kernel in kernels:
                    diag, scales, n = run_one(name, kernel, overrides, trips)
                    for k in sorted({1, trips}):
                        rows.append({"dim": d, "scene": scene, "scheme": name, "kernel": kernel,
                                     "particles": n, "trips": k, **changes(diag, scales, k)})
                    if d == 2 and kernel == "quadratic" and scene == "rotating disk":
                        curves[name] = diag
    elapsed = time.perf_counter() - start

    write_csv(out / "conservation.csv", rows)

    lines = [f"Relative change after {trips} round trips (ΔL angular momentum, ΔE energy):", "",
             *summary_table(rows, dims, schemes, kernels, trips), "",
             f"All quantities, after 1 and after {trips} round trips:", "",
             *markdown_table(["dim", "scene", "scheme", "kernel", "trips", *COLUMNS],
                             [[f"{r['dim']}D", r["scene"], r["scheme"], r["kernel"], r["trips"],
                               *(fmt(r[c], c == "energy") for c in COLUMNS)] for r in rows], left=4)]
    write_text(out / "conservation.md", lines)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, diag in curves.items():
        L = diag["angular_momentum"]
        E = diag["kinetic_energy"] + diag["affine_kinetic_energy"]
        for ax, y in zip(axes, (L / L[0], E / E[0]), strict=True):
            ax.plot(diag["step"], y, linestyle=scheme_style(name), lw=2, label=name)
    for ax, title in zip(axes, ("angular momentum L/L0", "energy E/E0 (affine part in)"), strict=True):
        ax.set_xlabel("round trips (Δt = 0)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle("2D rotating disk, quadratic kernel: P2G → G2P round trips")
    fig.tight_layout()
    save_figure(fig, out / "conservation.png", dpi=120)

    runs = {(r["dim"], r["scene"], r["scheme"], r["kernel"]) for r in rows}
    print(f"{len(runs)} runs of {trips} round trips in {elapsed:.0f} s")
    for name in ("conservation.md", "conservation.csv", "conservation.png"):
        print(f"wrote {out / name}")
    return rows


if __name__ == "__main__":
    main()
