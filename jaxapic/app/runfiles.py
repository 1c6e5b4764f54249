"""HDF5 files: initial states in, run results out (with an XDMF sidecar for ParaView).

Layouts are the public contract of docs/design.md §4:

    initial state   /particles/{x (N,d), v (N,d), mass (N,), volume (N,)}, optional C, F (N,d,d)
    run output      /diagnostics/<name> (T, ...) float64, one row per recorded step: /diagnostics/step
                    (T,) int, 0, every time.diagnostics_every steps and the last (T = steps + 1 for 1)
                    /frames/{step (F,), time (F,), x (F,N,d), v (F,N,d), C (F,N,d,d), speed (F,N)}
                    /state/<leaf>: the final `State` (particles/{x, v, mass, volume, C, F, J},
                    step, time, out_of_domain, grid_kinetic_energy)
                    root attributes: config (resolved TOML), jaxapic_version, complete (set last)

Initial-state files, sweep runs and sidecars are written to a temporary name in the same folder
and renamed into place. ``jaxapic run`` writes its output as it goes (`RunWriter`), with the full
state checkpointed at every frame under /checkpoint, so a killed run can be resumed; such a file
has ``complete = False`` until the run ends, and `read_run` refuses it.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import h5py
import jax
import numpy as np

from ..particles import Particles, make_particles
from .options import ConfigError

REQUIRED_DATASETS = ("x", "v", "mass", "volume")
OPTIONAL_DATASETS = ("C", "F")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike):  # also the writer of every report (``reports``)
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
    A material's internal state, where present, is read from /particles/internal/<name> (N, ...).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"initial-state file {str(path)!r} does not exist")
    arrays = {}
    needs = ("an initial-state file needs " + ", ".join(f"/particles/{n}" for n in REQUIRED_DATASETS)
             + " (optional: /particles/C, /particles/F, /particles/internal/<name>)")
    if not h5py.is_hdf5(path):
        raise ConfigError(f"initial-state file {str(path)!r} is not an HDF5 file; {needs}")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ConfigError(f"initial-state file {str(path)!r} is not a readable HDF5 file "
                          f"({str(err).splitlines()[0]})") from None
    with f:
        if "particles" not in f:
            raise ConfigError(f"{path}: not an initial-state file (no /particles group); {needs}")
        for name in REQUIRED_DATASETS + OPTIONAL_DATASETS:
            key = f"/particles/{name}"
            if key in f:
                arrays[name] = np.asarray(f[key][()], dtype=np.float64)
            elif name in REQUIRED_DATASETS:
                raise ConfigError(f"{path}: dataset {key} is missing; {needs}")
        internal = {f"internal/{k}": np.asarray(v[()], dtype=np.float64)
                    for k, v in f["particles"].get("internal", {}).items()}
    n = arrays["x"].shape[0] if arrays["x"].ndim == 2 else -1
    expected = {"x": (n, ndim), "v": (n, ndim), "mass": (n,), "volume": (n,),
                "C": (n, ndim, ndim), "F": (n, ndim, ndim)}
    expected.update({k: (n, *a.shape[1:]) for k, a in internal.items()})
    arrays.update(internal)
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
    internal = {k.split("/", 1)[1]: arrays.pop(k) for k in list(arrays) if k.startswith("internal/")}
    particles = make_particles(dtype=dtype, **arrays)
    return particles.replace(internal={k: jax.numpy.asarray(v, particles.x.dtype)
                                       for k, v in internal.items()})


def write_initial_state(path: str | os.PathLike, particles: Particles) -> None:
    """Write `particles` (x, v, mass, volume, C, F and any internal state) as an initial-state file,
    atomically."""
    with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
        for name in REQUIRED_DATASETS + OPTIONAL_DATASETS:
            f[f"/particles/{name}"] = np.asarray(getattr(particles, name))
        for name, a in particles.internal.items():
            f[f"/particles/internal/{name}"] = np.asarray(a)


def _xdmf(h5_name: str, times: np.ndarray, shapes: dict[str, tuple], precision: dict[str, int]) -> str:
    """An XDMF 3 temporal collection of the particle frames: positions, velocity and speed, each a
    hyperslab of the HDF5 datasets /frames/{x, v, speed}."""
    F, N, d = shapes["x"]
    geometry = "XY" if d == 2 else "XYZ"

    def slab(name, f):
        shape = shapes[name][1:]
        full = " ".join(str(s) for s in (F, *shape))
        start = " ".join([str(f)] + ["0"] * len(shape))
        count = " ".join(["1", *map(str, shape)])
        stride = " ".join(["1"] * (len(shape) + 1))
        dims = " ".join(map(str, shape))
        return (
            f'<DataItem ItemType="HyperSlab" Dimensions="{dims}">'
            f'<DataItem Dimensions="3 {len(shape) + 1}" Format="XML">{start} {stride} {count}'
            f"</DataItem>"
            f'<DataItem Dimensions="{full}" NumberType="Float" Precision="{precision[name]}" Format="HDF">'
            f"{h5_name}:/frames/{name}</DataItem></DataItem>"
        )

    steps = []
    for f in range(F):
        steps.append(
            f'<Grid Name="frame{f}" GridType="Uniform">'
            f'<Time Value="{float(times[f])!r}"/>'
            f'<Topology TopologyType="Polyvertex" NumberOfElements="{N}"/>'
            f'<Geometry GeometryType="{geometry}">{slab("x", f)}</Geometry>'
            f'<Attribute Name="v" AttributeType="Vector" Center="Node">{slab("v", f)}</Attribute>'
            f'<Attribute Name="speed" AttributeType="Scalar" Center="Node">{slab("speed", f)}</Attribute>'
            f"</Grid>"
        )
    body = "\n".join(steps)
    return (
        '<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
        '<Grid Name="particles" GridType="Collection" CollectionType="Temporal">\n'
        f"{body}\n</Grid></Domain></Xdmf>\n"
    )


def write_xdmf(path: str | os.PathLike) -> Path:
    """Write the ``.xdmf`` sidecar of the output file `path` (atomically); returns its path."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        frames = f["frames"]
        times = frames["time"][()]
        shapes = {k: frames[k].shape for k in ("x", "v", "speed")}
        precision = {k: frames[k].dtype.itemsize for k in ("x", "v", "speed")}
    sidecar = path.with_suffix(".xdmf")
    with atomic_write(sidecar) as tmp:
        tmp.write_text(_xdmf(path.name, times, shapes, precision))
    return sidecar


