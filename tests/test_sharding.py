"""Two host devices, in a child process (the device count is fixed when JAX starts): the sharded
step (``Model.sharded_step``: each device scatters its half of the particles into its own grid copy
and the copies are summed) and a sweep whose batch is sharded over them (``python -m jaxapic
sweep``) equal their one-device counterparts to round-off (float64).

The child inherits XLA_FLAGS (optimisation level 0, tests/conftest.py) with two host devices added.
The sharded step is checked on a case that exercises every psum of the step: APIC with the linear
kernel on a fixed-corotated solid (the P2G sums, the classical grid force and the carried B_p),
colliding and falling out of the grid (the clamp count); 40 steps under ``lax.scan``, a fifth of a
run's compile. The sweep's one-device runs are test_cli.py's program (the rotating disk). In make
test-all: a whole run with ``devices = 2`` (``solve``'s loop with its diagnostics) against the
one-device run, and MLS-MPM on the mpm88 fluid, inside and falling out of the grid, step by step.
"""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from conftest import DISKS32

from jaxapic.app.build import build
from jaxapic.app.config import load_config

# one pytest-xdist worker (make test's --dist loadgroup) runs this file's tests: they share cached
# programs and fixtures, which another worker would compile again
pytestmark = pytest.mark.xdist_group("two_devices")

# test_sweep.py's disks (512 particles, 32 x 32, the linear kernel, frames every 10 steps) lower,
# colliding at 5 (the stress: grid forces) and falling out of the grid under a strong gravity
# (clamped from step 31 on)
DISKS = [*DISKS32, "scene.center_a=[0.34,0.25]", "scene.center_b=[0.66,0.25]", "time.steps=40",
         "scene.velocity=[5.0,0.0]", "physics.gravity=[0.0,-2000.0]"]
# test_cli.py's rotating disk (208 particles, 16 x 16, frames every 6 steps, records every 3)
ROTATING = ["grid.shape=[16,16]", "grid.dx=0.0625", "time.steps=14", "time.save_every=6"]
STEPS = ["0.001", "0.002", "0.003"]  # time.dt of the sweep

# 40 steps one device and two, step by step: the largest differences of x, v, the grid kinetic energy
# (relative) and the clamp counts, for each case (config, --set overrides)
SHARDED_STEPS = r"""
def sharded_steps(cases):
    import jax, jax.numpy as jnp
    from jaxapic.app.build import build
    from jaxapic.app.config import load_config
    found = {}
    for name, (config, over) in cases.items():
        exp = build(load_config(config, over))
        state = exp.initial_state()
        if state.particles.num % 2:
            raise SystemExit(f"{name}: odd particle count {state.particles.num}")
        steps = {"one": exp.model.step_function(), "two": exp.model.sharded_step(jax.devices()[:2], state)}
        runs = {}
        for key, step in steps.items():
            def body(s, _, step=step):
                s = step(s, exp.params, exp.dt)
                return s, (s.grid_kinetic_energy, s.out_of_domain)
            runs[key] = jax.jit(lambda s, body=body: jax.lax.scan(body, s, None, length=40))(state)
        (a, (ke_a, out_a)), (b, (ke_b, out_b)) = runs["one"], runs["two"]
        found[name] = {"x": float(jnp.max(jnp.abs(a.particles.x - b.particles.x))),
                       "v": float(jnp.max(jnp.abs(a.particles.v - b.particles.v))),
                       "speed": float(jnp.max(jnp.abs(a.particles.v))),
                       "ke": float(jnp.max(jnp.abs(ke_a - ke_b) / jnp.max(ke_a))),
                       "clamped_one": int(out_a.sum()), "clamped_two": int(out_b.sum()),
                       "B": a.particles.B is not None,
                       "deformation": float(jnp.max(jnp.abs(a.particles.F - jnp.eye(exp.grid.ndim))))}
    return found
"""

# the sharded step, then the sweep as the program (`python -m jaxapic sweep`, through runpy as -m does;
# its exit status is the child's)
CHILD = SHARDED_STEPS + r"""
import json, runpy, sys
import jax
jax.config.update("jax_enable_x64", True)
disks, rotating, steps, out = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3], sys.argv[4]
found = sharded_steps({"apic linear elastic": ("configs/colliding_disks.toml", disks)})
print(json.dumps({"devices": jax.device_count(), **found}), flush=True)
sets = [a for s in rotating for a in ("--set", s)]
sys.argv = ["jaxapic", "sweep", "configs/rotating_disk.toml", *sets, "--over", "time.dt=" + steps,
            "--out", out + "/sweep", "--quiet"]
runpy.run_module("jaxapic", run_name="__main__", alter_sys=True)
"""


