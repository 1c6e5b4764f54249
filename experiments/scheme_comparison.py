"""Every transfer scheme on the same simulations: colliding elastic disks, a spinning elastic disk
and the mpm88 fluid block, with every scheme of the registry (``jaxapic.SCHEMES``).

Each scene is one ``jaxapic sweep`` over ``scheme.name`` (one compiled batch per scheme), written to
``OUT/<scene>/`` (run_XXXX.h5, summary.csv, summary.png). On top: one figure per scene of total
energy (kinetic + affine + elastic + gravitational), angular momentum and the sub-grid velocity
against time with every scheme on it, and a table (Markdown and CSV) of the final/initial energy,
the angular-momentum drift |L_T - L_0| / sum_p m_p |x_p - x_cm| |v_p| (at t = 0), clamped
particles, max CFL, the sub-grid velocity and its growth, and wall time.

The sub-grid velocity (``diagnostics.subgrid_velocity``, recorded with every run) is the part of
the particle velocity the grid cannot see, sqrt(sum m |v - P(v)|^2 / sum m |v|^2) with P the
scheme's own P2G then interpolation: FLIP's ringing. Its growth is the mean over the last quarter
of the records over the mean over the third quarter (in these scenes both after the impact):
above 1 the noise is still growing at the end of the run, about 1 it has levelled off.

    python experiments/scheme_comparison.py --out results/scheme_comparison [--quick]

``--steps``, ``--schemes`` and ``--scenes`` shorten or narrow the comparison; ``--tiny`` runs every
scene on a 16^2 grid (mpm88: 256 particles), 20 steps with frames every 5 (the test suite's smoke
run; tests/test_plotting.py runs the same spinning disk, so the two share their compiled programs).
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxapic import SCHEMES  # noqa: E402
from jaxapic.app.options import ConfigError, name_list  # noqa: E402
from jaxapic.app.plotting import scheme_style  # noqa: E402
from jaxapic.app.reports import markdown_table, save_figure, write_csv, write_text  # noqa: E402
from jaxapic.app.runfiles import read_run  # noqa: E402
from jaxapic.app.sweep import run_sweep  # noqa: E402
from jaxapic.diagnostics import total_energy  # noqa: E402

SCENES = {
    "colliding_disks": "configs/colliding_disks.toml",
    "spinning_disk": "configs/spinning_disk.toml",
    "mpm88": "configs/mpm88.toml",
}
QUICK = {"colliding_disks": 1000, "spinning_disk": 400, "mpm88": 800}  # past impact
FLOOR = 1e-17  # the sub-grid velocity's plot floor (APIC keeps a rigid rotation to round-off)

# --tiny: the scenes on 16^2 grids (mpm88: 256 particles of volume (dx / 2)^2, dt in proportion to dx)
TINY_GRID = ["grid.shape=[16,16]", "grid.dx=0.0625"]
TINY = {"colliding_disks": TINY_GRID, "spinning_disk": TINY_GRID,
        "mpm88": [*TINY_GRID, "scene.count=256", "scene.particle_volume=0.0009765625", "time.dt=0.0016"]}
TINY_STEPS, TINY_SAVE_EVERY = 20, 5


def growth(values: np.ndarray) -> float:
    """Mean of the last quarter of `values` over the mean of the third quarter (NaN with fewer than
    4 records, or a third quarter of zeros)."""
    quarter = len(values) // 4
    if quarter == 0:
        return float("nan")
    third, last = np.mean(values[-2 * quarter:-quarter]), np.mean(values[-quarter:])
    return float(last / third) if third > 0 else float("nan")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/scheme_comparison", help="output folder")
    parser.add_argument("--quick", action="store_true", help="fewer steps (the make demo run)")
    parser.add_argument("--tiny", action="store_true",
                        help=f"16^2 grids, {TINY_STEPS} steps, frames every {TINY_SAVE_EVERY} (smoke run)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--steps", type=int, help="steps of every scene (overrides --quick)")
    parser.add_argument("--schemes", default=",".join(SCHEMES), help="comma-separated scheme names")
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        scenes = {name: SCENES[name] for name in name_list("--scenes", args.scenes, SCENES)}
        schemes = name_list("--schemes", args.schemes, SCHEMES)
    except ConfigError as e:
        parser.error(str(e))

    rows = []
    for scene, path in scenes.items():
        steps = (args.steps or (TINY_STEPS if args.tiny else QUICK[scene] if args.quick else None)
                 or tomllib.loads(Path(path).read_text())["time"]["steps"])
        overrides = [*TINY[scene], f"time.save_every={TINY_SAVE_EVERY}"] if args.tiny else []
        overrides += [f"time.steps={steps}"]
        folder = out / scene
        summary = run_sweep(path, overrides, ["scheme.name=" + ",".join(schemes)], folder,
                            log=lambda *_: None, progress=not args.quiet)
        fig, axes = plt.subplots(1, 3, figsize=(16, 3.8))
        for row in summary:
            name = row["scheme.name"]
            if row["non-finite"]:  # the sweep writes no file for a run that blew up: a row that says so
                rows.append({"scene": scene, "scheme": name, "steps": steps, "final/initial energy": np.nan,
                             "angular momentum drift": np.nan, "out of domain": row["out of domain"],
                             "max cfl": np.nan, "sub-grid velocity": np.nan, "sub-grid growth": np.nan,
                             "wall s": row["wall s (batch)"], "file": "", "non-finite": row["non-finite"]})
                print(f"{scene:16s} {name:9s} {row['non-finite']}", flush=True)
                continue
            run = read_run(folder / f"{row['run']}.h5")
            d = run["diagnostics"]
            E, L, subgrid = total_energy(d), d["angular_momentum"], d["subgrid_velocity"]
            config = tomllib.loads(run["attrs"]["config"])
            rows.append({
                "scene": scene, "scheme": name, "steps": config["time"]["steps"],
                "dt": config["time"]["dt"], "particles": run["frames"]["x"].shape[1],
                **{k: row[k] for k in ("final/initial energy", "angular momentum drift", "out of domain",
                                       "max cfl")},
                "sub-grid velocity": float(subgrid[-1]), "sub-grid growth": growth(subgrid),
                "wall s": row["wall s (batch)"], "file": f"{scene}/{row['run']}.h5", "non-finite": "",
            })
            axes[0].plot(d["time"], E / E[0], linestyle=scheme_style(name), lw=2, label=name)
            axes[1].plot(d["time"], L, linestyle=scheme_style(name), lw=2, label=name)
            axes[2].semilogy(d["time"], np.maximum(subgrid, FLOOR), linestyle=scheme_style(name), lw=2,
                             label=name)
            print(f"{scene:16s} {name:9s} E_T/E_0 = {rows[-1]['final/initial energy']:.4f}  "
                  f"ΔL = {rows[-1]['angular momentum drift']:.2e}  sub-grid {subgrid[-1]:.2e} "
                  f"(x{rows[-1]['sub-grid growth']:.2f})  {rows[-1]['wall s']:.1f} s", flush=True)
        axes[0].set_title("total energy E / E(0)")
        axes[1].set_title("angular momentum about the origin")
        axes[2].set_title("sub-grid velocity |v - P(v)| / |v| (ringing)")
        for ax in axes:
            ax.set_xlabel("time")
            ax.grid(alpha=0.3)
        axes[0].legend()
        fig.suptitle(f"{scene}: {Path(path).name}")
        fig.tight_layout()
        save_figure(fig, out / f"{scene}.png")

    write_csv(out / "scheme_comparison.csv", rows)
    write_text(out / "scheme_comparison.md", markdown_table(
        ["scene", "scheme", "steps", "E_T / E_0", "ΔL", "clamped", "max CFL", "sub-grid v", "its growth",
         "wall s", "blew up"],
        [[r["scene"], r["scheme"], r["steps"], f"{r['final/initial energy']:.4f}",
          f"{r['angular momentum drift']:.1e}", r["out of domain"], f"{r['max cfl']:.3f}",
          f"{r['sub-grid velocity']:.2e}", f"{r['sub-grid growth']:.2f}", f"{r['wall s']:.1f}",
          r["non-finite"]] for r in rows], left=2))
    print(f"wrote {len(rows)} runs ({out}/<scene>/run_*.h5, with summary.csv and summary.png), "
          f"figures {out}/<scene>.png, "
          f"table {out / 'scheme_comparison.md'} and {out / 'scheme_comparison.csv'}")
    return rows


if __name__ == "__main__":
    main()
