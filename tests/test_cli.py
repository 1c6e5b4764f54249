"""`jaxapic run`: the output layout of DESIGN.md Sec. 4, its agreement with the library, bad input."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxapic import Grid, make_particles, make_scheme, particle_diagnostics
from jaxapic.cli import main
from jaxapic.config import load_config
from jaxapic.io import write_initial_state

SETTINGS = ["grid.shape=[16,16]", "grid.dx=0.0625", "time.steps=7", "time.save_every=3"]


def sets(*items):
    """--set arguments for each KEY=VALUE."""
    return [arg for item in items for arg in ("--set", item)]


SMALL = sets(*SETTINGS)


def run_cli(tmp_path, *args):
    out = tmp_path / "out.h5"
    code = main(["run", "configs/rotating_disk.toml", *args, "--out", str(out)])
    return code, out


def random_init(path, n=40, d=2, seed=1, with_C=True):
    """A random cloud whose quadratic stencils fit a 16^d grid of dx 1/16; returns the arrays."""
    rng = np.random.default_rng(seed)
    arrays = {
        "x": rng.uniform(0.2, 0.8, (n, d)),
        "v": rng.normal(size=(n, d)),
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
    code, out = run_cli(tmp_path, *SMALL)
    assert code == 0
    T = 8
    with h5py.File(out) as f:
        diag, frames = f["diagnostics"], f["frames"]
        assert set(diag) == {"time", "step", "mass", "linear_momentum", "angular_momentum",
                             "kinetic_energy", "affine_kinetic_energy", "grid_kinetic_energy",
                             "potential_energy", "out_of_domain", "cfl"}
        for name in diag:
            assert diag[name].shape[0] == T, name
        assert diag["linear_momentum"].shape == (T, 2) and diag["angular_momentum"].shape == (T,)
        assert all(diag[k].dtype == np.float64 for k in diag if k != "step")
        np.testing.assert_array_equal(diag["step"][()], np.arange(T))
        np.testing.assert_array_equal(frames["step"][()], [0, 3, 6, 7])
        N = frames["x"].shape[1]
        assert frames["x"].shape == (4, N, 2) and frames["v"].shape == (4, N, 2)
        assert frames["C"].shape == (4, N, 2, 2) and frames["time"].shape == (4,)
        config_text = f.attrs["config"]
        assert f.attrs["jaxapic_version"] and f.attrs["complete"]
    # the stored config is the resolved one and reloads to the same values
    stored = tmp_path / "stored.toml"
    stored.write_text(config_text)
    assert load_config(stored) == load_config("configs/rotating_disk.toml", SETTINGS)
    xdmf = ET.parse(out.with_suffix(".xdmf")).getroot()
    frames_xml = xdmf.findall(".//Grid[@GridType='Uniform']")
    assert len(frames_xml) == 4
    assert "out.h5:/frames/x" in ET.tostring(frames_xml[-1], encoding="unicode")


@pytest.mark.parametrize("scheme", ["pic", "apic", "rpic"])
def test_cli_matches_library(tmp_path, scheme):
    """The CLI's diagnostics equal those computed directly with the library on the same particles."""
    init = tmp_path / "init.h5"
    a = random_init(init)
    code, out = run_cli(tmp_path, *SMALL, *sets(f"scheme.name={scheme}"), "--init", str(init))
    assert code == 0
    grid = Grid((16, 16), 0.0625)
    s = make_scheme(scheme, "quadratic")
    p = s.prepare(make_particles(**{k: jnp.asarray(v) for k, v in a.items()}))
    step = jax.jit(lambda p: s.g2p(p, g := s.p2g(p, grid), g, grid))
    expected = [particle_diagnostics(p, grid, s.kernel)]
    for _ in range(7):
        p = step(p)
        expected.append(particle_diagnostics(p, grid, s.kernel))
    with h5py.File(out) as f:
        for name in ("mass", "linear_momentum", "angular_momentum", "kinetic_energy",
                     "affine_kinetic_energy"):
            want = np.stack([np.asarray(e[name]) for e in expected])
            np.testing.assert_allclose(f["diagnostics"][name][()], want, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(f["frames/x"][-1], np.asarray(p.x), rtol=0, atol=0)
        np.testing.assert_allclose(f["frames/v"][-1], np.asarray(p.v), rtol=1e-12, atol=1e-14)


def test_init_without_C_starts_at_zero(tmp_path):
    init = tmp_path / "init.h5"
    random_init(init, with_C=False)
    code, out = run_cli(tmp_path, *SMALL, "--init", str(init))
    assert code == 0
    with h5py.File(out) as f:
        assert np.all(f["frames/C"][0] == 0)
        assert f["diagnostics/affine_kinetic_energy"][0] == 0
        assert np.any(f["frames/C"][-1] != 0)  # APIC builds C from the grid


def test_float32_run_keeps_float64_diagnostics(tmp_path):
    code, out = run_cli(tmp_path, *SMALL, *sets("precision=float32"))
    assert code == 0
    with h5py.File(out) as f:
        assert f["frames/x"].dtype == np.float32
        assert f["diagnostics/kinetic_energy"].dtype == np.float64


def _write_bad_init(path, kind):
    a = random_init(path)
    with h5py.File(path, "a") as f:
        if kind == "nan":
            x = a["x"].copy()
            x[5, 1] = np.nan
            del f["/particles/x"]
            f["/particles/x"] = x
        elif kind == "missing":
            del f["/particles/mass"]
        elif kind == "3d":
            for k in ("x", "v", "C", "F"):
                del f[f"/particles/{k}"]
            rng = np.random.default_rng(0)
            f["/particles/x"] = rng.uniform(0.3, 0.6, (40, 3))
            f["/particles/v"] = np.zeros((40, 3))


@pytest.mark.parametrize(
    "args, init_kind, message",
    [
        (["--set", "scheme.name=apicc"], None, 'scheme.name = "apicc"'),
        (["--set", "scheme.kernel=quartic"], None, 'scheme.kernel = "quartic"'),
        (["--set", "grid.dx=0"], None, "grid.dx = 0"),
        (["--set", "grid.dx=-0.1"], None, "grid.dx = -0.1"),
        (["--set", "scene.radius=0.5"], None, "stencil reaching outside the grid"),
        (["--set", "scene.colour=1"], None, "scene.colour: unknown key"),
        (["--set", "scene=box"], None, "scene = 'box': expected a table"),
        (["--set", "physics.model=incompressible"], None, "not available yet"),
        ([], "nan", "/particles/x has 1 non-finite values"),
        ([], "missing", "/particles/mass is missing"),
        ([], "3d", "expected (40, 2)"),
    ],
)
def test_bad_input_is_a_clear_error_and_writes_nothing(tmp_path, capsys, args, init_kind, message):
    if init_kind:
        init = tmp_path / "init.h5"
        _write_bad_init(init, init_kind)
        args = [*args, "--init", str(init)]
    code, out = run_cli(tmp_path, *SMALL, *args)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err, err
    assert not out.exists() and not out.with_suffix(".xdmf").exists()
    assert not list(tmp_path.glob(".*partial*"))


def test_dimension_mismatch_between_grid_and_particles(tmp_path, capsys):
    init = tmp_path / "init.h5"
    random_init(init, d=3)
    code, out = run_cli(tmp_path, *SMALL, "--init", str(init))
    assert code == 2 and "for a 2D grid" in capsys.readouterr().err and not out.exists()


def test_crash_while_writing_leaves_no_file(tmp_path, monkeypatch):
    import jaxapic.io as io

    def explode(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(io, "_xdmf", explode)
    with pytest.raises(RuntimeError, match="disk full"):
        run_cli(tmp_path, *SMALL)
    assert not (tmp_path / "out.xdmf").exists()
    assert not list(tmp_path.glob(".*partial*"))


def test_initial_state_file_round_trip(tmp_path):
    from jaxapic.io import read_initial_state

    rng = np.random.default_rng(0)
    p = make_particles(rng.uniform(size=(5, 3)), rng.normal(size=(5, 3)), mass=2.0, volume=0.5)
    write_initial_state(tmp_path / "p.h5", p)
    q = read_initial_state(tmp_path / "p.h5", 3)
    for name in ("x", "v", "mass", "volume", "C", "F"):
        np.testing.assert_array_equal(np.asarray(getattr(q, name)), np.asarray(getattr(p, name)))


def test_python_dash_m(tmp_path):
    out = tmp_path / "m.h5"
    result = subprocess.run(
        [sys.executable, "-m", "jaxapic", "run", "configs/box.toml", "--set", "time.steps=2",
         "--out", str(out)], capture_output=True, text=True, check=False,
    )
    assert result.returncode == 0, result.stderr
    assert f"wrote {out}" in result.stdout and out.exists()
