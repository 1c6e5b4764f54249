"""The collapse of 2D granular columns against the published scaling laws, and the runout per
transfer scheme.

A Drucker-Prager sand column (``configs/granular_column.toml``: Klár et al. 2016's sand, friction
angle ``--friction-angle``, a sticky floor and walls, or with ``--floor friction`` walls that
separate with Coulomb friction 0.5) of width L0 and height H0 = a L0 rests on the floor against the
left wall and is released. After it has come to rest (the run lasts ``REST_TIMES`` x sqrt(H0 / g),
and the script checks that the deposit stopped) the normalised runout (L_inf - L0) / L0 and final
height H_inf / L0 are compared with the 2D channel experiments of Lube et al. 2005 and Lajeunesse et
al. 2005 (`REFERENCES`) over the aspect ratios ``--aspect-ratios``. L_inf is the front of the
deposit: the largest particle x, measured from the wall's face; H_inf the highest particle above the
floor's face.

1. One `jaxapic run` per aspect ratio (the grid grows with the expected runout, so each is its own
   program), ``OUT/a_<a>.h5``.
2. With ``--schemes``, the column of aspect ratio ``--scheme-aspect-ratio`` run with each scheme
   (one `jaxapic sweep` over ``scheme.name``), ``OUT/schemes/``.
3. With ``--convergence 2,1,0.5``, that column at the config's dx times each factor, on both
   floors, ``OUT/convergence/``.

Writes ``granular_collapse.md`` (the tables), ``granular_collapse.csv``, ``granular_collapse.png``
(runout and final height against a, with the published fits) and ``granular_deposits.png`` (the
final deposits).

    python experiments/granular_collapse.py --out results/granular_collapse [--quick]
        [--aspect-ratios 0.5,1,2,3,4,6,8] [--floor sticky|friction] [--schemes pic,apic,...]
        [--convergence 2,1,0.5]
"""

from __future__ import annotations

import argparse
import math
import tomllib
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.app.driver import execute_run  # noqa: E402
from jaxapic.app.options import ConfigError, name_list  # noqa: E402
from jaxapic.app.reports import markdown_table, save_figure, write_csv, write_text  # noqa: E402
from jaxapic.app.runfiles import read_run  # noqa: E402
from jaxapic.app.sweep import run_sweep  # noqa: E402
from jaxapic.schemes import SCHEMES  # noqa: E402

CONFIG = "configs/granular_column.toml"
WALL_CELLS = 3  # the config's wall thickness: the column's foot is 3 cells from the grid's corner
REST_TIMES = 5.0  # run length in units of sqrt(H0 / g)
AT_REST = 0.02  # at the end no particle may move faster than this x sqrt(g H0)
QUICK = {"aspect_ratios": (0.5, 2.0, 6.0), "dx_factor": 2.0}
# the floors (``--floor``; the convergence study runs both): the config's sticky one (v = 0 in the
# wall layer: the sand's own friction acts at its base) and walls that separate, with Coulomb
# friction 0.5 (Stomakhin et al. 2013, Sec. 8)
FLOORS = {"sticky": [], "friction": ['boundary.kind="separate"', "boundary.friction=0.5"]}



def two_regimes(linear: float, linear_until: float, coefficient: float, exponent: float, power_from: float):
    """f(a) = linear * a for a <= linear_until, coefficient * a^exponent for a >= power_from, and in
    between (the papers' transition, where neither fit is given) the straight line in log-log from
    the one to the other."""
    def f(a):
        a = np.asarray(a, float)
        low, high = linear * a, coefficient * a ** exponent
        if power_from <= linear_until:
            return np.where(a <= linear_until, low, high)
        t = np.clip(np.log(a / linear_until) / np.log(power_from / linear_until), 0, 1)
        start, end = linear * linear_until, coefficient * power_from ** exponent
        between = np.exp(np.log(start) + t * (np.log(end) - np.log(start)))
        return np.where(a <= linear_until, low, np.where(a >= power_from, high, between))
    return f


