"""Figures and animations of run output files (matplotlib only).

    plot_runs(paths, out)     energy and momentum against time, several runs overlaid
    render_run(path, out)     particles coloured by speed, one frame per saved frame (GIF, or MP4
                              when an ffmpeg encoder is present); 3D runs in two views,
                              the front (x-y) and the top (x-z)
    describe_run(path)        the text of ``jaxapic info``
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from ..diagnostics import total_energy
from .options import ConfigError
from .reports import save_figure
from .runfiles import atomic_write, read_run

# the line style of each scheme in the comparison figures; schemes without one cycle through the rest
SCHEME_STYLES = {"pic": "-", "flip": "--", "pic_flip": "-", "rpic": "-.", "apic": ":",
                 "mls_mpm": (0, (5, 1, 1, 1)), "asflip": (0, (3, 1)), "tpic": (0, (1, 1)),
                 "xpic": (0, (5, 2, 1, 2)), "polypic": (0, (8, 2))}
_SPARE_STYLES = ("-", "--", "-.", ":")


def scheme_style(name: str):
    """The matplotlib line style of scheme `name` in the comparison figures (`SCHEME_STYLES`)."""
    return SCHEME_STYLES.get(name, _SPARE_STYLES[sum(map(ord, name)) % len(_SPARE_STYLES)])


def _label(run: dict, path: Path) -> str:
    config = tomllib.loads(run["attrs"].get("config", ""))
    scheme = config.get("scheme", {})
    name = scheme.get("name", "?")
    if name == "pic_flip":
        name += f" {scheme.get('flip_ratio')}"
    return f"{name} ({path.stem})"


def record_axis(diagnostics: dict) -> tuple[np.ndarray, str]:
    """The x axis of a run's diagnostics: (time, "time") at their recorded steps, or (step, "step")
    for a run whose time stands still (dt = 0 round trips)."""
    t = np.asarray(diagnostics["time"])
    return (t, "time") if np.any(t != t[0]) else (np.asarray(diagnostics["step"]), "step")


def plot_runs(paths: list[str | Path], out: str | Path) -> Path:
    """Total energy and its parts, angular and linear momentum at the recorded steps, against time
    (or step when dt = 0), one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    (ax_total, ax_parts), (ax_L, ax_P) = axes
    for index, path in enumerate(map(Path, paths)):
        run = read_run(path)
        d, label = run["diagnostics"], _label(run, path)
        t, axis = record_axis(d)
        parts = {k: d[k] for k in ("kinetic_energy", "affine_kinetic_energy", "elastic_energy",
                                   "potential_energy") if k in d}
        total = sum(parts.values())
        (line,) = ax_total.plot(t, total, label=label)
        for (name, values), style in zip(parts.items(), ("-", ":", "--", "-."), strict=False):
            ax_parts.plot(t, values, style, color=line.get_color(),  # colours name the runs
                          label=name.replace("_", " ") if index == 0 else None)
        L = d["angular_momentum"]
        ax_L.plot(t, L if L.ndim == 1 else np.linalg.norm(L, axis=-1), color=line.get_color(), label=label)
        ax_P.plot(t, np.linalg.norm(d["linear_momentum"], axis=-1), color=line.get_color(), label=label)
    titles = ("total energy (kinetic + affine + elastic + potential)", "energy parts",
              "angular momentum about the origin (3D: |L|)", "|linear momentum|")
    for ax, title in zip(axes.flat, titles, strict=True):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(axis)
        ax.grid(alpha=0.3)
    ax_total.legend(fontsize=8)
    ax_parts.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out)


