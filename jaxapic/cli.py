"""The ``jaxapic`` command (also ``python -m jaxapic``).

    jaxapic run CONFIG.toml [--set KEY=VALUE ...] [--init INIT.h5] [--out OUT.h5] [--quiet]
    jaxapic run --resume OUT.h5
    jaxapic sweep CONFIG.toml --over KEY=V1,V2,... [--over ...] [--set KEY=VALUE ...] --out DIR
    jaxapic plot OUT.h5 [OUT2.h5 ...] --out FIG.png
    jaxapic render OUT.h5 --out ANIM.gif     (or .mp4 when an ffmpeg encoder is present)
    jaxapic info OUT.h5
    jaxapic grad CONFIG.toml --objective NAME --wrt KEY [--wrt ...] [--set ...] [--checkpoints K] [--check]
    jaxapic config [--describe]

Bad input (config keys, scene, initial-state file) is reported as ``jaxapic: error: ...`` with
exit status 2 before anything is computed or written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from .diagnostics import total_energy
from .options import ConfigError
from .simulate import NonFiniteError


def execute_run(config_path=None, overrides=(), init=None, out=None, log=print, progress=False,
                resume=None) -> Path:
    """Validate, build the scene, run and write the output file as the run goes; returns its path.

    The output is checkpointed at every frame (complete = False until the end); with `resume` (an
    output file of a run that was cut short) the run continues from its last checkpoint and ends
    bit for bit as the uninterrupted run would have. A NaN stops the run and removes the file, and
    so does a failure to complete the file or its sidecar once the run is done. A run too large for
    the machine's memory is refused before anything is compiled or written.
    """
    import jax

    jax.config.update("jax_enable_x64", True)  # diagnostics are float64 whatever the precision

    from . import __version__
    from .config import load_config, parse_config, to_toml
    from .experiment import build, check_memory
    from .io import RunWriter, read_run, restore_state, state_arrays, write_xdmf
    from .simulate import frame_arrays, run_segments

    if resume is not None:
        given = [name for name, v in (("CONFIG", config_path), ("--set", overrides), ("--init", init),
                                      ("--out", out)) if v]
        if given:
            raise ConfigError(f"--resume continues the run stored in {resume}, with its own config; "
                              f"drop {', '.join(given)}")
        writer, arrays = RunWriter.reopen(resume)
        try:
            exp = build(parse_config(tomllib.loads(writer.file.attrs["config"])))
            check_memory([exp], frames_held=False)  # the frames go to the file as the run goes
            state = restore_state(exp.initial_state(), arrays)
        except BaseException:
            writer.close()
            raise
        start, path = int(arrays["step"]), Path(resume)
    else:
        if config_path is None:
            raise ConfigError("jaxapic run needs a CONFIG.toml (or --resume OUT.h5)")
        config = load_config(config_path, list(overrides), init)
        path = Path(out) if out is not None else Path("results") / f"{Path(config_path).stem}.h5"
        if path.is_dir():
            raise ConfigError(f"--out {str(path)!r} is a directory; give a file name such as run.h5")
        exp = build(config)
        check_memory([exp], frames_held=False)
        state, start = exp.initial_state(), 0
        writer = RunWriter.create(path, to_toml(exp.resolved_config), __version__)
    t, devices = exp.config.time, exp.particle_devices
    log(f"jaxapic run: {exp.scheme.name} ({exp.scheme.kernel.name}), {exp.physics.model}, "
        f"{exp.grid.ndim}D grid {list(exp.grid.shape)}, {exp.particles.num} particles, "
        f"{t.steps} steps of dt = {exp.dt:.4g}, {exp.config.precision}, diagnostics every "
        f"{t.diagnostics_every} steps, particles on {devices} device(s)"
        + (f"; resuming {path} at step {start}" if resume is not None else ""))

    def write_segment(state, obs, steps):
        frame = {k: v[None] for k, v in frame_arrays(state).items()}
        writer.append({"time": steps * exp.dt, "step": steps, **obs},
                      {"step": steps[-1:], "time": steps[-1:] * exp.dt, **frame})
        writer.checkpoint(state_arrays(state))

    begin = time.perf_counter()
    try:
        run_segments(exp.scheme, exp.physics, exp.boundary, exp.grid, state, exp.params, exp.dt, t.steps,
                     t.save_every, start=start, progress=progress, on_segment=write_segment,
                     diagnostics_every=t.diagnostics_every, devices=devices)
    except NonFiniteError:
        writer.close()
        path.unlink(missing_ok=True)
        raise
    except BaseException:  # killed or interrupted: the file stays, incomplete and resumable
        writer.close()
        log(f"stopped; continue with: jaxapic run --resume {path}")
        raise
    elapsed = time.perf_counter() - begin
    try:
        writer.finish()
        write_xdmf(path)
    except BaseException:  # the run is done but its files could not be completed: leave none
        writer.close()
        path.unlink(missing_ok=True)
        raise
    log(summary(read_run(path)["diagnostics"], elapsed))
    log(f"wrote {path} and {path.with_suffix('.xdmf')}")
    return path


def execute_grad(args) -> dict:
    """The JSON object of ``jaxapic grad``: objective, value, grad (and with --check the finite
    differences and relative errors)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from .config import load_config
    from .experiment import build
    from .gradients import gradient

    exp = build(load_config(args.config, list(args.set)))
    target = None
    if args.target is not None:
        from .io import read_initial_state

        target = np.asarray(read_initial_state(args.target, exp.grid.ndim).x)
    result = gradient(exp, args.objective, args.wrt, args.component, target, args.checkpoints, args.mode,
                      args.check, progress=not args.quiet and sys.stderr.isatty())
    return result.as_json()


