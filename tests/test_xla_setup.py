"""The XLA:GPU float32 scatter-add workaround (jaxapic/xla_setup.py): the decision with versions and
environment faked, and once for real, in a fresh process with a fake CUDA plugin on the CPU."""

import importlib.metadata
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import pytest

from jaxapic import xla_setup
from jaxapic.xla_setup import (
    FTZ_ATOMICS_OPTION,
    OPT_OUT_VARIABLE,
    GpuAtomicsFixError,
    OptOutError,
    decide_xla_flags,
    with_ftz_atomics,
    without_ftz_atomics,
)

FIX = f"--xla_backend_extra_options={FTZ_ATOMICS_OPTION}"
YNN = xla_setup.YNN_REDUCE_FLAG


def decide(version="0.10.2", plugin=True, flags=None, opt_out=None, started=()):
    return decide_xla_flags(version, plugin, flags, opt_out, frozenset(started))


@pytest.mark.parametrize("version", ["0.10.2", "0.10.2.1", "0.10.2.dev20260701", "0.10.3", "0.11.0",
                                     "0.11.0rc1"])
def test_affected_jaxlib_with_a_cuda_plugin_gets_the_flag(version):
    assert decide(version).xla_flags == FIX


@pytest.mark.parametrize("version", ["0.10.1", "0.10.0", "0.9.2", "0.4.38", "0.11.1", "0.12.0", "1.0.0",
                                     "", "unknown"])
def test_unaffected_jaxlib_is_untouched(version):
    decision = decide(version, flags="--xla_dump_to=/tmp/d", started={"cuda"})  # and never raises
    assert decision.xla_flags is None and "not affected" in decision.reason


def test_cpu_only_install_is_untouched():
    assert decide(plugin=False).xla_flags is None
    assert decide(plugin=False, started={"cpu"}).reason == "no CUDA plugin installed"


@pytest.mark.parametrize("value", ["1", "true", "YES", " yes "])
def test_opt_out_is_honoured_even_after_jax_started(value):
    assert decide(opt_out=value).xla_flags is None
    assert "opted out" in decide(opt_out=value, started={"cpu", "cuda"}).reason


@pytest.mark.parametrize("value", ["", "0", "false", "No"])
def test_opt_out_off_values_apply_the_flag(value):
    assert decide(opt_out=value).xla_flags == FIX


def test_bad_opt_out_value_names_the_variable_and_the_allowed_values():
    with pytest.raises(OptOutError, match=rf"{OPT_OUT_VARIABLE}='maybe': expected one of .*'1'"):
        decide(opt_out="maybe", plugin=False)  # checked before anything else, CPU-only included


@pytest.mark.parametrize("flags", [FIX, f"--xla_backend_extra_options=-foo,-{FTZ_ATOMICS_OPTION}=false",
                                   f"-xla_backend_extra_options={FTZ_ATOMICS_OPTION}=1 --xla_dump_to=/tmp/d"])
def test_flag_already_there_is_not_duplicated(flags):
    assert decide(flags=flags, started={"cuda"}).xla_flags is None  # nor an error: it is in effect
    assert with_ftz_atomics(flags) == flags


@pytest.mark.parametrize("flags, expected", [
    (None, FIX),
    ("", FIX),
    ("--xla_gpu_autotune_level=0", f"--xla_gpu_autotune_level=0 {FIX}"),
    ("--xla_backend_extra_options=-foo=1 --xla_dump_to=/tmp/d",
     f"--xla_backend_extra_options=-foo=1,{FTZ_ATOMICS_OPTION} --xla_dump_to=/tmp/d"),
    ("--xla_backend_extra_options=\"-a,-b\"", f"--xla_backend_extra_options=\"-a,-b,{FTZ_ATOMICS_OPTION}\""),
    # XLA keeps the last occurrence: that one is extended, the first left alone
    ("--xla_backend_extra_options=-a  --xla_backend_extra_options=-b",
     f"--xla_backend_extra_options=-a  --xla_backend_extra_options=-b,{FTZ_ATOMICS_OPTION}"),
])
def test_existing_xla_flags_are_preserved(flags, expected):
    assert decide(flags=flags).xla_flags == expected


def test_without_ftz_atomics_keeps_the_other_options():
    assert without_ftz_atomics(f"--a=1 --xla_backend_extra_options=-x,{FTZ_ATOMICS_OPTION},-y") == \
        "--a=1 --xla_backend_extra_options=-x,-y"
    assert without_ftz_atomics(f"--a=1 {FIX}") == "--a=1"
    assert without_ftz_atomics("--a=1") == "--a=1"


@pytest.mark.parametrize("flags, fixed", [("--xla_gpu_ftz=true", True), ("--xla_gpu_ftz=TRUE", True),
                                          ("--xla_gpu_ftz", True), ("--xla_gpu_ftz=false", False),
                                          ("--xla_gpu_ftz_extra=true", False)])
