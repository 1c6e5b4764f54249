"""Property tests of the B-spline kernels and stencils (docs/design.md §3), the Grid validation and
the name look-ups. Random positions come from a hypothesis-drawn seed; shapes are fixed."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxapic
from jaxapic.kernels import inertia_diagonal, inside_bounds, stencil_inside

SEEDS = st.integers(0, 2**32 - 1)


def pairs(stored):
    """A per-(particle, node) quantity of a `Stencil`, stored (s, n) or (d, s, n), as (n, s[, d])."""
    return np.asarray(stored).T


@functools.cache
def stencil_fn(kernel, grid):
    """Jitted `jaxapic.stencil` for (kernel, grid), plus the D_p diagonal of `inertia_diagonal`
    and the result of `stencil_inside`."""

    def f(x):
        return (
            jaxapic.stencil(x, grid, kernel),
            inertia_diagonal(x, grid, kernel),
            stencil_inside(x, grid, kernel),
        )

    return jax.jit(eqx.debug.assert_max_traces(f, max_traces=1))


@functools.cache
def weight_jacobian_fn(kernel, grid):
    """Jitted d w_ip / d x_p by autodiff of one particle's weight vector, (n, s, d)."""

    def weights(xp):
        return jaxapic.stencil(xp[None], grid, kernel).weight[:, 0]

    return jax.jit(eqx.debug.assert_max_traces(jax.vmap(jax.jacobian(weights)), max_traces=1))


@given(seed=SEEDS)
def test_partition_of_unity_and_first_moment(kernel, grid, cloud, seed):
    """sum_i w_ip = 1 and sum_i w_ip (x_i - x_p) = 0 for every particle."""
    x = cloud(seed, grid, kernel, "grid").x
    s, _, _ = stencil_fn(kernel, grid)(x)
    np.testing.assert_allclose(jnp.sum(pairs(s.weight), axis=1), 1.0, rtol=0, atol=1e-14)
    first_moment = jnp.einsum("ps,psa->pa", pairs(s.weight), pairs(s.dpos))
    np.testing.assert_allclose(first_moment, 0.0, rtol=0, atol=1e-14 * grid.dx)
    assert np.all(np.asarray(pairs(s.weight)) >= 0)


@given(seed=SEEDS)
def test_node_positions_and_offsets_agree(kernel, grid, cloud, seed):
    """d_ip = x_i - x_p with x_i = origin + node * dx, and the stencil is the support^d block of
    nodes starting at floor(X - shift)."""
    x = cloud(seed, grid, kernel, "beyond").x
    s, _, _ = stencil_fn(kernel, grid)(x)
    node_x = np.asarray(grid.origin) + np.asarray(s.node) * grid.dx
    np.testing.assert_allclose(node_x - np.asarray(x)[:, None, :], pairs(s.dpos), rtol=0, atol=1e-14)
    X = (np.asarray(x) - np.asarray(grid.origin)) / grid.dx
    first = np.floor(X - kernel.shift).astype(int)
    np.testing.assert_array_equal(s.node, first[:, None, :] + kernel.offsets(grid.ndim)[None])


@given(seed=SEEDS)
def test_weight_gradients_match_autodiff(kernel, grid, cloud, seed):
    """Stencil.grad equals the Jacobian of the weight vector w.r.t. x_p (by jax.jacobian)."""
    x = cloud(seed, grid, kernel, "grid").x
    s, _, _ = stencil_fn(kernel, grid)(x)
    jac = weight_jacobian_fn(kernel, grid)(x)
    np.testing.assert_allclose(pairs(s.grad), jac, rtol=0, atol=1e-12 / grid.dx)
    np.testing.assert_allclose(jnp.sum(pairs(s.grad), axis=1), 0.0, rtol=0, atol=1e-12 / grid.dx)


@given(seed=SEEDS)
def test_inertia_tensor(kernel, grid, cloud, seed):
    """D_p = sum_i w_ip d_ip d_ip^T is diagonal and equals diag(Stencil.inertia) (and the
    `inertia_diagonal` the diagnostics use); dx^2/4 I for quadratic, dx^2/3 I for cubic."""
    x = cloud(seed, grid, kernel, "grid").x
    s, inertia, _ = stencil_fn(kernel, grid)(x)
    D = jnp.einsum("ps,psa,psb->pab", pairs(s.weight), pairs(s.dpos), pairs(s.dpos))
    atol = 1e-14 * grid.dx**2
    np.testing.assert_allclose(D, jax.vmap(jnp.diag)(pairs(s.inertia)), rtol=0, atol=atol)
    np.testing.assert_allclose(inertia, pairs(s.inertia), rtol=0, atol=atol)
    expected = {"quadratic": 1 / 4, "cubic": 1 / 3}.get(kernel.name)
    if expected is not None:
        np.testing.assert_allclose(D, np.broadcast_to(expected * grid.dx**2 * np.eye(grid.ndim),
                                                      D.shape), rtol=0, atol=atol)
    else:  # linear: f (1 - f) dx^2 per axis, f the fractional position in the cell
        X = (np.asarray(x) - np.asarray(grid.origin)) / grid.dx
        f = X - np.floor(X)
        np.testing.assert_allclose(pairs(s.inertia), f * (1 - f) * grid.dx**2, rtol=0, atol=atol)


