"""Shared test setup: the XLA flags, one persistent compilation cache per test run, and, in every process
that runs tests, the rest of `suite.py` (float64, the jaxtyping hook, the hypothesis profile, the grids,
random particle clouds and fixtures), whose names it re-exports (``from conftest import GRIDS``).

pytest-xdist's controller (``make test``'s ``-n 2``) hands the tests to its workers and runs none, so it
skips `suite.py`: importing jax and jaxapic there would delay the workers' start by 4 s.

Compile time is most of the suite's time, so the pytest-xdist workers of a run share one
persistent compilation cache: a program compiled by one worker (or rebuilt by another test) is
loaded, not compiled again, and the suite compiles with XLA's backend (LLVM) optimisation level 0:
the 10-step 3D gradient of test_gradients compiles in 13 s instead of 45 s, and a sample of
test_dynamics (15 tests, the 900-step mpm88 reference among them) took 312 s instead of 508 s
(docs/testing.md); and with XLA:CPU's elemental fusion emitters (``--xla_cpu_use_fusion_emitters=false``),
which compile faster than its newer ones. The programs are the same; only their machine code differs.
``JAXAPIC_TEST_XLA_OPTIMIZED=1`` (or an optimisation level in XLA_FLAGS) keeps XLA's default.
"""

import os
import shlex
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

# before anything starts a JAX backend (XLA reads XLA_FLAGS once); subprocesses inherit it
_flags = os.environ.get("XLA_FLAGS", "")
if not os.environ.get("JAXAPIC_TEST_XLA_OPTIMIZED") and "optimization_level" not in _flags:
    # LLVM at level 0, and XLA:CPU's elemental emitters for fusions instead of its (MLIR) fusion
    # emitters, which take longer to compile: the whole-run gradient of test_gradients compiles in
    # 5.2 s instead of 9.4 s, and gives the same numbers
    _flags += " --xla_backend_optimization_level=0"
    if "fusion_emitters" not in _flags:
        _flags += " --xla_cpu_use_fusion_emitters=false"
    os.environ["XLA_FLAGS"] = _flags.strip()
# equinox's runtime checks (diffrax's, in every run's loop) are host callbacks by default, and JAX
# never writes a program with host callbacks to the persistent cache: "nan" makes them NaN instead
# (no test expects them to raise), so a run compiled by one worker or process loads in the others.
# Before equinox is imported (it reads the variable once); subprocesses inherit it.
os.environ.setdefault("EQX_ON_ERROR", "nan")

# One cache per test run: the process that starts the run (pytest, or xdist's controller) makes the
# folder and names it in the environment, which its xdist workers and every subprocess a test starts
# (a `python -m jaxapic`, a killed run, two host devices) inherit, so each loads what the others
# compiled; only that process removes it (a child that runs pytest itself must not, mid-run).
_OWNS_CACHE = "JAXAPIC_TEST_COMPILATION_CACHE" not in os.environ
if _OWNS_CACHE:
    os.environ["JAXAPIC_TEST_COMPILATION_CACHE"] = tempfile.mkdtemp(prefix="jaxapic-tests-")
COMPILATION_CACHE = Path(os.environ["JAXAPIC_TEST_COMPILATION_CACHE"])
os.environ.update(JAX_COMPILATION_CACHE_DIR=str(COMPILATION_CACHE),
                  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                  JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


def _xdist_controller() -> bool:
    """Whether this process is pytest-xdist's controller: not a worker, and its command line (or
    PYTEST_ADDOPTS) asks for workers (``-n N`` with N > 0, ``auto`` or ``logical``) without what turns
    distribution off (``--collect-only``, ``-p no:xdist``). `pytest_configure` checks the guess."""
    if "PYTEST_XDIST_WORKER" in os.environ:
        return False
    args = sys.argv[1:] + shlex.split(os.environ.get("PYTEST_ADDOPTS", ""))
    if {"--collect-only", "--co", "no:xdist", "-pno:xdist"} & set(args):
        return False
    workers = None
    for i, arg in enumerate(args):
        if arg in ("-n", "--numprocesses") and i + 1 < len(args):
            workers = args[i + 1]
        elif arg.startswith("--numprocesses="):
            workers = arg.split("=", 1)[1]
        elif arg.startswith("-n") and len(arg) > 2 and not arg.startswith("--"):
            workers = arg[2:]
    return workers in ("auto", "logical") or (workers is not None and workers.isdigit() and int(workers) > 0)


XDIST_CONTROLLER = _xdist_controller()
if not XDIST_CONTROLLER:
    from suite import *  # noqa: E402, F403  (tests/suite.py: fixtures, hooks and shared cases)


def pytest_configure(config):
    distributes = config.getoption("numprocesses", None) and config.getoption("dist", "no") != "no"
    if XDIST_CONTROLLER and (not distributes or config.getoption("collectonly")):
        raise pytest.UsageError(
            "tests/conftest.py took this process for pytest-xdist's controller from its command line "
            f"({' '.join(sys.argv[1:])}) and skipped the fixtures, but it runs the tests itself: "
            "run pytest with -n N, or without it")


def pytest_sessionfinish(session):
    if _OWNS_CACHE:  # the controller, after every worker is done
        shutil.rmtree(COMPILATION_CACHE, ignore_errors=True)


def primitives(jaxpr, found=None) -> dict[str, int]:
    """How often each primitive occurs in a jaxpr, the jaxprs of its loops and calls included."""
    found = {} if found is None else found
    for eqn in jaxpr.eqns:
        found[eqn.primitive.name] = found.get(eqn.primitive.name, 0) + 1
        for value in eqn.params.values():
            inner = getattr(value, "jaxpr", value)
            if hasattr(inner, "eqns"):
                primitives(inner, found)
    return found
