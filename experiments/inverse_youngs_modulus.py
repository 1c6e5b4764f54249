"""Recover Young's modulus of the vibrating bar from its tip trajectory.

The bar of ``configs/vibrating_bar.toml`` (E = 1e4) is run once to record the mean x of its tip
particles after every step over half a period; then, starting at E = E_true / 2, Adam
(`jaxapic.optimize.adam`, on log E) minimises the mean squared difference between the simulated
and recorded tip trajectories. The gradient is reverse mode through the whole run
(``loop.solve``, ``diffrax.RecursiveCheckpointAdjoint``). Stops when E is within
--tolerance of the truth or after --iterations. Writes inverse_youngs_modulus.png (loss and E
per iteration) and .csv.

    python experiments/inverse_youngs_modulus.py --out results/inverse [--quick]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxapic.app.build import build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402
from jaxapic.app.reports import save_figure, write_csv  # noqa: E402
from jaxapic.loop import solve  # noqa: E402
from jaxapic.optimize import adam  # noqa: E402

QUICK = ["grid.shape=[40,20]", "grid.dx=0.025", "scene.width=0.15"]


def tip_loss(exp, steps: int):
    """loss(log E, target) = mean over steps of (tip x - target)^2 / amplitude^2, and the tip."""
    x0 = exp.particles.x
    tip = x0[:, 0] > jnp.max(x0[:, 0]) - 0.5 * exp.grid.dx

    def tip_x(state):
        return jnp.sum(jnp.where(tip, state.particles.x[:, 0], 0.0)) / jnp.sum(tip)

    state = exp.initial_state()
    scale = (exp.config.scene.params["amplitude"] * steps * exp.dt) ** 2

    def trajectory(log_E):
        params = eqx.tree_at(lambda p: p.material.youngs_modulus, exp.params, jnp.exp(log_E))
        return solve(state, params, exp.dt, exp.model, steps,
                     save=tip_x)[1]

    def loss(log_E, target):
        return jnp.mean((trajectory(log_E) - target) ** 2) / scale

    return loss, trajectory


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/inverse")
    parser.add_argument("--quick", action="store_true", help="a coarser bar (the test)")
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--lr", type=float, default=0.1, help="Adam step on log E")
    parser.add_argument("--tolerance", type=float, default=0.01,
                        help="stop when |E - E_true| / E_true is below it")
    args = parser.parse_args(argv)
    exp = build(load_config("configs/vibrating_bar.toml", QUICK if args.quick else []))
    E_true = float(exp.params.material.youngs_modulus)
    period = 4 * exp.config.scene.params["length"] / np.sqrt(E_true / exp.config.scene.params["density"])
    steps = int(round(0.5 * period / exp.dt))
    loss, trajectory = tip_loss(exp, steps)
    target = jax.jit(trajectory)(jnp.log(E_true))
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    history = []
    start = time.perf_counter()

    def record(i, log_E, value):
        E = float(jnp.exp(log_E))
        error = abs(E - E_true) / E_true
        history.append({"iteration": i, "loss": float(value), "E": E, "relative error": error})
        print(f"{i:4d}  loss {float(value):.3e}  E {E:9.2f}  error {error:.2%}", flush=True)
        return history[-1]["relative error"] < args.tolerance

    adam(lambda t: value_and_grad(t, target), jnp.log(0.5 * E_true), args.lr, args.iterations, record)
    seconds = time.perf_counter() - start
    out = Path(args.out)
    write_csv(out / "inverse_youngs_modulus.csv", history)
    fig, (ax_loss, ax_E) = plt.subplots(1, 2, figsize=(10, 3.6))
    it = [h["iteration"] for h in history]
    ax_loss.semilogy(it, [h["loss"] for h in history])
    ax_loss.set(xlabel="Adam iteration", title="tip-trajectory loss")
    ax_E.plot(it, [h["E"] for h in history], label="estimate")
    ax_E.axhline(E_true, color="k", ls="--", label="true E")
    ax_E.set(xlabel="Adam iteration", title="Young's modulus")
    ax_E.legend()
    for ax in (ax_loss, ax_E):
        ax.grid(alpha=0.3)
    fig.suptitle(f"vibrating bar, {exp.particles.num} particles, {steps} steps of dt = {exp.dt:.3g}")
    fig.tight_layout()
    save_figure(fig, out / "inverse_youngs_modulus.png")
    last = history[-1]
    print(f"E = {last['E']:.2f} (true {E_true:g}, error {last['relative error']:.3%}) after "
          f"{last['iteration']} iterations, {seconds:.1f} s; wrote {out}/inverse_youngs_modulus.png and .csv")
    return history


if __name__ == "__main__":
    main()