# The published 2D fits, f(a) for (L_inf - L0) / L0 and H_inf / L0 (docs/results.md names the
# sources and the materials' friction angles).
REFERENCES = {
    # Lube, Huppert, Sparks & Freundt 2005, Phys. Rev. E 72, 041301 (sand, rice, sugar), as tabulated
    # by Lagrée, Staron & Popinet 2011 (J. Fluid Mech. 686, Eqs. 3.1-3.2): runout 1.2 a below the
    # transition, 1.9 a^(2/3) above it (the transition a0 between 1.8 and 2.8); final height a below
    # a = 1.15 (the top of the column is never reached), about a^0.4 above
    "Lube et al. 2005": {
        "runout": two_regimes(1.2, 1.8, 1.9, 2 / 3, 2.8),
        "height": two_regimes(1.0, 1.15, 1.0, 0.4, 1.15),
        "style": "k-",
    },
    # Lajeunesse, Monnier & Homsy 2005, Phys. Fluids 17, 103302 (glass beads in a rectangular
    # channel, avalanche angle 27.4 degrees), as tabulated by Lagrée et al. 2011: 1.8 a for a <~ 3,
    # 2.3 a^(2/3) above; final height a for a <= 0.7 and proportional to a^(1/3) above (the paper
    # gives no coefficient: here continued from a = 0.7)
    "Lajeunesse et al. 2005": {
        "runout": two_regimes(1.8, 3.0, 2.3, 2 / 3, 3.0),
        "height": two_regimes(1.0, 0.7, 0.7 ** (2 / 3), 1 / 3, 0.7),
        "style": "k--",
    },
}


def expected_runout(a: float) -> float:
    """The larger of the references' runouts at `a` (sizes the tank)."""
    return max(float(ref["runout"](np.asarray(a))) for ref in REFERENCES.values())


def column_overrides(a: float, dx: float, width: float, dt: float) -> list[str]:
    """`CONFIG` overrides for a column of aspect ratio `a` (width L0 = `width`) on a grid of spacing
    `dx`, long enough for twice the expected runout and tall enough for the column, run for
    REST_TIMES sqrt(H0 / g)."""
    height = a * width
    length = width * (1 + 2 * expected_runout(a)) + 2 * WALL_CELLS * dx
    nodes_x = math.ceil(length / dx) + 1
    nodes_y = math.ceil((height + 0.25 * width) / dx) + 2 * WALL_CELLS + 1
    steps = math.ceil(REST_TIMES * math.sqrt(height / 9.8) / dt)
    return [f"grid.shape=[{nodes_x},{nodes_y}]", f"grid.dx={dx!r}", f"scene.width={width!r}",
            f"scene.height={height!r}", f"time.steps={steps}", f"time.save_every={steps}"]


def deposit(run: dict) -> dict:
    """Runout, final height (in L0) and the end's largest speed (in sqrt(g H0)) of a column run."""
    config = tomllib.loads(run["attrs"]["config"])
    scene, dx = config["scene"], config["grid"]["dx"]
    width, height = float(scene["width"]), float(scene["height"])
    face = WALL_CELLS * dx  # the walls' inner faces (origin 0)
    far_face = (config["grid"]["shape"][0] - 1 - WALL_CELLS) * dx
    frames = run["frames"]
    x, v = frames["x"][-1], frames["v"][-1]
    end_speed = float(np.linalg.norm(v, axis=-1).max() / math.sqrt(9.8 * height))
    notes = ([] if end_speed < AT_REST else ["still moving"]) + \
        ([] if x[:, 0].max() < far_face - 2 * dx else ["front at the far wall"])
    return {"a": height / width, "runout": (x[:, 0].max() - face - width) / width,
            "height": (x[:, 1].max() - face) / width, "end speed": end_speed,
            "t": float(frames["time"][-1]), "particles": x.shape[0], "note": ", ".join(notes)}


