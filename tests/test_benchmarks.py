"""The benchmark scripts run (tiny sizes): `make bench` must not rot. Nothing here is timed."""

import runpy
import sys

import pytest

from jaxapic import KERNELS, SCHEMES


@pytest.mark.slow  # make test-all
def test_transfer_throughput_runs(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["transfer_throughput.py", "--cells", "16", "--repeats", "1",
                                      "--precision", "float64"])
    runpy.run_path("benchmarks/transfer_throughput.py", run_name="__main__")
    out = capsys.readouterr().out
    # header lines + every scheme but mls_mpm (its round trip is APIC's) x every kernel
    assert out.count("\n") == 2 + (len(SCHEMES) - 1) * len(KERNELS)


@pytest.mark.slow  # make test-all
def test_loop_overhead_runs(capsys):
    runpy.run_path("benchmarks/loop_overhead.py", run_name="bench")["main"](
        ["--config", "configs/box.toml", "--steps", "3", "--repeats", "1", "--set", "grid.shape=[16,16]",
         "--set", "grid.dx=0.0625"])
    out = capsys.readouterr().out
    assert all(f"{name} " in out for name in ("scan", "runs' loop", "diffrax")) and "of the scan" in out


@pytest.mark.slow  # make test-all
def test_gradient_cost_runs(capsys):
    rows = runpy.run_path("benchmarks/gradient_cost.py", run_name="bench")["main"](
        ["--config", "configs/box.toml", "--steps", "4", "--checkpoints", "2", "--repeats", "1",
         "--set", "grid.shape=[16,16]", "--set", "grid.dx=0.0625"])
    assert [r[0] for r in rows] == ["forward", "gradient, checkpoints=4 (all)", "gradient, checkpoints=2"]
    assert "memory MB" in capsys.readouterr().out


def test_gradient_cost_ratio_is_the_median_of_the_rounds(monkeypatch):
    """A gradient's "vs forward" is the median over the rounds of its time over the forward run's in
    the same round, with made-up run times on a fake clock: the forward takes 1, 1 and 4 s, the
    gradient 3, 4 and 4 s, so the rounds' ratios are 3, 4 and 1 (median 3) where the ratio of the
    medians would be 4. Every program runs once per round, in order."""
    measure = runpy.run_path("benchmarks/gradient_cost.py", run_name="bench")["measure"]
    clock, order = [0.0], []

    class FakeTime:
        @staticmethod
        def perf_counter():
            return clock[0]

    def program(label, seconds):
        seconds = list(seconds)

        def run(*args):
            order.append(label)
            clock[0] += seconds.pop(0)
            return 0.0
        return run

    monkeypatch.setitem(measure.__globals__, "time", FakeTime)
    programs = {"forward": (program("forward", [1.0, 1.0, 4.0]), 2.0, 100),
                "gradient": (program("gradient", [3.0, 4.0, 4.0]), 5.0, 700)}
    rows = measure(programs, (), 3)
    assert order == ["forward", "gradient"] * 3
    assert rows["forward"] == (2.0, 1.0, 1.0, 4.0, 100, 1.0)
    assert rows["gradient"] == (5.0, 4.0, 3.0, 4.0, 700, 3.0)


@pytest.mark.slow  # make test-all
def test_fluid_step_runs(capsys):
    rows = runpy.run_path("benchmarks/fluid_step.py", run_name="bench")["main"](
        ["--cases", "2d", "--cells", "8", "--steps", "2", "--warmup", "1", "--repeats", "1"])
    assert [r["case"] for r in rows] == ["2d 8^2"] and rows[0]["CG iterations"] > 0
    assert "pressure share" in capsys.readouterr().out


@pytest.mark.slow  # about 17 s: make test-all
def test_benchmark_suite_runs_at_toy_sizes(tmp_path, capsys):
    """`make bench` without the peers (CI has no Taichi / Warp), at toy sizes; nothing is timed. Its
    one program compiles once: the sizes case in a subprocess, the schemes case loads it."""
    from benchmarks.__main__ import main

    out = tmp_path / "results.md"
    lines = main(["--tiny", "--repeats", "1", "--sections", "sizes,schemes", "--out", str(out)])
    text = out.read_text()
    assert text == "\n".join(lines) + "\n"
    for heading in ("## Sizes", "## Schemes x kernels", "## Targets"):
        assert heading in text
    assert text.count("| mpm88 | 256 | 16×16 | 2 |") == 1 and "elastic block 3D" not in text
    assert text.count("| mls_mpm | quadratic |") == 1 and "| pic |" not in text