def state_arrays(state) -> dict[str, np.ndarray]:
    """Host copies of every leaf of a pytree (a `State`), named by key path: particles/x, step, ...,
    particles/internal/<name> for a material's internal state."""
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]
    def name(k):  # a field (GetAttrKey) or a key of a dict (DictKey: internal state)
        return str(getattr(k, "name", getattr(k, "key", k)))

    return {"/".join(name(k) for k in path): np.asarray(leaf) for path, leaf in leaves}


def restore_state(template, arrays: dict[str, np.ndarray | np.generic]):
    """The pytree `template` with its leaves replaced by `arrays` (as from `state_arrays`), checking
    that names, shapes and dtypes agree."""
    expected = state_arrays(template)
    if set(expected) != set(arrays):
        raise ConfigError(f"checkpoint holds {sorted(arrays)}; expected {sorted(expected)}")
    for name, want in expected.items():
        if arrays[name].shape != want.shape or arrays[name].dtype != want.dtype:
            raise ConfigError(f"checkpoint {name} is {arrays[name].dtype}{list(arrays[name].shape)}; "
                              f"this config needs {want.dtype}{list(want.shape)}")
    treedef = jax.tree.structure(template)
    return jax.tree.unflatten(treedef, [jax.numpy.asarray(arrays[name]) for name in expected])