def summary(d: dict, elapsed: float) -> str:
    """One paragraph: wall time, angular momentum and energy drift, clamped particles, max CFL."""
    L0, L1 = np.atleast_1d(d["angular_momentum"][0]), np.atleast_1d(d["angular_momentum"][-1])
    energy = total_energy(d)
    E0 = energy[0]
    lines = [f"  {elapsed:.2f} s (compile included); angular momentum {np.round(L0, 12).tolist()} -> "
             f"{np.round(L1, 12).tolist()}, "
             f"total energy change {(energy[-1] - E0) / max(abs(E0), 1e-300):+.3e} (relative), "
             f"max CFL number (wave speed + max |v|) dt / dx {np.max(d['cfl']):.3g}"]
    clamped = np.asarray(d["out_of_domain"])
    if clamped.any():
        first = int(d["step"][np.argmax(clamped > 0)])
        lines.append(f"  warning: particles left the grid and were clamped back {int(clamped.sum())} times "
                     f"(first recorded at step {first}); see /diagnostics/out_of_domain")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxapic", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one experiment from a TOML config")
    run.add_argument("config", nargs="?", help="TOML config file (configs/*.toml)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config key, e.g. --set scheme.name=pic (repeatable)")
    run.add_argument("--init", metavar="INIT.h5", help="initial-state file (sets scene.kind = file)")
    run.add_argument("--out", metavar="OUT.h5", help="output file (default results/<config>.h5)")
    run.add_argument("--resume", metavar="OUT.h5", help="continue a run that was cut short from its last "
                     "checkpoint (no CONFIG, --set, --init or --out)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep = sub.add_parser("sweep", help="run the cartesian product of swept values, batched")
    sweep.add_argument("config", help="TOML config file")
    sweep.add_argument("--over", action="append", default=[], metavar="KEY=V1,V2,...",
                       help="a key and its values (repeatable; the runs are the cartesian product)")
    sweep.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sweep.add_argument("--out", required=True, metavar="DIR", help="folder for run_*.h5 and summary.*")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    plot = sub.add_parser("plot", help="energy and momentum of one or more runs over time")
    plot.add_argument("runs", nargs="+", metavar="OUT.h5")
    plot.add_argument("--out", required=True, metavar="FIG.png")
    render = sub.add_parser("render", help="animate a run's particles, coloured by speed")
    render.add_argument("run", metavar="OUT.h5")
    render.add_argument("--out", required=True, metavar="ANIM.gif")
    grad = sub.add_parser("grad", help="gradient of a run's objective with respect to config keys (JSON)")
    grad.add_argument("config", help="TOML config file")
    grad.add_argument("--objective", required=True, help="final_kinetic_energy | final_angular_momentum | "
                      "final_center_of_mass | target_positions")
    grad.add_argument("--wrt", action="append", default=[], metavar="KEY",
                      help="a traced config key, e.g. physics.youngs_modulus (repeatable)")
    grad.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    grad.add_argument("--component", type=int, help="axis of final_center_of_mass; 3D final_angular_momentum "
                      "component (default z)")
    grad.add_argument("--target", metavar="FILE.h5", help="/particles/x: the target of target_positions")
    grad.add_argument("--checkpoints", type=int, help="reverse-mode checkpoints (default: diffrax's, "
                      "about log2 of the steps)")
    grad.add_argument("--mode", default="reverse", help="reverse (default) or forward")
    grad.add_argument("--check", action="store_true", help="also central finite differences and the "
                      "relative error")
    grad.add_argument("--quiet", action="store_true", help="no progress bar")
    info = sub.add_parser("info", help="config, dataset shapes and final diagnostics of a run")
    info.add_argument("run", metavar="OUT.h5")
    cfg = sub.add_parser("config", help="document the config keys")
    cfg.add_argument("--describe", action="store_true", help="print every key as a Markdown table")
    return parser


def use_host_devices(args) -> None:
    """As the ``jaxapic`` program (not when `main` is called with arguments): before JAX starts,
    give a ``run`` as many host CPU devices as its config's ``devices`` asks (0: one per core), for
    its particles to be split over. Nothing when XLA_FLAGS sets a host device count, when a backend
    has started, or when the config does not load (the run reports that)."""
    if args.command != "run":
        return
    from .config import load_config, parse_config
    from .xla_setup import start_host_devices

    try:
        if args.resume is not None:
            import h5py

            with h5py.File(args.resume, "r") as f:
                config = parse_config(tomllib.loads(f.attrs["config"]))
        else:
            config = load_config(args.config, list(args.set), args.init)
    except Exception:  # noqa: BLE001  (execute_run reports a bad config or file)
        return
    start_host_devices(config.devices or os.cpu_count() or 1)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if argv is None:
        use_host_devices(args)
    try:
        if args.command == "run":
            execute_run(args.config, args.set, args.init, args.out, progress=not args.quiet,
                        resume=args.resume)
        elif args.command == "sweep":
            import jax

            jax.config.update("jax_enable_x64", True)
            from .sweep import run_sweep

            run_sweep(args.config, args.set, args.over, args.out, progress=not args.quiet)
        elif args.command == "grad":
            print(json.dumps(execute_grad(args)))
        elif args.command in ("plot", "render", "info"):
            from . import plotting
            from .io import open_output

            runs = args.runs if args.command == "plot" else [args.run]
            for run in runs:  # missing, not HDF5, or not written by jaxapic: a ConfigError
                open_output(run).close()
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
        if args.command == "grad":
            print(f"jaxapic: gradient failed: {err}", file=sys.stderr)
        else:
            print(f"jaxapic: run failed: {err}; no output written", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("jaxapic: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
