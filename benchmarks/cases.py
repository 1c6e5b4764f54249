"""One timed benchmark case: a config (with ``--set`` overrides) run through jaxapic's own loop
(``loop.advance_core``: the step, the diagnostics every ``time.diagnostics_every`` steps and the
particles split over the host's cores, what ``jaxapic run`` executes).

The loop of `steps` steps is compiled once (``lower().compile()``, timed apart), run once to warm
up, then `repeats` times from the same initial state with ``block_until_ready``. Reported: compile
seconds, steps/s and particle-updates/s (particles x steps / s) as median, min and max, and the
process's peak resident memory (``ru_maxrss``, meaningful when the case runs in a process of its
own: ``python -m benchmarks.cases CONFIG --steps N --repeats R --set KEY=VALUE ... --json``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)  # as `jaxapic run` does: diagnostics in float64

from jaxapic.xla_setup import start_host_devices  # noqa: E402

# as the jaxapic program does for the default devices = 0: one host device per core, for a run's
# particles to be split over (left alone when imported after JAX started, as in the tests)
start_host_devices(os.cpu_count() or 1)

from jaxapic.app.build import Experiment, build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.loop import advance_core  # noqa: E402

# dt of configs/mpm88.toml at dx = 1/128; it scales with dx so the CFL number stays the same
MPM88_DX, MPM88_DT = 1.0 / 128, 2e-4


def mpm88(particles: int, cells: int, precision: str = "float32") -> list[str]:
    """Overrides of configs/mpm88.toml for `particles` in the same block on a cells^2 grid."""
    dx = 1.0 / cells
    return [f"precision={precision}", f"grid.shape=[{cells},{cells}]", f"grid.dx={dx!r}",
            f"time.dt={MPM88_DT * dx / MPM88_DX!r}", f"scene.count={particles}",
            f"scene.particle_volume={(dx / 2) ** 2!r}"]


def elastic_block_3d(particles: int, cells: int, precision: str = "float32") -> list[str]:
    """Overrides of configs/falling_block.toml: a neo-Hookean block of `particles` falling in a
    sticky cells^3 box."""
    dx = 1.0 / cells
    return [f"precision={precision}", f"grid.shape=[{cells},{cells},{cells}]", f"grid.dx={dx!r}",
            "physics.gravity=[0.0,-9.8,0.0]", "scene.lo=[0.3,0.4,0.3]", "scene.hi=[0.7,0.7,0.7]",
            f"scene.count={particles}", "scene.velocity=[0.0,-1.0,0.0]",
            f"scene.particle_volume={(dx / 2) ** 3!r}"]


def loop(exp: Experiment, steps: int):
    """`jaxapic run`'s loop: the step and the diagnostics every ``time.diagnostics_every`` steps, the
    particles split over ``exp.particle_devices``."""
    return jax.jit(partial(advance_core, model=exp.model, length=steps,
                           diagnostics_every=exp.config.time.diagnostics_every, devices=exp.particle_devices))


def time_case(config: str, overrides: list[str], steps: int, repeats: int) -> dict:
    """Compile and run one case; see the module docstring."""
    exp = build(load_config(config, overrides))
    state = exp.initial_state()
    start = time.perf_counter()
    compiled = loop(exp, steps).lower(state, exp.params, exp.dt).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(state, exp.params, exp.dt))
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(state, exp.params, exp.dt))
        seconds.append(time.perf_counter() - start)
    rate = sorted(steps / s for s in seconds)
    n = exp.particles.num
    return {"config": config, "overrides": overrides, "particles": n, "grid": list(exp.grid.shape),
            "scheme": exp.scheme.name, "kernel": exp.scheme.kernel.name, "precision": exp.config.precision,
            "devices": exp.particle_devices,
            "steps": steps, "repeats": repeats, "compile_s": compile_s,
            "steps_per_s": {"median": statistics.median(rate), "min": rate[0], "max": rate[-1]},
            "updates_per_s": statistics.median(rate) * n,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("config")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = parser.parse_args(argv)
    result = time_case(args.config, args.set, args.steps, args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        s = result["steps_per_s"]
        print(f"{args.config} {result['particles']} particles {result['grid']}: {s['median']:.1f} steps/s "
              f"({s['min']:.1f}, {s['max']:.1f}), compile {result['compile_s']:.2f} s, "
              f"peak RSS {result['peak_rss_mb']:.0f} MB")
    return result


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
