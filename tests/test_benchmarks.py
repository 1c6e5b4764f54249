"""The benchmark scripts run (tiny sizes): `make bench` must not rot. Nothing here is timed."""

import runpy
import sys

import numpy as np
import pytest


def test_transfer_throughput_runs(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["transfer_throughput.py", "--cells", "16", "--repeats", "1",
                                      "--precision", "float64"])
    runpy.run_path("benchmarks/transfer_throughput.py", run_name="__main__")
    out = capsys.readouterr().out
    assert out.count("\n") == 2 + 5 * 3  # header lines + 5 schemes x 3 kernels


def test_loop_overhead_runs(capsys):
    runpy.run_path("benchmarks/loop_overhead.py", run_name="bench")["main"](
        ["--config", "configs/box.toml", "--steps", "3", "--repeats", "1", "--set", "grid.shape=[16,16]",
         "--set", "grid.dx=0.0625"])
    assert "diffrax / scan = " in capsys.readouterr().out


@pytest.mark.slow  # the suite test below runs gradient_cost too
def test_gradient_cost_runs(capsys):
    rows = runpy.run_path("benchmarks/gradient_cost.py", run_name="bench")["main"](
        ["--config", "configs/box.toml", "--steps", "4", "--checkpoints", "2", "--repeats", "1",
         "--set", "grid.shape=[16,16]", "--set", "grid.dx=0.0625"])
    assert [r[0] for r in rows] == ["forward", "gradient, checkpoints=4 (all)", "gradient, checkpoints=2"]
    assert "memory MB" in capsys.readouterr().out


def test_fluid_step_runs(capsys):
    rows = runpy.run_path("benchmarks/fluid_step.py", run_name="bench")["main"](
        ["--cases", "2d", "--cells", "8", "--steps", "2", "--warmup", "1", "--repeats", "1"])
    assert [r["case"] for r in rows] == ["2d 8^2"] and rows[0]["CG iterations"] > 0
    assert "pressure share" in capsys.readouterr().out


def test_benchmark_suite_runs_at_toy_sizes(tmp_path, capsys):
    """`make bench` without the peers (CI has no Taichi / Warp), at toy sizes; nothing is timed."""
    from benchmarks.__main__ import main

    lines = main(["--tiny", "--repeats", "1", "--out", str(tmp_path / "results.md")])
    text = (tmp_path / "results.md").read_text()
    assert text == "\n".join(lines) + "\n"
    for heading in ("## Sizes", "## Schemes x kernels", "## Forward + reverse"):
        assert heading in text
    assert text.count("| mls_mpm |") == 2 and text.count("| pic |") == 2 and "elastic block 3D" in text


def test_matvec_pairs_equals_the_einsum_it_replaces():
    """The optimised pair products of P2G and the MPM force equal the straightforward einsum."""
    from jaxapic.schemes.base import matvec_pairs

    rng = np.random.default_rng(0)
    for d, s in ((2, 9), (3, 27), (3, 64)):
        M, dpos = rng.normal(size=(50, d, d)), rng.normal(size=(50, s, d))
        np.testing.assert_allclose(matvec_pairs(M, dpos), np.einsum("pab,psb->psa", M, dpos),
                                   rtol=1e-12, atol=1e-13)