def fit_power_law(a: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(c, n) of y = c a^n by least squares in log-log."""
    n, log_c = np.polyfit(np.log(a), np.log(y), 1)
    return float(np.exp(log_c)), float(n)


def reference_runouts(ax, a: float) -> None:
    """Each reference's runout at aspect ratio `a` as a labelled horizontal line of `ax`."""
    for name, ref in REFERENCES.items():
        ax.axhline(float(ref["runout"](np.asarray(a))), linestyle=ref["style"][1:], color="k", label=name)


def collapse_figure(rows: list[dict], path: Path, phi: float, floor: str) -> None:
    a = np.array([r["a"] for r in rows])
    grid = np.geomspace(min(a.min(), 0.5) * 0.9, max(a.max(), 8) * 1.1, 200)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, label in ((axes[0], "runout", "(L∞ − L₀) / L₀"), (axes[1], "height", "H∞ / L₀")):
        for name, ref in REFERENCES.items():
            ax.plot(grid, ref[key](grid), ref["style"], lw=1.2, label=name)
        ax.plot(a, [r[key] for r in rows], "o", color="C0", ms=7,
                label=f"jaxapic, apic, φ = {phi:g}°, {floor} floor")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("a = H₀ / L₀")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    axes[0].set_title("normalised runout")
    axes[1].set_title("final height")
    fig.tight_layout()
    save_figure(fig, path)


def deposits_figure(runs: dict, path: Path) -> None:
    """The final deposit of every run (rows), in units of L0."""
    fig, axes = plt.subplots(len(runs), 1, figsize=(9, 1.3 * len(runs) + 0.6), squeeze=False)
    def scaled(run):  # final positions from the walls' faces, in L0
        config = tomllib.loads(run["attrs"]["config"])
        return (run["frames"]["x"][-1] - WALL_CELLS * config["grid"]["dx"]) / float(config["scene"]["width"])

    reach = max(float(scaled(run)[:, 0].max()) for run in runs.values())
    for ax, (label, run) in zip(axes[:, 0], runs.items(), strict=True):
        x = scaled(run)
        ax.scatter(x[:, 0], x[:, 1], s=0.4, color="C1", rasterized=True)
        ax.set_xlim(0, reach * 1.02)
        ax.set_aspect("equal")
        ax.set_ylabel(label, rotation=0, ha="right", va="center")
        ax.set_yticks([])
    axes[-1, 0].set_xlabel("x / L₀ from the wall")
    fig.suptitle("final deposits")
    fig.tight_layout()
    save_figure(fig, path, dpi=80)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/granular_collapse", help="output folder")
    parser.add_argument("--aspect-ratios", default="0.5,1,2,3,4,6,8", help="comma-separated a = H0 / L0")
    parser.add_argument("--friction-angle", type=float, default=None,
                        help="physics.friction_angle in degrees (default: the config's)")
    parser.add_argument("--schemes", default="", help="comma-separated schemes for the runout per scheme")
    parser.add_argument("--scheme-aspect-ratio", type=float, default=2.0)
    parser.add_argument("--floor", choices=tuple(FLOORS), default="sticky",
                        help="the config's sticky floor, or walls that separate with Coulomb friction 0.5")
    parser.add_argument("--convergence", default="", metavar="FACTORS",
                        help="comma-separated factors of the config's dx: the column of "
                             "--scheme-aspect-ratio at each, on both floors")
    parser.add_argument("--quick", action="store_true",
                        help=f"aspect ratios {QUICK['aspect_ratios']} on a grid "
                             f"{QUICK['dx_factor']:g}x coarser")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    def numbers(flag: str, text: str) -> list[float]:
        try:
            return [float(s) for s in text.split(",") if s.strip()]
        except ValueError:
            parser.error(f"{flag} {text!r}: expected comma-separated numbers")

    ratios = numbers("--aspect-ratios", args.aspect_ratios)
    if not ratios or any(not (0 < a <= 20) for a in ratios):
        parser.error(f"--aspect-ratios {args.aspect_ratios!r}: expected numbers in (0, 20]")
    factors = numbers("--convergence", args.convergence)
    if any(not (0.1 <= f <= 4) for f in factors):
        parser.error(f"--convergence {args.convergence!r}: expected factors in [0.1, 4]")
    try:
        schemes = name_list("--schemes", args.schemes, tuple(SCHEMES)) if args.schemes else []
    except ConfigError as e:
        parser.error(str(e))
    if args.quick:
        ratios = list(QUICK["aspect_ratios"]) if args.aspect_ratios == parser.get_default("aspect_ratios") \
            else ratios
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    base = load_config(CONFIG, [])
    dx = base.grid.dx * (QUICK["dx_factor"] if args.quick else 1.0)
    width = float(base.scene.params["width"])
    phi = args.friction_angle if args.friction_angle is not None else base.physics.friction_angle
    physics = [f"physics.friction_angle={phi!r}"]
    common = physics + FLOORS[args.floor]
    dt = resolved_dt(dx)

    rows, runs = [], {}
    for a in ratios:
        overrides = common + column_overrides(a, dx, width, dt)
        path = execute_run(CONFIG, overrides, out=out / f"a_{a:g}.h5", log=lambda *_: None,
                           progress=not args.quiet)
        run = read_run(path)
        row = deposit(run)
        rows.append(row)
        runs[f"a = {a:g}"] = run
        print(f"a = {a:4g}: runout {row['runout']:.3f} L0, height {row['height']:.3f} L0, end speed "
              f"{row['end speed']:.2e} sqrt(g H0), {row['particles']} particles, t = {row['t']:.3f} s",
              flush=True)
    lines = report(rows, out, phi, args.floor)
    collapse_figure(rows, out / "granular_collapse.png", phi, args.floor)
    deposits_figure(runs, out / "granular_deposits.png")
    if schemes:
        lines += scheme_runout(schemes, args.scheme_aspect_ratio, dx, width, dt, common, out, args.quiet)
    if factors:
        lines += convergence_study(factors, args.scheme_aspect_ratio, dx, width, physics, out, args.quiet)
    write_text(out / "granular_collapse.md", lines)
    extra = ", granular_schemes.csv, granular_schemes.png and the runs in schemes/" if schemes else ""
    if factors:
        extra += ", granular_convergence.csv, granular_convergence.png and the runs in convergence/"
    print(f"wrote {out}/: granular_collapse.md, granular_collapse.csv, granular_collapse.png, "
          f"granular_deposits.png, a_<a>.h5{extra}")


def resolved_dt(dx: float) -> float:
    """The Δt of the config's rule ("auto": 0.4 dx over the P-wave speed) at spacing `dx`."""
    from jaxapic.app.build import build

    side = 4 * dx  # a small column on a 16 x 16 grid of that spacing
    return float(build(load_config(CONFIG, [f"grid.dx={dx!r}", "grid.shape=[16,16]", f"scene.width={side!r}",
                                            f"scene.height={side!r}"])).dt)


def cells(row: dict) -> list:
    """A table row's values, numbers to 3 significant digits."""
    return [f"{v:.3g}" if isinstance(v, float) else v for v in row.values()]


def report(rows: list[dict], out: Path, phi: float, floor: str) -> list[str]:
    """Writes the CSV; returns the markdown lines of the table and the fits."""
    table = []
    for r in rows:
        record = dict(r)
        for name, ref in REFERENCES.items():
            for key in ("runout", "height"):
                record[f"{key} error vs {name}"] = r[key] / float(ref[key](np.asarray(r["a"]))) - 1
        table.append(record)
    write_csv(out / "granular_collapse.csv", table)
    headers = list(table[0])
    lines = [f"Granular collapse, Drucker-Prager sand, friction angle {phi:g} degrees, {floor} floor", ""]
    lines += markdown_table(headers, [cells(r) for r in table])
    a = np.array([r["a"] for r in rows])
    large = a >= 3
    if large.sum() >= 2:
        c, n = fit_power_law(a[large], np.array([r["runout"] for r in rows])[large])
        ch, nh = fit_power_law(a[large], np.array([r["height"] for r in rows])[large])
        lines += ["", f"power law over a >= 3: runout = {c:.3g} a^{n:.3f}, height = {ch:.3g} a^{nh:.3f}"]
    small = a <= 1.5
    if small.sum() >= 1:
        slope = float(np.sum(a[small] * np.array([r["runout"] for r in rows])[small]) / np.sum(a[small] ** 2))
        lines += [f"linear over a <= 1.5: runout = {slope:.3g} a"]
    print("\n".join(lines))
    return lines


def scheme_runout(schemes, a, dx, width, dt, common, out, quiet) -> list[str]:
    """The column of aspect ratio `a` with every scheme (one sweep); writes its CSV and figure and
    returns its markdown lines."""
    overrides = common + column_overrides(a, dx, width, dt)
    folder = out / "schemes"
    summary = run_sweep(CONFIG, overrides, ["scheme.name=" + ",".join(schemes)], folder,
                        log=lambda *_: None, progress=not quiet)
    rows = []
    for row in summary:
        name = row["scheme.name"]
        if not (folder / f"{row['run']}.h5").exists():
            rows.append({"scheme": name, "runout": math.nan, "height": math.nan, "end speed": math.nan,
                         "note": row["non-finite"] or "no run file"})
            continue
        d = deposit(read_run(folder / f"{row['run']}.h5"))
        rows.append({"scheme": name, **{k: d[k] for k in ("runout", "height", "end speed", "note")}})
        print(f"a = {a:g}, {name:9s}: runout {d['runout']:.3f} L0, height {d['height']:.3f} L0", flush=True)
    write_csv(out / "granular_schemes.csv", rows)
    lines = ["", f"Runout per scheme, a = {a:g}", ""]
    lines += markdown_table(list(rows[0]), [cells(r) for r in rows])
    print("\n".join(lines))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(range(len(rows)), [r["runout"] for r in rows], color="C0")
    ax.set_xticks(range(len(rows)), [r["scheme"] for r in rows], rotation=30)
    reference_runouts(ax, a)
    ax.set_ylabel("(L∞ − L₀) / L₀")
    ax.set_title(f"runout per scheme, a = {a:g}")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, out / "granular_schemes.png")
    return lines


