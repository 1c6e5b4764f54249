"""The Taichi and Warp mpm88 peers (benchmarks/peers) take jaxapic's steps, and the peer timing runs.

Skipped unless both peers are installed (the ``bench`` extra); the main CI does not install them.
Tiny sizes only: 64 particles on a 32^2 grid. Nothing here is timed.
"""

import sys
from pathlib import Path

import pytest

pytest.importorskip("taichi")
pytest.importorskip("warp")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmarks/ is not an installed package
    sys.path.insert(0, str(ROOT))

from benchmarks.peers import check_trajectories, timing  # noqa: E402

TINY = timing.mpm88_overrides(64, 32, "float64")[1:]  # without the precision item


def test_peers_follow_jaxapic():
    diffs = check_trajectories.trajectory_differences(steps=50, overrides=TINY)
    assert set(diffs) == set(check_trajectories.PEERS)
    for name, diff in diffs.items():
        assert diff < 1e-12, f"{name}: max position difference {diff:.3g} after 50 float64 steps"


def test_peers_reject_other_steps():
    exp = check_trajectories.build(check_trajectories.load_config("configs/mpm88.toml",
                                                                  [*TINY, "scheme.name=apic"]))
    with pytest.raises(ValueError, match="scheme.name"):
        check_trajectories.make_peer("warp", exp)


def test_time_peers_runs():
    results = timing.time_peers(sizes=[(64, 32)], repeats=2, steps=2)
    (res,) = results
    names = ["jaxapic", *check_trajectories.PEERS]
    assert list(res["steps_per_s"]) == names and list(res["ratio"]) == names[1:]
    assert all(s["min"] <= s["median"] <= s["max"] and s["min"] > 0 for s in res["steps_per_s"].values())
    assert res["dt"] == pytest.approx(2e-4 * 4)  # dt scaled with dx from 1/128 to 1/32
    table = timing.table(results)
    assert table.count("\n") == 1 + len(names) and "| 64 | 32² | warp |" in table
