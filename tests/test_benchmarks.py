"""The benchmark scripts run (tiny sizes): `make bench` must not rot. Nothing here is timed."""

import runpy
import sys


def test_transfer_throughput_runs(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["transfer_throughput.py", "--cells", "16", "--repeats", "1",
                                      "--precision", "float64"])
    runpy.run_path("benchmarks/transfer_throughput.py", run_name="__main__")
    out = capsys.readouterr().out
    assert out.count("\n") == 2 + 5 * 3  # header lines + 5 schemes x 3 kernels
