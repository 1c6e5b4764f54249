"""Config validation: every error names the key, the value and what is allowed."""

from __future__ import annotations

from pathlib import Path

import pytest

from jaxapic.app import config as config_module
from jaxapic.app.config import describe, load_config, parse_config, to_toml
from jaxapic.app.options import ConfigError

CONFIGS = sorted(Path("configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_configs_load_and_round_trip(path, tmp_path):
    config = load_config(path)
    again = tmp_path / "again.toml"
    again.write_text(to_toml(config))
    assert load_config(again) == config


@pytest.mark.parametrize(
    "raw, message",
    [
        ({"scheme": {"name": "apic2"}}, 'scheme.name = "apic2": expected one of "pic"'),
        ({"scheme": {"flip_ratio": -0.1}}, "scheme.flip_ratio = -0.1: expected a number >= 0.0"),
        ({"scheme": {"kernel": 2}}, "scheme.kernel = 2: expected a string"),
        ({"physics": {"model": "incompressible"}, "scheme": {"name": "mls_mpm"}},
         'scheme.name = "mls_mpm" with physics.model = "incompressible"'),
        ({"scheme": {"name": "mls_mpm", "kernel": "linear"}}, "MLS-MPM needs a constant D_p"),
        ({"grid": {"shape": [8]}}, "grid.shape = [8]: expected 2 or 3 integers"),
        ({"grid": {"shape": [8, 8.5]}}, "grid.shape = [8, 8.5]: expected a list of 2 or 3 integers"),
        ({"grid": {"shape": [1, 8]}}, "at least 2 nodes"),
        ({"grid": {"dx": "small"}}, 'grid.dx = "small": expected a number'),
        ({"grid": {"origin": [0, 0, 0]}}, "grid.origin = [0, 0, 0]: expected 2 numbers"),
        ({"time": {"steps": -1}}, "time.steps = -1: expected an integer >= 0"),
        ({"time": {"save_every": 0}}, "time.save_every = 0"),
        ({"time": {"diagnostics_every": 0}}, "time.diagnostics_every = 0: expected an integer >= 1"),
        ({"time": {"diagnostics_every": 2.5}}, "time.diagnostics_every = 2.5: expected an integer"),
        ({"time": {"diagnostics_every": "auto"}}, 'time.diagnostics_every = "auto": expected an integer'),
        ({"time": {"save_every": 10, "diagnostics_every": 4}},
         "time.diagnostics_every = 4 with time.save_every = 10: time.save_every must be a multiple of "
         "time.diagnostics_every (frames fall on diagnostics records); "
         "allowed: a divisor of 10 (1, 2, 5, 10)"),
        ({"time": {"dt": -1e-3}}, 'time.dt = -0.001: expected a number or "auto" >= 0.0'),
        ({"time": {"cfl": 1.5}}, "time.cfl = 1.5: expected a number <= 1.0"),
        ({"time": {"dt": float("nan")}}, "time.dt = nan"),
        ({"physics": {"gravity": [0, 0, -9.8]}}, "physics.gravity = [0, 0, -9.8]: expected a list of 2"),
        ({"boundary": {"kind": "glue"}}, 'boundary.kind = "glue": expected one of'),
        ({"precision": "float16"}, 'precision = "float16": expected one of "float64", "float32"'),
        ({"seed": True}, "seed = True: expected an integer"),
        ({"sceme": {}}, "sceme: unknown key; allowed top-level keys"),
        ({"grid": {"spacing": 1}}, "grid.spacing: unknown key; allowed keys in [grid]: shape, dx, origin"),
        ({"scene": {"kind": "teapot"}}, 'scene.kind = "teapot": expected one of "rotating_disk"'),
        ({"scene": {"kind": "box", "radius": 1}}, 'scene.radius: unknown key for scene.kind = "box"'),
        ({"scene": {"kind": "file"}}, "scene.path is required"),
        ({"scene": {"angular_velocity": [0, 0, 1]}}, "the angular velocity of a 2D grid is a scalar"),
        ({"scene": {"jitter": 2}}, "scene.jitter = 2: expected a number <= 1.0"),
        ({"scene": {"ppc": 0}}, "scene.ppc = 0: expected an integer >= 1"),
    ],
)
def test_bad_values_name_key_value_and_allowed(raw, message):
    with pytest.raises(ConfigError) as info:
        parse_config(raw)
    assert message in str(info.value)


def test_defaults_and_3d_vectors():
    config = parse_config({"grid": {"shape": [8, 8, 8], "dx": 0.125}, "scene": {"angular_velocity": 2.0}})
    assert config.make_grid().ndim == 3
    assert config.scene.params["angular_velocity"] == (0.0, 0.0, 2.0)
    assert parse_config({}).scheme.name == "apic"


@pytest.mark.parametrize("save_every, given, expected", [
    (10, None, 10), (25, None, 5), (7, None, 7), (13, None, 1), (100, None, 10), (1, None, 1),
    (100, 20, 20), (10, 1, 1),
])
def test_diagnostics_every_default_divides_save_every(monkeypatch, save_every, given, expected):
    """Absent, time.diagnostics_every is the largest divisor of save_every up to the default (here
    10); given, it is kept."""
    monkeypatch.setattr(config_module, "DIAGNOSTICS_EVERY", 10)
    time = {"save_every": save_every} | ({} if given is None else {"diagnostics_every": given})
    assert parse_config({"time": time}).time.diagnostics_every == expected


def test_set_overrides_use_dotted_keys_and_toml_values():
    config = load_config("configs/rotating_disk.toml",
                         ["scheme.name=pic", "grid.shape=[32, 32]", "scene.jitter=0", "scene.radius=0.2"])
    assert config.scheme.name == "pic" and config.grid.shape == (32, 32)
    assert config.scene.params["jitter"] == 0.0 and config.scene.params["radius"] == 0.2
    with pytest.raises(ConfigError, match='unknown key for scene.kind = "box"'):
        load_config("configs/rotating_disk.toml", ["scene.kind=box"])  # the disk's keys stay
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        load_config(None, ["scheme.name"])
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("configs/nope.toml")


def test_describe_lists_every_key():
    text = describe()
    for key in ("scheme.flip_ratio", "grid.dx", "time.save_every", "scene.radius (rotating_disk)",
                "scene.path (file)"):
        assert f"`{key}`" in text


# docs/config.md's table of config keys is checked against describe() in tests/test_docs.py
