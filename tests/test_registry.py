"""The extension claim of docs/design.md §1: a new scheme or material is one class and one registry
line, and every shared property test then runs on it with no other change.

`toy_registry.py` registers a scheme (`toy_pic`) and a material (`toy_stvk`) as a contributor would;
pytest collects the property-test files with it loaded, and every test that runs for all the
registered schemes (materials) must also run for the new one. (Tests of what only some schemes
have, such as APIC's exact angular momentum, are parametrized over those by name.) The toy
scheme's own traced parameter, declared in its file, must reach the config, `build` and gradients.
Both are checked in one child process that loads the plugin (`PLUGIN_CHILD`).
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from jaxapic.materials import MATERIALS
from jaxapic.schemes import SCHEMES

TESTS = Path(__file__).resolve().parent
# one pytest-xdist worker (make test's --dist loadgroup) runs the child process for every test here
pytestmark = pytest.mark.xdist_group("registry")
SCHEME_FILES = ["test_transfers.py", "test_angular_momentum.py"]
MATERIAL_FILES = ["test_materials.py"]


def plugin_env() -> dict:
    """The environment of a subprocess that imports the plugin: tests/ on the path, the run's
    compilation cache inherited (conftest.py: the child does not own it, so it leaves it in place),
    and no jaxtyping hook (5 s of instrumenting jaxapic at import; what the child checks is which
    tests are collected and the toy's numbers)."""
    return {**os.environ, "JAXAPIC_TYPECHECK": "0",
            "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}


def run_plugin_child(run: bool) -> dict:
    """What `PLUGIN_CHILD` found: the test ids pytest collects from the property-test files with the
    plugin loaded (``collected``), and the toy's numbers (with `run`, its `Experiment.run` too)."""
    files = [str(TESTS / f) for f in SCHEME_FILES + MATERIAL_FILES]
    out = subprocess.run([sys.executable, "-c", PLUGIN_CHILD, str(run), *files], capture_output=True,
                         text=True, env=plugin_env(), cwd=TESTS.parent, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def child() -> dict:
    return run_plugin_child(run=False)


@pytest.fixture(scope="module")
def collected(child) -> list[str]:
    assert child["collect"] == 0
    return child["collected"]


def functions_run_for(ids: list[str], name: str) -> set[str]:
    """The test functions (file::function) with a parametrization naming `name`."""
    pattern = re.compile(rf"[\[-]{re.escape(name)}[\]-]")
    return {i.split("[", 1)[0] for i in ids if "[" in i and pattern.search("[" + i.split("[", 1)[1])}


def shared(ids: list[str], names) -> set[str]:
    """The test functions that run for every one of `names`."""
    return set.intersection(*(functions_run_for(ids, name) for name in names))


def test_a_new_scheme_gets_every_shared_property_test(collected):
    ids = [i for i in collected if any(f in i for f in SCHEME_FILES)]
    expected = shared(ids, SCHEMES)  # this process does not load the plugin: the real registry
    assert len(expected) >= 5, expected
    missing = expected - functions_run_for(ids, "toy_pic")
    assert not missing, f"tests that run for every scheme but not for a newly registered one: {missing}"


def test_a_new_material_gets_every_shared_property_test(collected):
    ids = [i for i in collected if any(f in i for f in MATERIAL_FILES)]
    expected = shared(ids, MATERIALS)
    assert expected, "no test runs for every material"
    missing = expected - functions_run_for(ids, "toy_stvk")
    assert not missing, f"tests that run for every material but not for a newly registered one: {missing}"


def test_the_check_sees_a_test_that_skips_the_registry():
    """The set difference above catches a test parametrized over a hand-written list."""
    ids = ["t.py::test_a[pic-2d]", "t.py::test_a[toy_pic-2d]", "t.py::test_b[pic]"]
    assert functions_run_for(ids, "pic") - functions_run_for(ids, "toy_pic") == {"t.py::test_b"}
    assert functions_run_for(["t.py::test_c[rpic]"], "pic") == set()


# First pytest's collection of the property-test files with the plugin (the ids it would run), then
# the toy: toy_registry registers toy_pic and its parameter scheme.toy_gain before the config layer
# loads. The objective and its derivative in forward mode (a fifth of reverse mode's compile), at
# gains 1 and 2 (traced: one compile); with "True" as its first argument `Experiment.run` at gain 2
# as well (another compile: make test-all).
PLUGIN_CHILD = """
import json, sys
import pytest

run = sys.argv[1] == "True"


class Collect:
    ids = []

    def pytest_collection_finish(self, session):
        Collect.ids = [item.nodeid for item in session.items]


code = pytest.main(["--collect-only", "-q", "-p", "toy_registry", "-p", "no:cacheprovider", "-m", "",
                    *sys.argv[2:]], plugins=[Collect()])
import diffrax
import jax
jax.config.update("jax_enable_x64", True)
import toy_registry
from jaxapic.app.build import build
from jaxapic.app.config import describe, load_config
from jaxapic.app.grad import initial_values, objective_function, traced_keys
from jaxapic.app.options import ConfigError

base = ["time.steps=3", "time.dt=0.001", "grid.shape=[24,24]", "grid.dx=0.0416667", "devices=1"]
exp = build(load_config(None, base + ['scheme.name="toy_pic"', "scheme.toy_gain=2.0"]))
f = objective_function(exp, ["scheme.toy_gain"], "final_kinetic_energy", adjoint=diffrax.ForwardMode())
values = initial_values(exp, ["scheme.toy_gain"])
with_slope = jax.jit(lambda v: jax.jvp(f, (v,), (jax.tree.map(jax.numpy.ones_like, v),)))
value, slope = with_slope(values)
at_one, _ = with_slope({"scheme.toy_gain": jax.numpy.ones_like(values["scheme.toy_gain"])})
pic = build(load_config(None, base + ['scheme.name="pic"']))
try:
    load_config(None, base + ['scheme.name="pic"', "scheme.toy_gain=2.0"])
    refused = ""
except ConfigError as err:
    refused = str(err)
print(json.dumps({"collect": int(code), "collected": Collect.ids,
                  "gain": float(exp.params.scheme.toy_gain), "keys": traced_keys(exp),
                  "pic_keys": traced_keys(pic), "ke": float(value), "dke": float(slope),
                  "ke_at_gain_1": float(at_one),
                  "toy_ke": float(exp.run().diagnostics["kinetic_energy"][-1]) if run else None,
                  "refused": refused, "described": "scheme.toy_gain" in describe()}))
"""


def test_a_new_schemes_own_parameter_reaches_config_build_and_gradients(child):
    """The toy's `toy_gain`, declared in its file only, is a config key of that scheme (refused for
    another), set by `build`, listed by `traced_keys` and differentiable (forward mode), and reaches
    the loop (``solve``: the objective); `Experiment.run` below."""
    got = child
    assert got["gain"] == 2.0 and got["described"]
    assert "scheme.toy_gain" in got["keys"] and "scheme.toy_gain" not in got["pic_keys"]
    assert "scheme.toy_gain = 2.0: a parameter of scheme.name = 'toy_pic', not of \"pic\"" in got["refused"]
    # G2P scales every velocity by the gain each step: with gain 2 the kinetic energy grows (over a
    # gain of 1, which is PIC), and d KE / d gain > 0
    assert got["ke"] > 4 * got["ke_at_gain_1"] > 0
    assert got["dke"] > 0


@pytest.mark.slow
def test_the_toy_runs_the_loop_of_runs():
    """`Experiment.run` of the toy: its final kinetic energy is the objective's."""
    got = run_plugin_child(run=True)
    assert got["ke"] > 0 and abs(got["ke"] - got["toy_ke"]) <= 1e-12 * got["toy_ke"]
