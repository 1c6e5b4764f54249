"""Throw an elastic ball at a target: find the initial velocity that puts its centre of mass on a
target point after N steps.

An elastic disk (``rotating_disk`` scene with no spin, fixed-corotated, gravity (0, -9.8), no
walls) starts at rest-shape at (0.3, 0.3). Gauss-Newton on ``scene.velocity`` drives the miss
r(v0) = x_cm(N) - target to zero: v0 <- v0 - J^-1 r with the 2 x 2 Jacobian J = d x_cm(N) / d v0
in forward mode through the whole run (`jaxapic.gradients.objective_function` with a custom,
vector-valued objective, ``diffrax.ForwardMode``). Without walls the transfer
conserves momentum exactly, so x_cm(N) = x_cm(0) + N dt v0 + g dt^2 N (N + 1) / 2 and the answer
is known: the script prints the optimised and the analytic velocity. Writes
optimize_initial_velocity.png (the ball's path for the first guess and the optimum, and the
distance to the target per iteration).

    python experiments/optimize_initial_velocity.py --out results/initial_velocity [--scheme apic]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxapic.app.build import build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.app.grad import objective_function  # noqa: E402
from jaxapic.app.reports import save_figure  # noqa: E402

SETTINGS = ["grid.shape=[48,48]", "grid.dx=0.020833333333333332", "physics.model=elastic",
            "physics.youngs_modulus=2000", "physics.poisson_ratio=0.3", "physics.gravity=[0,-9.8]",
            "scene.center=[0.3,0.3]", "scene.radius=0.08", "scene.angular_velocity=0", "time.dt=auto",
            "time.save_every=10"]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/initial_velocity")
    parser.add_argument("--scheme", default="apic")
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--target", type=float, nargs=2, default=(0.65, 0.45))
    parser.add_argument("--iterations", type=int, default=10)
    args = parser.parse_args(argv)
    exp = build(load_config("configs/rotating_disk.toml", [*SETTINGS, f"scheme.name={args.scheme}",
                                                           f"time.steps={args.steps}"]))
    target = jnp.asarray(args.target)

    def miss(last, diagnostics):
        p = last.particles
        return jnp.sum(p.mass[:, None] * p.x, axis=0) / jnp.sum(p.mass) - target

    f = objective_function(exp, ["scene.velocity"], miss, adjoint=diffrax.ForwardMode())
    residual = lambda v: f({"scene.velocity": v})  # noqa: E731
    residual_and_jacobian = jax.jit(lambda v: (residual(v), jax.jacfwd(residual)(v)))
    history = []
    v = jnp.zeros(2)
    for i in range(args.iterations):
        r, J = residual_and_jacobian(v)
        history.append((i, np.asarray(v), float(jnp.linalg.norm(r))))
        print(f"{i:4d}  v0 = {np.round(np.asarray(v), 6)}  |x_cm(N) - target| = {history[-1][2]:.3e}",
              flush=True)
        if history[-1][2] < 1e-10:
            break
        v = v - jnp.linalg.solve(J, r)
    p = exp.particles
    x0 = np.sum(np.asarray(p.mass)[:, None] * np.asarray(p.x), axis=0) / np.sum(np.asarray(p.mass))
    N, dt, g = args.steps, exp.dt, np.array([0.0, -9.8])
    analytic = (np.asarray(target) - x0 - g * dt**2 * N * (N + 1) / 2) / (N * dt)
    print(f"optimised v0 = {np.asarray(v)}, analytic (ballistic centre of mass) {analytic}, "
          f"difference {np.linalg.norm(np.asarray(v) - analytic):.2e}")

    paths = {}
    for label, v0 in (("first guess v0 = 0", jnp.zeros(2)), ("optimised v0", v)):
        velocity = f"scene.velocity=[{float(v0[0])!r},{float(v0[1])!r}]"
        config = load_config("configs/rotating_disk.toml", [*SETTINGS, f"scheme.name={args.scheme}",
                                                            f"time.steps={args.steps}", velocity])
        run = build(config).run()
        m = np.asarray(p.mass)
        paths[label] = (run.frames["x"], np.einsum("n,fnd->fd", m, run.frames["x"]) / m.sum())
    fig, (ax_path, ax_miss) = plt.subplots(1, 2, figsize=(10, 4.2))
    for label, (x, com) in paths.items():
        ax_path.plot(com[:, 0], com[:, 1], lw=2, label=label)
        ax_path.scatter(x[-1, :, 0], x[-1, :, 1], s=2)
    ax_path.plot(*args.target, "k*", ms=14, label="target")
    ax_path.set(aspect="equal", title=f"centre of mass over {N} steps ({args.scheme})", xlabel="x",
                ylabel="y")
    ax_path.legend(fontsize=8)
    ax_miss.semilogy([h[0] for h in history], [h[2] for h in history])
    ax_miss.set(xlabel="Gauss-Newton iteration", title="|x_cm(N) - target|")
    for ax in (ax_path, ax_miss):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(args.out)
    save_figure(fig, out / "optimize_initial_velocity.png")
    print(f"wrote {out / 'optimize_initial_velocity.png'}")
    return {"velocity": np.asarray(v), "analytic": analytic, "distance": history[-1][2]}


if __name__ == "__main__":
    main()