def read_group(group: h5py.Group) -> dict[str, np.ndarray | np.generic]:  # scalars: np.generic
    """Every dataset under an HDF5 group, by its path relative to the group."""
    out = {}
    group.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
    return out


OUTPUT_ATTRIBUTES = ("config", "jaxapic_version", "complete")


def open_output(path: str | os.PathLike, mode: str = "r", label: str | None = None) -> h5py.File:
    """Open an output file of ``jaxapic run`` or ``sweep``, refusing with a one-line ConfigError
    (prefixed by `label`, default the path) a missing file, a file that is not HDF5, and an HDF5
    file that jaxapic did not write (no `OUTPUT_ATTRIBUTES` root attributes, or a checkpointed or
    complete run without /diagnostics and /frames)."""
    path = Path(path)
    label = label or str(path)
    expected = "expected an output file of jaxapic run or jaxapic sweep"
    if not path.is_file():
        raise ConfigError(f"{label}: no such output file")
    if not h5py.is_hdf5(path):
        raise ConfigError(f"{label}: not an HDF5 file; {expected}")
    try:
        f = h5py.File(path, mode)
    except OSError as err:
        raise ConfigError(f"{label}: not a readable HDF5 file ({str(err).splitlines()[0]})") from None
    attributes = [name for name in OUTPUT_ATTRIBUTES if name not in f.attrs]
    written = not attributes and (f.attrs["complete"] or "checkpoint" in f.attrs)  # rows exist
    groups = [f"/{group}" for group in ("diagnostics", "frames") if written and group not in f]
    if attributes or groups:
        f.close()
        missing = ("root attribute " + ", ".join(attributes)) if attributes else ", ".join(groups)
        raise ConfigError(f"{label}: not a jaxapic output file (no {missing}); {expected}")
    return f


class IncompleteRunError(ConfigError):
    """An output file whose run was cut short (no ``complete`` attribute)."""


