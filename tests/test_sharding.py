"""Particle sharding of a single run (``Model.sharded_step``): with two host devices each device
scatters its half of the particles into its own grid copy and the copies are summed; the
trajectory equals the one-device step to round-off (float64). Checked in a subprocess, since the
host device count is fixed when JAX starts."""

import json
import os
import subprocess
import sys

import pytest

# Three cases, each exercising one psum of the sharded step: MLS-MPM on the mpm88 fluid (the P2G
# sums), APIC + linear with a fixed-corotated solid (the classical grid force and the carried B),
# and mpm88 without walls, falling out of the grid (the clamp count).
CHILD = r"""
import json, jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from jaxapic.app.config import load_config
from jaxapic.app.build import build
CASES = {
    "mls_mpm fluid": ("mpm88", ["grid.shape=[16,16]", "grid.dx=0.0625", "scene.count=256",
                                 "scene.particle_volume=0.0009765625", "time.dt=0.0016"]),
    "apic linear elastic": ("colliding_disks", ["grid.shape=[16,16]", "grid.dx=0.0625", "scene.ppc=2",
                                                 "scheme.kernel=linear", "time.dt=0.0005"]),
    "mpm88 falling out": ("mpm88", ["grid.shape=[16,16]", "grid.dx=0.0625", "scene.count=256",
                                     "scene.particle_volume=0.0009765625", "time.dt=0.0016",
                                     "boundary.kind=none", "physics.gravity=[0.0,-300.0]"]),
}
out = {"devices": jax.device_count()}
for name, (config, over) in CASES.items():
    exp = build(load_config(f"configs/{config}.toml", over))
    state = exp.initial_state()
    if state.particles.num % 2:
        raise SystemExit(f"{name}: odd particle count {state.particles.num}")
    steps = {"one": exp.model.step_function(), "two": exp.model.sharded_step(jax.devices()[:2], state)}
    runs = {}
    for key, step in steps.items():
        def body(s, _):
            s = step(s, exp.params, exp.dt)
            return s, (s.grid_kinetic_energy, s.out_of_domain)
        runs[key] = jax.jit(lambda s: jax.lax.scan(body, s, None, length=40))(state)
    (a, (ke_a, out_a)), (b, (ke_b, out_b)) = runs["one"], runs["two"]
    out[name] = {"x": float(jnp.max(jnp.abs(a.particles.x - b.particles.x))),
                 "v": float(jnp.max(jnp.abs(a.particles.v - b.particles.v))),
                 "speed": float(jnp.max(jnp.abs(a.particles.v))),
                 "ke": float(jnp.max(jnp.abs(ke_a - ke_b) / jnp.max(ke_a))),
                 "clamped_one": int(out_a.sum()), "clamped_two": int(out_b.sum())}
# the wiring: a whole run (solve's loop with its diagnostics) with the config's devices = 2
small = ["grid.shape=[16,16]", "grid.dx=0.0625", "scene.count=256", "scene.particle_volume=0.0009765625",
         "time.dt=0.0016", "time.steps=20", "time.save_every=10"]
runs = {k: build(load_config("configs/mpm88.toml", [*small, f"devices={k}"])) for k in (1, 2)}
one, two = runs[1].run(), runs[2].run()
out["run"] = {"devices": [runs[1].particle_devices, runs[2].particle_devices],
              "rows": len(two.diagnostics["kinetic_energy"]),
              "ke": float(np.max(np.abs(one.diagnostics["kinetic_energy"] - two.diagnostics["kinetic_energy"])
                                 / np.max(one.diagnostics["kinetic_energy"]))),
              "x": float(np.max(np.abs(np.asarray(one.particles.x) - np.asarray(two.particles.x))))}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def sharded():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    done = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True,
                          timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("case", ["mls_mpm fluid", "apic linear elastic", "mpm88 falling out"])
def test_sharded_step_equals_the_one_device_step(sharded, case):
    assert sharded["devices"] == 2
    r = sharded[case]
    assert r["x"] < 1e-13 and r["v"] < 1e-12 * max(1.0, r["speed"]) and r["ke"] < 1e-12, r
    assert r["clamped_one"] == r["clamped_two"], r
    if case == "mpm88 falling out":
        assert r["clamped_one"] > 0, r  # the clamp count is exercised


def test_a_run_with_devices_2_splits_its_particles_and_matches_one_device(sharded):
    r = sharded["run"]
    assert r["devices"] == [1, 2] and r["rows"] == 5, r
    assert r["ke"] < 1e-12 and r["x"] < 1e-13, r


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
