"""A pytest plugin that attributes JAX's tracing, lowering and XLA compile time to each test:
``pytest -p compile_profile`` writes ``compile-profile.csv`` (test, wall s, trace s, lower s,
compile s, compiles, cache hits) at the end of the run, one file per xdist worker
(``compile-profile-gw0.csv``, ...). It measures where the suite's time goes (docs/testing.md)."""

from __future__ import annotations

import collections
import csv
import os
import time

import jax.monitoring
import pytest

EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "compile"}
_current = collections.Counter()
_rows: list[dict] = []
_functions: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


def _on_duration(event: str, seconds: float, fun_name: str = "?", **_):
    if event in EVENTS:
        _current[EVENTS[event]] += seconds
        _functions[fun_name][EVENTS[event]] += seconds
        if event.endswith("backend_compile_duration"):
            _current["compiles"] += 1
            _functions[fun_name]["compiles"] += 1


def _on_event(event: str, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _current["cache_hits"] += 1


jax.monitoring.register_event_duration_secs_listener(_on_duration)
jax.monitoring.register_event_listener(_on_event)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _current.clear()
    start = time.perf_counter()
    yield
    _rows.append({"test": item.nodeid, "wall": time.perf_counter() - start,
                  **{k: _current[k] for k in ("trace", "lower", "compile", "compiles", "cache_hits")}})


def pytest_sessionfinish(session):
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None and hasattr(session.config, "workerinput") is False and not _rows:
        return
    name = f"compile-profile-{worker}.csv" if worker else "compile-profile.csv"
    with open(name, "w", newline="") as f:
        writer = csv.DictWriter(f, ["test", "wall", "trace", "lower", "compile", "compiles", "cache_hits"])
        writer.writeheader()
        writer.writerows(_rows)
    name = f"compile-profile-functions-{worker}.csv" if worker else "compile-profile-functions.csv"
    with open(name, "w", newline="") as f:
        writer = csv.DictWriter(f, ["function", "trace", "lower", "compile", "compiles"])
        writer.writeheader()
        writer.writerows({"function": k, **{c: v[c] for c in ("trace", "lower", "compile", "compiles")}}
                         for k, v in sorted(_functions.items(), key=lambda kv: -sum(kv[1].values())))
