"""Cost of a gradient through a whole run: wall time against the forward run, and memory with
reverse-mode checkpointing.

The gradient of ``final_kinetic_energy`` by the traced parameters (`jaxapic.gradients.run_objective`,
``jax.grad`` by `Params`) through --steps steps of --config, with
``diffrax.RecursiveCheckpointAdjoint(checkpoints=k)`` for k = steps (every state stored: no
recomputation) and each --checkpoints value. Memory is XLA's plan for the compiled function
(``compiled.memory_analysis()``: temporaries + outputs + arguments), the peak the run allocates
beyond the Python process. Each function is compiled once (timed apart), then run --repeats times;
medians with min and max.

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


def measure(fn, args, repeats):
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    mem = compiled.memory_analysis()
    peak = mem.temp_size_in_bytes + mem.output_size_in_bytes + mem.argument_size_in_bytes
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return compile_s, statistics.median(times), min(times), max(times), peak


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
          f"{platform.processor() or platform.machine()}; median of {args.repeats} (min, max)")
    print(f"{'':28s} {'compile s':>9s} {'run s':>8s} {'(min, max)':>16s} {'vs forward':>10s} "
          f"{'memory MB':>10s} {'vs forward':>10s}")
    forward = experiment_objective(exp, "final_kinetic_energy")
    base = measure(forward, inputs, args.repeats)
    rows = [("forward", base)]
    for k in [args.steps, *args.checkpoints]:
        adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=k)
        f = experiment_objective(exp, "final_kinetic_energy", adjoint=adjoint)
        label = f"gradient, checkpoints={k}" + (" (all)" if k == args.steps else "")
        rows.append((label, measure(jax.grad(f, argnums=1), inputs, args.repeats)))
    for label, (c, med, lo, hi, peak) in rows:
        print(f"{label:28s} {c:9.2f} {med:8.2f} ({lo:6.2f}, {hi:6.2f}) {med / base[1]:9.2f}x "
              f"{peak / 2**20:10.1f} {peak / base[4]:9.2f}x", flush=True)
    return rows


if __name__ == "__main__":
    main()