class RunWriter:
    """An output file written while the run goes: diagnostics and frames appended at every frame,
    the full state checkpointed there, ``complete = True`` set last by `finish`.

    The checkpoint alternates between /checkpoint/a and /checkpoint/b; the root attributes
    ``checkpoint`` (which slot) and ``checkpoint_step`` are written after the slot is complete and
    the file is flushed, so a run killed at any point between HDF5 calls leaves its last full
    checkpoint valid. `finish` moves it to /state.
    """

    def __init__(self, path: Path, f: h5py.File):
        self.path, self.file = path, f

    @classmethod
    def create(cls, path: str | os.PathLike, config_text: str, version: str) -> RunWriter:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        f = h5py.File(path, "w")
        f.attrs["config"] = config_text
        f.attrs["jaxapic_version"] = version
        f.attrs["complete"] = False
        return cls(path, f)

    @classmethod
    def reopen(cls, path: str | os.PathLike) -> tuple[RunWriter, dict[str, np.ndarray | np.generic]]:
        """Open a cut-short output file to continue it: drops rows written after its last checkpoint
        and returns (writer, the checkpointed state's arrays)."""
        path = Path(path)
        f = open_output(path, "r+", f"--resume {str(path)!r}")
        if f.attrs.get("complete", False):
            f.close()
            raise ConfigError(f"--resume {str(path)!r}: the run is already complete")
        if "checkpoint" not in f.attrs:
            f.close()
            raise ConfigError(f"--resume {str(path)!r}: the run was stopped before its first checkpoint; "
                              "start it again")
        step = int(f.attrs["checkpoint_step"])
        slot = f[f"checkpoint/{f.attrs['checkpoint']}"]
        arrays = read_group(slot)
        recorded = int(np.sum(f["diagnostics/step"][()] <= step))
        for d in f["diagnostics"].values():
            d.resize(recorded, axis=0)
        kept = int(np.sum(f["frames/step"][()] <= step))
        for d in f["frames"].values():
            d.resize(kept, axis=0)
        return cls(path, f), arrays

    @staticmethod
    def _append(group: h5py.Group, name: str, rows: np.ndarray, chunk: int):
        if name not in group:
            group.create_dataset(name, data=rows, maxshape=(None, *rows.shape[1:]),
                                 chunks=(chunk, *rows.shape[1:]))
        else:
            d = group[name]
            d.resize(d.shape[0] + len(rows), axis=0)
            d[-len(rows):] = rows

    def append(self, diagnostics: dict[str, np.ndarray], frames: dict[str, np.ndarray]):
        """Append diagnostic rows (name -> (L, ...), `step` and `time` included) and frames (name ->
        (k, ...): step, time, x, v, C; speed = |v| is added)."""
        diag = self.file.require_group("diagnostics")
        for name, rows in diagnostics.items():
            rows = np.asarray(rows)
            self._append(diag, name, rows if name == "step" else rows.astype(np.float64), 256)
        group = self.file.require_group("frames")
        frames = {**frames, "speed": np.linalg.norm(frames["v"], axis=-1)}
        for name, value in frames.items():
            self._append(group, name, np.asarray(value), 1)

    def checkpoint(self, state: dict[str, np.ndarray]):
        """Store the full state (from `state_arrays`) in the free slot, then commit it."""
        slot = "b" if self.file.attrs.get("checkpoint") == "a" else "a"
        group = self.file.require_group("checkpoint")
        if slot in group:
            del group[slot]
        for name, value in state.items():
            group[f"{slot}/{name}"] = value
        self.file.flush()
        self.file.attrs["checkpoint"] = slot  # the commit: this slot is now whole
        self.file.attrs["checkpoint_step"] = int(state["step"])
        self.file.flush()

    def finish(self) -> Path:
        """Move the last checkpoint to /state, set ``complete = True`` (last) and close."""
        f = self.file
        if "checkpoint" in f.attrs:
            f.move(f"checkpoint/{f.attrs['checkpoint']}", "state")
            del f["checkpoint"]
            for key in ("checkpoint", "checkpoint_step"):
                del f.attrs[key]
        f.attrs["complete"] = True
        f.close()
        return self.path

    def close(self):
        self.file.close()


def write_run(path: str | os.PathLike, diagnostics: dict[str, np.ndarray], frames: dict[str, np.ndarray],
              config_text: str, version: str, state=None) -> Path:
    """Write a whole run's output file and its ``.xdmf`` sidecar, atomically; returns the path.

    `frames` holds (F, ...) arrays; `state` (a `State`, optional) is stored as /state. Diagnostics
    are stored as float64 whatever the run's precision; frames keep the run's dtype.
    """
    path = Path(path)
    with atomic_write(path) as tmp:
        writer = RunWriter.create(tmp, config_text, version)
        try:
            writer.append(diagnostics, frames)
            if state is not None:
                writer.checkpoint(state_arrays(state))
            writer.finish()
        finally:
            writer.file.close()
    write_xdmf(path)
    return path


def read_run(path: str | os.PathLike, allow_incomplete: bool = False) -> dict:
    """Read a run's output: {"diagnostics": {...}, "frames": {...}, "state": {...}, "attrs": {...}}.

    Raises IncompleteRunError for a run that was cut short unless `allow_incomplete`.
    """
    with open_output(path) as f:
        attrs = dict(f.attrs)
        if not attrs.get("complete", False) and not allow_incomplete:
            step = attrs.get("checkpoint_step")
            where = f" (checkpointed at step {step})" if step is not None else ""
            raise IncompleteRunError(f"{path}: the run was cut short{where}; continue it with "
                                     f"jaxapic run --resume {path}")
        out = {"attrs": attrs}
        for group in ("diagnostics", "frames", "state"):
            out[group] = read_group(f[group]) if group in f else {}
        return out
