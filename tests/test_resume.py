"""Checkpoint and resume: a run killed partway (SIGKILL of a subprocess) leaves a file that reads as
incomplete, and ``jaxapic run --resume`` finishes it bit for bit as the uninterrupted run.

The killed child loads the run this process compiled just before from the test run's persistent
compilation cache (its environment: tests/conftest.py), and the configs are those of other tests (the
32 x 32 disks of test_sweep.py, the 33 x 17 tank of test_fluid.py), so a case compiles its run at
most once.
"""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest
from conftest import DISKS32

from jaxapic.app.cli import main
from jaxapic.app.runfiles import IncompleteRunError, read_group, read_run

CONFIG = "configs/colliding_disks.toml"
# one pytest-xdist worker (make test's --dist loadgroup) runs the disks' program for all of its tests
pytestmark = pytest.mark.xdist_group("disks32")

# The child runs the real command and SIGKILLs itself at a chosen point of the k-th frame: just
# after the checkpoint commit, or after the frame's rows were appended but before its checkpoint.
KILLER = """
import os, signal, sys
import jaxapic.app.runfiles as io
from jaxapic.app.cli import main
where, k = sys.argv[1], int(sys.argv[2])
calls = {"append": 0, "checkpoint": 0}
def patch(name):
    real = getattr(io.RunWriter, name)
    def wrapped(self, *a):
        calls[name] += 1
        if where == "before_checkpoint" and name == "checkpoint" and calls[name] == k:
            os.kill(os.getpid(), signal.SIGKILL)
        real(self, *a)
        if where == "after_checkpoint" and name == "checkpoint" and calls[name] == k:
            os.kill(os.getpid(), signal.SIGKILL)
    setattr(io.RunWriter, name, wrapped)
patch("append"); patch("checkpoint")
sys.exit(main(sys.argv[3:]))
"""


def _datasets(path):
    with h5py.File(path) as f:
        return read_group(f), dict(f.attrs)


# diagnostics every 5 steps: the cut file's rows past its checkpoint are found by /diagnostics/step.
# The program of test_sweep.py's single runs (frames every 10 steps, diagnostics every 5, 32 x 32, the
# linear kernel: the State carries B_p)
DISKS = [*DISKS32, "time.steps=47"]
# an incompressible run: its State carries the pressure solve's stats as well (the program of
# test_fluid.py's deterministic-files test: frames every 10 steps, 33 x 17)
SLOSHING = ["time.steps=47", "time.save_every=10", "grid.shape=[33,17]", "grid.dx=0.03125"]


@pytest.mark.parametrize("config, settings, where, k, precision", [
    (CONFIG, DISKS, "before_checkpoint", 4, "float64"),  # the file holds rows past its last checkpoint
    ("configs/sloshing_tank.toml", SLOSHING, "after_checkpoint", 3, "float64"),
    pytest.param(CONFIG, DISKS, "after_checkpoint", 3, "float32", marks=pytest.mark.slow),
], ids=["disks-float64", "sloshing-float64", "disks-float32"])
def test_resume_after_kill_is_bit_identical(tmp_path, capsys, config, settings, where, k, precision):
    settings = [*settings, f"precision={precision}"]
    args = ["run", config, *(a for s in settings for a in ("--set", s)), "--quiet"]
    full = tmp_path / "full.h5"
    assert main([*args, "--out", str(full)]) == 0
    cut = tmp_path / "cut.h5"
    child = subprocess.run([sys.executable, "-c", KILLER, where, str(k), *args, "--out", str(cut)],
                           capture_output=True, text=True, check=False)
    assert child.returncode == -9, child.stderr  # killed, not finished
    with h5py.File(cut) as f:
        assert not f.attrs["complete"]
        assert f.attrs["checkpoint_step"] == 10 * (k - 1 if where == "after_checkpoint" else k - 2)
    assert not cut.with_suffix(".xdmf").exists()
    with pytest.raises(IncompleteRunError, match="--resume"):
        read_run(cut)
    assert main(["plot", str(cut), "--out", str(tmp_path / "cut.png")]) == 2
    assert "cut short" in capsys.readouterr().err
    assert main(["info", str(cut)]) == 0
    assert "INCOMPLETE: cut short, checkpointed at step" in capsys.readouterr().out
    assert main(["run", "--resume", str(cut), "--quiet"]) == 0
    got, got_attrs = _datasets(cut)
    want, want_attrs = _datasets(full)
    assert set(got) == set(want)
    for name in want:
        assert got[name].dtype == want[name].dtype, name
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)  # bit for bit
    assert got_attrs == want_attrs
    assert cut.with_suffix(".xdmf").read_text() == full.with_suffix(".xdmf").read_text().replace(
        "full.h5", "cut.h5")


def test_resume_refuses_complete_runs_and_extra_arguments(tmp_path, capsys):
    out = tmp_path / "a.h5"
    short = [a for s in [*DISKS, "time.steps=10"] for a in ("--set", s)]  # the program of the disks above
    assert main(["run", CONFIG, *short, "--out", str(out), "--quiet"]) == 0
    assert main(["run", "--resume", str(out)]) == 2
    assert "already complete" in capsys.readouterr().err
    assert main(["run", CONFIG, "--resume", str(out)]) == 2
    assert "drop CONFIG" in capsys.readouterr().err
    assert main(["run", "--resume", str(tmp_path / "missing.h5")]) == 2
    assert "no such output file" in capsys.readouterr().err
    assert main(["run"]) == 2
    assert "needs a CONFIG" in capsys.readouterr().err
