"""The benchmark suite behind ``make bench``: prints its tables and writes benchmarks/results.md.

    python -m benchmarks [--peers] [--repeats 5] [--out benchmarks/results.md] [--tiny]

1. mpm88 (MLS-MPM, weakly compressible fluid) at (8192 particles, 128^2), (32768, 256^2) and
   (262144, 512^2), dt in proportion to dx (the CFL number of configs/mpm88.toml), and a 3D
   neo-Hookean block (32768 particles, 64^3): steps/s, particle-updates/s, compile time, peak RSS,
   each case in a process of its own (``benchmarks.cases``).
2. Every scheme x kernel at (8192, 128^2) on the same fluid (classical MPM stress for the schemes
   other than mls_mpm), the schemes of one kernel timed interleaved, round by round, with the
   ratio to PIC of the same kernel (the median over the rounds) and cubic / quadratic.
3. Forward + reverse through 500 steps of mpm88 (8192, 128^2) against the forward run, with every
   state stored and with 16 and 40 checkpoints (``benchmarks/gradient_cost.py``).
4. With ``--peers`` (``pip install -e '.[bench]'``): the same mpm88 step written for Taichi and for
   Warp on the CPU (``benchmarks/peers``), first checked against jaxapic's trajectory in float64
   (max position difference after 1000 steps), then timed interleaved with jaxapic on the same
   particles, with the ratios taken round by round: at the three mpm88 sizes, one process each.
5. The targets of issue 13, each with what this run measured and whether it is met (`targets_table`).

All timings are float32, medians of --repeats runs with min and max, compile time apart, with
``block_until_ready``. ``--tiny`` runs everything at toy sizes (the smoke test).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import runpy
import statistics
import subprocess
import sys

import jax

jax.config.update("jax_enable_x64", True)

from benchmarks.cases import Case, elastic_block_3d, mpm88, time_interleaved  # noqa: E402
from benchmarks.peers.timing import machine  # noqa: E402
from jaxapic import KERNELS, SCHEMES  # noqa: E402
from jaxapic.app.reports import markdown_table, write_text  # noqa: E402

FULL = {"sizes": [("mpm88", 8192, 128, 100), ("mpm88", 32768, 256, 40), ("mpm88", 262144, 512, 8),
                  ("elastic block 3D", 32768, 64, 10)],
        "schemes": (8192, 128, 100), "scheme_names": tuple(SCHEMES), "kernels": tuple(KERNELS),
        "gradient": (8192, 128, 500), "checkpoints": (16, 40),
        # (particles, cells, steps per run) of the peers' interleaved timing
        "peers": [(8192, 128, 200), (32768, 256, 200), (262144, 512, 20)],
        "trajectory_steps": 1000}
# --tiny: one program, compiled once: the sizes case is the schemes table's one case (mls_mpm, the
# mpm88 scheme), which loads the subprocess's compile from the tests' persistent cache (in_subprocess)
TINY = {"sizes": [("mpm88", 256, 16, 2)], "schemes": (256, 16, 2),
        "scheme_names": ("mls_mpm",), "kernels": ("quadratic",), "gradient": (256, 16, 4),
        "checkpoints": (2,), "peers": [(256, 16, 2)], "trajectory_steps": 5}
CONFIGS = {"mpm88": ("configs/mpm88.toml", mpm88), "elastic block 3D": ("configs/falling_block.toml",
                                                                        elastic_block_3d)}


def rate(s: dict, digits: int = 1) -> str:
    """"median (min, max)" of a {median, min, max} dict."""
    return f"{s['median']:.{digits}f} ({s['min']:.{digits}f}, {s['max']:.{digits}f})"


def in_subprocess(code: str) -> dict | list:
    """Run python code that prints one JSON line (its last line of output) in a fresh process.

    Where this process has a persistent compilation cache (the tests'), the child shares it and gets
    this process's device count (a cache key holds the device count; XLA's host device count flag
    does not): a program the child compiles, this process then loads, and the other way round."""
    env = dict(os.environ)
    if jax.config.jax_compilation_cache_dir:
        env.update(JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
                   XLA_FLAGS=f"{env.get('XLA_FLAGS', '')} "
                             f"--xla_force_host_platform_device_count={jax.device_count()}".strip())
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env=env).stdout
    return json.loads(out.strip().splitlines()[-1])


def sizes_table(plan, repeats: int) -> tuple[list[str], list[dict]]:
    results = []
    for name, particles, cells, steps in plan["sizes"]:
        config, overrides = CONFIGS[name]
        args = [config, "--steps", str(steps), "--repeats", str(repeats), "--json"]
        for item in overrides(particles, cells):
            args += ["--set", item]
        code = f"from benchmarks.cases import main; main({args!r})"
        results.append({"case": name, **in_subprocess(code)})
        print(f"  {name} {particles} particles, {cells}^{len(results[-1]['grid'])}: "
              f"{results[-1]['steps_per_s']['median']:.1f} steps/s", flush=True)
    rows = [[r["case"], r["particles"], "×".join(map(str, r["grid"])), r["steps"], rate(r["steps_per_s"]),
             f"{r['updates_per_s'] / 1e6:.2f}", f"{r['compile_s']:.2f}", f"{r['peak_rss_mb']:.0f}"]
            for r in results]
    return markdown_table(["case", "particles", "grid", "steps per run", "steps/s, median (min, max)",
                           "M particle-updates/s", "compile s", "peak RSS MB"], rows, left=1), results


def schemes_table(plan, repeats: int) -> tuple[list[str], list[dict]]:
    """Per kernel, every scheme compiled, then timed round by round (`time_interleaved`); the ratio
    to PIC is the median over the rounds of the step time over PIC's in the same round."""
    particles, cells, steps = plan["schemes"]
    results, ratios = {}, {}
    for kernel in plan["kernels"]:
        cases = {}
        for name in plan["scheme_names"]:
            if name == "mls_mpm" and kernel == "linear":
                continue  # MLS-MPM needs a constant D_p (a config error)
            overrides = mpm88(particles, cells) + [f"scheme.name={name}", f"scheme.kernel={kernel}"]
            cases[name, kernel] = Case("configs/mpm88.toml", overrides, steps)
        timed, rounds = time_interleaved(cases, repeats)
        del cases
        results.update(timed)
        if ("pic", kernel) in timed:
            pic = ("pic", kernel)
            ratios.update({key: statistics.median(r[key] / r[pic] for r in rounds) for key in timed})
        for key, r in timed.items():
            print(f"  {key[0]} {key[1]}: {rate(r['steps_per_s'])} steps/s", flush=True)
    rows = []
    for (name, kernel), r in results.items():
        s = r["steps_per_s"]
        # each ratio where its reference ran (--tiny runs one case)
        vs_pic = f"{ratios[name, kernel]:.2f}" if (name, kernel) in ratios else ""
        cubic = ""
        if kernel == "cubic" and (name, "quadratic") in results:
            cubic = f"{results[name, 'quadratic']['steps_per_s']['median'] / s['median']:.2f}"
        rows.append([name, kernel, rate(s), f"{r['compile_s']:.2f}", vs_pic, cubic])
    header = ["scheme", "kernel", "steps/s, median (min, max)", "compile s",
              "step time / pic's (median of the rounds)", "step time / quadratic's"]
    measured = [{"scheme": name, "kernel": kernel, "vs_pic": ratios.get((name, kernel)), **r}
                for (name, kernel), r in results.items()]
    return markdown_table(header, rows, left=2), measured