@given(seed=SEEDS)
def test_linear_gradient_form_equals_affine_moment(grid, cloud, seed):
    """For the linear kernel sum_i v_i (grad w_ip)^T = B_p D_p^-1, B_p = sum_i w_ip v_i d_ip^T,
    for arbitrary node velocities v_i (D_p is invertible off grid lines)."""
    kernel = jaxapic.LINEAR
    x = cloud(seed, grid, kernel, "grid").x
    s, _, _ = stencil_fn(kernel, grid)(x)
    invertible = np.all(np.asarray(pairs(s.inertia)) > 1e-6 * grid.dx**2, axis=-1)  # off grid lines
    assert invertible.sum() > len(invertible) // 2
    v_nodes = np.random.default_rng(seed).normal(size=pairs(s.grad).shape)
    C_grad = jnp.einsum("psa,psb->pab", v_nodes, pairs(s.grad))
    B = jnp.einsum("ps,psa,psb->pab", pairs(s.weight), v_nodes, pairs(s.dpos))
    np.testing.assert_allclose(C_grad[invertible], (B / pairs(s.inertia)[:, None, :])[invertible],
                               rtol=1e-9, atol=1e-9 / grid.dx)


@given(seed=SEEDS)
def test_flat_index_of_outside_nodes_is_num_nodes(kernel, grid, cloud, seed):
    """Stencil.flat is the row-major index of inside nodes and grid.num_nodes for outside ones."""
    x = cloud(seed, grid, kernel, "beyond").x
    s, _, _ = stencil_fn(kernel, grid)(x)
    node = np.asarray(s.node)
    inside = np.all((node >= 0) & (node < np.asarray(grid.shape)), axis=-1)
    assert inside.any() and not inside.all()
    expected = np.full(inside.shape, grid.num_nodes)
    expected[inside] = np.ravel_multi_index(tuple(node[inside].T), grid.shape)
    np.testing.assert_array_equal(pairs(s.flat), expected)


@given(seed=SEEDS)
def test_stencil_inside_agrees_with_inside_bounds(kernel, grid, cloud, seed):
    """stencil_inside(x) holds exactly where lo <= x < hi per axis, [lo, hi) = inside_bounds, and
    there every stencil node is a grid node."""
    x = cloud(seed, grid, kernel, "beyond").x
    s, _, inside = stencil_fn(kernel, grid)(x)
    lo, hi = inside_bounds(grid, kernel)
    in_box = np.all((np.asarray(x) >= lo) & (np.asarray(x) < hi), axis=-1)
    assert in_box.any() and not in_box.all()
    np.testing.assert_array_equal(inside, in_box)
    np.testing.assert_array_equal(inside, np.all(np.asarray(pairs(s.flat)) < grid.num_nodes, axis=-1))


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(shape=(8, 8), dx=0.0), "grid.dx"),
        (dict(shape=(8, 8), dx=-0.5), "grid.dx"),
        (dict(shape=(8, 8), dx=float("nan")), "grid.dx"),
        (dict(shape=(8, 8), dx="0.1"), "grid.dx"),
        (dict(shape=(8,), dx=0.1), "grid.shape"),
        (dict(shape=(4, 4, 4, 4), dx=0.1), "grid.shape"),
        (dict(shape=(8, 1), dx=0.1), "grid.shape"),
        (dict(shape=(8, 8.0), dx=0.1), "grid.shape"),
        (dict(shape=(8, 8), dx=0.1, origin=(0.0, 0.0, 0.0)), "grid.origin"),
        (dict(shape=(8, 8, 8), dx=0.1, origin=(0.0,)), "grid.origin"),
    ],
)
def test_grid_validation_errors_name_the_key(kwargs, key):
    """An invalid Grid raises ValueError whose message names the offending key."""
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        jaxapic.Grid(**kwargs)


def test_valid_grid_is_normalised():
    """A valid Grid stores tuples of Python numbers and defaults the origin to zeros."""
    grid = jaxapic.Grid([4, 5, 6], 1)
    assert grid.shape == (4, 5, 6) and grid.dx == 1.0 and grid.origin == (0.0, 0.0, 0.0)
    assert grid.ndim == 3 and grid.num_nodes == 120
    assert hash(grid) == hash(jaxapic.Grid((4, 5, 6), 1.0, (0, 0, 0)))


def test_unknown_names_raise_value_errors_listing_allowed_names():
    """get_kernel / make_scheme reject unknown names with the allowed names in the message."""
    with pytest.raises(ValueError) as err:
        jaxapic.get_kernel("quintic")
    assert "quintic" in str(err.value)
    assert all(name in str(err.value) for name in jaxapic.KERNELS)
    with pytest.raises(ValueError) as err:
        jaxapic.make_scheme("mls_mpm2")
    assert "mls_mpm2" in str(err.value)
    assert all(name in str(err.value) for name in jaxapic.SCHEMES)
    with pytest.raises(ValueError) as err:
        jaxapic.make_scheme("apic", "quintic")
    assert all(name in str(err.value) for name in jaxapic.KERNELS)
