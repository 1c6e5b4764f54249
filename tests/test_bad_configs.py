"""Bad input: each broken config gives its own clear message (key, value, what is allowed), exit
status 2, and leaves no output file behind."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from test_cli import SMALL, random_init, sets

from jaxapic.app.cli import main


def _bad_init(path, kind):
    if kind == "text":
        path.write_text("x, y\n0.5, 0.5\n")
        return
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
        elif kind == "no_particles":
            f.move("/particles", "/points")
        elif kind == "negative_mass":
            m = a["mass"].copy()
            m[3] = -1.0
            del f["/particles/mass"]
            f["/particles/mass"] = m


BROKEN = [  # (--set items or a config file's text, initial-state defect, expected message)
    (["scheme.name=apicc"], None, 'scheme.name = "apicc"'),
    (["scheme.kernel=quartic"], None, 'scheme.kernel = "quartic"'),
    (["scheme.name=mls_mpm", "scheme.kernel=linear"], None, 'with scheme.kernel = "linear": MLS-MPM needs'),
    (["scheme.flip_ratio=1.5"], None, "scheme.flip_ratio = 1.5: expected a number <= 1.0"),
    (['scheme.flip_ratio="high"'], None, 'scheme.flip_ratio = "high": expected a number'),
    (["grid.dx=0"], None, "grid.dx = 0"),
    (["grid.dx=-0.1"], None, "grid.dx = -0.1"),
    (["grid.shape=[16]"], None, "grid.shape = [16]: expected 2 or 3 integers"),
    (["grid.origin=[0,0,0]"], None, "grid.origin = [0, 0, 0]: expected 2 numbers"),
    (["physics.gravity=[0,-9.8,0]"], None, "physics.gravity = [0, -9.8, 0]: expected a list of 2 numbers"),
    (["physics.model=elastic", "physics.poisson_ratio=0.5"], None, "physics.poisson_ratio = 0.5"),
    (["physics.model=elastic", "physics.youngs_modulus=-1"], None, "physics.youngs_modulus = -1"),
    (["physics.model=elastic", "time.dt=0.1"], None, "time.dt = 0.1: CFL number"),
    (["physics.model=incompressible", "scheme.name=mls_mpm"], None, "the MAC grid carries no stress"),
    (["physics.model=incompressible", "boundary.kind=separate"], None, 'allowed: "slip" (free-slip walls'),
    (["physics.model=incompressible", "physics.advection=rk4"], None, 'physics.advection = "rk4"'),
    (["physics.model=incompressible", "physics.pressure_tolerance=0"], None,
     "physics.pressure_tolerance = 0"),
    (["time.steps=-1"], None, "time.steps = -1: expected an integer >= 0"),
    (["time.steps=1.5"], None, "time.steps = 1.5: expected an integer"),
    (["time.save_every=0"], None, "time.save_every = 0: expected an integer >= 1"),
    (["time.dt=-1"], None, "time.dt = -1"),
    (["precision=float16"], None, 'precision = "float16"'),
    (["seed=-3"], None, "seed = -3"),
    (["boundary.kind=wall"], None, 'boundary.kind = "wall"'),
    (["solver.tol=1"], None, "solver: unknown key"),
    (["scene.radius=0.5"], None, "stencil reaching outside the grid"),
    (["scene.colour=1"], None, "scene.colour: unknown key"),
    (["scene=box"], None, "scene = 'box': expected a table"),
    ("[scheme]\nname = 'pic'\nname = 'apic'\n", None, "not valid TOML"),
    ([], "nan", "/particles/x has 1 non-finite values"),
    ([], "missing", "/particles/mass is missing"),
    ([], "3d", "expected (40, 2)"),
    ([], "negative_mass", "/particles/mass[3] = -1.0; must be > 0"),
    ([], "text", "init.h5' is not an HDF5 file; an initial-state file needs /particles/x"),
    ([], "no_particles", "not an initial-state file (no /particles group)"),
    # 1e12 nodes: more memory than any machine has; refused before compiling, naming the keys
    (["grid.shape=[1000000,1000000]"], None, "grid.shape = [1000000, 1000000], 208 particles, "
     "time.steps = 14, time.save_every = 6: the run needs about 8e+04 GB of memory"),
]


def test_the_table_is_broad():
    messages = [m for *_, m in BROKEN]
    assert len(messages) >= 15 and len(set(messages)) == len(messages)


@pytest.mark.parametrize("items, init_kind, message", BROKEN, ids=[m[:40] for *_, m in BROKEN])
def test_broken_config_is_a_clear_error_and_writes_nothing(tmp_path, capsys, items, init_kind, message):
    config = "configs/rotating_disk.toml"
    args = list(SMALL)
    if isinstance(items, str):
        config = tmp_path / "broken.toml"
        config.write_text(items)
    else:
        args += sets(*items)
    if init_kind:
        init = tmp_path / "init.h5"
        _bad_init(init, init_kind)
        args += ["--init", str(init)]
    out = tmp_path / "out.h5"
    code = main(["run", str(config), *args, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err, err
    assert err.startswith("jaxapic: error: ") and err.count("\n") == 1  # one line, no traceback
    assert not out.exists() and not out.with_suffix(".xdmf").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        {"broken.toml", "init.h5"} & {p.name for p in tmp_path.iterdir()})


def _foreign_file(path, kind):
    """A file jaxapic did not write: plain text, HDF5 with a dataset of someone else's, or HDF5 with
    jaxapic's root attributes and nothing else."""
    if kind == "text":
        path.write_text("step,energy\n0,1.0\n")
        return
    with h5py.File(path, "w") as f:
        if kind == "attributes":
            f.attrs.update({"config": "", "jaxapic_version": "0", "complete": True})
        else:
            f["/diagnostics/energy"] = np.ones(3)


