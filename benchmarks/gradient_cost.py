"""Cost of a gradient through a whole run: wall time against the forward run, and memory with
reverse-mode checkpointing.

The gradient of ``final_kinetic_energy`` by the traced parameters (`jaxapic.gradients.run_objective`,
``jax.grad`` by `Params`) through --steps steps of --config, with
``diffrax.RecursiveCheckpointAdjoint(checkpoints=k)`` for k = steps (every state stored: no
recomputation) and each --checkpoints value. Memory is XLA's plan for the compiled function
(``compiled.memory_analysis()``: temporaries + outputs + arguments), the peak the run allocates
beyond the Python process. Each function is compiled once (timed apart) and warmed up; then
--repeats rounds run each once, and a gradient's "vs forward" is the median over the rounds of its
time over the forward run's in the same round (this machine's speed moved by up to 2x within
minutes). Times are medians with min and max.

    python benchmarks/gradient_cost.py [--config configs/mpm88.toml] [--steps 2000] [--checkpoints 64 16]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402

from jaxapic.app.build import build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.app.grad import experiment_objective  # noqa: E402


def compile_program(fn, args):
    """(compiled, compile seconds, XLA's planned peak bytes: temporaries + outputs + arguments)."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    mem = compiled.memory_analysis()
    jax.block_until_ready(compiled(*args))  # warm up
    return compiled, compile_s, mem.temp_size_in_bytes + mem.output_size_in_bytes + mem.argument_size_in_bytes


def measure(programs: dict, args, repeats: int) -> dict:
    """Each compiled program run once per round, `repeats` rounds (the machine's changes of speed fall
    on all of them): {label: (compile s, median s, min s, max s, peak bytes, median over the rounds
    of the run's time over the first program's in the same round)}."""
    times = {label: [] for label in programs}
    for _ in range(repeats):
        for label, (compiled, _, _) in programs.items():
            start = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times[label].append(time.perf_counter() - start)
    first = times[next(iter(programs))]
    return {label: (compile_s, statistics.median(times[label]), min(times[label]), max(times[label]), peak,
                    statistics.median([t / f for t, f in zip(times[label], first, strict=True)]))
            for label, (_, compile_s, peak) in programs.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/mpm88.toml")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--checkpoints", type=int, nargs="*", default=[64, 16])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    exp = build(load_config(args.config, [*args.set, f"time.steps={args.steps}"]))
    inputs = (exp.particles, exp.params, exp.dt)
    print(f"{args.config}: {exp.particles.num} particles, {args.steps} steps, {exp.config.precision}; "
          f"jax {jax.__version__}, {jax.devices()[0].platform}, "
          f"{platform.processor() or platform.machine()}; "
          f"median of {args.repeats} interleaved rounds (min, max)")
    print(f"{'':28s} {'compile s':>9s} {'run s':>8s} {'(min, max)':>16s} {'vs forward':>10s} "
          f"{'memory MB':>10s} {'vs forward':>10s}")
    programs = {"forward": compile_program(experiment_objective(exp, "final_kinetic_energy"), inputs)}
    for k in [args.steps, *args.checkpoints]:
        adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=k)
        f = experiment_objective(exp, "final_kinetic_energy", adjoint=adjoint)
        label = f"gradient, checkpoints={k}" + (" (all)" if k == args.steps else "")
        programs[label] = compile_program(jax.grad(f, argnums=1), inputs)
    rows = list(measure(programs, inputs, args.repeats).items())
    base_peak = rows[0][1][4]
    for label, (c, med, lo, hi, peak, ratio) in rows:
        print(f"{label:28s} {c:9.2f} {med:8.2f} ({lo:6.2f}, {hi:6.2f}) {ratio:9.2f}x "
              f"{peak / 2**20:10.1f} {peak / base_peak:9.2f}x", flush=True)
    return rows


if __name__ == "__main__":
    main()
