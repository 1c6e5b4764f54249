"""A small optimiser for the inverse problems (jax.numpy only; no optax)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def adam(value_and_grad: Callable, theta, lr: float, steps: int, callback: Callable | None = None,
         b1: float = 0.9, b2: float = 0.999, eps: float = 1e-12):
    """Minimise with Adam (Kingma & Ba 2015) from `theta` (any pytree of arrays).

    ``value_and_grad(theta) -> (value, gradient)``; ``callback(i, theta, value)`` is called before
    each update (i from 0) and returns True to stop. Returns the last theta.
    """
    m = jax.tree.map(jnp.zeros_like, theta)
    v = jax.tree.map(jnp.zeros_like, theta)
    for i in range(1, steps + 1):
        value, g = value_and_grad(theta)
        if callback is not None and callback(i - 1, theta, value):
            break
        m = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, m, g)
        v = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g**2, v, g)
        c1, c2 = 1 - b1**i, 1 - b2**i  # bias corrections
        theta = jax.tree.map(lambda t, m, v, c1=c1, c2=c2: t - lr * (m / c1) / (jnp.sqrt(v / c2) + eps),
                             theta, m, v)
    return theta
