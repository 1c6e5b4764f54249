"""Incompressible liquids with every transfer scheme: the dam break against Martin & Moyce (1952)
and the inviscid Taylor-Green vortex, with every scheme that runs on the MAC grid
(``physics.model = "incompressible"``: all but mls_mpm; pic_flip and asflip at their configs' 0.97)
or those of ``--schemes``.

Each scene is one ``jaxapic sweep`` over ``scheme.name`` (the dam break also over
``boundary.kind``: no-slip walls as in its config and in the experiment's tank, and free-slip
ones), written to ``OUT/<scene>/``. On top:
- ``<scene>_energy.png``: kinetic energy (with the affine part) against time, every scheme, with
  the config's walls;
- ``<scene>_snapshots.png``: the particles of every scheme at the same times;
- ``dam_break_front.png``: the surge front Z = z / a against T = t sqrt(2 g / a) with the
  experiment's points, one panel per wall kind (Martin & Moyce 1952, Phil. Trans. R. Soc. A 244,
  a column of width a and height 2a, n^2 = 2, a = 2.25 in), z measured from the wall the column
  leaned on;
- ``fluid_comparison.md``, ``<scene>.csv``: the front's relative error at the measured times and the
  Taylor-Green kinetic energy kept.

    python experiments/fluid_comparison.py --out results/fluid_comparison [--quick] [--schemes a,b]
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

from jaxapic.app.options import ConfigError, name_list  # noqa: E402
from jaxapic.app.plotting import scheme_style  # noqa: E402
from jaxapic.app.reports import markdown_table, save_figure, write_csv, write_text  # noqa: E402
from jaxapic.app.runfiles import read_run  # noqa: E402
from jaxapic.app.sweep import run_sweep  # noqa: E402
from jaxapic.dynamics import wall_thickness  # noqa: E402
from jaxapic.physics.boundary import Boundary  # noqa: E402
from jaxapic.schemes import SCHEMES as TRANSFER_SCHEMES  # noqa: E402

SCHEMES = tuple(name for name, scheme in TRANSFER_SCHEMES.items() if scheme.staggered)
SCENES = {"dam_break": "configs/dam_break.toml", "taylor_green_vortex": "configs/taylor_green_vortex.toml"}
# --quick: half the resolution (a = 12 cells), a fraction of the time
QUICK = {"dam_break": ["grid.shape=[65,33]", "grid.dx=0.015625", "scene.lo=[0.03125,0.03125]",
                       "time.steps=50"],
         "taylor_green_vortex": ["grid.shape=[33,33]", "grid.dx=0.03125", "scene.lo=[0.0625,0.0625]",
                                 "scene.hi=[0.9375,0.9375]", "time.steps=25"]}
WALLS = {"sticky": "no-slip", "slip": "free-slip"}  # the dam break runs with both
# Martin & Moyce (1952), n^2 = 2: (T, Z) of the surge front
MARTIN_MOYCE = np.array([(0.832, 1.217), (1.219, 1.474), (1.997, 2.292), (2.547, 2.995), (3.345, 4.134),
                         (4.034, 4.944), (5.091, 6.980)])


def column_scales(config: dict) -> tuple[float, float, float, float]:
    """(a, wall, g, reach) of a dam break config: the column width, the x of the wall it leans on,
    |g| and the tank's length in units of a (the far wall is at Z = reach)."""
    scene, grid, boundary = config["scene"], config["grid"], config["boundary"]
    a, wall = float(scene["size"][0]), float(scene["lo"][0])
    cells = grid["shape"][0] - 1
    thickness = wall_thickness(Boundary(boundary["kind"], boundary["thickness"]))
    far_wall = grid.get("origin", [0.0])[0] + (cells - thickness) * grid["dx"]
    return a, wall, float(np.linalg.norm(config["physics"]["gravity"])), (far_wall - wall) / a


