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


def test_granular_collapse_measures_the_deposit_and_the_published_fits():
    """experiments/granular_collapse.py's measures on a made-up run (no simulation): the runout from
    the wall's face minus L0 and the height from the floor's face, in L0; the published fits at
    points their papers give (Lube et al. 2005: 1.2 a, 1.9 a^(2/3); Lajeunesse et al. 2005: 1.8 a,
    2.3 a^(2/3)) and across the transitions; the power-law fit."""
    lib = runpy.run_path("experiments/granular_collapse.py", run_name="experiment")
    dx, width = 0.01, 0.05
    config = f'[grid]\nshape = [100, 30]\ndx = {dx}\n[scene]\nwidth = {width}\nheight = 0.1\n'
    x = np.array([[0.03 + 0.2, 0.03], [0.05, 0.03 + 0.04], [0.04, 0.04]])  # walls' faces at 3 dx = 0.03
    v = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.099]])
    run = {"attrs": {"config": config}, "frames": {"x": x[None], "v": v[None], "time": np.array([0.5])}}
    d = lib["deposit"](run)
    assert np.isclose(d["a"], 2.0) and np.isclose(d["runout"], (0.2 - width) / width)
    assert np.isclose(d["height"], 0.04 / width) and np.isclose(d["end speed"], 0.099 / np.sqrt(9.8 * 0.1))
    assert d["note"] == "still moving"  # 0.1 sqrt(g H0) > AT_REST
    run["frames"]["x"] = np.array([[[(100 - 1 - 3) * dx - dx, 0.03]]])  # at the far wall's face
    run["frames"]["v"] = np.zeros((1, 1, 2))
    assert lib["deposit"](run)["note"] == "front at the far wall"
    lube, lajeunesse = (lib["REFERENCES"][k]["runout"]
                        for k in ("Lube et al. 2005", "Lajeunesse et al. 2005"))
    np.testing.assert_allclose(lube(np.array([1.0, 1.8, 2.8, 8.0])), [1.2, 2.16, 1.9 * 2.8 ** (2 / 3), 7.6])
    np.testing.assert_allclose(lajeunesse(np.array([1.0, 3.0, 8.0])), [1.8, 5.4, 9.2])
    between = lube(np.array([2.0, 2.5]))  # log-log line from (1.8, 2.16) to (2.8, 3.77)
    assert 2.16 < between[0] < between[1] < 1.9 * 2.8 ** (2 / 3)
    c, n = lib["fit_power_law"](np.array([3.0, 5.0, 8.0]), 2.0 * np.array([3.0, 5.0, 8.0]) ** 0.7)
    assert np.isclose(c, 2.0) and np.isclose(n, 0.7)


@pytest.mark.slow  # make test-all: four columns and a two-scheme sweep, about a minute
def test_granular_collapse_quick_writes_its_tables_and_figures(tmp_path):
    experiment("granular_collapse")(["--out", str(tmp_path), "--quick", "--aspect-ratios", "0.5,2",
                                     "--schemes", "pic,apic", "--convergence", "1", "--quiet"])
    table = (tmp_path / "granular_collapse.md").read_text()
    assert "Runout per scheme, a = 2" in table and "| apic |" in table and "power law" not in table
    assert "Runout against resolution, a = 2" in table and "| sticky |" in table
    for name in ("granular_collapse.png", "granular_deposits.png", "granular_schemes.png", "a_0.5.h5",
                 "granular_collapse.csv", "granular_schemes.csv", "granular_convergence.csv",
                 "granular_convergence.png", "convergence/sticky_dx1.h5", "convergence/friction_dx1.h5"):
        assert (tmp_path / name).exists(), name


@pytest.mark.parametrize("args, message", [
    (["--convergence", "1,x"], "--convergence '1,x': expected comma-separated numbers"),
    (["--convergence", "0.01"], "--convergence '0.01': expected factors in [0.1, 4]"),
    (["--aspect-ratios", "0"], "--aspect-ratios '0': expected numbers in (0, 20]"),
])
def test_granular_collapse_refuses_bad_options_before_any_run(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as stop:
        experiment("granular_collapse")(["--out", str(tmp_path / "out"), *args])
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
