"""Peer implementations of jaxapic's mpm88 step, for side-by-side benchmarks (issue 7).

``taichi_mpm88.Mpm88`` (Taichi, CPU backend) and ``warp_mpm88.Mpm88`` (NVIDIA Warp, device "cpu") each
reproduce ``jaxapic.dynamics.collocated`` for configs/mpm88.toml operation for operation: MLS-MPM with the
quadratic B-spline, the weakly compressible fluid (tau = K (J - 1) I from J), gravity where the node
has mass, the "separate" walls and the particle clamp. ``common`` holds the constants both derive
from jaxapic's definitions; ``check_trajectories`` compares them with jaxapic in float64 and
``timing`` times all three, interleaved, in float32. Neither peer is imported here, so this package
loads without Taichi or Warp (they come with the ``bench`` extra).
"""
