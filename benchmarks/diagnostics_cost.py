"""What the per-step float64 diagnostics cost the mpm88 loop, by ``time.diagnostics_every`` k.

The mpm88 case (configs/mpm88.toml through ``benchmarks.cases.mpm88``, float32 state, x64 enabled
so the diagnostics are float64, as ``jaxapic run`` does) at each size, `--steps` steps of:

    step only          the bare step in a ``lax.fori_loop``: no diagnostics
    plain k = 1        ``solve``: diffrax, one step per solver step, recorded (gradients' loop)
    k, no diagnostics  ``advance_core(diagnostics_every=k, save=time)``: the loop of k steps per record
    k                  ``advance_core(diagnostics_every=k)``: what ``jaxapic run`` executes

for k in 1, 2, 5, 10, 20, 50. Each loop is compiled apart (``lower().compile()``), run once to
warm up, then all are run `--repeats` times interleaved with ``block_until_ready``; medians.
Printed per k: steps/s with and without the diagnostics, the diagnostics' share (t_k - t_k,none)
/ t_step and the loop's (t_k,none - t_step) / t_step, t per step. The default
``time.diagnostics_every`` (``config.DIAGNOSTICS_EVERY``) is the smallest k whose diagnostics'
share is <= ~10% at every size.

    python -m benchmarks.diagnostics_cost [--sizes 8192:128,32768:256] [--steps 100] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)  # as `jaxapic run` does: diagnostics in float64

from benchmarks.cases import mpm88  # noqa: E402
from jaxapic.app.build import Experiment, build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.app.reports import markdown_table  # noqa: E402
from jaxapic.loop import advance_core, solve  # noqa: E402

EVERY = (1, 2, 5, 10, 20, 50)


def loops(exp: Experiment, steps: int) -> dict:
    """name -> f(state, params, dt), the cases of the module docstring."""
    step = exp.model.step_function()
    run = partial(advance_core, model=exp.model, length=steps)

    def bare(state, params, dt):
        return jax.lax.fori_loop(0, steps, lambda i, s: step(s, params, dt), state)

    cases = {"step only": bare, "plain k = 1": partial(solve, model=exp.model, length=steps)}
    for k in EVERY:
        cases[f"{k}, no diagnostics"] = partial(run, diagnostics_every=k, save=lambda s: s.time)
        cases[f"{k}"] = partial(run, diagnostics_every=k)
    return cases


def time_size(particles: int, cells: int, steps: int, repeats: int) -> dict:
    """Median seconds per step and compile seconds of every case at one size."""
    exp = build(load_config("configs/mpm88.toml", mpm88(particles, cells)))
    args = (exp.initial_state(), exp.params, exp.dt)
    compiled, compile_s = {}, {}
    for name, f in loops(exp, steps).items():
        start = time.perf_counter()
        compiled[name] = jax.jit(f).lower(*args).compile()
        compile_s[name] = time.perf_counter() - start
        jax.block_until_ready(compiled[name](*args))  # warm up
    seconds = {name: [] for name in compiled}
    for _ in range(repeats):
        for name, f in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(f(*args))
            seconds[name].append(time.perf_counter() - start)
    return {name: (statistics.median(s) / steps, compile_s[name]) for name, s in seconds.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="8192:128,32768:256", help="PARTICLES:CELLS,...")
    parser.add_argument("--steps", type=int, default=100, help="steps per timed run (a multiple of 50)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    print(f"mpm88, float32 state, float64 diagnostics, {jax.devices()[0].platform} "
          f"({jax.device_count()} device(s)), {args.steps} steps, median of {args.repeats}, interleaved\n")
    shares = {k: [] for k in EVERY}
    for size in args.sizes.split(","):
        particles, cells = map(int, size.split(":"))
        t = time_size(particles, cells, args.steps, args.repeats)
        bare, plain = t["step only"][0], t["plain k = 1"][0]
        print(f"({particles}, {cells}^2): step only {1 / bare:.1f} steps/s; plain k = 1 loop with "
              f"diagnostics {1 / plain:.1f} steps/s ({100 * (plain - bare) / bare:+.1f}% of the step)")
        rows = []
        for k in EVERY:
            (with_, compile_s), without = t[f"{k}"], t[f"{k}, no diagnostics"][0]
            shares[k].append((with_ - without) / bare)
            rows.append([k, f"{1 / with_:.1f}", f"{1 / without:.1f}", f"{100 * shares[k][-1]:+.1f}%",
                         f"{100 * (without - bare) / bare:+.1f}%", f"{compile_s:.1f}"])
        print("\n".join(markdown_table(["k", "steps/s", "steps/s, no diagnostics", "diagnostics / step",
                                        "loop / step", "compile s"], rows)))
        print()
    cheap = [k for k in EVERY if max(shares[k]) <= 0.10]
    print("smallest k whose diagnostics cost <= 10% of the step at every size: "
          + (str(cheap[0]) if cheap else f"none up to {EVERY[-1]}"))


if __name__ == "__main__":
    main()