def test_gpu_ftz_makes_the_native_atomic_match(flags, fixed):
    assert (decide(flags=flags).xla_flags is None) == fixed


def test_already_started_gpu_backend_raises_with_instructions():
    with pytest.raises(GpuAtomicsFixError) as error:
        decide(flags="--xla_dump_to=/tmp/d", started={"cpu", "cuda"})
    message = str(error.value)
    for text in ("jaxlib 0.10.2", "jax-ml/jax#38806", "cpu, cuda", "import jaxapic before",
                 f"XLA_FLAGS='--xla_dump_to=/tmp/d {FIX}'", f"{OPT_OUT_VARIABLE}=1", "docs/gpu.md"):
        assert text in message


def test_already_started_without_a_gpu_is_left_alone():
    decision = decide(started={"cpu"})
    assert decision.xla_flags is None and "without a GPU" in decision.reason


def test_apply_sets_xla_flags_from_the_gathered_facts(monkeypatch):
    monkeypatch.setattr(xla_setup, "installed_version", {"jaxlib": "0.10.2"}.get)
    monkeypatch.setattr(xla_setup, "started_backends", frozenset)
    environ = {"XLA_FLAGS": "--xla_dump_to=/tmp/d"}
    assert xla_setup.apply_gpu_atomics_fix(environ).reason == "no CUDA plugin installed"
    assert environ == {"XLA_FLAGS": "--xla_dump_to=/tmp/d"}
    monkeypatch.setattr(xla_setup, "installed_version", {"jaxlib": "0.10.2", "jax-cuda13-pjrt": "0.10.2"}.get)
    xla_setup.apply_gpu_atomics_fix(environ)
    assert environ == {"XLA_FLAGS": f"--xla_dump_to=/tmp/d {FIX}"}
    xla_setup.apply_gpu_atomics_fix(environ)  # a second import changes nothing
    assert environ == {"XLA_FLAGS": f"--xla_dump_to=/tmp/d {FIX}"}
    environ = {OPT_OUT_VARIABLE: "1"}
    xla_setup.apply_gpu_atomics_fix(environ)
    assert environ == {OPT_OUT_VARIABLE: "1"}


def test_started_backends_sees_the_running_cpu_backend():
    """A canary for JAX upgrades: the private attribute it reads must still say what started."""
    jnp.zeros(1).block_until_ready()
    assert "cpu" in xla_setup.started_backends()


def test_import_sets_the_flag_before_jax_starts(tmp_path):
    """In a fresh process with a fake jax-cuda12-plugin (metadata only, nothing to import) on the
    path: ``import jaxapic`` sets XLA_FLAGS on an affected jaxlib before any of its modules starts
    a backend (else it would see one started), then the CPU reduction flag, and the CPU compiler
    accepts both (a float32 scatter-add with a repeated index still adds up)."""
    dist_info = tmp_path / "jax_cuda12_plugin-0.10.2.dist-info"
    dist_info.mkdir()
    (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: jax-cuda12-plugin\nVersion: 0.10.2\n")
    code = ("import json, os, jaxapic, jax.numpy as jnp; "
            "y = jnp.zeros(3, jnp.float32).at[jnp.array([1, 1, 2])].add(0.5); "
            "print(json.dumps({'flags': os.environ.get('XLA_FLAGS'), 'y': y.tolist()}))")
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", OPT_OUT_VARIABLE, xla_setup.CPU_OPT_OUT_VARIABLE)}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), os.getcwd()])
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    affected = xla_setup.is_affected(importlib.metadata.version("jaxlib"))
    assert result["flags"] == " ".join([FIX] * affected + [xla_setup.YNN_REDUCE_FLAG])
    assert result["y"] == [0.0, 1.0, 0.5]


@pytest.mark.parametrize("flags, opt_out, started, expected", [
    (None, None, (), YNN),
    ("--xla_dump_to=/tmp/d", None, (), f"--xla_dump_to=/tmp/d {YNN}"),
    ("--xla_cpu_experimental_ynn_fusion_type=", None, (), None),  # the user chose: leave it
    (None, "1", (), None),
    (None, "no", (), YNN),
    (None, None, ("cpu",), None),  # too late, and only speed is at stake: no error
])
def test_cpu_reduction_decision(flags, opt_out, started, expected):
    assert xla_setup.decide_cpu_flags(flags, opt_out, started).xla_flags == expected


def test_cpu_reduction_opt_out_must_be_a_known_value():
    with pytest.raises(OptOutError, match="JAXAPIC_KEEP_YNN_REDUCTIONS='maybe'"):
        xla_setup.decide_cpu_flags(None, "maybe", ())