def render_run(path: str | Path, out: str | Path, fps: int = 12) -> Path:
    """Animate the particle frames, coloured by speed (GIF; MP4 needs an ffmpeg encoder); a 3D run in
    two projections side by side, the front (x-y) and the top (x-z)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    path, out = Path(path), Path(out)
    run = read_run(path)
    x, v, t = run["frames"]["x"], run["frames"]["v"], run["frames"]["time"]
    speed = np.linalg.norm(v, axis=-1)
    if out.suffix == ".mp4":
        if not animation.FFMpegWriter.isAvailable():
            raise ConfigError(f"--out {out}: no ffmpeg encoder found for .mp4; use a .gif name")
        writer = animation.FFMpegWriter(fps=fps)
    elif out.suffix == ".gif":
        writer = animation.PillowWriter(fps=fps)
    else:
        raise ConfigError(f"--out {out}: expected a .gif or .mp4 file name")
    # 2D: the x-y plane; 3D: two views side by side, the front (x-y) and the top (x-z)
    views = [(0, 1)] if x.shape[-1] == 2 else [(0, 1), (0, 2)]
    fig, axes = plt.subplots(1, len(views), figsize=(5.5 * len(views), 5), squeeze=False)
    lo, hi = x.min(axis=(0, 1)), x.max(axis=(0, 1))
    pad = 0.05 * (hi - lo).max()
    style = dict(c=speed[0], s=2, cmap="viridis", vmin=0, vmax=max(float(speed.max()), 1e-12))
    points = []
    for ax, (i, j) in zip(axes[0], views, strict=True):
        ax.set(xlim=(lo[i] - pad, hi[i] + pad), ylim=(lo[j] - pad, hi[j] + pad), aspect="equal",
               xlabel="xyz"[i], ylabel="xyz"[j])
        points.append(ax.scatter(x[0, :, i], x[0, :, j], **style))
    fig.colorbar(points[-1], ax=list(axes[0]), label="speed")
    title = fig.suptitle("")
    views_note = "  (front x-y, top x-z)" if len(views) > 1 else ""

    def draw(f):
        for dots, (i, j) in zip(points, views, strict=True):
            dots.set_offsets(x[f][:, [i, j]])
            dots.set_array(speed[f])
        title.set_text(f"{_label(run, path)}  t = {t[f]:.4g}{views_note}")
        return (*points, title)

    anim = animation.FuncAnimation(fig, draw, frames=len(t), blit=False)
    with atomic_write(out) as tmp:
        anim.save(str(tmp), writer=writer)
    plt.close(fig)
    return out


def describe_run(path: str | Path) -> str:
    """The resolved config, the datasets' shapes and the final diagnostics of an output file."""
    run = read_run(path, allow_incomplete=True)
    attrs = run["attrs"]
    status = ("complete" if attrs.get("complete", False) else
              f"INCOMPLETE: cut short, checkpointed at step {attrs.get('checkpoint_step', '?')}; "
              f"continue with jaxapic run --resume {path}")
    lines = [f"# {path} (jaxapic {attrs.get('jaxapic_version', '?')}): {status}", "",
             attrs.get("config", "").rstrip(), "", "# datasets"]
    for group in ("diagnostics", "frames", "state"):
        for name, value in run[group].items():
            lines.append(f"/{group}/{name}  {value.dtype} {value.shape}")
    lines += ["", "# final diagnostics (initial -> final)"]
    for name, value in run["diagnostics"].items():
        first, last = np.asarray(value[0]), np.asarray(value[-1])
        lines.append(f"{name}: {np.array2string(first, precision=6)} -> {np.array2string(last, precision=6)}")
    return "\n".join(lines)


def plot_sweep_summary(rows: list[dict], curves: list[dict], path: Path) -> Path:
    """Energy and angular momentum of every run of a sweep (its summary rows and diagnostics);
    runs that went non-finite are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_E, ax_L) = plt.subplots(1, 2, figsize=(13, 4.2))
    axis = "time"
    swept = [k for k in rows[0] if "." in k]
    colours = plt.get_cmap("tab20" if len(rows) <= 20 else "viridis")(np.linspace(0, 1, len(rows)))
    for row, d, colour in zip(rows, curves, colours, strict=True):
        if row["non-finite"]:
            continue
        label = ", ".join(f"{k.split('.')[-1]}={row[k]}" for k in swept)
        E = total_energy(d)
        t, axis = record_axis(d)
        ax_E.plot(t, E / E[0] if E[0] != 0 else E, label=label, color=colour)
        L = d["angular_momentum"]
        ax_L.plot(t, L if L.ndim == 1 else np.linalg.norm(L, axis=-1), color=colour)
    ax_E.set_title("total energy E / E(0)")
    ax_L.set_title("angular momentum about the origin (3D: |L|)")
    for ax in (ax_E, ax_L):
        ax.set_xlabel(axis)
        ax.grid(alpha=0.3)
    fig.legend(loc="center right", fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0, 0.74, 1))
    return save_figure(fig, path)
