"""models/winograd.py: the "wino" form (Winograd F(2x2, 3x3)) of a 3x3 stride-1 convolution's
forward, input gradient and weight gradient against lax's, in float32 and bfloat16, alone
and as a plan of conv_impl's planned convolution."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from distinajax.models import conv_impl, conv_tuner, winograd

DIMS = conv_impl.DIMS


def _case(seed, b, h, w, cin, cout, dtype=jnp.float32):
    r = np.random.default_rng(seed)
    x = jnp.asarray(r.normal(size=(b, h, w, cin)), dtype)
    k = jnp.asarray(r.normal(size=(3, 3, cin, cout)) / np.sqrt(9 * cin), dtype)
    return x, k


def _lax_passes(x, k, pads, gy=None):
    """(y, dx, dw) of lax's convolution in float32 at the highest precision."""
    x, k = x.astype(jnp.float32), k.astype(jnp.float32)
    y, vjp = jax.vjp(lambda a, b: lax.conv_general_dilated(
        a, b, (1, 1), pads, dimension_numbers=DIMS, precision="highest"), x, k)
    if gy is None:
        gy = jnp.asarray(np.random.default_rng(3).normal(size=y.shape), jnp.float32)
    return (y, *vjp(gy.astype(jnp.float32))), gy


def _rel(a, b) -> float:
    """Largest error relative to b's largest value."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("b,h,w,pads", [
    (2, 12, 16, ((1, 1), (1, 1))),  # even: whole tiles
    (1, 11, 9, ((1, 1), (1, 1))),  # odd: the last tile row and column half outside
    (2, 13, 10, ((0, 0), (0, 0))),  # VALID
    (1, 13, 10, ((-1, 1), (1, -1))),  # negative padding crops, as in lax
    (1, 7, 6, ((2, 0), (0, 2))),  # asymmetric
])
@pytest.mark.parametrize("batched", [True, False], ids=["batched", "planes"])
def test_every_pass_equals_lax_in_float32(b, h, w, pads, batched, monkeypatch):
    """Both ways of running the 16 products (one batched product, float32's; 16 separate
    ones, bfloat16's) give lax's numbers."""
    monkeypatch.setattr(winograd, "batched", lambda dtype: batched)
    x, k = _case(b * 100 + h, b, h, w, 5, 7)
    (y, dx, dw), gy = _lax_passes(x, k, pads)
    assert _rel(winograd.forward(x, k, pads), y) < 2e-6
    assert _rel(winograd.input_grad(gy, k, x.shape, pads), dx) < 2e-6
    assert _rel(winograd.weight_grad(x, gy, pads), dw) < 2e-6


def test_bfloat16_error_is_near_the_direct_convolutions():
    """bfloat16 operands: the transforms run in float32 and round transformed tiles to
    bfloat16, so the error against float32 is larger than lax's bfloat16 convolution's, but
    of its size: measured 1.0-1.7x over three seeds and two shapes (largest error relative to
    the largest value, each pass); the bound here is 2.5x, and 1e-2 absolute."""
    pads = ((1, 1), (1, 1))
    for seed in range(2):
        x, k = _case(seed, 1, 20, 24, 64, 64)
        (y, dx, dw), gy = _lax_passes(x, k, pads)
        xb, kb, gb = x.astype(jnp.bfloat16), k.astype(jnp.bfloat16), gy.astype(jnp.bfloat16)
        args = ((1, 1), pads, (1, 1))
        for form, (got, direct), want in (
                ("fwd", [conv_impl.forward_form(f, xb, kb, *args) for f in ("wino", "xla")], y),
                ("dx", [conv_impl.input_grad_form(f, xb, kb, gb, *args)
                        for f in ("wino", "xla")], dx),
                ("dw", [conv_impl.weight_grad_form(f, xb, kb, gb, *args)
                        for f in ("wino", "xla")], dw)):
            assert got.dtype == jnp.bfloat16
            assert _rel(got, want) < min(2.5 * _rel(direct, want), 1e-2), form


def test_a_wino_plan_trains_and_infers_as_lax():
    """Plan("wino", "wino", "wino", infer="wino") through the planned convolution (the
    custom VJP a model runs): value and both gradients equal lax's to float32 round-off."""
    x, k = _case(5, 2, 11, 14, 6, 4)
    plan = conv_impl.Plan("wino", "wino", "wino", "wino")
    conv = functools.partial(conv_impl.conv_general_dilated_planned, window_strides=(1, 1),
                             padding="SAME", dimension_numbers=DIMS, planner=lambda g: plan)
    (y, dx, dw), gy = _lax_passes(x, k, ((1, 1), (1, 1)))
    loss = lambda a, b: jnp.sum(conv(a, b) * gy)  # noqa: E731
    got_y = jax.jit(conv)(x, k)
    got_dx, got_dw = jax.jit(jax.grad(loss, (0, 1)))(x, k)
    for got, want in ((got_y, y), (got_dx, dx), (got_dw, dw)):
        assert _rel(got, want) < 2e-6


@pytest.mark.parametrize("kernel,strides,dilation", [((3, 3), (2, 2), (1, 1)),
                                                     ((1, 1), (1, 1), (1, 1)),
                                                     ((3, 3), (1, 1), (2, 2))])
def test_wino_is_refused_where_it_does_not_apply(kernel, strides, dilation):
    assert not winograd.applies(kernel, strides, dilation)
    x = jnp.zeros((1, 8, 8, 4))
    k = jnp.zeros((*kernel, 4, 4))
    with pytest.raises(ValueError, match="wino"):
        conv_impl.conv_general_dilated_planned(
            x, k, strides, "SAME", rhs_dilation=dilation, dimension_numbers=DIMS,
            planner=lambda g: conv_impl.Plan("xla", "xla", "wino"))
    geo = conv_impl.Geometry(1, (8, 8), kernel, 4, 4, strides, "float32")
    if dilation == (1, 1):  # the tuner's geometries carry no dilation (the model has none)
        assert all("wino" not in forms for forms in conv_tuner.candidates(geo).values())
    assert winograd.applies((3, 3), (1, 1))
    three = geo._replace(kernel_hw=(3, 3), strides=(1, 1))
    assert all("wino" in forms for forms in conv_tuner.candidates(three).values())
