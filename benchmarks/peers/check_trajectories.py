"""Do the peers take the same steps as jaxapic? Max position difference after a float64 run.

Builds the mpm88 experiment the way ``jaxapic run configs/mpm88.toml`` does (``config.load_config``,
``experiment.build``), runs jaxapic's own loop (``loop.simulate``) and each peer from the same
particles for the same steps in float64, and prints max |x_peer - x_jaxapic| over particles and axes.
Round-off level (< 1e-9 after 1000 steps) means the peer computes the same step.

    python -m benchmarks.peers.check_trajectories [--config configs/mpm88.toml] [--steps 1000]
        [--peers taichi,taichi_chunked,warp] [--precision float64] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxapic.app.build import Experiment, build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.loop import simulate  # noqa: E402

PEERS = ("taichi", "taichi_chunked", "warp")
"""taichi: mpm88's parallel particle loop with atomic adds; taichi_chunked: one particle range and
grid copy per thread, plain adds (``taichi_mpm88.Mpm88(p2g="chunked")``); warp: Warp on the CPU."""


def peer_class(name: str):
    """(Mpm88 class, its extra options) of peer `name` (one of PEERS); imports its package."""
    if name in ("taichi", "taichi_chunked"):
        from .taichi_mpm88 import Mpm88

        return Mpm88, {"p2g": "chunked" if name == "taichi_chunked" else "atomic"}
    if name == "warp":
        from .warp_mpm88 import Mpm88

        return Mpm88, {}
    raise ValueError(f"peer {name!r}: allowed: {', '.join(PEERS)}")


def check_experiment(exp: Experiment) -> None:
    """Raise ValueError unless `exp` is the step the peers implement (2D mls_mpm, quadratic,
    fluid_wc, separate walls)."""
    c = exp.config
    wanted = {"scheme.name": (c.scheme.name, "mls_mpm"), "scheme.kernel": (c.scheme.kernel, "quadratic"),
              "physics.model": (c.physics.model, "fluid_wc"), "boundary.kind": (c.boundary.kind, "separate"),
              "grid dimension": (exp.grid.ndim, 2)}
    for key, (have, need) in wanted.items():
        if have != need:
            raise ValueError(f"{key} = {have!r}: the mpm88 peers implement only {need!r}")


def make_peer(name: str, exp: Experiment, dtype=None, **options):
    """Peer `name` started from `exp`'s initial particles, with its grid, dt and parameters."""
    check_experiment(exp)
    p = exp.initial_state().particles
    dtype = np.dtype(dtype or p.x.dtype)
    params = exp.params
    cls, defaults = peer_class(name)
    return cls(
        np.asarray(p.x), np.asarray(p.v), np.asarray(p.C), np.asarray(p.J), np.asarray(p.mass),
        np.asarray(p.volume), shape=exp.grid.shape, dx=exp.grid.dx, origin=exp.grid.origin, dt=exp.dt,
        gravity=tuple(float(g) for g in np.asarray(params.gravity)),
        bulk_modulus=float(params.material.bulk_modulus), thickness=exp.model.walls.thickness, dtype=dtype,
        **{**defaults, **options})


def trajectory_differences(config: str = "configs/mpm88.toml", steps: int = 1000, peers=PEERS,
                           overrides=(), precision: str = "float64", log=None) -> dict[str, float]:
    """{peer: max |x_peer - x_jaxapic|} after `steps` steps of `config` (with `overrides`, ``--set``
    items) in `precision`. Each call builds fresh peers (for Taichi: in a runtime of that precision)."""
    exp = build(load_config(config, [f"precision={precision}", *overrides]))
    start = time.perf_counter()
    run = simulate(exp.model, exp.particles, exp.params, exp.dt, steps,
                   check_finite=True)
    reference = np.asarray(run.particles.x)
    if log:
        log(f"{'jaxapic':15s} {steps} steps in {time.perf_counter() - start:.1f} s (compile included)")
    result = {}
    for name in peers:
        start = time.perf_counter()
        peer = make_peer(name, exp)
        peer.step(steps)
        x = peer.state()["x"]
        result[name] = float(np.max(np.abs(x - reference)))
        if log:
            log(f"{name:15s} {steps} steps in {time.perf_counter() - start:.1f} s (compile included)")
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/mpm88.toml")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--peers", default=",".join(PEERS))
    parser.add_argument("--precision", default="float64", choices=("float64", "float32"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    peers = [p for p in args.peers.split(",") if p]
    diffs = trajectory_differences(args.config, args.steps, peers, args.set, args.precision, log=print)
    print(f"{args.config}, {args.precision}, {args.steps} steps: max |x_peer - x_jaxapic|")
    for name, value in diffs.items():
        print(f"  {name:15s} {value:.3e}")
    return diffs


if __name__ == "__main__":
    main()
