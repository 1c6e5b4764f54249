"""`jaxapic sweep`: batched runs equal single runs, batches group by static configuration.

Every sweep here runs the 32 x 32 colliding disks (the linear kernel) with frames every 10 steps and
diagnostics every 5, in batches of three: one compiled batch serves the two batches of the Young's
modulus x step count sweep and the blown-up dt (traced values only; the step count only sets how
often the loop is called), and the single runs they are compared with are the program of
test_resume.py, test_sharding.py and test_simulate.py's blow-up. A sweep over schemes (a compiled
batch each) runs in make test-all; here its grouping is checked from the plan. The sweep sharded
over two host devices is checked in test_sharding.py (its child process starts the devices).
"""

from __future__ import annotations

import csv

import h5py
import numpy as np
import pytest
from conftest import DISKS32

from jaxapic.app.build import build
from jaxapic.app.cli import main
from jaxapic.app.config import load_config
from jaxapic.app.sweep import _signature, plan, run_sweep, split_values

# one pytest-xdist worker (make test's --dist loadgroup) runs the disks' programs for all of its tests
pytestmark = pytest.mark.xdist_group("disks32")

CONFIG = "configs/colliding_disks.toml"
# diagnostics every 5 steps: batches and single runs record the same steps
SMALL = [*DISKS32, "time.steps=60"]
SETS = sum((["--set", s] for s in SMALL), [])
LENGTHS = ["40", "60"]  # time.steps
MODULI = ["500", "800", "1000"]  # 1000: the config's own


def groups(runs) -> list[list[int]]:
    """The indices of the planned runs (`plan`) that `run_sweep` batches together."""
    found: dict = {}
    for index, (_, exp) in enumerate(runs):
        found.setdefault(_signature(exp), []).append(index)
    return list(found.values())


@pytest.fixture(scope="module")
def alone():
    """(time.steps, Young's modulus) -> the single run (`Experiment.run`) of the disks."""
    return {(n, E): build(load_config(CONFIG, [*SMALL, f"time.steps={n}", f"physics.youngs_modulus={E}"]))
            .run() for n in LENGTHS for E in MODULI}


@pytest.fixture(scope="module")
def traced_sweep(tmp_path_factory):
    """Two step counts x three Young's moduli, the step traced by a counter (the jit cache of the loop
    cleared first, so that a compile by an earlier test cannot pass as 0 traces): (traces, log,
    output folder)."""
    import jaxapic.loop as simulate_module
    from jaxapic.model import Model

    out, traces, lines = tmp_path_factory.mktemp("sweep") / "sweep", [], []
    real = Model.step_function
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Model, "step_function", lambda *a: (traces.append(a), real(*a))[1])
        simulate_module._advance.clear_cache()
        overs = ["time.steps=" + ",".join(LENGTHS), "physics.youngs_modulus=" + ",".join(MODULI)]
        run_sweep(CONFIG, SMALL, overs, out, log=lambda *a: lines.append(" ".join(map(str, a))))
    return traces, "\n".join(lines), out


def test_split_values_keeps_vectors_whole():
    assert split_values("0,0.5, 1") == ["0", "0.5", "1"]
    assert split_values("[0,-9.8],[0,-1.6]") == ["[0,-9.8]", "[0,-1.6]"]


def test_sweep_points_group_by_static_configuration():
    """A batch per scheme (or step count), the traced values (FLIP ratio, E) vmapped inside it, in
    the order of the --over values; traced values alone make one batch."""
    schemes = plan(CONFIG, SMALL, ["scheme.name=pic_flip,apic", "scheme.flip_ratio=0.2,0.5,0.9"])
    assert [(a["scheme.name"], a["scheme.flip_ratio"]) for a, _ in schemes] == [
        (name, ratio) for name in ("pic_flip", "apic") for ratio in ("0.2", "0.5", "0.9")]
    assert groups(schemes) == [[0, 1, 2], [3, 4, 5]]
    assert [float(e.params.scheme.flip_ratio) for _, e in schemes[:3]] == [0.2, 0.5, 0.9]
    lengths = plan(CONFIG, SMALL, ["time.steps=40,60", "physics.youngs_modulus=500,800"])
    assert groups(lengths) == [[0, 1], [2, 3]]
    traced = plan(CONFIG, SMALL, ["physics.youngs_modulus=500,800", "time.dt=1e-4,2e-4"])
    assert groups(traced) == [[0, 1, 2, 3]]