def convergence_study(factors, a, dx, width, physics, out, quiet) -> list[str]:
    """The column of aspect ratio `a` at grid spacings dx x `factors` (dt by the config's rule), on
    each of `FLOORS`; writes granular_convergence.csv and .png and returns the markdown lines."""
    folder = out / "convergence"
    rows = []
    for floor, overrides in FLOORS.items():
        for factor in sorted(factors, reverse=True):
            spacing = dx * factor
            run_overrides = physics + column_overrides(a, spacing, width, resolved_dt(spacing)) + overrides
            name = f"{floor}_dx{factor:g}.h5"
            path = execute_run(CONFIG, run_overrides, out=folder / name, log=lambda *_: None,
                               progress=not quiet)
            d = deposit(read_run(path))
            rows.append({"floor": floor, "cells across L0": width / spacing,
                         **{k: d[k] for k in ("runout", "height", "end speed", "particles", "note")}})
            print(f"a = {a:g}, {floor}, L0 = {width / spacing:.3g} cells: runout {d['runout']:.3f} L0, "
                  f"height {d['height']:.3f} L0", flush=True)
    write_csv(out / "granular_convergence.csv", rows)
    lines = ["", f"Runout against resolution, a = {a:g}", ""]
    lines += markdown_table(list(rows[0]), [cells(r) for r in rows])
    print("\n".join(lines))
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for i, floor in enumerate(FLOORS):
        mine = [r for r in rows if r["floor"] == floor]
        ax.plot([r["cells across L0"] for r in mine], [r["runout"] for r in mine], "o-", color=f"C{i}",
                label=f"jaxapic, {floor} floor")
    reference_runouts(ax, a)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("cells across L₀")
    ax.set_ylabel("(L∞ − L₀) / L₀")
    ax.set_title(f"runout against resolution, a = {a:g}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out / "granular_convergence.png")
    return lines


if __name__ == "__main__":
    main()
