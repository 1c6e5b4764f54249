"""Steps per second of jaxapic's mpm88 step against the Taichi and Warp CPU peers, float32, interleaved.

For each size (particles, grid nodes per axis) the mpm88 config is scaled: dx = 1 / cells,
dt = 2e-4 * dx / (1/128) (dt in proportion to dx keeps the CFL number (c + |v|) dt / dx of the 128^2
config, 0.54; at 256^2 dt = 1e-4), particle_volume = (dx / 2)^2, the same
falling block [0.2, 0.6]^2 with `particles` particles. jaxapic runs its own loop (``loop.solve``,
with its diagnostics every ``time.diagnostics_every`` steps and the particles split over the
host's cores, as ``jaxapic run`` does) jit-compiled for `steps`
steps, its compile timed apart; each peer is built from the same initial particles and warmed up
(its compile timed apart). Then `repeats` rounds run jaxapic, Taichi, Warp, jaxapic, Taichi, Warp, ...
each from the same initial particles (the peers are reloaded untimed before each run), each run
ending synchronised (``block_until_ready``, ``ti.sync``, ``wp.synchronize_device``).

Ratios are jaxapic's steps/s over the peer's, taken round by round (same round, same machine load),
reported as their median (min, max). As ``jaxapic run`` does, float64 is enabled for the diagnostics;
the step itself is float32. Taichi uses every core (``taichi`` with mpm88's atomic adds,
``taichi_chunked`` with one particle range and grid copy per thread); Warp's CPU backend runs kernels
on one thread.

    python -m benchmarks.peers.timing [--sizes 8192:128,32768:256] [--repeats 5] [--steps 200]
        [--peers taichi,taichi_chunked,warp] [--step-only]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import platform
import statistics
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)  # as `jaxapic run` does: diagnostics in float64

from benchmarks.cases import loop as benchmarks_loop  # noqa: E402
from benchmarks.cases import mpm88  # noqa: E402
from jaxapic.app.build import Experiment, build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402

from .check_trajectories import PEERS, make_peer  # noqa: E402

SIZES = ((8192, 128), (32768, 256))
mpm88_overrides = mpm88  # the scaled configs/mpm88.toml of the whole benchmark suite


def mpm88_experiment(particles: int, cells: int, precision: str = "float32",
                     config: str = "configs/mpm88.toml") -> Experiment:
    """The scaled mpm88 experiment (see `mpm88_overrides`)."""
    return build(load_config(config, mpm88_overrides(particles, cells, precision)))


class JaxapicRunner:
    """jaxapic's loop for `steps` steps, compiled once; `run()` times nothing, it just runs."""

    name = "jaxapic"

    def __init__(self, exp: Experiment, steps: int):
        self.exp, self.state = exp, exp.initial_state()
        loop = benchmarks_loop(exp, steps)  # jaxapic run's loop, as benchmarks.cases times it
        start = time.perf_counter()
        self.compiled = loop.lower(self.state, exp.params, exp.dt).compile()
        self.compile_s = time.perf_counter() - start
        self.run()  # first call: allocations, thread pools

    def reset(self):
        pass  # every run starts from self.state: the loop is a pure function

    def run(self):
        jax.block_until_ready(self.compiled(self.state, self.exp.params, self.exp.dt))


class BareStepRunner(JaxapicRunner):
    """jaxapic's step alone in a ``lax.scan`` (no per-step diagnostics): what the loop's diagnostics
    cost, for comparison; not what ``jaxapic run`` executes."""

    name = "jaxapic_step_only"

    def __init__(self, exp: Experiment, steps: int):
        step = exp.model.step_function()

        def loop(state, params, dt):
            return jax.lax.scan(lambda s, _: (step(s, params, dt), None), state, None, steps)[0]

        self.exp, self.state = exp, exp.initial_state()
        start = time.perf_counter()
        self.compiled = jax.jit(loop).lower(self.state, exp.params, exp.dt).compile()
        self.compile_s = time.perf_counter() - start
        self.run()