def gradient_table(plan, repeats: int) -> tuple[list[str], list[dict]]:
    """The gradient through plan["gradient"]'s steps with every state stored and with each of
    plan["checkpoints"], against the forward run (``benchmarks/gradient_cost.py``)."""
    particles, cells, steps = plan["gradient"]
    args = ["--steps", str(steps), "--repeats", str(repeats),
            "--checkpoints", *map(str, plan["checkpoints"])]
    for item in mpm88(particles, cells):
        args += ["--set", item]
    rows = runpy.run_path("benchmarks/gradient_cost.py", run_name="bench")["main"](args)
    forward_peak = rows[0][1][4]
    measured = [{"run": label, "compile_s": c, "seconds": med, "vs_forward": ratio,
                 "memory_vs_forward": peak / forward_peak} for label, (c, med, lo, hi, peak, ratio) in rows]
    table = markdown_table(["run", "compile s", "run s, median (min, max)",
                            "vs forward (median of the rounds)", "memory MB", "memory vs forward"],
                           [[label, f"{c:.2f}", f"{med:.3f} ({lo:.3f}, {hi:.3f})", f"{ratio:.2f}",
                             f"{peak / 1e6:.1f}", f"{peak / forward_peak:.2f}"]
                            for label, (c, med, lo, hi, peak, ratio) in rows], left=1)
    return table, measured


