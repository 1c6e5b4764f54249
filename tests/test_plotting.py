"""`jaxapic plot`, `render` and `info` on real output files."""

from __future__ import annotations

import runpy
import shutil

import h5py
import numpy as np
import pytest
from PIL import Image

from jaxapic.app.cli import main

# one worker runs these and the make demo script's smoke run, whose compiled programs they share
# (tests/test_experiments.py; make test's --dist loadgroup)
pytestmark = pytest.mark.xdist_group("spinning16")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A pic and an apic run of the spinning disk (16^2, 20 steps, frames every 5), from ``jaxapic
    sweep``: the static config of the `make demo` script's smoke run (scheme_comparison.py --tiny,
    tests/test_experiments.py), so the two tests share their compiled programs."""
    demo = runpy.run_path("experiments/scheme_comparison.py", run_name="experiment")
    sets = [*demo["TINY"]["spinning_disk"], f"time.steps={demo['TINY_STEPS']}",
            f"time.save_every={demo['TINY_SAVE_EVERY']}"]
    folder = tmp_path_factory.mktemp("runs")
    args = sum((["--set", s] for s in sets), [])
    assert main(["sweep", "configs/spinning_disk.toml", *args, "--over", "scheme.name=pic,apic", "--out",
                 str(folder), "--quiet"]) == 0
    return [folder / "run_0000.h5", folder / "run_0001.h5"]


def test_plot_overlays_runs(runs, tmp_path, capsys):
    fig = tmp_path / "fig.png"
    assert main(["plot", *map(str, runs), "--out", str(fig)]) == 0
    assert f"wrote {fig}" in capsys.readouterr().out
    with Image.open(fig) as im:
        assert im.format == "PNG" and im.size[0] > 500


def test_render_writes_one_gif_frame_per_saved_frame(runs, tmp_path):
    gif = tmp_path / "anim.gif"
    assert main(["render", str(runs[1]), "--out", str(gif)]) == 0
    with Image.open(gif) as im:
        assert im.n_frames == 5  # steps 0, 5, 10, 15, 20
    assert not list(tmp_path.glob(".*partial*"))


def test_render_shows_a_3d_run_from_the_front_and_the_top(runs, tmp_path):
    """A 3D run (here the apic run with its x and v given a z component, the x one) is drawn in two
    panels side by side, the front (x-y) and the top (x-z): twice as wide as a 2D run's frames."""
    run_3d = tmp_path / "run_3d.h5"
    shutil.copy(runs[1], run_3d)
    with h5py.File(run_3d, "r+") as f:
        for name in ("x", "v"):
            planar = f[f"frames/{name}"][()]
            del f[f"frames/{name}"]
            f[f"frames/{name}"] = np.concatenate([planar, planar[..., :1]], axis=-1)
    sizes = {}
    for label, path in (("2d", runs[1]), ("3d", run_3d)):
        gif = tmp_path / f"{label}.gif"
        assert main(["render", str(path), "--out", str(gif)]) == 0
        with Image.open(gif) as im:
            assert im.n_frames == 5
            sizes[label] = im.size
    assert sizes["3d"][1] == sizes["2d"][1] and sizes["3d"][0] == 2 * sizes["2d"][0], sizes


def test_info_prints_config_shapes_and_final_values(runs, capsys):
    assert main(["info", str(runs[0])]) == 0
    out = capsys.readouterr().out
    assert 'name = "pic"' in out and "/frames/x" in out and "kinetic_energy:" in out


@pytest.mark.parametrize("args, message", [
    (["plot", "nope.h5", "--out", "x.png"], "nope.h5: no such output file"),
    (["render", "RUN", "--out", "anim.avi"], "expected a .gif or .mp4 file name"),
])
def test_bad_plot_input(runs, tmp_path, capsys, args, message):
    args = [str(runs[0]) if a == "RUN" else a for a in args]
    assert main(args) == 2
    assert message in capsys.readouterr().err
