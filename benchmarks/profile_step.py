"""Where the time of one mpm88 step goes: a ``jax.profiler`` trace of the compiled step, its XLA
operations ranked by time per step, each with the jaxapic stage (``jax.named_scope``) it comes
from.

    python benchmarks/profile_step.py [--particles 32768] [--cells 256] [--top 15]
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

from benchmarks.cases import mpm88  # noqa: E402
from jaxapic.app.build import build  # noqa: E402
from jaxapic.app.config import load_config  # noqa: E402


def op_stages(hlo: str) -> dict[str, str]:
    """XLA instruction name -> the op_name metadata (named scopes) it was lowered from."""
    stages = {}
    for match in re.finditer(r"%([\w.\-]+) = [^\n]*?op_name=\"([^\"]+)\"", hlo):
        stages[match.group(1)] = match.group(2).removeprefix("jit(<lambda>)/")
    return stages


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--particles", type=int, default=32768)
    parser.add_argument("--cells", type=int, default=256)
    parser.add_argument("--scheme", default="mls_mpm")
    parser.add_argument("--steps", type=int, default=10, help="steps per traced run (3 runs)")
    parser.add_argument("--top", type=int, default=15)
    args = parser.parse_args(argv)
    overrides = mpm88(args.particles, args.cells) + [f"scheme.name={args.scheme}"]
    exp = build(load_config("configs/mpm88.toml", overrides))
    state = exp.initial_state()
    step = exp.model.step_function()
    steps = args.steps
    run = jax.jit(lambda s: jax.lax.fori_loop(0, steps, lambda i, s: step(s, exp.params, exp.dt), s))
    compiled = run.lower(state).compile()
    stages = op_stages(compiled.as_text())
    jax.block_until_ready(compiled(state))
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            for _ in range(3):
                jax.block_until_ready(compiled(state))
        trace = sorted(Path(folder).rglob("*.trace.json.gz"))[-1]
        events = json.load(gzip.open(trace))["traceEvents"]
    total = collections.Counter()
    for event in events:
        if event.get("ph") == "X" and event.get("name") in stages:
            total[event["name"]] += event["dur"]
    per_step = {name: us / (3 * steps) / 1e3 for name, us in total.items()}
    busy = sum(per_step.values())
    print(f"mpm88 {args.scheme}, {exp.particles.num} particles, {args.cells}^2, {exp.config.precision}: "
          f"XLA ops {busy:.3f} ms per step")
    print(f"{'ms/step':>8s} {'share':>6s}  op  <-  stage")
    for name, ms in sorted(per_step.items(), key=lambda kv: -kv[1])[:args.top]:
        print(f"{ms:8.3f} {ms / busy:6.1%}  {name}  <-  {stages[name][:90]}")
    return per_step, stages


if __name__ == "__main__":
    main()
