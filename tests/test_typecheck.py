"""The jaxtyping shape checks of the suite are on (tests/typecheck.py, installed by suite.py before
jaxapic is imported), and they fail a wrong-shape call: each of these calls runs without error,
or with another one, when the hook is off."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import typecheck
from jaxtyping import TypeCheckError

import jaxapic
from jaxapic.rotation import matmul

pytestmark = pytest.mark.skipif(not typecheck.enabled(), reason="JAXAPIC_TYPECHECK=0: the hook is off")

N, D = 7, 2


def test_hook_instruments_the_package():
    """Every jaxapic module is loaded through jaxtyping's import hook, so its functions are wrapped."""
    assert type(jaxapic.kernels.__loader__).__module__ == "jaxtyping._import_hook"
    assert hasattr(jaxapic.kernels.stencil, "__wrapped__")
    assert hasattr(matmul, "__wrapped__")


def test_particles_in_the_wrong_layout_are_rejected():
    """The public `Particles` constructor checks the shapes of its fields against each other: a
    field in the component-major layout of `to_rows`, or positions transposed, is refused."""
    rng = np.random.default_rng(0)
    x, v = jnp.asarray(rng.uniform(size=(N, D))), jnp.zeros((N, D))
    mass, eye = jnp.ones(N), jnp.broadcast_to(jnp.eye(D), (N, D, D))
    jaxapic.Particles(x, v, mass, mass, eye, eye, mass)  # the right shapes pass
    with pytest.raises(TypeCheckError, match="parameter 'C'"):
        jaxapic.Particles(x, v, mass, mass, jnp.moveaxis(eye, 0, -1), eye, mass)  # C (d, d, n)
    with pytest.raises(TypeCheckError, match="parameter 'mass'"):
        jaxapic.Particles(x.T, v.T, mass, mass, eye, eye, mass)  # x, v (d, n): n, d swapped


def test_inconsistent_dimensions_are_rejected_at_trace_time():
    """A dimension name has one size per call, also under jit (checked once, on the tracers):
    `matmul` of a (2, 2, n) by a (3, 3, n) batch would silently use B's first two rows."""
    A, B = jnp.ones((2, 2, N)), jnp.ones((3, 3, N))
    assert matmul(A, A).shape == (2, 2, N)
    with pytest.raises(TypeCheckError, match="parameter 'B'"):
        matmul(A, B)
    with pytest.raises(TypeCheckError, match="parameter 'B'"):
        jax.jit(matmul)(A, B)