def child_env(devices: int) -> dict:
    """This environment (the test run's compilation cache and XLA_FLAGS: tests/conftest.py) with
    `devices` host devices added to XLA_FLAGS."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    return {**os.environ, "XLA_FLAGS": flags}


def run_child(code: str, *args: str) -> tuple[str, dict]:
    """(stdout, its line of JSON) of `code` run with two host devices."""
    done = subprocess.run([sys.executable, "-c", code, *args], env=child_env(2), capture_output=True,
                          text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout, json.loads(next(line for line in done.stdout.splitlines() if line.startswith("{")))


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """(the child's stdout, its JSON, its output folder)."""
    out = tmp_path_factory.mktemp("two_devices")
    log, found = run_child(CHILD, json.dumps(DISKS), json.dumps(ROTATING), ",".join(STEPS), str(out))
    assert found["devices"] == 2, found
    return log, found, out


def check_sharded_steps(r: dict, clamps: bool):
    assert r["x"] < 1e-13 and r["v"] < 1e-12 * max(1.0, r["speed"]) and r["ke"] < 1e-12, r
    assert r["clamped_one"] == r["clamped_two"], r
    if clamps:
        assert r["clamped_one"] > 0, r  # the clamp count is exercised


def test_sharded_step_equals_the_one_device_step(two_devices):
    """40 steps: positions to 1e-13, velocities to 1e-12 of the top speed, the grid kinetic energy to
    1e-12 of its largest value, the same clamp count; the case carries B_p and deforms (|F - I| of
    a percent or more: stresses, grid forces)."""
    r = two_devices[1]["apic linear elastic"]
    check_sharded_steps(r, clamps=True)
    assert r["B"] and r["deformation"] > 1e-2, r


def test_sweep_shards_over_several_devices(two_devices):
    """With two (host) devices the batch of three is padded to four and sharded; each run equals the
    same run done alone on one device. Run as the program, ``python -m jaxapic sweep``."""
    log, _, out = two_devices
    assert "3 runs in 1 compiled batch(es) on 2 cpu device(s)" in log
    for i, dt in enumerate(STEPS):
        alone = build(load_config("configs/rotating_disk.toml", [*ROTATING, f"time.dt={dt}"])).run()
        with h5py.File(out / "sweep" / f"run_{i:04d}.h5") as f:
            for name in ("kinetic_energy", "angular_momentum", "out_of_domain"):
                np.testing.assert_allclose(f["diagnostics"][name][()], alone.diagnostics[name], rtol=1e-10,
                                           atol=1e-15, err_msg=name)
            np.testing.assert_allclose(f["frames/x"][()], alone.frames["x"], rtol=0, atol=1e-12)


# make test-all: MLS-MPM on the mpm88 fluid (the P2G sums of its stress impulse), the classical force
# with the linear kernel at a small dt, mpm88 without walls falling out of the grid, step by step; and
# a whole run of the disks above with devices = 2
SLOW_CHILD = SHARDED_STEPS + r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jaxapic.app.build import build
from jaxapic.app.config import load_config

disks, out = json.loads(sys.argv[1]), sys.argv[2]
MPM88 = ["grid.shape=[16,16]", "grid.dx=0.0625", "scene.count=256", "scene.particle_volume=0.0009765625",
         "time.dt=0.0016"]
found = sharded_steps({
    "mls_mpm fluid": ("configs/mpm88.toml", MPM88),
    "apic linear elastic, small dt": ("configs/colliding_disks.toml", ["grid.shape=[16,16]", "grid.dx=0.0625",
                                      "scene.ppc=2", "scheme.kernel=linear", "time.dt=0.0005"]),
    "mpm88 falling out": ("configs/mpm88.toml", [*MPM88, "boundary.kind=none",
                                                 "physics.gravity=[0.0,-300.0]"]),
})
exp = build(load_config("configs/colliding_disks.toml", [*disks, "devices=2"]))
run = exp.run()
p = run.particles
np.savez(out + "/run.npz", devices=exp.particle_devices, x=p.x, v=p.v, F=p.F, C=p.C,
         **{"diagnostics/" + k: v for k, v in run.diagnostics.items()})
print(json.dumps({"devices": jax.device_count(), **found}))
"""


@pytest.fixture(scope="module")
def two_devices_slow(tmp_path_factory):
    out = tmp_path_factory.mktemp("two_devices_slow")
    _, found = run_child(SLOW_CHILD, json.dumps(DISKS), str(out))
    assert found["devices"] == 2, found
    return found, out


@pytest.mark.slow
@pytest.mark.parametrize("case", ["mls_mpm fluid", "apic linear elastic, small dt", "mpm88 falling out"])
def test_more_sharded_steps_equal_the_one_device_step(two_devices_slow, case):
    check_sharded_steps(two_devices_slow[0][case], clamps=case == "mpm88 falling out")


@pytest.mark.slow
def test_a_run_with_devices_2_splits_its_particles_and_equals_one_device(two_devices_slow):
    """The whole loop (`Experiment.run`, diagnostics every 5 steps): positions to 1e-13, velocities to
    1e-12 of the top speed, the kinetic and elastic energies to 1e-12 of the largest kinetic energy,
    the same clamp count."""
    _, out = two_devices_slow
    exp = build(load_config("configs/colliding_disks.toml", DISKS))
    one = exp.run()
    two = np.load(out / "run.npz")
    assert exp.particle_devices == 1 and int(two["devices"]) == 2
    speed = np.max(np.abs(np.asarray(one.particles.v)))
    np.testing.assert_allclose(two["x"], one.particles.x, rtol=0, atol=1e-13)
    np.testing.assert_allclose(two["v"], one.particles.v, rtol=0, atol=1e-12 * speed)
    np.testing.assert_allclose(two["F"], one.particles.F, rtol=0, atol=1e-12)
    np.testing.assert_allclose(two["C"], one.particles.C, rtol=0, atol=1e-10 * speed)
    ke = one.diagnostics["kinetic_energy"]
    assert len(two["diagnostics/kinetic_energy"]) == len(ke) == 9  # steps 0, 5, ..., 40
    np.testing.assert_allclose(two["diagnostics/kinetic_energy"], ke, rtol=0, atol=1e-12 * ke.max())
    elastic = one.diagnostics["elastic_energy"]
    assert elastic[-1] > 1e-3 * ke[0]  # the disks collided: stresses, grid forces
    np.testing.assert_allclose(two["diagnostics/elastic_energy"], elastic, rtol=0, atol=1e-12 * ke.max())
    clamped = one.diagnostics["out_of_domain"]
    np.testing.assert_array_equal(two["diagnostics/out_of_domain"], clamped)
    assert clamped.sum() > 0


@pytest.mark.parametrize("requested, available, particles, cores, model, expected", [
    (0, 4, 8, 4, "fluid_wc", 4),  # 0: one per core
    (0, 2, 8, 4, "fluid_wc", 2),  # no more than JAX has
    (3, 4, 8, 4, "fluid_wc", 2),  # the largest count <= 3 dividing 8
    (4, 4, 9, 4, "fluid_wc", 3),
    (2, 2, 7, 2, "fluid_wc", 1),  # a prime particle count: not split
    (4, 4, 8, 4, "incompressible", 1),  # the MAC grid runs on one device
])
def test_particle_devices(monkeypatch, requested, available, particles, cores, model, expected):
    from types import SimpleNamespace

    import jaxapic.app.build as experiment
    from jaxapic.dynamics import Collocated, Incompressible

    monkeypatch.setattr(experiment.jax, "device_count", lambda: available)
    monkeypatch.setattr(experiment.os, "cpu_count", lambda: cores)
    dynamics = Incompressible() if model == "incompressible" else Collocated()
    fake = SimpleNamespace(model=SimpleNamespace(dynamics=dynamics),
                           config=SimpleNamespace(devices=requested),
                           particles=SimpleNamespace(num=particles))
    assert experiment.Experiment.particle_devices.fget(fake) == expected


def test_the_program_starts_the_host_devices_a_run_asks_for(monkeypatch):
    """`main()` as the program sets jax_num_cpu_devices from the config before JAX starts; called
    with arguments (a library caller, these tests) it leaves the process alone."""
    import jaxapic.app.cli as cli
    import jaxapic.xla_setup as xla_setup

    calls = []
    monkeypatch.setattr(cli, "execute_run", lambda *a, **k: None)
    monkeypatch.setattr(xla_setup, "started_backends", lambda: frozenset())
    monkeypatch.setattr("jax.config.update", lambda name, value: calls.append((name, value)))
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    for devices, expected in (("3", [("jax_num_cpu_devices", 3)]), ("1", [])):
        calls.clear()
        argv = ["jaxapic", "run", "configs/mpm88.toml", "--set", f"devices={devices}"]
        monkeypatch.setattr(sys, "argv", argv)
        assert cli.main() == 0
        assert calls == expected
    calls.clear()
    assert cli.main(["run", "configs/mpm88.toml", "--set", "devices=3"]) == 0
    assert calls == []