def surge_front(run: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """(T, Z, reach) of a dam-break run, a (T, Z) per frame: T = t sqrt(2 g / a),
    Z = (max_p x_p - wall) / a."""
    a, wall, g, reach = column_scales(tomllib.loads(run["attrs"]["config"]))
    frames = run["frames"]
    return frames["time"] * np.sqrt(2 * g / a), (frames["x"][:, :, 0].max(axis=1) - wall) / a, reach


def front_errors(T: np.ndarray, Z: np.ndarray, reach: float) -> np.ndarray:
    """Relative error (Z_sim - Z_exp) / Z_exp at each Martin & Moyce point the run can show: NaN past
    the run's last time and where the experiment's front is beyond the far wall (Z_exp > reach)."""
    shown = (MARTIN_MOYCE[:, 0] <= T[-1]) & (MARTIN_MOYCE[:, 1] < reach)
    Z_sim = np.interp(MARTIN_MOYCE[:, 0], T, Z)
    return np.where(shown, (Z_sim - MARTIN_MOYCE[:, 1]) / MARTIN_MOYCE[:, 1], np.nan)


def kinetic_energy(d: dict) -> np.ndarray:
    return d["kinetic_energy"] + d["affine_kinetic_energy"]


def snapshots(runs: dict, path: Path, title: str) -> None:
    """Particles of every scheme (rows) at four common frame times (columns)."""
    first = next(iter(runs.values()))
    frames = np.linspace(0, len(first["frames"]["time"]) - 1, 4).round().astype(int)
    config = tomllib.loads(first["attrs"]["config"])
    shape, dx = config["grid"]["shape"], config["grid"]["dx"]
    extent = (np.asarray(shape) - 1) * dx
    fig, axes = plt.subplots(len(runs), len(frames), figsize=(3.2 * len(frames) * extent[0] / extent[1] / 1.5,
                                                           2.2 * len(runs)), squeeze=False)
    # the colour scale ends at the 99.9th percentile of all speeds: a few splash particles go far faster
    speed_max = float(np.percentile(np.concatenate([np.linalg.norm(run["frames"]["v"], axis=-1).ravel()
                                                    for run in runs.values()]), 99.9))
    for row, (name, run) in zip(axes, runs.items(), strict=True):
        x, v = run["frames"]["x"], run["frames"]["v"]
        for ax, i in zip(row, frames, strict=True):
            ax.scatter(x[i, :, 0], x[i, :, 1], s=0.3, c=np.linalg.norm(v[i], axis=-1), cmap="viridis",
                       vmin=0, vmax=max(speed_max, 1e-12), rasterized=True)
            ax.set_xlim(0, extent[0])
            ax.set_ylim(0, extent[1])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if name == next(iter(runs)):
                ax.set_title(f"t = {run['frames']['time'][i]:.3f}")
        row[0].set_ylabel(name)
    fig.suptitle(f"{title} (colour: speed, 0 to {speed_max:.3g}, the 99.9th percentile)")
    fig.tight_layout()
    save_figure(fig, path, dpi=60)


def energy_figure(runs: dict, path: Path, title: str) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for name, run in runs.items():
        d = run["diagnostics"]
        ax.plot(d["time"], kinetic_energy(d), linestyle=scheme_style(name), lw=2, label=name)
    ax.set_xlabel("time")
    ax.set_title(f"{title}: kinetic energy (with the affine part)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def front_figure(runs: dict, path: Path) -> None:
    """Z(T) of every scheme, one panel per wall kind, with the experiment's points."""
    kinds = sorted({walls for _, walls in runs}, key=list(WALLS).index)
    fig, axes = plt.subplots(1, len(kinds), figsize=(6 * len(kinds), 4), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        for (name, walls), run in runs.items():
            if walls == kind:
                T, Z, reach = surge_front(run)
                ax.plot(T, Z, linestyle=scheme_style(name), lw=2, label=name)
        ax.axhline(reach, color="grey", lw=1)
        ax.text(0.98, reach, "far wall", transform=ax.get_yaxis_transform(), ha="right", va="bottom",
                color="grey")
        ax.plot(*MARTIN_MOYCE.T, "ko", label="Martin & Moyce (1952)")
        ax.fill_between(MARTIN_MOYCE[:, 0], 0.85 * MARTIN_MOYCE[:, 1], 1.15 * MARTIN_MOYCE[:, 1], color="k",
                        alpha=0.08, label="±15%")
        ax.set_xlabel("T = t √(2g/a)")
        ax.set_ylabel("Z = z / a")
        ax.set_title(f"dam break surge front, {WALLS[kind]} walls")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/fluid_comparison", help="output folder")
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--schemes", default=",".join(SCHEMES), help="comma-separated schemes")
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        schemes = name_list("--schemes", args.schemes, SCHEMES)
    except ConfigError as e:
        parser.error(str(e))

    rows, fronts = [], {}
    for scene, path in SCENES.items():
        folder = out / scene
        overs = ["scheme.name=" + ",".join(schemes)]
        if scene == "dam_break":
            overs.append("boundary.kind=" + ",".join(WALLS))
        summary = run_sweep(path, QUICK[scene] if args.quick else [], overs, folder, log=lambda *_: None,
                            progress=not args.quiet)
        runs = {}
        for row in summary:
            run = read_run(folder / f"{row['run']}.h5")
            walls = tomllib.loads(run["attrs"]["config"])["boundary"]["kind"]
            runs[row["scheme.name"], walls] = run
            d = run["diagnostics"]
            ke = kinetic_energy(d)
            record = {"scene": scene, "scheme": row["scheme.name"], "walls": walls,
                      "steps": int(d["step"][-1]),
                      "max pressure iterations": int(d["pressure_iterations"].max()),
                      "max divergence x dt": float(d["divergence"].max()), "wall s": row["wall s (batch)"]}
            if scene == "dam_break":
                fronts[row["scheme.name"], walls] = run
                errors = front_errors(*surge_front(run))
                record.update({f"front error T={t:.3g}": e
                               for t, e in zip(MARTIN_MOYCE[:, 0], errors, strict=True)})
            else:
                record["final KE / initial KE"] = ke[-1] / ke[0]
            rows.append(record)
            shown = {k.removeprefix("front error "): v for k, v in record.items()
                     if k.startswith("front error") or k == "final KE / initial KE"}
            print(f"{scene:20s} {row['scheme.name']:9s} {walls:7s} "
                  + "  ".join(f"{k} {v:+.3f}" for k, v in shown.items()))
        own = tomllib.loads(Path(path).read_text())["boundary"]["kind"]  # the config's walls
        mine = {name: run for (name, walls), run in runs.items() if walls == own}
        energy_figure(mine, out / f"{scene}_energy.png", scene)
        snapshots(mine, out / f"{scene}_snapshots.png", f"{scene}: {Path(path).name}")
    front_figure(fronts, out / "dam_break_front.png")

    for scene in SCENES:
        write_csv(out / f"{scene}.csv", [r for r in rows if r["scene"] == scene])
    dam = [r for r in rows if r["scene"] == "dam_break"]
    times = [k for k in dam[0] if k.startswith("front error")]
    lines = markdown_table(["scheme", "walls", *(k.removeprefix("front error ") for k in times)],
                           [[r["scheme"], WALLS[r["walls"]],
                             *(f"{r[k]:+.1%}" if np.isfinite(r[k]) else "" for k in times)]
                            for r in dam], left=2)
    tg = [r for r in rows if r["scene"] == "taylor_green_vortex"]
    lines += [""] + markdown_table(["scheme", "Taylor-Green KE(T) / KE(0)", "max pressure iterations"],
                                   [[r["scheme"], f"{r['final KE / initial KE']:.4f}",
                                     r["max pressure iterations"]] for r in tg])
    write_text(out / "fluid_comparison.md", lines)
    print(f"wrote the runs ({out}/<scene>/run_*.h5), figures {out}/dam_break_front.png, "
          f"{out}/<scene>_energy.png and {out}/<scene>_snapshots.png, tables {out}/fluid_comparison.md "
          f"and {out}/<scene>.csv")


if __name__ == "__main__":
    main()
