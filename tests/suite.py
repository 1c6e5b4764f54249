"""The test suite's setup that needs jax and jaxapic, run in every process that runs tests
(tests/conftest.py imports it and re-exports its names; pytest-xdist's controller skips it):
float64, the persistent compilation cache conftest.py named, jaxtyping's shape checks, the hypothesis
profile, and the shared grids, particle clouds, cases and fixtures.

Every drawn example has the same shapes (a fixed grid per dimension, a fixed particle count), so a
jitted function compiles once per scheme x kernel x dimension, not once per example.

Every jaxapic function is checked against its jaxtyping annotations, shapes included
(``tests/typecheck.py``: jaxtyping's import hook with beartype; ``JAXAPIC_TYPECHECK=0`` turns it off).
"""

import os

import jax
import typecheck  # tests/typecheck.py

# jaxtyping's shape checks on every jaxapic function: before anything imports jaxapic
typecheck.install()
jax.config.update("jax_enable_x64", True)
# the cache conftest.py made (its environment variables name it too, but jax may have been imported
# before conftest.py set them: by a plugin such as tests/compile_profile.py)
jax.config.update("jax_compilation_cache_dir", os.environ["JAXAPIC_TEST_COMPILATION_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

import jaxapic  # noqa: E402  (after typecheck.install())
from jaxapic.kernels import inside_bounds  # noqa: E402

# The default profile is derandomized (the same examples every run: CI never fails on a new draw)
# and keeps no example database; the long one draws fresh examples, for local exploration:
# JAXAPIC_HYPOTHESIS_PROFILE=jaxapic-long make test
settings.register_profile(
    "jaxapic", deadline=None, max_examples=10, suppress_health_check=[HealthCheck.too_slow],
    derandomize=True, database=None, print_blob=True,
)
settings.register_profile(
    "jaxapic-long", deadline=None, max_examples=500, suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.load_profile(os.environ.get("JAXAPIC_HYPOTHESIS_PROFILE", "jaxapic"))


# The 32 x 32 colliding disks (512 particles, the linear kernel: the State carries B_p) with frames every
# 10 steps and diagnostics every 5, as --set overrides of configs/colliding_disks.toml: one compiled run
# loop serves the runs of test_sweep, test_resume, test_simulate, test_dynamics, test_gradients and
# test_sharding, which add only traced values (the step count, dt, E, where the disks start), so a
# worker loads it from the test run's compilation cache instead of compiling it again.
DISKS32 = ["grid.shape=[32,32]", "grid.dx=0.03125", "scheme.kernel=linear", "scene.center_a=[0.34,0.5]",
           "scene.center_b=[0.66,0.5]", "scene.radius=0.14", "time.save_every=10", "time.diagnostics_every=5"]

# Non-square grids with non-zero origins, so axis-order and origin mistakes show.
GRIDS = {
    2: jaxapic.Grid((16, 13), 0.1, (-0.3, 0.2)),
    3: jaxapic.Grid((10, 9, 8), 0.125, (0.25, -0.5, 0.1)),
}
NUM_PARTICLES = {2: 48, 3: 64}


def random_cloud(seed: int, grid: jaxapic.Grid, kernel: jaxapic.Kernel, region: str = "inside"):
    """`NUM_PARTICLES[d]` particles, uniform at random in `region`, with random v ~ N(0, 1),
    C ~ N(0, 1) (1/time) and masses in [0.5, 1.5]. Regions: "inside" (every stencil inside the
    grid, `kernels.inside_bounds`), "corner" (the first 30% of "inside" per axis), "grid" (the
    box of grid nodes; some stencils stick out) and "beyond" (two cells past the grid)."""
    rng = np.random.default_rng(seed)
    n, d = NUM_PARTICLES[grid.ndim], grid.ndim
    lo, hi = inside_bounds(grid, kernel)
    if region == "corner":
        hi = lo + 0.3 * (hi - lo)
    elif region == "grid":
        lo, hi = grid.lower, grid.upper
    elif region == "beyond":
        lo, hi = grid.lower - 2 * grid.dx, grid.upper + 2 * grid.dx
    elif region != "inside":
        raise ValueError(f"region = {region!r}")
    return jaxapic.make_particles(
        rng.uniform(lo, hi, (n, d)),
        rng.normal(size=(n, d)),
        mass=rng.uniform(0.5, 1.5, n),
        volume=grid.dx**d / 4,
        C=rng.normal(size=(n, d, d)),
    )


# make test runs a covering set of the scheme x kernel x dimension product of the shared fixtures below
# (one compile each); make test-all runs all of it. Every scheme runs with the quadratic kernel in 2D;
# in 3D apic (the shared stencil and scatter in 3D, the 3D affine part) and polypic (its 3D mode basis);
# the linear kernel (D_p varies with the position: the B_p path) with pic, rpic and apic, and the cubic
# one with apic and mls_mpm. Tests of a kernel alone (a named scheme or none) run every kernel in 2D,
# and the quadratic one in 3D in test_kernels.py (the kernels' own identities).
CORE_SCHEME_CASES = ({(name, "quadratic", 2) for name in jaxapic.SCHEMES}
                     | {("apic", "quadratic", 3), ("polypic", "quadratic", 3)}
                     | {("pic", "linear", 2), ("rpic", "linear", 2), ("apic", "linear", 2),
                        ("apic", "cubic", 2), ("mls_mpm", "cubic", 2)})
CORE_KERNEL_CASES = {(name, 2) for name in jaxapic.KERNELS}
CORE_KERNEL_CASES_3D = {"test_kernels.py": {("quadratic", 3)}}


def fixture_case(item) -> tuple | None:
    """(scheme, kernel, dimension) or (kernel, dimension) of a test parametrised by the `kernel` and
    `grid` fixtures (the scheme from the `scheme` fixture or a `name` parameter); None otherwise."""
    params = getattr(getattr(item, "callspec", None), "params", {})
    if "kernel" not in params or "grid" not in params:
        return None
    scheme, kernel, dim = params.get("scheme", params.get("name")), params["kernel"], params["grid"]
    return (kernel, dim) if scheme is None else (scheme, kernel, dim)


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marker
def pytest_collection_modifyitems(config, items):
    """Marks the cases outside the covering sets slow, and groups each case's tests on one
    pytest-xdist worker (``--dist loadgroup``, the Makefile's): they share its compiled transfers
    instead of both workers tracing and compiling them."""
    for item in items:
        case = fixture_case(item)
        if case is None:
            continue
        core = (CORE_SCHEME_CASES if len(case) == 3
                else CORE_KERNEL_CASES | CORE_KERNEL_CASES_3D.get(item.path.name, set()))
        if case not in core:
            item.add_marker(pytest.mark.slow)
        item.add_marker(pytest.mark.xdist_group("-".join(map(str, case))))


@pytest.fixture(scope="session", params=[2, 3], ids=["2d", "3d"])
def grid(request) -> jaxapic.Grid:
    return GRIDS[request.param]


@pytest.fixture(scope="session", params=list(jaxapic.KERNELS))
def kernel(request) -> jaxapic.Kernel:
    return jaxapic.get_kernel(request.param)


@pytest.fixture(scope="session", params=list(jaxapic.SCHEMES))
def scheme(request, kernel) -> jaxapic.TransferScheme:
    if request.param == "mls_mpm" and kernel.inverse_inertia is None:
        pytest.skip("mls_mpm needs a constant D_p: no linear kernel (a config error)")
    return jaxapic.make_scheme(request.param, kernel)


@pytest.fixture(scope="session")
def cloud():
    """The `random_cloud` builder."""
    return random_cloud