def test_schemes_table_ratios(monkeypatch):
    """The schemes table's ratios (to pic's step time in the same round, cubic to quadratic), with
    made-up run times in place of the timed runs: mls_mpm skips the linear kernel, a ratio without
    its reference is blank, and the ratio to pic is the median of the rounds' ratios (pic's runs
    slow down over the rounds, mls_mpm's do not: the ratio of the medians would be 1, not 2)."""
    import benchmarks.__main__ as bench

    seconds = {("pic", "linear"): [1.0, 1.0, 1.0], ("pic", "quadratic"): [1.0, 2.0, 4.0],
               ("mls_mpm", "quadratic"): [2.0, 4.0, 2.0], ("pic", "cubic"): [1.0, 1.0, 1.0],
               ("mls_mpm", "cubic"): [4.0, 4.0, 4.0]}
    order = []

    class FakeCase:
        def __init__(self, config, overrides, steps):
            self.key = tuple(o.split("=")[1] for o in overrides
                             if o.startswith(("scheme.name=", "scheme.kernel=")))
            self.times, self.steps, self.compile_s = list(seconds[self.key]), steps, 1.5

        def run(self):
            order.append(self.key)
            return self.times.pop(0)

        def result(self, times):
            rates = sorted(self.steps / t for t in times)
            return {"steps_per_s": {"median": rates[1], "min": rates[0], "max": rates[-1]},
                    "compile_s": self.compile_s}

    monkeypatch.setattr(bench, "Case", FakeCase)
    plan = {"schemes": (256, 16, 2), "scheme_names": ("pic", "mls_mpm"),
            "kernels": ("linear", "quadratic", "cubic")}
    lines, results = bench.schemes_table(plan, 3)
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    assert [(r[0], r[1], r[4], r[5]) for r in rows] == [
        ("pic", "linear", "1.00", ""), ("pic", "quadratic", "1.00", ""), ("mls_mpm", "quadratic", "2.00", ""),
        ("pic", "cubic", "1.00", "0.50"), ("mls_mpm", "cubic", "4.00", "2.00")]
    assert rows[0][2] == "2.0 (2.0, 2.0)" and rows[0][3] == "1.50" and len(results) == 5
    # interleaved: within a kernel the schemes alternate round by round
    assert order[3:9] == [("pic", "quadratic"), ("mls_mpm", "quadratic")] * 3
    lines, _ = bench.schemes_table({**plan, "scheme_names": ("mls_mpm",), "kernels": ("cubic",)}, 3)
    assert [c.strip() for c in lines[2].strip("|").split("|")][4:] == ["", ""]


def test_targets_table_judges_each_target_from_the_measurements():
    """The targets section says met or not from the numbers the sections measured: a peer ratio
    at each size against its own target, every scheme's ratio to PIC against 1.3 (naming those
    above), the gradient against 4x only among the runs within 10x the forward's memory, and the
    mpm88 loop's compile time against 5 s; a section that did not run judges nothing."""
    import benchmarks.__main__ as bench

    ratio = lambda m: {"median": m, "min": m, "max": m}  # noqa: E731
    measured = {
        "peers": [{"particles": 8192, "cells": 128,
                   "ratio": {"warp": ratio(1.25), "taichi": ratio(1.4), "taichi_chunked": ratio(1.0)}}],
        "schemes": [{"scheme": "pic", "kernel": "cubic", "vs_pic": 1.0},
                    {"scheme": "xpic", "kernel": "cubic", "vs_pic": 1.82},
                    {"scheme": "mls_mpm", "kernel": "quadratic", "vs_pic": None}],
        # 3.0x holds 46x the memory: only the 5.3x within 10x counts
        "gradient": [{"run": "forward", "vs_forward": 1.0, "memory_vs_forward": 1.0},
                     {"run": "all", "vs_forward": 3.0, "memory_vs_forward": 46.0},
                     {"run": "40", "vs_forward": 5.3, "memory_vs_forward": 7.5}],
        "sizes": [{"case": "mpm88", "particles": 8192, "compile_s": 2.9},
                  {"case": "mpm88", "particles": 32768, "compile_s": 9.0}]}
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in bench.targets_table(measured)[2:]]
    met = {r[0]: r[2] for r in rows}
    assert len(rows) == 6
    assert met["jaxapic ≥ 1.2× Warp CPU, 8192 particles, 128²"] == "yes"
    assert met["jaxapic ≥ 1.5× Taichi CPU (atomic), 8192 particles, 128²"] == "no"
    assert met["jaxapic ≥ 1.0× Taichi, per-thread grids, 8192 particles, 128²"] == "yes"
    scheme_row = next(r for r in rows if r[0].startswith("every scheme"))
    assert scheme_row[1:] == ["above: xpic cubic 1.82", "no"]
    assert next(r for r in rows if r[0].startswith("gradient"))[2] == "no"
    assert met["compile: the mpm88 loop ≤ 5 s"] == "yes"
    measured["gradient"][2]["vs_forward"] = 3.9
    measured["schemes"].pop(1)
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in bench.targets_table(measured)[2:]]
    assert next(r for r in rows if r[0].startswith("gradient"))[2] == "yes"
    assert next(r for r in rows if r[0].startswith("every scheme"))[1:] == ["at most 1.00×", "yes"]
    assert bench.targets_table({})[2:] == []


@pytest.mark.slow  # make test-all
def test_profile_step_ranks_the_ops(capsys):
    per_step, stages = runpy.run_path("benchmarks/profile_step.py", run_name="bench")["main"](
        ["--particles", "64", "--cells", "16", "--steps", "1", "--top", "3"])
    assert per_step and set(per_step) <= set(stages)
    assert "ms per step" in capsys.readouterr().out
