"""`jaxapic sweep`: batched runs equal single runs, batches group by static configuration."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from jaxapic.app.build import build
from jaxapic.app.cli import main
from jaxapic.app.config import load_config
from jaxapic.app.sweep import split_values

# diagnostics every 5 steps: batches and single runs record the same steps
SMALL = ["time.diagnostics_every=5", "grid.shape=[32,32]", "grid.dx=0.03125", "scene.center_a=[0.34,0.5]",
         "scene.center_b=[0.66,0.5]", "scene.radius=0.14", "time.steps=60", "time.save_every=20"]
SETS = sum((["--set", s] for s in SMALL), [])


def test_split_values_keeps_vectors_whole():
    assert split_values("0,0.5, 1") == ["0", "0.5", "1"]
    assert split_values("[0,-9.8],[0,-1.6]") == ["[0,-9.8]", "[0,-1.6]"]


def test_batched_runs_equal_single_runs(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep", "configs/colliding_disks.toml", *SETS, "--over", "scheme.name=pic_flip,apic",
                 "--over", "scheme.flip_ratio=0.2,0.9", "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "4 runs in 2 compiled batch(es)" in log  # one batch per scheme, ratios vmapped inside
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["scheme.name"], r["scheme.flip_ratio"]) for r in rows] == [
        ("pic_flip", "0.2"), ("pic_flip", "0.9"), ("apic", "0.2"), ("apic", "0.9")]
    assert all(r["batch size"] == "2" for r in rows) and (out / "summary.png").exists()
    single = build(load_config("configs/colliding_disks.toml", [*SMALL, "scheme.name=pic_flip",
                                                                "scheme.flip_ratio=0.9"])).run()
    with h5py.File(out / "run_0001.h5") as f:
        for name in ("kinetic_energy", "linear_momentum", "elastic_energy"):
            np.testing.assert_allclose(f["diagnostics"][name][()], single.diagnostics[name],
                                       rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(f["frames/x"][-1], single.frames["x"][-1], rtol=0, atol=1e-12)
        assert f.attrs["complete"]
    assert float(rows[0]["final/initial energy"]) != float(rows[1]["final/initial energy"])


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


def test_sweep_shards_over_several_devices(tmp_path):
    """With two (host) devices the batch of three is padded to four and sharded; the results
    match the one-device sweep."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    args = ["sweep", "configs/colliding_disks.toml", *SETS, "--over", "physics.youngs_modulus=500,800,1000"]
    multi = subprocess.run([sys.executable, "-m", "jaxapic", *args, "--out", str(tmp_path / "two")],
                           env=env, capture_output=True, text=True, check=False)
    assert multi.returncode == 0, multi.stderr
    assert "on 2 cpu device(s)" in multi.stdout
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    for i in range(3):
        name = f"run_{i:04d}.h5"
        with h5py.File(tmp_path / "two" / name) as a, h5py.File(tmp_path / "one" / name) as b:
            key = "diagnostics/kinetic_energy"
            np.testing.assert_allclose(a[key][()], b[key][()], rtol=1e-10)


def test_traced_sweep_compiles_once_and_equals_runs_one_by_one(tmp_path, monkeypatch):
    """Three Young's moduli are one batch: the step is traced once (the jit cache cleared first, so a
    compile by an earlier test cannot pass as 0 traces), and each run equals the same run done
    alone, to round-off."""

    import jaxapic.loop as simulate_module
    from jaxapic.app.sweep import run_sweep
    from jaxapic.model import Model
    traces = []
    real = Model.step_function
    monkeypatch.setattr(Model, "step_function", lambda *a: (traces.append(a), real(*a))[1])
    simulate_module._advance.clear_cache()
    settings = [*SMALL[:-2], "time.steps=45", "time.save_every=15"]
    values = ["500", "800", "1000"]
    rows = run_sweep("configs/colliding_disks.toml", settings, ["physics.youngs_modulus=" + ",".join(values)],
                     tmp_path / "sweep", log=lambda *_: None)
    assert len(traces) == 1 and len(rows) == 3
    monkeypatch.setattr(Model, "step_function", real)
    for i, E in enumerate(values):
        config = load_config("configs/colliding_disks.toml", [*settings, f"physics.youngs_modulus={E}"])
        alone = build(config).run()
        with h5py.File(tmp_path / "sweep" / f"run_{i:04d}.h5") as f:
            for name in ("kinetic_energy", "elastic_energy", "angular_momentum"):
                np.testing.assert_allclose(f["diagnostics"][name][()], alone.diagnostics[name],
                                           rtol=1e-10, atol=1e-15)
            np.testing.assert_allclose(f["frames/x"][()], alone.frames["x"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(f["state/particles/F"][()], alone.state.particles.F, atol=1e-12)


def test_a_run_that_blows_up_is_reported_and_gets_no_file(tmp_path, capsys):
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "run_0007.h5").write_text("left by an earlier sweep")
    assert main(["sweep", "configs/colliding_disks.toml", *SETS, "--set", "time.allow_unstable=true",
                 "--over", "time.dt=1e-4,0.01", "--out", str(out), "--quiet"]) == 0
    log = capsys.readouterr().out
    assert "run_0001 (time.dt=0.01) went non-finite at step" in log
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["non-finite"] == "" and rows[1]["non-finite"].startswith("step ")
    assert sorted(p.name for p in out.glob("run_*")) == ["run_0000.h5", "run_0000.xdmf"]
