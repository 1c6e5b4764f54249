"""The memory a run needs, estimated before anything is compiled, and what the machine has.

A grid or particle count too large for the machine is refused as a one-line `ConfigError`
(naming grid.shape, the particle count and time.steps / time.save_every) instead of an XLA
allocation error after the compile. The estimate, in bytes of the run's dtype:

    baseline                     the Python process with JAX and the compiled step (`BASELINE_BYTES`)
    grid      nodes x fields x STEP_TEMPORARIES      fields: mass, momentum, velocity (1 + 2d) on
                                                     the collocated grid; `FACE_FIELDS` per face
                                                     axis plus the cell fields of the pressure
                                                     solve (`PRESSURE_FIELDS`) on the MAC grid
    particles N x (state floats x STATE_COPIES + stencil nodes x (3d + 2))
    frames    frames held x N x (x, v, C, speed), diagnostics (steps + 1) x DIAGNOSTIC_COLUMNS float64

all times the batch size for a sweep. Calibrated against the peak RSS (``/usr/bin/time -v``) of
``jaxapic run ... --set time.steps=2``, float64, 2D, on the 2-core CPU machine:

    case                                              measured peak    estimate
    colliding_disks, grid.shape [4097, 4097] (elastic)     1.76 GB     1.94 GB   (70 vs 80 B/node)
    dam_break, grid.shape [2049, 2049] (incompressible)     1.29 GB     1.68 GB   (214 vs 256 B/node)
    rotating_disk, [256, 256], scene.ppc = 8: 823592 particles  1.66 GB  1.73 GB  (1298 vs 1368 B each)
    any of them with a 65^2 grid and a few thousand particles   0.39-0.59 GB (the baseline)

so the estimate is within a factor 1.3 of the measured peak, on the safe side. The scene's own
sampling (before the check) is not counted.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from .options import ConfigError

BASELINE_BYTES = 600e6  # measured: 390-590 MB peak RSS with a 65^2 grid
STEP_TEMPORARIES = 2.0  # the step's grid temporaries (updated velocity, scatter buffers), measured
FACE_FIELDS = 4  # mass, momentum, velocity before and after the projection
PRESSURE_FIELDS = 8  # pressure, divergence, the CG's solution, residual, direction, product, masks
STATE_COPIES = 6  # state, step output, diffrax's saved copy, the scene's particles, host copies
DIAGNOSTIC_COLUMNS = 32


def available_bytes() -> float:
    """Memory the run may use: the accelerator's limit, else /proc/meminfo's MemAvailable, else the
    physical memory (os.sysconf)."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        limit = (device.memory_stats() or {}).get("bytes_limit")
        if limit:
            return float(limit)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def run_bytes(shape: tuple[int, ...], staggered: bool, num_particles: int, support: int, itemsize: int,
              steps: int, frames_held: int) -> dict[str, float]:
    """The estimate of the module docstring for one run, by part: grid, particles, frames (bytes)."""
    d = len(shape)
    nodes = float(np.prod(shape, dtype=float))
    fields = FACE_FIELDS * d + PRESSURE_FIELDS if staggered else 1 + 2 * d
    state_floats = 2 * d + 2 * d * d + 3  # x, v, C, F, mass, volume, J
    per_particle = state_floats * STATE_COPIES + support**d * (3 * d + 2)  # weights, offsets, momenta
    frame_floats = 2 * d + d * d + 1  # x, v, C, speed
    return {
        "grid": nodes * fields * STEP_TEMPORARIES * itemsize,
        "particles": float(num_particles) * per_particle * itemsize,
        "frames": float(frames_held) * num_particles * frame_floats * itemsize
        + (steps + 1) * DIAGNOSTIC_COLUMNS * 8.0,
    }


def check_fits(parts: dict[str, float], batch: int, keys: str, available: float | None = None) -> None:
    """Refuse (ConfigError) when baseline + batch x the parts exceed the available memory; `keys`
    names the config values the estimate came from."""
    available = available_bytes() if available is None else available
    need = BASELINE_BYTES + batch * sum(parts.values())
    if need > available:
        split = ", ".join(f"{name} {batch * b / 1e9:.3g}" for name, b in parts.items())
        raise ConfigError(
            f"{keys}{f' x a batch of {batch} runs' if batch > 1 else ''}: the run needs about "
            f"{need / 1e9:.3g} GB of memory ({split} GB, plus {BASELINE_BYTES / 1e9:.1f} GB for JAX) but "
            f"{available / 1e9:.3g} GB are available; reduce grid.shape, the particle count or the "
            "frames kept (time.steps / time.save_every)"
        )
