"""pooling.max_pool: lax's max pool forward bit for bit, and its gradient routed as
select_and_scatter routes it (the first maximum of each window), to float32 round-off."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distinajax.models.pooling import max_pool


def _both(x, window, strides, pads, g):
    def ref(x):
        return nn.max_pool(x, window, strides=strides, padding=pads)

    def mine(x):
        return max_pool(x, window, strides, pads)

    out = []
    for f in (ref, mine):
        y, vjp = jax.vjp(f, x)
        out.append((y, vjp(g)[0]))
    return out


@pytest.mark.parametrize("window,strides,pads", [
    ((3, 3), (2, 2), ((1, 1), (1, 1))),  # ResNet's stem pool
    ((2, 2), (2, 2), ((0, 0), (0, 0))),
    ((3, 3), (1, 1), ((1, 1), (1, 1))),
    ((3, 2), (2, 1), ((1, 0), (0, 1))),
])
@pytest.mark.parametrize("size", [(9, 12), (10, 7)])
def test_forward_equal_gradient_routed_as_lax(window, strides, pads, size):
    rng = np.random.default_rng(0)
    # ReLU'd input: many tied zeros, where the first maximum must take the gradient.
    x = jnp.asarray(np.maximum(rng.normal(size=(2, *size, 3)), 0), jnp.float32)
    y_shape = nn.max_pool(x, window, strides=strides, padding=pads).shape
    g = jnp.asarray(rng.normal(size=y_shape), jnp.float32)
    (y_ref, d_ref), (y, d) = jax.jit(lambda x, g: _both(x, window, strides, pads, g))(x, g)
    np.testing.assert_array_equal(y, y_ref)
    np.testing.assert_array_equal(d != 0, d_ref != 0)  # the same inputs receive gradient
    np.testing.assert_allclose(d, d_ref, rtol=1e-6, atol=1e-6)


def test_ties_go_to_the_first_maximum():
    """A constant window: the whole gradient to its top-left element, as PyTorch's
    MaxPool2d and lax's select_and_scatter give it."""
    x = jnp.ones((1, 4, 4, 1))
    g = jnp.arange(1.0, 5.0).reshape(1, 2, 2, 1)
    (_, d_ref), (_, d) = _both(x, (2, 2), (2, 2), ((0, 0), (0, 0)), g)
    np.testing.assert_array_equal(d, d_ref)
    assert float(d[0, 0, 0, 0]) == 1.0 and float(d[0, 1, 1, 0]) == 0.0


def test_bfloat16_and_errors():
    x = jnp.asarray(np.random.default_rng(1).normal(size=(1, 8, 8, 4)), jnp.bfloat16)
    g = jnp.ones((1, 4, 4, 4), jnp.bfloat16)
    (y_ref, d_ref), (y, d) = _both(x, (3, 3), (2, 2), ((1, 1), (1, 1)), g)
    assert y.dtype == d.dtype == jnp.bfloat16
    np.testing.assert_array_equal(y, y_ref)
    np.testing.assert_array_equal(d, d_ref)  # sums of at most a few ones: exact in bf16
    with pytest.raises(ValueError, match="2-D over NHWC"):
        max_pool(x[0], (3, 3), (2, 2), ((1, 1), (1, 1)))
