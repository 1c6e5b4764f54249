"""The GPU benchmark behind ``make bench-gpu``: the float32 scatter-add workaround measured, and
what a GPU does with jaxapic's loop. Writes a Markdown table (benchmarks/results-gpu.md).

    python -m benchmarks.gpu [--out benchmarks/results-gpu.md] [--repeats 3] [--case-budget-s 15]
    python -m benchmarks.gpu --smoke --out /tmp/gpu.md     # toy sizes, seconds, any machine

1. The mpm88 sizes of ``make bench`` (benchmarks/__main__.py: 8192 particles on 128^2, 32768 on
   256^2, 262144 on 512^2) in float32 and float64, and the 3D neo-Hookean block (32768 particles,
   64^3, float32), each with and without ``-nvptx-allow-ftz-atomics`` (jaxapic/xla_setup.py,
   docs/gpu.md). XLA reads XLA_FLAGS once per process, so the runs without the flag go first, in a
   process of their own (``JAXAPIC_NO_GPU_ATOMICS_FIX=1`` and the option taken out of XLA_FLAGS);
   the runs with it (as ``import jaxapic`` sets it) then run in this process.
2. With the flag, float32: a sweep batch (16 mpm88 runs of 8192 particles over
   physics.bulk_modulus, one ``jit(vmap(solve))``) and a gradient (``jax.value_and_grad`` of the
   final kinetic energy by the params through 100 steps of the same mpm88,
   ``RecursiveCheckpointAdjoint(checkpoints=16)``; its run-steps/s against the 8192-particle float32
   row of 1. is the cost of reverse mode).

``--smoke`` runs one tiny program per code path (mpm88 float32 both ways, the sweep, the gradient;
no float64, no 3D block): what tests/test_gpu_benchmark.py checks on the CPU.

Every case is timed by ``benchmarks.cases.time_case`` (compile apart, one warm-up run, then
--repeats runs ended by ``block_until_ready``) or, for the sweep and the gradient,
``benchmarks.gradient_cost.measure``. Each case asks for the steps in `FULL`; after the first case
of a (setting, precision) the steps are cut so that the warm-up and the repeats take about
--case-budget-s seconds at the rate of the case before (scaled by the particle count), which keeps
the slow float32 runs without the flag inside the budget; the process without the flag is stopped
after `CHILD_TIMEOUT_S` all the same (the table then says so and lists what it finished). The
whole script is meant to take under 10 minutes on one H100 (not yet run on one).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
from functools import partial

import diffrax
import jax
import jax.numpy as jnp

from benchmarks.__main__ import FULL as BENCH_PLAN
from benchmarks.cases import elastic_block_3d, mpm88, time_case
from benchmarks.gradient_cost import measure
from jaxapic.app.build import build
from jaxapic.app.config import load_config
from jaxapic.app.grad import experiment_objective
from jaxapic.app.reports import markdown_table, write_text
from jaxapic.app.sweep import plan as sweep_plan
from jaxapic.loop import solve
from jaxapic.xla_setup import (
    FTZ_ATOMICS_OPTION,
    OPT_OUT_VARIABLE,
    installed_version,
    started_backends,
    without_ftz_atomics,
)

MPM88, BLOCK = "configs/mpm88.toml", "configs/falling_block.toml"
GPU_STEPS = {8192: 200, 32768: 100, 262144: 50, "elastic block 3D": 50}  # more than `make bench` asks
# (particles, cells, steps asked for): the sizes of `make bench`; sweep and gradient add the batch
# size and the checkpoints
FULL = {"mpm88": [(p, c, GPU_STEPS[p]) for name, p, c, _ in BENCH_PLAN["sizes"] if name == "mpm88"],
        "block": next((p, c, GPU_STEPS[name]) for name, p, c, _ in BENCH_PLAN["sizes"] if name != "mpm88"),
        "precisions": ("float32", "float64"), "sweep": (8192, 128, 100, 16), "gradient": (8192, 128, 100, 16)}
# one program per code path (tracing, not running, is the cost): no float64 and no 3D block
SMOKE = {"mpm88": [(256, 16, 2)], "block": None, "precisions": ("float32",), "sweep": (256, 16, 2, 2),
         "gradient": (256, 16, 2, 2)}
SETTINGS = ("without", "with")  # the order they run in: see the module docstring
CHILD_TIMEOUT_S = 300  # the runs without the flag; the rest takes about as long


def fit_steps(asked: int, particles: int, previous: dict | None, budget_s: float, runs: int) -> int:
    """`asked`, or fewer so that `runs` runs take about `budget_s` at the previous case's rate
    (steps/s scaled by its particles / `particles`); at least 2."""
    if previous is None:
        return asked
    rate = previous["steps_per_s"]["median"] * previous["particles"] / particles
    return max(2, min(asked, int(budget_s * rate / runs)))


def device() -> str:
    d = jax.devices()[0]
    return f"{d.platform} {d.device_kind}"


def loop_cases(setting: str, plan: dict, repeats: int, budget_s: float):
    """The time_case cases of one setting, as result dicts (with the setting and XLA_FLAGS)."""
    flags = os.environ.get("XLA_FLAGS", "")
    # without the flag float64 first: its results are in even if the slow float32 runs time out
    precisions = sorted(plan["precisions"], reverse=setting == "without")
    cases = [("mpm88", MPM88, mpm88, size, precision) for precision in precisions for size in plan["mpm88"]]
    if plan["block"]:
        cases.append(("elastic block 3D", BLOCK, elastic_block_3d, plan["block"], "float32"))
    previous = {}
    for name, config, overrides, (particles, cells, asked), precision in cases:
        steps = fit_steps(asked, particles, previous.get((name, precision)), budget_s, repeats + 1)
        result = time_case(config, overrides(particles, cells, precision), steps, repeats)
        previous[name, precision] = result
        yield {"case": name, "setting": setting, "xla_flags": flags, "device": device(), **result}


def batch_cases(plan: dict, repeats: int):
    """The sweep batch and the gradient (with the flag), as result dicts."""
    particles, cells, steps, batch = plan["sweep"]
    moduli = ",".join(str(400.0 * (1 + i / batch)) for i in range(batch))
    exps = [exp for _, exp in sweep_plan(MPM88, mpm88(particles, cells), [f"physics.bulk_modulus={moduli}"])]
    first = exps[0]
    stack = lambda trees: jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *trees)  # noqa: E731
    inputs = (stack([e.initial_state() for e in exps]), stack([e.params for e in exps]),
              jnp.asarray([e.dt for e in exps], first.particles.x.dtype))
    run = partial(solve, model=first.model,
                  length=steps)
    compile_s, median, low, high, memory = measure(jax.vmap(run), inputs, repeats)
    yield {"case": f"sweep batch of {batch} (bulk_modulus)", "particles": particles, "grid": [cells, cells],
           "steps": steps, "compile_s": compile_s, "seconds": [median, low, high], "memory": memory,
           "batch": batch}
    particles, cells, steps, checkpoints = plan["gradient"]
    exp = build(load_config(MPM88, [*mpm88(particles, cells), f"time.steps={steps}"]))
    inputs = (exp.particles, exp.params, exp.dt)
    adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
    objective = experiment_objective(exp, "final_kinetic_energy", adjoint=adjoint)
    compile_s, median, low, high, memory = measure(jax.value_and_grad(objective, argnums=1), inputs, repeats)
    yield {"case": f"final kinetic energy and its gradient by params, checkpoints={checkpoints}",
           "particles": particles, "grid": [cells, cells], "steps": steps, "compile_s": compile_s,
           "seconds": [median, low, high], "memory": memory, "batch": 1}


def worker(setting: str, plan: dict, repeats: int, budget_s: float) -> None:
    """Print one JSON line per case (a parent that times out still gets the cases done)."""
    for result in loop_cases(setting, plan, repeats, budget_s):
        print(json.dumps(result), flush=True)


def run_without_flag(args) -> tuple[list[dict], str]:
    """The cases without the flag in a fresh process: (results, a note if it stopped early)."""
    env = dict(os.environ, **{OPT_OUT_VARIABLE: "1"})
    env["XLA_FLAGS"] = without_ftz_atomics(env.get("XLA_FLAGS", ""))
    if jax.config.jax_compilation_cache_dir:  # share this process's persistent cache (the tests')
        env.update(JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    command = [sys.executable, "-m", "benchmarks.gpu", "--worker", "without", "--repeats", str(args.repeats),
               "--case-budget-s", str(args.case_budget_s)] + (["--smoke"] if args.smoke else [])
    try:
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
        out, note = done.stdout, "" if done.returncode == 0 else f"stopped: {done.stderr.strip()[-300:]}"
    except subprocess.TimeoutExpired as timeout:
        out = timeout.stdout.decode() if isinstance(timeout.stdout, bytes) else (timeout.stdout or "")
        note = f"stopped after {CHILD_TIMEOUT_S} s (the cases left out took longer)"
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")], note


def rate(s: dict) -> str:
    return f"{s['median']:.1f} ({s['min']:.1f}, {s['max']:.1f})"


def loop_table(results: list[dict]) -> list[str]:
    """mpm88 sizes and the 3D block: steps/s with the flag, without, and their ratio."""
    by_key = {}
    for r in results:
        by_key.setdefault((r["case"], r["precision"], r["particles"]), {})[r["setting"]] = r
    rows = []
    for (case, precision, particles), pair in by_key.items():
        on, off = pair.get("with"), pair.get("without")
        anyone = on or off
        ratio = f"{on['steps_per_s']['median'] / off['steps_per_s']['median']:.2f}" if on and off else ""
        rows.append([case, precision, particles, "×".join(map(str, anyone["grid"])),
                     " / ".join(str(r["steps"]) if r else "-" for r in (on, off)),
                     rate(on["steps_per_s"]) if on else "-", rate(off["steps_per_s"]) if off else "-", ratio,
                     " / ".join(f"{r['compile_s']:.1f}" if r else "-" for r in (on, off))])
    return markdown_table(["case", "precision", "particles", "grid", "steps per run (with / without)",
                           "steps/s with the flag", "steps/s without", "with / without",
                           "compile s (with / without)"], rows, left=2)


def batch_table(results: list[dict]) -> list[str]:
    rows = [[r["case"], r["particles"], "×".join(map(str, r["grid"])), r["steps"],
             "{:.3f} ({:.3f}, {:.3f})".format(*r["seconds"]),
             f"{r['batch'] * r['steps'] / r['seconds'][0]:.1f}",
             f"{r['compile_s']:.1f}", f"{r['memory'] / 2**20:.1f}"] for r in results]
    return markdown_table(["case", "particles", "grid", "steps", "run s, median (min, max)", "run-steps/s",
                           "compile s", "memory MB (XLA's plan)"], rows, left=1)


def versions() -> str:
    names = ("jax", "jaxlib", "jax-cuda12-plugin", "jax-cuda12-pjrt", "jax-cuda13-plugin", "jax-cuda13-pjrt")
    return ", ".join(f"{n} {v}" for n in names if (v := installed_version(n)))


def main(argv=None) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="benchmarks/results-gpu.md")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--case-budget-s", type=float, default=15.0,
                        help="seconds for the warm-up and repeats of one case (sets its steps)")
    parser.add_argument("--smoke", action="store_true", help="toy sizes: checks the script runs, anywhere")
    parser.add_argument("--worker", choices=SETTINGS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.case_budget_s <= 0:
        parser.error(f"--repeats {args.repeats} / --case-budget-s {args.case_budget_s}: need >= 1 and > 0")
    plan = SMOKE if args.smoke else FULL
    if args.worker:
        worker(args.worker, plan, args.repeats, args.case_budget_s)
        return []
    if started_backends():
        print(f"note: JAX already started ({', '.join(sorted(started_backends()))}); the runs without "
              "the flag still get a fresh process", flush=True)
    print("without the flag (fresh process) ...", flush=True)
    results, note = run_without_flag(args)
    print("with the flag ...", flush=True)
    results += list(loop_cases("with", plan, args.repeats, args.case_budget_s))
    batches = list(batch_cases(plan, args.repeats))
    flags = {s: next((r["xla_flags"] for r in results if r["setting"] == s), "?") for s in SETTINGS}
    lines = ["# GPU benchmark results", "",
             f"`python -m benchmarks.gpu{' --smoke' if args.smoke else ''}` on "
             f"{datetime.date.today().isoformat()}: "
             f"{device()}, {versions()}. steps/s are medians of {args.repeats} runs (min, max), compile time "
             "apart, each run ended with `block_until_ready`; every run is jaxapic's loop (the step and "
             "the diagnostics every time.diagnostics_every steps).", "",
             f"With the flag: XLA_FLAGS='{flags['with']}' (as `import jaxapic` leaves it; the flag is "
             f"{FTZ_ATOMICS_OPTION}, added only for jaxlib 0.10.2-0.11.0 with a CUDA plugin). Without: "
             f"{OPT_OUT_VARIABLE}=1, XLA_FLAGS='{flags['without']}', in a process of its own.", "",
             "## mpm88 sizes and the 3D elastic block, with and without the flag", "",
             *loop_table(results), ""]
    if note:
        lines += [f"The process without the flag {note}.", ""]
    lines += ["## A sweep batch and a gradient (float32, with the flag)", "", *batch_table(batches), ""]
    write_text(args.out, lines)
    print("\n".join(lines))
    print(f"wrote {args.out}")
    return lines


if __name__ == "__main__":
    main()