def test_traced_sweep_compiles_once_and_equals_runs_one_by_one(traced_sweep, alone):
    """Three Young's moduli are one batch, and the two step counts two batches of one compiled loop:
    the step is traced once; the rows follow the --over values, and each run equals the same run
    done alone, to round-off."""
    traces, log, out = traced_sweep
    assert len(traces) == 1
    assert "6 runs in 2 compiled batch(es)" in log
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    points = [(n, E) for n in LENGTHS for E in MODULI]
    assert [(r["time.steps"], r["physics.youngs_modulus"]) for r in rows] == points
    assert all(r["batch size"] == "3" for r in rows) and (out / "summary.png").exists()
    for i, point in enumerate(points):
        single = alone[point]
        with h5py.File(out / f"run_{i:04d}.h5") as f:
            assert f.attrs["complete"]
            for name in ("kinetic_energy", "elastic_energy", "angular_momentum", "linear_momentum"):
                np.testing.assert_allclose(f["diagnostics"][name][()], single.diagnostics[name],
                                           rtol=1e-10, atol=1e-15)
            np.testing.assert_allclose(f["frames/x"][()], single.frames["x"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(f["state/particles/F"][()], single.state.particles.F, atol=1e-12)
    assert len({round(float(r["final/initial energy"]), 12) for r in rows}) == 6  # E and steps reach each


@pytest.mark.parametrize("over, message", [
    ("scheme.flip_ratio", "expected KEY=V1,V2"),
    ("scheme.flip_ratio=0.5,2", "sweep point scheme.flip_ratio=2: scheme.flip_ratio = 2"),
    ("physics.poisson_ratio=0.1,,0.2", "every value must be non-empty"),
])
def test_bad_sweeps_fail_before_any_run(tmp_path, capsys, over, message):
    out = tmp_path / "sweep"
    assert main(["sweep", "configs/colliding_disks.toml", *SETS, "--over", over, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_run_that_blows_up_is_reported_and_gets_no_file(tmp_path, capsys):
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "run_0007.h5").write_text("left by an earlier sweep")
    assert main(["sweep", "configs/colliding_disks.toml", *SETS, "--set", "time.allow_unstable=true",
                 "--over", "time.dt=1e-4,2e-4,0.01", "--out", str(out), "--quiet"]) == 0
    log = capsys.readouterr().out
    assert "run_0002 (time.dt=0.01) went non-finite at step" in log
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["non-finite"] == rows[1]["non-finite"] == "" and rows[2]["non-finite"].startswith("step ")
    assert sorted(p.name for p in out.glob("run_*")) == ["run_0000.h5", "run_0000.xdmf", "run_0001.h5",
                                                         "run_0001.xdmf"]


@pytest.mark.slow
def test_batched_runs_equal_single_runs(tmp_path, capsys, alone):
    """Two schemes x three FLIP ratios: one compiled batch per scheme, the ratios vmapped inside,
    rows in the order of the --over values; the ratios reach their runs in that order (the larger
    the FLIP share, the more energy pic_flip keeps: PIC dissipates), and batch members equal the
    same runs done alone (apic ignores the ratio: each apic member is the config's run)."""
    out = tmp_path / "sweep"
    assert main(["sweep", CONFIG, *SETS, "--over", "scheme.name=pic_flip,apic", "--over",
                 "scheme.flip_ratio=0.2,0.5,0.9", "--out", str(out), "--quiet"]) == 0
    assert "6 runs in 2 compiled batch(es)" in capsys.readouterr().out
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["scheme.name"], r["scheme.flip_ratio"]) for r in rows] == [
        (name, ratio) for name in ("pic_flip", "apic") for ratio in ("0.2", "0.5", "0.9")]
    assert all(r["batch size"] == "3" for r in rows)
    kept = [float(r["final/initial energy"]) for r in rows[:3]]
    assert kept[0] < kept[1] < kept[2] < 1, kept
    pic_flip = build(load_config(CONFIG, [*SMALL, "scheme.name=pic_flip", "scheme.flip_ratio=0.9"])).run()
    for index, single in ((2, pic_flip), (3, alone[("60", "1000")]), (5, alone[("60", "1000")])):
        with h5py.File(out / f"run_{index:04d}.h5") as f:
            for name in ("kinetic_energy", "linear_momentum", "elastic_energy"):
                np.testing.assert_allclose(f["diagnostics"][name][()], single.diagnostics[name],
                                           rtol=1e-10, atol=1e-15)
            np.testing.assert_allclose(f["frames/x"][-1], single.frames["x"][-1], rtol=0, atol=1e-12)