NOT_OUTPUT_FILES = [  # (command, the file's kind, expected message): each reader of output files
    ("info", "text", "run.h5: not an HDF5 file; expected an output file of jaxapic run or jaxapic sweep"),
    ("info", "hdf5", "run.h5: not a jaxapic output file (no root attribute config, jaxapic_version, "
                     "complete)"),
    ("plot", "hdf5", "run.h5: not a jaxapic output file (no root attribute"),
    ("info", "attributes", "run.h5: not a jaxapic output file (no /diagnostics, /frames)"),
    ("render", "text", "run.h5: not an HDF5 file"),
    ("resume", "hdf5", "--resume '{path}': not a jaxapic output file"),
    ("resume", "text", "--resume '{path}': not an HDF5 file"),
]


@pytest.mark.parametrize("command, kind, message", NOT_OUTPUT_FILES, ids=[f"{c}-{k}" for c, k, _ in
                                                                          NOT_OUTPUT_FILES])
def test_a_file_jaxapic_did_not_write_is_a_clear_error(tmp_path, capsys, command, kind, message):
    """Not "the run was cut short" or a traceback: one line saying what the file is not."""
    run = tmp_path / "run.h5"
    _foreign_file(run, kind)
    before = run.read_bytes()
    out = ["--out", str(tmp_path / ("fig.png" if command == "plot" else "anim.gif"))]
    argv = {"info": ["info", str(run)], "plot": ["plot", str(run), *out],
            "render": ["render", str(run), *out], "resume": ["run", "--resume", str(run), "--quiet"]}[command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message.format(path=run) in err, err
    assert err.startswith("jaxapic: error: ") and err.count("\n") == 1
    assert [p.name for p in tmp_path.iterdir()] == ["run.h5"] and run.read_bytes() == before


def test_a_sweep_too_large_for_memory_is_refused_with_its_batch(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(["sweep", "configs/rotating_disk.toml", *SMALL, *sets("grid.shape=[1000000,1000000]"),
                 "--over", "scheme.flip_ratio=0.1,0.2", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "time.save_every = 6 x a batch of 2 runs: the run needs about 1.6e+05 GB" in err, err
    assert not out.exists()
