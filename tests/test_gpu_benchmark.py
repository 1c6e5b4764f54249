"""benchmarks/gpu.py runs (its --smoke sizes, on the CPU): ``make bench-gpu`` must not rot before a
GPU is there to run it. Nothing here is timed."""

import jax.numpy as jnp
import pytest

from benchmarks.gpu import fit_steps, main
from jaxapic.xla_setup import FTZ_ATOMICS_OPTION, OPT_OUT_VARIABLE, YNN_REDUCE_FLAG

FIX = f"--xla_backend_extra_options={FTZ_ATOMICS_OPTION}"


def test_fit_steps_keeps_a_slow_case_inside_its_budget():
    previous = {"steps_per_s": {"median": 100.0}, "particles": 1000}
    assert fit_steps(500, 1000, None, budget_s=10, runs=4) == 500  # the first case: as asked
    assert fit_steps(500, 1000, previous, budget_s=10, runs=4) == 250  # 4 runs x 250 steps at 100/s
    assert fit_steps(500, 8000, previous, budget_s=10, runs=4) == 31  # 8x the particles, 1/8 the rate
    assert fit_steps(100, 1000, previous, budget_s=10, runs=4) == 100  # never more than asked
    assert fit_steps(500, 10**6, previous, budget_s=10, runs=4) == 2  # never fewer than 2


@pytest.mark.slow  # make test-all (a minute and more of compiles); make test keeps the suite's smoke
def test_gpu_benchmark_smoke_writes_the_table(tmp_path, monkeypatch):
    """Both settings ran every loop case (the one without the flag in its own process, given the
    opt-out and an XLA_FLAGS with the option taken out), then the sweep batch and the gradient."""
    # start this process's backend first: then the option only travels to the child, which drops it
    # (a jaxlib outside 0.10.2-0.11.0 would stop at the option: "Unknown command line argument")
    jnp.zeros(1).block_until_ready()
    monkeypatch.setenv("XLA_FLAGS", f"--xla_cpu_enable_fast_math=false {FIX}")
    monkeypatch.delenv(OPT_OUT_VARIABLE, raising=False)
    out = tmp_path / "results-gpu.md"
    lines = main(["--smoke", "--repeats", "1", "--out", str(out)])
    text = out.read_text()
    assert text == "\n".join(lines) + "\n"
    assert f"With the flag: XLA_FLAGS='--xla_cpu_enable_fast_math=false {FIX}'" in text
    # the child's own `import jaxapic` adds the CPU reduction flag (xla_setup.decide_cpu_flags)
    assert (f"Without: {OPT_OUT_VARIABLE}=1, XLA_FLAGS='--xla_cpu_enable_fast_math=false {YNN_REDUCE_FLAG}', "
            "in a") in text
    assert "stopped" not in text
    rows = [line.split(" | ") for line in lines if line.startswith(("| mpm88 |", "| elastic block 3D |"))]
    assert [(r[0], r[1]) for r in rows] == [("| mpm88", "float32")]  # --smoke: one of each
    for row in rows:  # steps/s with and without, and their ratio, all there
        assert row[4] == "2 / 2" and "-" not in row[5:7] and float(row[7]) > 0
    for case in ("| sweep batch of 2 (bulk_modulus) |",
                 "| final kinetic energy and its gradient by params, checkpoints=2 |"):
        assert text.count(case) == 1


def test_bad_arguments_are_refused_before_anything_runs(capsys):
    with pytest.raises(SystemExit):
        main(["--smoke", "--repeats", "0"])
    assert "--repeats 0" in capsys.readouterr().err