def peers_tables(plan, repeats: int) -> tuple[list[str], list[dict]]:
    steps = plan["trajectory_steps"]
    differences = in_subprocess(
        "import json; from benchmarks.peers.check_trajectories import trajectory_differences; "
        f"print(json.dumps(trajectory_differences(steps={steps})))")
    lines = [f"Trajectory check (float64, configs/mpm88.toml, {steps} steps, same initial particles):", ""]
    lines += markdown_table(["peer", "max position difference to jaxapic"],
                            [[name, f"{d:.2e}"] for name, d in differences.items()], left=1)
    results = []
    for particles, cells, steps in plan["peers"]:
        results += in_subprocess(
            "import json; from benchmarks.peers.timing import time_peers; "
            f"print(json.dumps(time_peers([({particles}, {cells})], repeats={repeats}, steps={steps})))")
    rows = []
    for res in results:
        for name, s in res["steps_per_s"].items():
            ratio = res["ratio"].get(name)
            rows.append([res["particles"], f"{res['cells']}²", name, rate(s, 0),
                         f"{res['compile_s'][name]:.2f}", "" if ratio is None else rate(ratio, 2)])
    runs = ", ".join(f"{steps} steps per run at {particles} particles"
                     for particles, _, steps in plan["peers"])
    lines += ["", f"Interleaved timing (float32, {runs}, {repeats} rounds):", ""]
    lines += markdown_table(["particles", "grid", "code", "steps/s, median (min, max)", "compile s",
                             "jaxapic / code, median (min, max)"], rows, left=3)
    return lines, results


# issue 13's targets: jaxapic's steps/s over each peer's (at every size timed), a scheme's step time
# over PIC's with the same kernel, the gradient's time and memory over the forward run's, and the
# compile time of the mpm88 loop (seconds)
PEER_TARGETS = {"warp": 1.2, "taichi": 1.5, "taichi_chunked": 1.0}
PEER_NAMES = {"warp": "Warp CPU", "taichi": "Taichi CPU (atomic)",
              "taichi_chunked": "Taichi, per-thread grids"}
SCHEME_LIMIT, GRADIENT_LIMIT, GRADIENT_MEMORY_LIMIT, MPM88_COMPILE_LIMIT = 1.3, 4.0, 10.0, 5.0


