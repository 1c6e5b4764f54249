"""Forward cost of jaxapic's two time loops against a plain ``lax.scan`` of the same step.

Runs and sweeps go through runs' loop (``loop.advance_core``: a ``lax.fori_loop`` over the
records, each a while loop of k steps then ``observe``), gradients through ``loop.solve``
(``diffrax.diffeqsolve`` with `StepSolver`, ``SaveAt(steps=True, fn=observe)``), for diffrax's
checkpointed adjoint. This measures what each costs a forward run with the diagnostics recorded
every step (k = 1): all three take the same steps and record the same diagnostics. Each is built
once from cleared caches, its tracing, lowering and XLA compile timed apart; then all are run
``--repeats`` times interleaved, with ``block_until_ready``; medians, min and max, and the ratios
to the scan.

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
from jaxapic.loop import advance_core, solve  # noqa: E402


def scan_loop(state, params, dt, exp, length):
    """The reference: the same step and diagnostics in a ``lax.scan``."""
    step = exp.model.step_function()

    def one(s, _):
        s = step(s, params, dt)
        return s, exp.model.observe(s, params, dt)

    return jax.lax.scan(one, state, None, length)


def runs_loop(state, params, dt, exp, length):
    return advance_core(state, params, dt, exp.model, length)


def diffrax_loop(state, params, dt, exp, length):
    return solve(state, params, dt, exp.model, length)


LOOPS = (("scan", scan_loop), ("runs' loop", runs_loop), ("diffrax", diffrax_loop))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/mpm88.toml")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    exp = build(load_config(args.config, args.set))
    state = exp.initial_state()
    inputs = (state, exp.params, exp.dt)
    compiled, build_s, times = {}, {}, {name: [] for name, _ in LOOPS}
    for name, f in LOOPS:
        f = jax.jit(partial(f, exp=exp, length=args.steps))
        jax.clear_caches()  # no loop reuses another's traces of the step's inner functions
        start = time.perf_counter()
        traced = f.trace(*inputs)
        traced_at = time.perf_counter()
        lowered = traced.lower()
        lowered_at = time.perf_counter()
        compiled[name] = lowered.compile()
        build_s[name] = (traced_at - start, lowered_at - traced_at, time.perf_counter() - lowered_at)
        jax.block_until_ready(compiled[name](*inputs))  # warm up
    for _ in range(args.repeats):
        for name, f in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(f(*inputs))
            times[name].append(time.perf_counter() - start)
    print(f"{args.config} ({exp.particles.num} particles, {exp.config.precision}), {args.steps} steps, "
          f"{jax.devices()[0].platform}, median of {args.repeats} (min, max); trace, lower, compile s:")
    med = {name: statistics.median(t) for name, t in times.items()}
    for name, t in times.items():
        trace, lower, xla = build_s[name]
        print(f"  {name:10s} {med[name] * 1e3:9.1f} ms ({min(t) * 1e3:.1f}, {max(t) * 1e3:.1f})  "
              f"{args.steps / med[name]:8.0f} steps/s  x{med[name] / med['scan']:.3f} of the scan;  "
              f"built in {trace:.2f} + {lower:.2f} + {xla:.2f} s")


if __name__ == "__main__":
    main()
