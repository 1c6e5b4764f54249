"""Bad input: each broken config gives its own clear message (key, value, what is allowed), exit
status 2, and leaves no output file behind."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from test_cli import SMALL, random_init, sets

from jaxapic.cli import main


def _bad_init(path, kind):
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