def targets_table(measured: dict) -> list[str]:
    """Every target the sections that ran can judge, with what they measured and whether it is met:
    `measured` holds each section's results (`sizes_table`, `schemes_table`, `gradient_table`,
    `peers_tables`) under its name."""
    rows = []
    for res in measured.get("peers", []):
        for name, target in PEER_TARGETS.items():
            if name in res["ratio"]:
                ratio = res["ratio"][name]["median"]
                rows.append([f"jaxapic ≥ {target}× {PEER_NAMES[name]}, {res['particles']} particles, "
                             f"{res['cells']}²", f"{ratio:.2f}×", "yes" if ratio >= target else "no"])
    if measured.get("schemes"):
        judged = [r for r in measured["schemes"] if r["vs_pic"] is not None]
        above = [f"{r['scheme']} {r['kernel']} {r['vs_pic']:.2f}" for r in judged
                 if r["vs_pic"] > SCHEME_LIMIT]
        worst = max((r["vs_pic"] for r in judged), default=None)
        if worst is not None:
            rows.append([f"every scheme ≤ {SCHEME_LIMIT}× PIC's step time, same kernel",
                         "above: " + ", ".join(above) if above else f"at most {worst:.2f}×",
                         "no" if above else "yes"])
    if measured.get("gradient"):
        within = [r for r in measured["gradient"][1:] if r["memory_vs_forward"] <= GRADIENT_MEMORY_LIMIT]
        every = "; ".join(f"{r['run']}: {r['vs_forward']:.2f}× the time, "
                          f"{r['memory_vs_forward']:.1f}× the memory" for r in measured["gradient"][1:])
        best = min((r["vs_forward"] for r in within), default=None)
        rows.append([f"gradient ≤ {GRADIENT_LIMIT}× the forward run, memory ≤ "
                     f"{GRADIENT_MEMORY_LIMIT:g}× the forward's",
                     every, "yes" if best is not None and best <= GRADIENT_LIMIT else "no"])
    for r in measured.get("sizes", []):
        if r["case"] == "mpm88" and r["particles"] == 8192:
            rows.append([f"compile: the mpm88 loop ≤ {MPM88_COMPILE_LIMIT:g} s", f"{r['compile_s']:.2f} s",
                         "yes" if r["compile_s"] <= MPM88_COMPILE_LIMIT else "no"])
    return markdown_table(["target", "measured", "met?"], rows, left=2)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--peers", action="store_true", help="also Taichi and Warp (the bench extra)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="benchmarks/results.md")
    parser.add_argument("--tiny", action="store_true", help="toy sizes: checks the suite runs")
    parser.add_argument("--sections", default="sizes,schemes,gradient",
                        help="comma-separated, of sizes, schemes, gradient")
    args = parser.parse_args(argv)
    plan = TINY if args.tiny else FULL
    header = machine()
    print(f"{header}\nfloat32; medians of {args.repeats} runs (min, max); compile time apart", flush=True)
    lines = ["# Benchmark results", "",
             f"`python -m benchmarks{' --peers' if args.peers else ''}` on "
             f"{datetime.date.today().isoformat()}: {header}. float32; steps/s are medians of {args.repeats} "
             "runs (min, max), compile time apart, each run ended with `block_until_ready`.", ""]
    sections = args.sections.split(",")
    measured = {}
    if "sizes" in sections:
        print("sizes:")
        table, measured["sizes"] = sizes_table(plan, args.repeats)
        lines += ["## Sizes (jaxapic run's loop: the step, diagnostics every time.diagnostics_every steps, "
                  "particles over one device per core)", "", *table, ""]
        print("\n".join(table))
    if "schemes" in sections:
        print("schemes x kernels:")
        table, measured["schemes"] = schemes_table(plan, args.repeats)
        particles, cells, steps = plan["schemes"]
        lines += [f"## Schemes x kernels (mpm88 scene, {particles} particles, {cells}², "
                  f"{steps} steps per run)", "", *table, ""]
        print("\n".join(table))
    if "gradient" in sections:
        print("gradient:")
        table, measured["gradient"] = gradient_table(plan, args.repeats)
        particles, cells, steps = plan["gradient"]
        lines += [f"## Forward + reverse ({particles} particles, {cells}², {steps} steps, "
                  "d final KE / d params)", "", *table, ""]
    if args.peers:
        print("peers:")
        table, measured["peers"] = peers_tables(plan, args.repeats)
        lines += ["## Against Taichi and Warp (CPU)", "", *table, ""]
        print("\n".join(table))
    table = targets_table(measured)
    lines += ["## Targets (issue 13), as this run measured them", "", *table, ""]
    print("targets:\n" + "\n".join(table))
    write_text(args.out, lines)
    print(f"wrote {args.out}")
    return lines


if __name__ == "__main__":
    main()
