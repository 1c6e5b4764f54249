"""XLA_FLAGS before JAX starts: the workaround for the XLA:GPU float32 scatter-add regression, and
XLA:CPU's reductions kept off YNNPACK (`decide_cpu_flags`, at the end).

From jaxlib 0.10.2 through 0.11.0, XLA:GPU lowers a float32 scatter-add (``x.at[i].add(y)``,
every P2G of jaxapic) to a compare-and-swap retry loop instead of the native ``atom.add.f32``,
up to ~450-2000x slower when many updates hit the same node, which is what P2G does
(openxla/xla#46225, jax-ml/jax#38806; float64 is not affected). The cause is an LLVM NVPTX
change, llvm/llvm-project#200732 ("Respect FTZ flag when lowering atomicrmw fadd"): the native
atomic flushes float32 denormals, so LLVM no longer uses it for functions that keep them. The
hidden LLVM option ``-nvptx-allow-ftz-atomics``, passed through XLA_FLAGS as
``--xla_backend_extra_options=-nvptx-allow-ftz-atomics``, brings the native atomic back (and
jaxlib <= 0.10.1's numerics: a denormal float32 summand of an atomic add is flushed to zero).

XLA reads XLA_FLAGS once, when JAX starts its first backend, so the flag must be in the
environment before then. `decide_xla_flags` is the whole decision as a pure function of the facts
(jaxlib version, CUDA plugin installed, XLA_FLAGS, the opt-out variable, the backends already
started); `apply_gpu_atomics_fix` gathers the facts and sets XLA_FLAGS, and ``jaxapic/__init__.py``
calls it before any of its modules can start a backend. ``JAXAPIC_NO_GPU_ATOMICS_FIX=1`` opts out.
The flag is added only to affected jaxlibs: an LLVM without the option (jaxlib <= 0.10.1) stops
the process at the first compile ("Unknown command line argument"). See docs/gpu.md.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
from collections.abc import Collection, MutableMapping
from dataclasses import dataclass


class OptOutError(ValueError):
    """An opt-out environment variable has a value that is not one of `OPT_OUT_VALUES`."""


FTZ_ATOMICS_OPTION = "-nvptx-allow-ftz-atomics"
AFFECTED_JAXLIB = ((0, 10, 2), (0, 11, 0))  # first and last affected release, inclusive
OPT_OUT_VARIABLE = "JAXAPIC_NO_GPU_ATOMICS_FIX"
OPT_OUT_VALUES = {"": False, "0": False, "false": False, "no": False, "1": True, "true": True, "yes": True}
# the distributions that bring XLA:GPU for CUDA; jax[cuda12] pins them to the jaxlib version
CUDA_PLUGIN_DISTRIBUTIONS = ("jax-cuda12-plugin", "jax-cuda12-pjrt", "jax-cuda13-plugin", "jax-cuda13-pjrt")
GPU_PLATFORMS = frozenset({"cuda", "gpu"})
# the last --xla_backend_extra_options=VALUE of XLA_FLAGS (XLA keeps the last); VALUE may be quoted
_EXTRA_OPTIONS = re.compile(r"(?<!\S)(--?xla_backend_extra_options=)(\"[^\"]*\"|'[^']*'|\S*)")
_GPU_FTZ_ON = re.compile(r"(?<!\S)--?xla_gpu_ftz(=(true|1))?(?!\S)", re.IGNORECASE)


class GpuAtomicsFixError(RuntimeError):
    """JAX already started a CUDA backend without the flag: float32 scatters would run slow."""


@dataclass(frozen=True)
class XlaFlagsDecision:
    """What `decide_xla_flags` decided: `xla_flags` is the new XLA_FLAGS, None to leave the
    environment as it is; `reason` says why, in a few words."""

    xla_flags: str | None
    reason: str


def release(version: str) -> tuple[int, ...] | None:
    """The leading numeric release of a version string ("0.10.2.dev20260701" -> (0, 10, 2)), or None."""
    match = re.match(r"\d+(\.\d+)*", version.strip())
    return tuple(int(part) for part in match.group().split(".")) if match else None


def is_affected(jaxlib_version: str) -> bool:
    """Whether this jaxlib release lies in `AFFECTED_JAXLIB` (post-releases like 0.10.2.1 do too)."""
    parts = release(jaxlib_version)
    return parts is not None and AFFECTED_JAXLIB[0] <= parts[:3] <= AFFECTED_JAXLIB[1]


def opted_out(value: str | None, variable: str = OPT_OUT_VARIABLE,
              meaning: str = "1 skips the XLA:GPU float32 scatter-add workaround") -> bool:
    """An opt-out variable's value as a bool; any value outside `OPT_OUT_VALUES` is an error naming
    `variable` and, in `meaning`, what opting out does."""
    key = (value or "").strip().lower()
    if key not in OPT_OUT_VALUES:
        allowed = ", ".join(repr(v) for v in OPT_OUT_VALUES)
        raise OptOutError(f"{variable}={value!r}: expected one of {allowed} (case-insensitive); {meaning}")
    return OPT_OUT_VALUES[key]


def backend_extra_options(xla_flags: str) -> list[str]:
    """The LLVM options of the last ``--xla_backend_extra_options=a,b,...`` in `xla_flags`."""
    matches = list(_EXTRA_OPTIONS.finditer(xla_flags))
    if not matches:
        return []
    value = matches[-1].group(2).strip("\"'")
    return [option.strip() for option in value.split(",") if option.strip()]


def _is_ftz_atomics(option: str) -> bool:
    return option.lstrip("-").split("=")[0] == FTZ_ATOMICS_OPTION.lstrip("-")


def has_ftz_atomics(xla_flags: str) -> bool:
    """Whether `xla_flags` already sets -nvptx-allow-ftz-atomics (to any value)."""
    return any(_is_ftz_atomics(option) for option in backend_extra_options(xla_flags))


def _set_extra_options(xla_flags: str, options: list[str]) -> str:
    """`xla_flags` with the last --xla_backend_extra_options replaced by `options` (appended if
    absent, dropped if `options` is empty); the rest kept as it was, but for blanks at the ends."""
    matches = list(_EXTRA_OPTIONS.finditer(xla_flags))
    value = ",".join(options)
    if not matches:
        return f"{xla_flags} --xla_backend_extra_options={value}".strip() if options else xla_flags
    last = matches[-1]
    quote = last.group(2)[:1] if last.group(2)[:1] in "\"'" else ""
    replacement = f"{last.group(1)}{quote}{value}{quote}" if options else ""
    return (xla_flags[:last.start()] + replacement + xla_flags[last.end():]).strip()


def with_ftz_atomics(xla_flags: str) -> str:
    """`xla_flags` with -nvptx-allow-ftz-atomics added to its backend extra options (once)."""
    if has_ftz_atomics(xla_flags):
        return xla_flags
    return _set_extra_options(xla_flags, [*backend_extra_options(xla_flags), FTZ_ATOMICS_OPTION])


def without_ftz_atomics(xla_flags: str) -> str:
    """`xla_flags` with any -nvptx-allow-ftz-atomics removed (the benchmark's run without the flag)."""
    kept = [option for option in backend_extra_options(xla_flags) if not _is_ftz_atomics(option)]
    return _set_extra_options(xla_flags, kept) if has_ftz_atomics(xla_flags) else xla_flags


def decide_xla_flags(jaxlib_version: str, cuda_plugin: bool, xla_flags: str | None, opt_out: str | None,
                     started_platforms: Collection[str]) -> XlaFlagsDecision:
    """Whether and how to change XLA_FLAGS, from the facts alone (no environment, no JAX).

    Args:
        jaxlib_version: the installed jaxlib's version string.
        cuda_plugin: whether a CUDA plugin distribution (`CUDA_PLUGIN_DISTRIBUTIONS`) is installed.
        xla_flags: the current XLA_FLAGS (None when unset).
        opt_out: the value of JAXAPIC_NO_GPU_ATOMICS_FIX (None when unset).
        started_platforms: the platforms of the JAX backends already started (empty: none yet).

    Raises:
        OptOutError: `opt_out` is not one of `OPT_OUT_VALUES`.
        GpuAtomicsFixError: the fix is needed but a CUDA backend already started without it.
    """
    flags = xla_flags or ""
    if opted_out(opt_out):
        return XlaFlagsDecision(None, f"{OPT_OUT_VARIABLE}={opt_out} (opted out)")
    if not cuda_plugin:
        return XlaFlagsDecision(None, "no CUDA plugin installed")
    if not is_affected(jaxlib_version):
        first, last = (".".join(map(str, v)) for v in AFFECTED_JAXLIB)
        return XlaFlagsDecision(None, f"jaxlib {jaxlib_version} is not affected (only {first} to {last} are)")
    if has_ftz_atomics(flags):
        return XlaFlagsDecision(None, f"XLA_FLAGS already sets {FTZ_ATOMICS_OPTION}")
    if _GPU_FTZ_ON.search(flags):
        return XlaFlagsDecision(None, "XLA_FLAGS sets --xla_gpu_ftz=true: the native atomic matches already")
    started = set(started_platforms)
    if started & GPU_PLATFORMS:
        raise GpuAtomicsFixError(
            f"jaxlib {jaxlib_version} compiles float32 scatter-adds (jaxapic's P2G) on the GPU to a "
            "compare-and-swap loop, up to ~2000x slower (openxla/xla#46225, jax-ml/jax#38806). jaxapic "
            f"fixes it by adding {FTZ_ATOMICS_OPTION} to XLA_FLAGS on import, but JAX has already started "
            f"its backends ({', '.join(sorted(started))}) and XLA reads XLA_FLAGS only once. Either import "
            "jaxapic before anything runs a JAX computation, or start Python with "
            f"XLA_FLAGS='{with_ftz_atomics(flags)}', or install jax[cuda12]==0.10.1 (not affected), or "
            f"set {OPT_OUT_VARIABLE}=1 to run with slow float32 scatters (float64 is not affected). "
            "See docs/gpu.md.")
    if started:
        return XlaFlagsDecision(None, f"JAX already started without a GPU ({', '.join(sorted(started))})")
    return XlaFlagsDecision(with_ftz_atomics(flags), f"jaxlib {jaxlib_version} with a CUDA plugin: "
                                                     f"{FTZ_ATOMICS_OPTION} added")


def installed_version(distribution: str) -> str | None:
    """The installed version of a distribution from its metadata (nothing is imported), or None."""
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def cuda_plugin_installed() -> bool:
    """Whether any CUDA plugin distribution is installed, by package metadata (never imported)."""
    return any(installed_version(name) is not None for name in CUDA_PLUGIN_DISTRIBUTIONS)


def started_backends() -> frozenset[str]:
    """The platforms of the backends JAX has started, read without starting one (JAX's private
    ``xla_bridge._backends``; empty when that is gone in some JAX version: then "none yet")."""
    try:
        from jax._src import xla_bridge

        return frozenset(getattr(xla_bridge, "_backends", {}))
    except ImportError:
        return frozenset()


def apply_gpu_atomics_fix(environ: MutableMapping[str, str] = os.environ) -> XlaFlagsDecision:
    """Gather the facts, decide (`decide_xla_flags`) and set ``environ["XLA_FLAGS"]`` if needed."""
    decision = decide_xla_flags(installed_version("jaxlib") or "", cuda_plugin_installed(),
                                environ.get("XLA_FLAGS"), environ.get(OPT_OUT_VARIABLE), started_backends())
    if decision.xla_flags is not None:
        environ["XLA_FLAGS"] = decision.xla_flags
    return decision


# --- XLA:CPU: reductions left to XLA's own emitter ------------------------------------------------
# jaxlib 0.10 hands reductions on the CPU to YNNPACK ("ynn_fusion"), which runs the short
# reductions of jaxapic's loops several times slower than XLA's own loops: the float64 sums of the
# diagnostics, and in reverse mode the transposes of every broadcast over the stencil or component
# axis. Measured (benchmarks/gradient_cost.py, configs/mpm88.toml, 500 steps, float64): gradient
# 11.6 s with YNNPACK reductions, 5.9 s without; the forward run 1.47 s and 1.24 s.
YNN_REDUCE_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-LIBRARY_FUSION_TYPE_REDUCE"
CPU_OPT_OUT_VARIABLE = "JAXAPIC_KEEP_YNN_REDUCTIONS"
_YNN_FUSION_TYPE = re.compile(r"(?<!\S)--?xla_cpu_experimental_ynn_fusion_type=")


def decide_cpu_flags(xla_flags: str | None, opt_out: str | None,
                     started_platforms: Collection[str]) -> XlaFlagsDecision:
    """Whether to add `YNN_REDUCE_FLAG` to XLA_FLAGS, from the facts alone: not when opted out
    (``JAXAPIC_KEEP_YNN_REDUCTIONS=1``), when XLA_FLAGS already chooses the YNN fusion types, or
    once a backend has started (XLA read XLA_FLAGS then; only speed is at stake, so no error).

    Raises:
        OptOutError: `opt_out` is not one of `OPT_OUT_VALUES`.
    """
    flags = xla_flags or ""
    if opted_out(opt_out, CPU_OPT_OUT_VARIABLE, "1 keeps XLA:CPU's YNNPACK reductions"):
        return XlaFlagsDecision(None, f"{CPU_OPT_OUT_VARIABLE}={opt_out} (opted out)")
    if _YNN_FUSION_TYPE.search(flags):
        return XlaFlagsDecision(None, "XLA_FLAGS already sets --xla_cpu_experimental_ynn_fusion_type")
    if started_platforms:
        return XlaFlagsDecision(None, f"JAX already started ({', '.join(sorted(started_platforms))})")
    return XlaFlagsDecision(f"{flags} {YNN_REDUCE_FLAG}".strip(), "YNNPACK reductions turned off")


def apply_cpu_reduction_fix(environ: MutableMapping[str, str] = os.environ) -> XlaFlagsDecision:
    """Gather the facts, decide (`decide_cpu_flags`) and set ``environ["XLA_FLAGS"]`` if needed."""
    decision = decide_cpu_flags(environ.get("XLA_FLAGS"), environ.get(CPU_OPT_OUT_VARIABLE),
                                started_backends())
    if decision.xla_flags is not None:
        environ["XLA_FLAGS"] = decision.xla_flags
    return decision


def start_host_devices(count: int, environ: MutableMapping[str, str] = os.environ) -> bool:
    """Give JAX `count` host CPU devices (``jax_num_cpu_devices``, for a run's particles to be split
    over) unless `count` <= 1, XLA_FLAGS sets a host device count or a backend has started (then
    it is too late, and the device count stays as it is); returns whether it did."""
    if count <= 1 or "xla_force_host_platform_device_count" in environ.get("XLA_FLAGS", "") \
            or started_backends():
        return False
    import jax

    jax.config.update("jax_num_cpu_devices", count)
    return True
