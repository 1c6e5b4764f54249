"""HDF5 files: initial states in, run results out (with an XDMF sidecar for ParaView).

Layouts are the public contract of DESIGN.md Sec. 4:

    initial state   /particles/{x (N,d), v (N,d), mass (N,), volume (N,)}, optional C, F (N,d,d)
    run output      /diagnostics/<name> (T, ...) float64, T = steps + 1
                    /frames/{step (F,), time (F,), x (F,N,d), v (F,N,d), C (F,N,d,d)}
                    root attributes: config (resolved TOML), jaxapic_version, complete (set last)

Every file is written to a temporary name in the same folder and renamed into place, so a crash
never leaves a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import h5py
import numpy as np

from .options import ConfigError
from .particles import Particles, make_particles

REQUIRED_DATASETS = ("x", "v", "mass", "volume")
OPTIONAL_DATASETS = ("C", "F")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike):
    """Yield a temporary path beside `path`; rename it to `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")  # keeps the suffix
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_initial_state(path: str | os.PathLike, ndim: int, dtype=None) -> Particles:
    """Read and validate an initial-state file for a grid of dimension `ndim`.

    Raises ConfigError naming the file and dataset when a required dataset is missing, shapes
    disagree, values are not finite, or mass / volume are not positive. C defaults to 0, F to I.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"initial-state file {str(path)!r} does not exist")
    arrays = {}
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ConfigError(f"initial-state file {str(path)!r} is not a readable HDF5 file ({err})") from None
    with f:
        for name in REQUIRED_DATASETS + OPTIONAL_DATASETS:
            key = f"/particles/{name}"
            if key in f:
                arrays[name] = np.asarray(f[key][()], dtype=np.float64)
            elif name in REQUIRED_DATASETS:
                raise ConfigError(
                    f"{path}: dataset {key} is missing; an initial-state file needs "
                    + ", ".join(f"/particles/{n}" for n in REQUIRED_DATASETS)
                    + " (optional: /particles/C, /particles/F)"
                )
    n = arrays["x"].shape[0] if arrays["x"].ndim == 2 else -1
    expected = {"x": (n, ndim), "v": (n, ndim), "mass": (n,), "volume": (n,),
                "C": (n, ndim, ndim), "F": (n, ndim, ndim)}
    for name, a in arrays.items():
        if a.shape != expected[name] or n < 1:
            want = "(N, d)" if n < 1 else str(expected[name])
            raise ConfigError(
                f"{path}: /particles/{name} has shape {a.shape}; expected {want} for a "
                f"{ndim}D grid (N particles, taken from /particles/x)"
            )
        bad = ~np.isfinite(a)
        if bad.any():
            first = np.unravel_index(np.argmax(bad), a.shape)
            raise ConfigError(
                f"{path}: /particles/{name} has {int(bad.sum())} non-finite values "
                f"(NaN or inf; first at index {tuple(int(i) for i in first)}); all must be finite"
            )
    for name in ("mass", "volume"):
        if np.any(arrays[name] <= 0):
            first = int(np.argmax(arrays[name] <= 0))
            raise ConfigError(
                f"{path}: /particles/{name}[{first}] = {arrays[name][first]}; must be > 0"
            )
    if "F" in arrays:  # J = det F unless the file says otherwise
        arrays["J"] = np.linalg.det(arrays["F"])
    return make_particles(dtype=dtype, **arrays)


def write_initial_state(path: str | os.PathLike, particles: Particles) -> None:
    """Write `particles` (x, v, mass, volume, C, F) as an initial-state file, atomically."""
    with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
        for name in REQUIRED_DATASETS + OPTIONAL_DATASETS:
            f[f"/particles/{name}"] = np.asarray(getattr(particles, name))


def _xdmf(h5_name: str, frames: dict[str, np.ndarray]) -> str:
    """An XDMF 3 temporal collection of the particle frames, referencing the HDF5 datasets."""
    F, N, d = frames["x"].shape
    geometry = "XY" if d == 2 else "XYZ"
    prec = frames["x"].dtype.itemsize

    def slab(name, f, shape):
        full = " ".join(str(s) for s in (F, *shape))
        start = " ".join([str(f)] + ["0"] * len(shape))
        count = " ".join(["1", *map(str, shape)])
        stride = " ".join(["1"] * (len(shape) + 1))
        dims = " ".join(map(str, shape))
        return (
            f'<DataItem ItemType="HyperSlab" Dimensions="{dims}">'
            f'<DataItem Dimensions="3 {len(shape) + 1}" Format="XML">{start} {stride} {count}'
            f"</DataItem>"
            f'<DataItem Dimensions="{full}" NumberType="Float" Precision="{prec}" Format="HDF">'
            f"{h5_name}:/frames/{name}</DataItem></DataItem>"
        )

    steps = []
    for f in range(F):
        steps.append(
            f'<Grid Name="frame{f}" GridType="Uniform">'
            f'<Time Value="{float(frames["time"][f])!r}"/>'
            f'<Topology TopologyType="Polyvertex" NumberOfElements="{N}"/>'
            f'<Geometry GeometryType="{geometry}">{slab("x", f, (N, d))}</Geometry>'
            f'<Attribute Name="v" AttributeType="Vector" Center="Node">{slab("v", f, (N, d))}'
            f"</Attribute></Grid>"
        )
    body = "\n".join(steps)
    return (
        '<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
        '<Grid Name="particles" GridType="Collection" CollectionType="Temporal">\n'
        f"{body}\n</Grid></Domain></Xdmf>\n"
    )


def write_run(path: str | os.PathLike, diagnostics: dict[str, np.ndarray],
              frames: dict[str, np.ndarray], config_text: str, version: str) -> Path:
    """Write a run's output file and its ``.xdmf`` sidecar, both atomically; returns the path.

    Diagnostics are stored as float64 whatever the run's precision; frames keep the run's dtype.
    """
    path = Path(path)
    with atomic_write(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for name, value in diagnostics.items():
                value = np.asarray(value)
                f[f"/diagnostics/{name}"] = value if name == "step" else value.astype(np.float64)
            for name, value in frames.items():
                f[f"/frames/{name}"] = np.asarray(value)
            f.attrs["config"] = config_text
            f.attrs["jaxapic_version"] = version
            f.attrs["complete"] = True  # set last: a file without it was cut short
    with atomic_write(path.with_suffix(".xdmf")) as tmp:
        tmp.write_text(_xdmf(path.name, frames))
    return path


def read_run(path: str | os.PathLike) -> dict:
    """Read a run's output: {"diagnostics": {...}, "frames": {...}, "attrs": {...}}."""
    with h5py.File(path, "r") as f:
        return {
            "diagnostics": {k: v[()] for k, v in f["diagnostics"].items()},
            "frames": {k: v[()] for k, v in f["frames"].items()},
            "attrs": dict(f.attrs),
        }