class PeerRunner:
    """A peer for `steps` steps from `exp`'s initial particles; compile (first step) timed apart."""

    def __init__(self, name: str, exp: Experiment, steps: int):
        self.name, self.steps = name, steps
        start = time.perf_counter()
        self.peer = make_peer(name, exp, np.float32)
        self.peer.step(1)  # compiles the kernels
        self.compile_s = time.perf_counter() - start
        p = exp.initial_state().particles
        self.initial = [np.asarray(a) for a in (p.x, p.v, p.C, p.J)]

    def reset(self):
        self.peer.load(*self.initial)

    def run(self):
        self.peer.step(self.steps)


def summary(values) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def time_size(particles: int, cells: int, repeats: int = 5, steps: int = 200, peers=PEERS,
              step_only: bool = False) -> dict:
    """One size: {"particles", "cells", "steps", "repeats", "dt", "compile_s": {name: s},
    "steps_per_s": {name: {median, min, max}}, "ratio": {peer: {median, min, max}} (jaxapic / peer)}.
    With `step_only`, "jaxapic_step_only" (`BareStepRunner`) joins the rounds (no ratio)."""
    exp = mpm88_experiment(particles, cells)
    runners = [JaxapicRunner(exp, steps)] + ([BareStepRunner(exp, steps)] if step_only else [])
    runners += [PeerRunner(name, exp, steps) for name in peers]
    rates = {r.name: [] for r in runners}
    for _ in range(repeats):
        for r in runners:
            r.reset()
            start = time.perf_counter()
            r.run()
            rates[r.name].append(steps / (time.perf_counter() - start))
    return {
        "particles": particles, "cells": cells, "steps": steps, "repeats": repeats, "dt": exp.dt,
        "compile_s": {r.name: r.compile_s for r in runners},
        "steps_per_s": {name: summary(v) for name, v in rates.items()},
        "ratio": {name: summary([a / b for a, b in zip(rates["jaxapic"], rates[name], strict=True)])
                  for name in peers},
    }


def time_peers(sizes=SIZES, repeats: int = 5, steps: int = 200, peers=PEERS,
               step_only: bool = False) -> list[dict]:
    """`time_size` for each (particles, cells) in `sizes`, float32. Builds float32 Taichi instances:
    a float64 Taichi instance built earlier in this process is invalidated (see ``taichi_mpm88``)."""
    if repeats < 1 or steps < 1:
        raise ValueError(f"repeats = {repeats}, steps = {steps}: both must be >= 1")
    return [time_size(n, c, repeats, steps, peers, step_only) for n, c in sizes]


def machine() -> str:
    """One line: processor, cores and the versions that matter."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    versions = []
    for package in ("jax", "jaxlib", "taichi", "warp-lang"):
        try:
            versions.append(f"{package} {importlib.metadata.version(package)}")
        except importlib.metadata.PackageNotFoundError:
            pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, " + ", ".join(versions)


def table(results: list[dict]) -> str:
    """The results as a Markdown table."""
    lines = ["| particles | grid | code | steps/s, median (min, max) | compile s | jaxapic / code (min, max) "
             "|",
             "|---:|---:|---|---:|---:|---:|"]
    for res in results:
        for name, s in res["steps_per_s"].items():
            ratio = res["ratio"].get(name)
            ratio_text = "" if ratio is None else (f"{ratio['median']:.2f} "
                                                   f"({ratio['min']:.2f}, {ratio['max']:.2f})")
            lines.append(f"| {res['particles']} | {res['cells']}² | {name} | {s['median']:.0f} "
                         f"({s['min']:.0f}, {s['max']:.0f}) | {res['compile_s'][name]:.2f} | {ratio_text} |")
    return "\n".join(lines)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """"8192:128,32768:256" -> [(8192, 128), (32768, 256)]."""
    try:
        return [tuple(int(v) for v in item.split(":")) for item in text.split(",") if item]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sizes {text!r}: expected PARTICLES:CELLS[,...]") from None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=parse_sizes, default=list(SIZES), help="PARTICLES:CELLS[,...]")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--peers", default=",".join(PEERS))
    parser.add_argument("--step-only", action="store_true",
                        help="also time jaxapic's step alone in a lax.scan, without the loop's diagnostics")
    args = parser.parse_args(argv)
    peers = [p for p in args.peers.split(",") if p]
    results = time_peers(args.sizes, args.repeats, args.steps, peers, args.step_only)
    print(f"mpm88, float32, {args.steps} steps per run, {args.repeats} interleaved rounds; {machine()}")
    print(table(results))
    return results


if __name__ == "__main__":
    main()
