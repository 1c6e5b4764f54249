"""Smoke runs of the experiment scripts at toy sizes, so none can rot: `make demo`'s scheme
comparison, the Δt = 0 conservation table, the PIC/FLIP ratio sweep and the transfer-Jacobian
spectra. Each asserts what its table says, not only that files appear."""

import runpy

import jax
import numpy as np
import pytest

from jaxapic import SCHEMES, sample_ball


def experiment(name):
    return runpy.run_path(f"experiments/{name}.py", run_name="experiment")["main"]


@pytest.mark.xdist_group("spinning16")  # the worker of test_plotting.py's runs (make test's --dist loadgroup)
def test_scheme_comparison_the_make_demo_script(tmp_path):
    """--tiny: the spinning disk on 16^2 for 20 steps, the programs tests/test_plotting.py shares."""
    rows = experiment("scheme_comparison")(
        ["--out", str(tmp_path), "--tiny", "--schemes", "pic,apic", "--scenes", "spinning_disk", "--quiet"])
    assert [(r["scene"], r["scheme"]) for r in rows] == [("spinning_disk", "pic"), ("spinning_disk", "apic")]
    assert all(r["steps"] == 20 and np.isfinite(r["final/initial energy"]) for r in rows)
    spinning = {r["scheme"]: r["angular momentum drift"] for r in rows if r["scene"] == "spinning_disk"}
    assert spinning["apic"] < 1e-12 < spinning["pic"]  # APIC keeps L exactly, PIC loses some each step
    # the sub-grid velocity (ringing) of each run's last record, and its growth over the run
    assert all(0 <= r["sub-grid velocity"] < 1 and np.isfinite(r["sub-grid growth"]) for r in rows)
    table = (tmp_path / "scheme_comparison.md").read_text()
    assert "sub-grid v" in table and "its growth" in table
    for name in ("spinning_disk.png", "scheme_comparison.md", "scheme_comparison.csv",
                 "spinning_disk/summary.csv", "spinning_disk/run_0001.h5"):
        assert (tmp_path / name).exists(), name


@pytest.mark.slow  # make test-all: ten compiled runs; make test runs pic and apic (above)
def test_scheme_comparison_runs_every_scheme(tmp_path):
    """make demo's script with every scheme (--tiny, the spinning disk): a row and a file each."""
    rows = experiment("scheme_comparison")(
        ["--out", str(tmp_path), "--tiny", "--scenes", "spinning_disk", "--quiet"])
    assert [r["scheme"] for r in rows] == list(SCHEMES)
    assert all(r["steps"] == 20 and np.isfinite(r["final/initial energy"]) and not r["non-finite"]
               for r in rows)
    spinning = {r["scheme"]: r["angular momentum drift"] for r in rows}
    assert spinning["apic"] < 1e-12 < spinning["pic"]
    assert all((tmp_path / r["file"]).exists() for r in rows)


def test_subgrid_growth_is_the_last_quarter_over_the_third():
    growth = runpy.run_path("experiments/scheme_comparison.py", run_name="experiment")["growth"]
    assert growth(np.array([1.0, 1, 2, 2, 3, 3, 9, 9])) == 3.0  # (9 + 9) / (3 + 3)
    assert growth(np.array([7.0, 1, 2, 4, 5])) == 1.25  # quarters of one record: 5 / 4
    assert np.isnan(growth(np.ones(3))) and np.isnan(growth(np.array([5.0, 1, 0, 1])))


def test_conservation_table_narrowed(tmp_path):
    rows = experiment("conservation_table")(
        ["--out", str(tmp_path), "--quick", "--schemes", "apic", "--kernels", "quadratic", "--trips", "5"])
    final = {r["scene"]: r for r in rows if r["trips"] == 5}
    assert set(final) == {"rotating disk", "Taylor-Green"}
    assert all(r["mass"] < 1e-14 and r["linear momentum"] < 1e-13 for r in final.values())
    assert final["rotating disk"]["angular momentum"] < 1e-12  # APIC keeps the rigid rotation
    assert final["Taylor-Green"]["energy"] <= 1e-14  # and never gains energy
    text = (tmp_path / "conservation.md").read_text()
    assert "after 5 round trips" in text and (tmp_path / "conservation.png").exists()


def test_conservation_table_refuses_unknown_names(tmp_path, capsys):
    with pytest.raises(SystemExit):
        experiment("conservation_table")(["--out", str(tmp_path), "--schemes", "pic,mls"])
    assert '--schemes = "pic,mls": expected comma-separated names from pic, flip' in capsys.readouterr().err


def test_flip_ratio_sweep_short(tmp_path):
    table = experiment("flip_ratio_sweep")(["--out", str(tmp_path), "--ratios", "16", "--steps", "3"])
    np.testing.assert_allclose(sorted(r["flip_ratio"] for r in table), np.linspace(0, 1, 16), atol=1e-6)
    assert all(np.isfinite(r["velocity noise"]) and r["final/initial energy"] > 0 for r in table)
    assert (tmp_path / "flip_ratio.png").exists() and (tmp_path / "flip_ratio.csv").exists()


def test_transfer_jacobian_keeps_the_modes_each_scheme_represents(tmp_path):
    """Eigenvalues 1 of one round trip: PIC keeps the d translations, RPIC adds the rotation, APIC
    all d + d^2 affine modes, FLIP every particle velocity (n d)."""
    table = experiment("transfer_jacobian")(["--out", str(tmp_path), "--cells", "8"])
    rows = {r["scheme"]: r for r in table}
    n_d = rows["flip"]["kept, velocity block"]
    assert rows["pic"]["kept (|λ| > 0.999)"] == 2
    assert rows["rpic"]["kept (|λ| > 0.999)"] == 3
    assert rows["apic"]["kept (|λ| > 0.999)"] == 6
    assert rows["flip"]["kept (|λ| > 0.999)"] == n_d == rows["flip"]["dimension"] // 3
    trace = {name: r["trace / dimension"] for name, r in rows.items()}
    assert trace["pic"] < trace["rpic"] < trace["apic"]
    assert rows["tpic"]["kept (|λ| > 0.999)"] == 6  # its C is a gradient of the grid field: affine
    # lossless PolyPIC (full mode set) keeps each grid velocity under the particles: d x the nodes
    # their quadratic stencils touch, counted here from the positions the script samples
    x, _ = sample_ball([0.5, 0.5], 0.2, 1 / 8, ppc=2, jitter=0.5, key=jax.random.key(0))
    base = np.floor(np.asarray(x) * 8 - 0.5).astype(int)
    nodes = {(a + i, b + j) for a, b in base for i in range(3) for j in range(3)}
    assert rows["polypic"]["kept (|λ| > 0.999)"] == 2 * len(nodes) == rows["polypic"]["grid dofs touched"]
