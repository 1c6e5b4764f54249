"""The ``jaxapic`` command (also ``python -m jaxapic``).

    jaxapic run CONFIG.toml [--set KEY=VALUE ...] [--init INIT.h5] [--out OUT.h5]
    jaxapic sweep CONFIG.toml --over KEY=V1,V2,... [--over ...] [--set KEY=VALUE ...] --out DIR
    jaxapic plot OUT.h5 [OUT2.h5 ...] --out FIG.png
    jaxapic render OUT.h5 --out ANIM.gif     (or .mp4 when an ffmpeg encoder is present)
    jaxapic info OUT.h5
    jaxapic config [--describe]

Bad input (config keys, scene, initial-state file) is reported as ``jaxapic: error: ...`` with
exit status 2 before anything is computed or written.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .diagnostics import total_energy
from .options import ConfigError
from .simulate import NonFiniteError


def execute_run(config_path, overrides=(), init=None, out=None, log=print) -> Path:
    """Validate, build the scene, run and write the output file; returns its path."""
    import jax

    jax.config.update("jax_enable_x64", True)  # diagnostics are float64 whatever the precision

    from . import __version__
    from .config import load_config, to_toml
    from .experiment import build
    from .io import write_run

    config = load_config(config_path, list(overrides), init)
    if out is None:
        out = Path("results") / f"{Path(config_path).stem if config_path else 'run'}.h5"
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a directory; give a file name such as run.h5")
    exp = build(config)
    log(f"jaxapic run: {exp.scheme.name} ({exp.scheme.kernel.name}), {exp.physics.model}, "
        f"{exp.grid.ndim}D grid {list(exp.grid.shape)}, {exp.particles.num} particles, "
        f"{config.time.steps} steps of dt = {exp.dt:.4g}, {config.precision}")
    start = time.perf_counter()
    run = exp.run()
    elapsed = time.perf_counter() - start
    path = write_run(out, run.diagnostics, run.frames, to_toml(exp.resolved_config), __version__)
    log(summary(run.diagnostics, elapsed))
    log(f"wrote {path} and {path.with_suffix('.xdmf')}")
    return path


def summary(d: dict, elapsed: float) -> str:
    """One paragraph: wall time, angular momentum and energy drift, clamped particles, max CFL."""
    L0, L1 = np.atleast_1d(d["angular_momentum"][0]), np.atleast_1d(d["angular_momentum"][-1])
    energy = total_energy(d)
    E0 = energy[0]
    lines = [f"  {elapsed:.2f} s (compile included); angular momentum {np.round(L0, 12).tolist()} -> "
             f"{np.round(L1, 12).tolist()}, "
             f"total energy change {(energy[-1] - E0) / max(abs(E0), 1e-300):+.3e} (relative), "
             f"max |v| dt / dx {np.max(d['cfl']):.3g}"]
    clamped = np.asarray(d["out_of_domain"])
    if clamped.any():
        lines.append(f"  warning: particles left the grid and were clamped back {int(clamped.sum())} times "
                     f"(first at step {int(np.argmax(clamped > 0))}); see /diagnostics/out_of_domain")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxapic", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one experiment from a TOML config")
    run.add_argument("config", help="TOML config file (configs/*.toml)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config key, e.g. --set scheme.name=pic (repeatable)")
    run.add_argument("--init", metavar="INIT.h5", help="initial-state file (sets scene.kind = file)")
    run.add_argument("--out", metavar="OUT.h5", help="output file (default results/<config>.h5)")
    sweep = sub.add_parser("sweep", help="run the cartesian product of swept values, batched")
    sweep.add_argument("config", help="TOML config file")
    sweep.add_argument("--over", action="append", default=[], metavar="KEY=V1,V2,...",
                       help="a key and its values (repeatable; the runs are the cartesian product)")
    sweep.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sweep.add_argument("--out", required=True, metavar="DIR", help="folder for run_*.h5 and summary.*")
    plot = sub.add_parser("plot", help="energy and momentum of one or more runs over time")
    plot.add_argument("runs", nargs="+", metavar="OUT.h5")
    plot.add_argument("--out", required=True, metavar="FIG.png")
    render = sub.add_parser("render", help="animate a run's particles, coloured by speed")
    render.add_argument("run", metavar="OUT.h5")
    render.add_argument("--out", required=True, metavar="ANIM.gif")
    info = sub.add_parser("info", help="config, dataset shapes and final diagnostics of a run")
    info.add_argument("run", metavar="OUT.h5")
    cfg = sub.add_parser("config", help="document the config keys")
    cfg.add_argument("--describe", action="store_true", help="print every key as a Markdown table")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "run":
            execute_run(args.config, args.set, args.init, args.out)
        elif args.command == "sweep":
            import jax

            jax.config.update("jax_enable_x64", True)
            from .sweep import run_sweep

            run_sweep(args.config, args.set, args.over, args.out)
        elif args.command in ("plot", "render", "info"):
            from . import plotting

            runs = args.runs if args.command == "plot" else [args.run]
            missing = [r for r in runs if not Path(r).is_file()]
            if missing:
                raise ConfigError(f"{missing[0]}: no such output file")
            if args.command == "plot":
                print(f"wrote {plotting.plot_runs(runs, args.out)}")
            elif args.command == "render":
                print(f"wrote {plotting.render_run(args.run, args.out)}")
            else:
                print(plotting.describe_run(args.run))
        elif args.command == "config":
            from .config import describe

            print(describe())
    except ConfigError as err:
        print(f"jaxapic: error: {err}", file=sys.stderr)
        return 2
    except NonFiniteError as err:
        print(f"jaxapic: run failed: {err}; no output written", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
