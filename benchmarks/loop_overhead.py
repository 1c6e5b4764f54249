"""Forward cost of the diffrax time loop against a plain ``lax.scan`` of the same step.

jaxapic's one time loop is ``loop.solve`` (``diffrax.diffeqsolve`` with `StepSolver`,
``SaveAt(steps=True, fn=observe)``), so that gradients get diffrax's checkpointed adjoint. This
measures what that costs a forward run: both loops take the same steps and record the same
diagnostics; each is compiled once (timed apart), then run ``--repeats`` times interleaved, with
``block_until_ready``; medians, min and max are reported with the ratio diffrax / scan.

    python benchmarks/loop_overhead.py [--config configs/mpm88.toml] [--steps 200] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)

from jaxapic.app.build import build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.loop import solve  # noqa: E402


def scan_loop(state, params, dt, exp, length):
    """The reference: the same step and diagnostics in a ``lax.scan``."""
    step = exp.model.step_function()

    def one(s, _):
        s = step(s, params, dt)
        return s, exp.model.observe(s, params, dt)

    return jax.lax.scan(one, state, None, length)


def diffrax_loop(state, params, dt, exp, length):
    return solve(state, params, dt, exp.model, length)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/mpm88.toml")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    exp = build(load_config(args.config, args.set))
    state = exp.initial_state()
    loops = {name: jax.jit(partial(f, exp=exp, length=args.steps))
             for name, f in (("scan", scan_loop), ("diffrax", diffrax_loop))}
    compiled, times = {}, {name: [] for name in loops}
    for name, f in loops.items():
        start = time.perf_counter()
        compiled[name] = f.lower(state, exp.params, exp.dt).compile()
        print(f"{name:8s} compile {time.perf_counter() - start:.2f} s")
    for _ in range(args.repeats):
        for name, f in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(f(state, exp.params, exp.dt))
            times[name].append(time.perf_counter() - start)
    print(f"{args.config} ({exp.particles.num} particles, {exp.config.precision}), {args.steps} steps, "
          f"{jax.devices()[0].platform}, median of {args.repeats} (min, max):")
    med = {name: statistics.median(t) for name, t in times.items()}
    for name, t in times.items():
        print(f"  {name:8s} {med[name] * 1e3:9.1f} ms ({min(t) * 1e3:.1f}, {max(t) * 1e3:.1f})  "
              f"{args.steps / med[name]:8.0f} steps/s")
    print(f"  diffrax / scan = {med['diffrax'] / med['scan']:.3f}")


if __name__ == "__main__":
    main()
