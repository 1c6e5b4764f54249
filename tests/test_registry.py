"""The extension claim of docs/design.md §1: a new scheme or material is one class and one registry
line, and every shared property test then runs on it with no other change.

`toy_registry.py` registers a scheme (`toy_pic`) and a material (`toy_stvk`) as a contributor would;
pytest collects the property-test files with it loaded, and every test that runs for all the
registered schemes (materials) must also run for the new one. (Tests of what only some schemes
have, such as APIC's exact angular momentum, are parametrized over those by name.)
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from jaxapic.materials import MATERIALS
from jaxapic.schemes import SCHEMES

TESTS = Path(__file__).resolve().parent
SCHEME_FILES = ["test_transfers.py", "test_angular_momentum.py"]
MATERIAL_FILES = ["test_materials.py"]


@pytest.fixture(scope="module")
def collected() -> list[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    files = [str(TESTS / f) for f in SCHEME_FILES + MATERIAL_FILES]
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "toy_registry",
                          "-p", "no:cacheprovider", "-m", "", *files],
                         capture_output=True, text=True, env=env, cwd=TESTS.parent, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return [line for line in out.stdout.splitlines() if "::" in line]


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
