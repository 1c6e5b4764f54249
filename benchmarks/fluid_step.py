"""Steps/s of the incompressible dam break (MAC grid, pressure projection) and the share of the step
time the pressure solve takes: 2D at 128^2 cells and 3D at 64^3 cells, float32 by default.

Each case is ``configs/dam_break*.toml`` rescaled to the grid (column a = 3 cells / 16 wide, 2a high;
in 3D half the tank deep), run ``--warmup`` steps into the collapse so the solve sees a moving
free surface. Then, each compiled once (timed apart) and run ``--repeats`` times with
``block_until_ready``: ``--steps`` steps through jaxapic's loop, and the pressure projection alone
on the face velocities of the state reached (its inputs computed beforehand). Medians, min and max.

    python benchmarks/fluid_step.py [--cases 2d,3d] [--steps 20] [--repeats 5] [--precision float32]
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)

from jaxapic import mac  # noqa: E402
from jaxapic.app.build import build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.dynamics import wall_thickness  # noqa: E402
from jaxapic.dynamics.incompressible import accelerate_faces  # noqa: E402
from jaxapic.loop import solve  # noqa: E402
from jaxapic.physics import fluid  # noqa: E402

CASES = {"2d": ("configs/dam_break.toml", 128), "3d": ("configs/dam_break_3d.toml", 64)}


def case_overrides(dim: str, cells: int, precision: str) -> list[str]:
    """The dam break on `cells` cells per axis (a unit box), column a = 3/16 of it wide (as in
    configs/dam_break.toml)."""
    d = 2 if dim == "2d" else 3
    dx = 1.0 / cells
    wall = 2 * dx
    a = (3 * cells // 16) * dx
    size = [a, 2 * a] + ([0.5 - wall] if d == 3 else [])
    return [f"grid.shape={[cells + 1] * d}", f"grid.dx={dx}", f"scene.lo={[wall] * d}", f"scene.size={size}",
            f"precision={precision}"]


def timed(f, *args, repeats: int):
    compiled_at = time.perf_counter()
    compiled = f.lower(*args).compile()
    compile_s = time.perf_counter() - compiled_at
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return compile_s, times


def projection_inputs(exp, state):
    """P2G, gravity and labels of `state`: what the pressure projection of its next step gets."""
    grid = mac.MACGrid(exp.grid)
    solid = fluid.solid_cells(grid, wall_thickness(exp.model.walls))
    faces = fluid.open_faces(solid)
    p = state.particles
    velocity = accelerate_faces(mac.p2g(exp.scheme, p, grid), faces, exp.params.gravity, exp.dt)
    return grid, faces, velocity, fluid.label_cells(p.x, grid, solid)


def measure(dim: str, cells: int, steps: int, warmup: int, repeats: int, precision: str) -> dict:
    config, _ = CASES[dim]
    exp = build(load_config(config, case_overrides(dim, cells, precision)))
    def advance(state, length):
        return solve(state, exp.params, exp.dt, exp.model, length)

    state = exp.initial_state()
    if warmup:
        state, _ = jax.jit(partial(advance, length=warmup))(state)
    compile_s, step_times = timed(jax.jit(partial(advance, length=steps)), state, repeats=repeats)
    grid, faces, velocity, labels = projection_inputs(exp, state)
    ph = exp.model.dynamics
    project = jax.jit(lambda u, labels: fluid.project(u, labels, faces, grid, exp.dt, ph.pressure_tolerance,
                                                        ph.pressure_max_iterations))
    _, solve_times = timed(project, velocity, labels, repeats=repeats)
    _, stats = project(velocity, labels)
    step_s = statistics.median(step_times) / steps
    solve_s = statistics.median(solve_times)
    return {"case": f"{dim} {cells}^{2 if dim == '2d' else 3}", "particles": exp.particles.num,
            "compile s": compile_s, "steps/s": 1 / step_s,
            "steps/s min": steps / max(step_times), "steps/s max": steps / min(step_times),
            "pressure share": solve_s / step_s, "CG iterations": int(stats.iterations)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="2d,3d", help="comma-separated: 2d, 3d")
    parser.add_argument("--cells", type=int, default=None, help="cells per axis; default 128 (2D), 64 (3D)")
    parser.add_argument("--steps", type=int, default=20, help="steps per timed run")
    parser.add_argument("--warmup", type=int, default=60, help="steps run before timing")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--precision", default="float32", choices=("float32", "float64"))
    args = parser.parse_args(argv)
    print(f"{jax.devices()[0].device_kind} ({jax.devices()[0].platform}), jax {jax.__version__}, "
          f"{args.precision}, {args.steps} steps per run, median of {args.repeats} (min, max)")
    print(f"{'case':10s} {'particles':>9s} {'compile s':>9s} {'steps/s':>21s} {'pressure share':>14s} "
          f"{'CG iterations':>13s}")
    rows = []
    for dim in args.cases.split(","):
        row = measure(dim, args.cells or CASES[dim][1], args.steps, args.warmup, args.repeats, args.precision)
        rows.append(row)
        print(f"{row['case']:10s} {row['particles']:9d} {row['compile s']:9.2f} {row['steps/s']:7.2f} "
              f"({row['steps/s min']:.2f}, {row['steps/s max']:.2f}) {row['pressure share']:14.0%} "
              f"{row['CG iterations']:13d}", flush=True)
    return rows


if __name__ == "__main__":
    main()
