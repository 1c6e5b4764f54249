"""The benchmark scripts run (tiny sizes): `make bench` must not rot. Nothing here is timed."""

import runpy
import sys

import pytest


@pytest.mark.slow  # make test-all: keeps make test under its 10-minute budget
def test_transfer_throughput_runs(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["transfer_throughput.py", "--cells", "16", "--repeats", "1",
                                      "--precision", "float64"])
    runpy.run_path("benchmarks/transfer_throughput.py", run_name="__main__")
    out = capsys.readouterr().out
    assert out.count("\n") == 2 + 5 * 3  # header lines + 5 schemes x 3 kernels


@pytest.mark.slow  # make test-all: keeps make test under its 10-minute budget
def test_loop_overhead_runs(capsys):
    runpy.run_path("benchmarks/loop_overhead.py", run_name="bench")["main"](
        ["--config", "configs/box.toml", "--steps", "3", "--repeats", "1", "--set", "grid.shape=[16,16]",
         "--set", "grid.dx=0.0625"])
    assert "diffrax / scan = " in capsys.readouterr().out


def test_gradient_cost_runs(capsys):
    rows = runpy.run_path("benchmarks/gradient_cost.py", run_name="bench")["main"](
        ["--config", "configs/box.toml", "--steps", "4", "--checkpoints", "2", "--repeats", "1",
         "--set", "grid.shape=[16,16]", "--set", "grid.dx=0.0625"])
    assert [r[0] for r in rows] == ["forward", "gradient, checkpoints=4 (all)", "gradient, checkpoints=2"]
    assert "memory MB" in capsys.readouterr().out


@pytest.mark.slow  # make test-all: keeps make test under its 10-minute budget
def test_fluid_step_runs(capsys):
    rows = runpy.run_path("benchmarks/fluid_step.py", run_name="bench")["main"](
        ["--cases", "2d", "--cells", "8", "--steps", "2", "--warmup", "1", "--repeats", "1"])
    assert [r["case"] for r in rows] == ["2d 8^2"] and rows[0]["CG iterations"] > 0
    assert "pressure share" in capsys.readouterr().out


def test_benchmark_suite_runs_at_toy_sizes(tmp_path, capsys):
    """`make bench` without the peers (CI has no Taichi / Warp), at toy sizes; nothing is timed."""
    from benchmarks.__main__ import main

    out = tmp_path / "results.md"
    lines = main(["--tiny", "--repeats", "1", "--sections", "sizes,schemes", "--out", str(out)])
    text = out.read_text()
    assert text == "\n".join(lines) + "\n"
    for heading in ("## Sizes", "## Schemes x kernels"):
        assert heading in text
    assert text.count("| mls_mpm |") == 1 and text.count("| pic |") == 1 and "elastic block 3D" not in text


def test_profile_step_ranks_the_ops(capsys):
    per_step, stages = runpy.run_path("benchmarks/profile_step.py", run_name="bench")["main"](
        ["--particles", "64", "--cells", "16", "--steps", "1", "--top", "3"])
    assert per_step and set(per_step) <= set(stages)
    assert "ms per step" in capsys.readouterr().out
