"""Do the peers take the same steps as jaxapic? Max position difference after a float64 run.

Builds the mpm88 experiment the way ``jaxapic run configs/mpm88.toml`` does (``config.load_config``,
``experiment.build``), runs jaxapic's own loop (``simulate.simulate``) and each peer from the same
particles for the same steps in float64, and prints max |x_peer - x_jaxapic| over particles and axes.
Round-off level (< 1e-9 after 1000 steps) means the peer computes the same step.

    python -m benchmarks.peers.check_trajectories [--config configs/mpm88.toml] [--steps 1000]
        [--peers taichi,warp] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxapic.config import load_config  # noqa: E402
from jaxapic.experiment import Experiment, build  # noqa: E402
from jaxapic.simulate import simulate  # noqa: E402

PEERS = ("taichi", "warp")


def peer_class(name: str):
    """The Mpm88 class of peer `name` ("taichi" or "warp"); imports its package."""
    if name == "taichi":
        from .taichi_mpm88 import Mpm88
    elif name == "warp":
        from .warp_mpm88 import Mpm88
    else:
        raise ValueError(f"peer {name!r}: allowed: {', '.join(PEERS)}")
    return Mpm88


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
    return peer_class(name)(
        np.asarray(p.x), np.asarray(p.v), np.asarray(p.C), np.asarray(p.J), np.asarray(p.mass),
        np.asarray(p.volume), shape=exp.grid.shape, dx=exp.grid.dx, origin=exp.grid.origin, dt=exp.dt,
        gravity=tuple(float(g) for g in np.asarray(params.gravity)),
        bulk_modulus=float(params.material.bulk_modulus), thickness=exp.boundary.thickness, dtype=dtype,
        **options)


def trajectory_differences(config: str = "configs/mpm88.toml", steps: int = 1000, peers=PEERS,
                           overrides=(), log=None) -> dict[str, float]:
    """{peer: max |x_peer - x_jaxapic|} after `steps` float64 steps of `config` (with `overrides`,
    ``--set`` items)."""
    exp = build(load_config(config, ["precision=float64", *overrides]))
    start = time.perf_counter()
    run = simulate(exp.scheme, exp.physics, exp.boundary, exp.grid, exp.particles, exp.params, exp.dt, steps,
                   check_finite=True)
    reference = np.asarray(run.particles.x)
    if log:
        log(f"jaxapic  {steps} steps in {time.perf_counter() - start:.1f} s (compile included)")
    result = {}
    for name in peers:
        start = time.perf_counter()
        peer = make_peer(name, exp, np.float64)
        peer.step(steps)
        x = peer.state()["x"]
        result[name] = float(np.max(np.abs(x - reference)))
        if log:
            log(f"{name:8s} {steps} steps in {time.perf_counter() - start:.1f} s (compile included)")
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/mpm88.toml")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--peers", default=",".join(PEERS))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    peers = [p for p in args.peers.split(",") if p]
    diffs = trajectory_differences(args.config, args.steps, peers, args.set, log=print)
    print(f"{args.config}, float64, {args.steps} steps: max |x_peer - x_jaxapic|")
    for name, value in diffs.items():
        print(f"  {name:8s} {value:.3e}")
    return diffs


if __name__ == "__main__":
    main()
