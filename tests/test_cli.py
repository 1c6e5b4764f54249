"""`jaxapic run`: the output layout of docs/design.md §4, its agreement with the library, bad input.

Every float64 run here is one compiled program (`SETTINGS`: APIC on a 16 x 16 grid, 208 particles,
frames every 6 steps, diagnostics every 3; an initial-state file holds as many particles), also
that of test_diagnostics_every.py's runs with records every 3 steps.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxapic
from jaxapic import Grid, make_particles, make_scheme, particle_diagnostics
from jaxapic.app.build import build
from jaxapic.app.cli import main
from jaxapic.app.config import load_config
from jaxapic.app.runfiles import write_initial_state, write_run

# one pytest-xdist worker (make test's --dist loadgroup) runs the rotating disk's program for all of its
# tests
pytestmark = pytest.mark.xdist_group("rotating16")

SETTINGS = ["grid.shape=[16,16]", "grid.dx=0.0625", "time.steps=14", "time.save_every=6"]
N = 208  # the rotating disk's particles on that grid


def sets(*items):
    """--set arguments for each KEY=VALUE."""
    return [arg for item in items for arg in ("--set", item)]


SMALL = sets(*SETTINGS)


def run_cli(tmp_path, *args):
    out = tmp_path / "out.h5"
    code = main(["run", "configs/rotating_disk.toml", *args, "--out", str(out)])
    return code, out


def random_init(path, n=N, d=2, seed=1, with_C=True):
    """A random cloud whose quadratic stencils fit a 16^d grid of dx 1/16, its velocities N(0, 1) about
    a drift of 0.5 (that the grid keeps, where it averages the noise out); returns the arrays."""
    rng = np.random.default_rng(seed)
    arrays = {
        "x": rng.uniform(0.2, 0.75, (n, d)),
        "v": rng.normal(size=(n, d)) + 0.5 * np.linspace(1.0, 0.5, d),
        "mass": rng.uniform(0.5, 2.0, n),
        "volume": np.full(n, 1e-3),
        "C": rng.normal(size=(n, d, d)),
        "F": np.broadcast_to(np.eye(d), (n, d, d)).copy(),
    }
    if not with_C:
        del arrays["C"]
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f[f"/particles/{k}"] = v
    return arrays


def test_output_layout(tmp_path):
    """docs/design.md §4 key by key: every group, dataset, shape, dtype and root attribute; the
    diagnostics recorded every 3 steps and at the last, their steps in /diagnostics/step."""
    code, out = run_cli(tmp_path, *SMALL, *sets("time.diagnostics_every=3"))
    assert code == 0
    T, F = 6, 4
    with h5py.File(out) as f:
        assert set(f) == {"diagnostics", "frames", "state"}
        assert set(f.attrs) == {"config", "jaxapic_version", "complete"}
        assert f.attrs["complete"] and f.attrs["jaxapic_version"] == jaxapic.__version__
        N = f["frames/x"].shape[1]
        float64 = np.dtype("float64")
        want = {
            "diagnostics/time": ((T,), float64), "diagnostics/step": ((T,), np.dtype("int64")),
            "diagnostics/mass": ((T,), float64), "diagnostics/linear_momentum": ((T, 2), float64),
            "diagnostics/angular_momentum": ((T,), float64), "diagnostics/kinetic_energy": ((T,), float64),
            "diagnostics/affine_kinetic_energy": ((T,), float64),
            "diagnostics/grid_kinetic_energy": ((T,), float64),
            "diagnostics/potential_energy": ((T,), float64), "diagnostics/out_of_domain": ((T,), float64),
            "diagnostics/cfl": ((T,), float64), "diagnostics/subgrid_velocity": ((T,), float64),
            "frames/step": ((F,), np.dtype("int64")), "frames/time": ((F,), float64),
            "frames/x": ((F, N, 2), float64), "frames/v": ((F, N, 2), float64),
            "frames/C": ((F, N, 2, 2), float64), "frames/speed": ((F, N), float64),
            "state/particles/x": ((N, 2), float64), "state/particles/v": ((N, 2), float64),
            "state/particles/mass": ((N,), float64), "state/particles/volume": ((N,), float64),
            "state/particles/C": ((N, 2, 2), float64), "state/particles/F": ((N, 2, 2), float64),
            "state/particles/J": ((N,), float64), "state/step": ((), np.dtype("int32")),
            "state/time": ((), float64), "state/out_of_domain": ((), np.dtype("int32")),
            "state/grid_kinetic_energy": ((), float64),
        }
        found = {}
        f.visititems(lambda name, obj: found.__setitem__(name, (obj.shape, obj.dtype))
                     if isinstance(obj, h5py.Dataset) else None)
        assert found == want
        diag, frames = f["diagnostics"], f["frames"]
        np.testing.assert_array_equal(diag["step"][()], [0, 3, 6, 9, 12, 14])
        np.testing.assert_array_equal(frames["step"][()], [0, 6, 12, 14])
        dt = float(tomllib.loads(f.attrs["config"])["time"]["dt"])
        np.testing.assert_array_equal(diag["time"][()], np.array([0, 3, 6, 9, 12, 14]) * dt)
        np.testing.assert_array_equal(frames["x"][-1], f["state/particles/x"][()])
        np.testing.assert_array_equal(frames["speed"][()], np.linalg.norm(frames["v"][()], axis=-1))
        assert f["state/step"][()] == 14
        config_text = f.attrs["config"]
    # the stored config is the resolved one and reloads to the same values
    stored = tmp_path / "stored.toml"
    stored.write_text(config_text)
    assert load_config(stored) == load_config("configs/rotating_disk.toml",
                                              [*SETTINGS, "time.diagnostics_every=3"])


def test_xdmf_points_at_existing_datasets(tmp_path):
    """The sidecar parses as XML, has one time step per frame (positions, v, speed) and every HDF
    reference names a dataset of the output file with the declared dimensions, sliced in range."""
    code, out = run_cli(tmp_path, *SMALL)
    assert code == 0
    root = ET.parse(out.with_suffix(".xdmf")).getroot()
    grids = root.findall(".//Grid[@GridType='Uniform']")
    with h5py.File(out) as f:
        times = f["frames/time"][()]
        assert len(grids) == len(times)
        for index, grid in enumerate(grids):
            assert float(grid.find("Time").get("Value")) == times[index]
            assert {a.get("Name") for a in grid.findall("Attribute")} == {"v", "speed"}
            slabs = grid.findall(".//DataItem[@ItemType='HyperSlab']")
            assert len(slabs) == 3
            for slab in slabs:
                select, source = slab.findall("DataItem")
                file_name, dataset = source.text.split(":")
                assert (out.parent / file_name).resolve() == out.resolve()
                assert dataset.lstrip("/") in f, dataset
                shape = f[dataset].shape
                assert tuple(map(int, source.get("Dimensions").split())) == shape
                assert int(source.get("Precision")) == f[dataset].dtype.itemsize
                start, stride, count = np.array(select.text.split(), int).reshape(3, -1)
                assert np.all(start + (count - 1) * stride < shape) and start[0] == index
                assert tuple(map(int, slab.get("Dimensions").split())) == shape[1:]


@pytest.mark.parametrize("scheme", [pytest.param("pic", marks=pytest.mark.slow), "apic",
                                    pytest.param("rpic", marks=pytest.mark.slow)])
def test_cli_matches_library(tmp_path, scheme):
    """The CLI's diagnostics and frames equal fourteen steps written out with the library's transfers
    (P2G, G2P, x += dt v) on the same particles, at a dt that moves them by a few percent of a
    cell per step (pic and rpic, another compile each, in make test-all)."""
    dt = 0.005  # |v| ~ 1, dx = 1/16: CFL ~ 0.1
    init = tmp_path / "init.h5"
    a = random_init(init)
    code, out = run_cli(tmp_path, *SMALL, *sets(f"scheme.name={scheme}", f"time.dt={dt}"),
                        "--init", str(init))
    assert code == 0
    grid = Grid((16, 16), 0.0625)
    s = make_scheme(scheme, "quadratic")

    def step(p):
        g = s.p2g(p, grid)
        q = s.g2p(p, g, g, grid)
        return q.replace(x=p.x + dt * q.v)

    p = s.prepare(make_particles(**{k: jnp.asarray(v) for k, v in a.items()}))
    step = jax.jit(step)
    observe = jax.jit(particle_diagnostics, static_argnums=(1, 2))
    expected = [observe(p, grid, s.kernel)]
    for _ in range(14):
        p = step(p)
        expected.append(observe(p, grid, s.kernel))
    with h5py.File(out) as f:
        assert np.all(f["diagnostics/out_of_domain"][()] == 0)  # no clamping: the library steps hold
        recorded = f["diagnostics/step"][()]  # every time.diagnostics_every steps, and the last
        assert recorded[0] == 0 and recorded[-1] == 14
        for name in ("mass", "linear_momentum", "angular_momentum", "kinetic_energy",
                     "affine_kinetic_energy"):
            want = np.stack([np.asarray(e[name]) for e in expected])[recorded]
            np.testing.assert_allclose(f["diagnostics"][name][()], want, rtol=1e-12, atol=1e-14)
        x = f["frames/x"][()]
        np.testing.assert_allclose(x[-1], np.asarray(p.x), rtol=0, atol=1e-14)
        np.testing.assert_allclose(f["frames/v"][-1], np.asarray(p.v), rtol=1e-12, atol=1e-14)
    moved = np.linalg.norm(x[-1] - a["x"], axis=-1)
    assert np.median(moved) > 0.3 * grid.dx  # the particles moved: dt > 0 is exercised


def test_init_without_C_starts_at_zero(tmp_path):
    init = tmp_path / "init.h5"
    random_init(init, with_C=False)
    code, out = run_cli(tmp_path, *SMALL, "--init", str(init))
    assert code == 0
    with h5py.File(out) as f:
        assert np.all(f["frames/C"][0] == 0)
        assert f["diagnostics/affine_kinetic_energy"][0] == 0
        assert np.any(f["frames/C"][-1] != 0)  # APIC builds C from the grid


def test_float32_state_keeps_float64_diagnostics(tmp_path):
    """precision = float32: the state is float32, every diagnostic of it is computed in float64
    (`Model.observe`, what the loop records) and a run file keeps the float32 frames and float64
    diagnostics. The run itself, another compile, in make test-all (below)."""
    exp = build(load_config("configs/rotating_disk.toml", [*SETTINGS, "precision=float32"]))
    state = exp.initial_state()
    diagnostics = jax.jit(exp.model.observe)(state, exp.params, exp.dt)
    assert state.particles.x.dtype == np.float32
    assert {k: np.asarray(v).dtype for k, v in diagnostics.items()} == dict.fromkeys(diagnostics, np.float64)
    p, first = state.particles, {"step": np.zeros(1, int), "time": np.zeros(1)}
    frames = {**first, **{k: np.asarray(getattr(p, k))[None] for k in "xvC"}}
    rows = {**first, **{k: np.asarray(v)[None] for k, v in diagnostics.items()}}
    write_run(tmp_path / "run.h5", rows, frames, "", "test")
    with h5py.File(tmp_path / "run.h5") as f:
        assert f["frames/x"].dtype == np.float32
        assert f["diagnostics/kinetic_energy"].dtype == np.float64


@pytest.mark.slow
def test_float32_run_keeps_float64_diagnostics(tmp_path):
    code, out = run_cli(tmp_path, *SMALL, *sets("precision=float32"))
    assert code == 0
    with h5py.File(out) as f:
        assert f["frames/x"].dtype == np.float32
        assert f["diagnostics/kinetic_energy"].dtype == np.float64


def test_dimension_mismatch_between_grid_and_particles(tmp_path, capsys):
    init = tmp_path / "init.h5"
    random_init(init, d=3)
    code, out = run_cli(tmp_path, *SMALL, "--init", str(init))
    assert code == 2 and "for a 2D grid" in capsys.readouterr().err and not out.exists()


def test_crash_while_writing_leaves_no_file(tmp_path, monkeypatch):
    import jaxapic.app.runfiles as io

    def explode(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(io, "_xdmf", explode)
    with pytest.raises(RuntimeError, match="disk full"):
        run_cli(tmp_path, *SMALL)
    assert list(tmp_path.iterdir()) == []  # no out.h5, out.xdmf or .out.partial-* temporaries


def test_initial_state_file_round_trip(tmp_path):
    from jaxapic.app.runfiles import read_initial_state

    rng = np.random.default_rng(0)
    p = make_particles(rng.uniform(size=(5, 3)), rng.normal(size=(5, 3)), mass=2.0, volume=0.5)
    write_initial_state(tmp_path / "p.h5", p)
    q = read_initial_state(tmp_path / "p.h5", 3)
    for name in ("x", "v", "mass", "volume", "C", "F"):
        np.testing.assert_array_equal(np.asarray(getattr(q, name)), np.asarray(getattr(p, name)))


@pytest.mark.slow  # make test: test_sharding.py's child runs ``python -m jaxapic sweep``
def test_python_dash_m(tmp_path):
    """The program, run as ``python -m jaxapic``: the run of the tests above, compiled here first (a
    no-op when one of them ran in this process) and loaded by the child from this test run's
    persistent compilation cache (XLA_FLAGS and EQX_ON_ERROR inherited: tests/conftest.py). With
    devices = 1: the program would start one host device per core for the default, 0, and split
    the particles over them (another compile)."""
    args = ["run", "configs/rotating_disk.toml", *SMALL, *sets("devices=1"), "--quiet"]
    assert main([*args, "--out", str(tmp_path / "here.h5")]) == 0
    out = tmp_path / "m.h5"
    result = subprocess.run([sys.executable, "-m", "jaxapic", *args, "--out", str(out)], capture_output=True,
                            text=True, check=False)
    assert result.returncode == 0, result.stderr
    assert f"wrote {out}" in result.stdout and out.exists()
