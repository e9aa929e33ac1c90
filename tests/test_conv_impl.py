"""models/conv_impl.py: the matmul-weight-gradient `conv_general_dilated` against lax's, alone
and as nn.Conv's `conv_general_dilated`; `model.conv_impl` reaching every convolution."""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from distinajax.models import conv_impl, conv_tuner, layers
from distinajax.models.conv_impl import conv_general_dilated_matmul_wgrad

DIMS = ("NHWC", "HWIO", "NHWC")
matmul_always = functools.partial(conv_general_dilated_matmul_wgrad, wgrad="matmul")

# (kernel, stride, padding, cin, cout): every combination DistinaNet uses (stem 7x7/2 on RGB,
# 3x3/1 and 3x3/2 in blocks, FPN P6/P7 and heads, 1x1/1 laterals and bottlenecks, 1x1/2
# downsamples, CBAM's 7x7/1 on 2 channels), with channel counts on both sides of the im2col
# threshold.
MODEL_CASES = [
    (7, 2, 3, 3, 8),
    (3, 1, 1, 20, 12),
    (3, 2, 1, 20, 12),
    (3, 1, 1, 4, 6),
    (3, 2, 1, 4, 6),
    (1, 1, 0, 20, 12),
    (1, 2, 0, 20, 12),
    (7, 1, 3, 2, 1),
    (3, 2, 1, 128, 8),  # wide enough for wgrad="auto" to take the matmul path
]
SIZES = [(12, 16), (11, 9)]  # even and odd


def _ref(x, w, stride, pads, dilation=(1, 1)):
    return lax.conv_general_dilated(x, w, (stride, stride) if isinstance(stride, int) else stride,
                                    pads, rhs_dilation=dilation, dimension_numbers=DIMS)


def _data(seed, b, h, w, k, cin, cout, kw=None):
    r = np.random.default_rng(seed)
    x = jnp.asarray(r.normal(size=(b, h, w, cin)), jnp.float32)
    wt = jnp.asarray(r.normal(size=(k, kw or k, cin, cout)) / np.sqrt(k * k * cin), jnp.float32)
    return x, wt


def _close(a, b, rel=2e-5):
    """Equal to float32 round-off, relative to b's largest value."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    scale = max(float(np.max(np.abs(b))), 1e-30)
    np.testing.assert_allclose(a, b, rtol=rel, atol=rel * scale)


def _grads(fn, x, w, probe):
    """(forward, dL/dx, dL/dw) of L = sum(fn(x, w) * probe), jitted."""
    loss = lambda x, w: jnp.sum(fn(x, w).astype(jnp.float32) * probe)  # noqa: E731
    return jax.jit(lambda x, w: (fn(x, w), *jax.grad(loss, (0, 1))(x, w)))(x, w)


@pytest.mark.parametrize("wgrad", ["matmul", "auto"])
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("case", MODEL_CASES, ids=lambda c: "k{}s{}p{}c{}-{}".format(*c))
def test_forward_and_gradients_match_lax(case, size, wgrad):
    k, s, p, cin, cout = case
    x, w = _data(k * 100 + s * 10 + cin + size[1], 2, *size, k, cin, cout)
    pads = ((p, p), (p, p))
    y_ref = _ref(x, w, s, pads)
    probe = jnp.asarray(np.random.default_rng(1).normal(size=y_ref.shape), jnp.float32)
    fast = _grads(lambda x, w: conv_general_dilated_matmul_wgrad(
        x, w, (s, s), pads, dimension_numbers=DIMS, wgrad=wgrad), x, w, probe)
    ref = _grads(lambda x, w: _ref(x, w, s, pads), x, w, probe)
    np.testing.assert_array_equal(fast[0], ref[0])  # the forward is lax's own
    for got, want in zip(fast, ref, strict=True):
        assert got.dtype == want.dtype
        _close(got, want)


@pytest.mark.parametrize(
    "kernel,strides,padding,dilation",
    [
        ((3, 3), (1, 1), "SAME", (2, 2)),
        ((3, 3), (2, 2), ((2, 2), (2, 2)), (2, 2)),
        ((3, 5), (2, 1), ((1, 0), (2, 3)), (1, 1)),  # non-square, asymmetric
        ((3, 3), (2, 2), "SAME", (1, 1)),  # XLA SAME on even input pads bottom/right
        ((3, 3), (1, 1), "VALID", (1, 1)),
        ((3, 3), (1, 1), ((-1, 1), (1, -1)), (1, 1)),  # negative padding crops
    ],
)
def test_other_geometries(kernel, strides, padding, dilation):
    for cin in (3, 20):  # im2col and per-tap weight gradients
        x, w = _data(7 + cin, 2, 13, 10, kernel[0], cin, 5, kw=kernel[1])
        pads = conv_impl.normalize_padding(padding, x.shape[1:3], kernel, strides, dilation)
        y_ref = _ref(x, w, strides, pads, dilation)
        probe = jnp.asarray(np.random.default_rng(2).normal(size=y_ref.shape), jnp.float32)
        fast = _grads(lambda x, w: matmul_always(x, w, strides, padding, rhs_dilation=dilation,
                                                 dimension_numbers=DIMS), x, w, probe)
        ref = _grads(lambda x, w, pads=pads: _ref(x, w, strides, pads, dilation), x, w, probe)
        for got, want in zip(fast, ref, strict=True):
            _close(got, want)


def test_bfloat16_operands():
    """bf16 operands (what nn.Conv's promote_dtype passes in a bfloat16 model): the forward
    and input gradient are lax's bit for bit, the weight gradient (float32 accumulation,
    returned in the kernel's bf16) within bf16 rounding of float32's."""
    for k, s, p, cin, cout in [(3, 2, 1, 20, 12), (3, 1, 1, 4, 6), (1, 2, 0, 20, 12)]:
        x, w = _data(3, 2, 11, 12, k, cin, cout)
        pads = ((p, p), (p, p))
        probe = jnp.asarray(np.random.default_rng(4).normal(size=_ref(x, w, s, pads).shape),
                            jnp.float32)
        xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
        fast = _grads(lambda x, w, s=s, pads=pads: matmul_always(
            x, w, (s, s), pads, dimension_numbers=DIMS), xb, wb, probe)
        xla = _grads(lambda x, w, s=s, pads=pads: _ref(x, w, s, pads), xb, wb, probe)
        f32 = _grads(lambda x, w, s=s, pads=pads: _ref(x, w, s, pads), x, w, probe)
        assert all(g.dtype == jnp.bfloat16 for g in fast)
        np.testing.assert_array_equal(fast[0], xla[0])
        np.testing.assert_array_equal(fast[1], xla[1])
        _close(fast[2], f32[2], rel=1e-2)  # bf16 has 8 mantissa bits: 2^-8 = 0.4 %
        # float32 outputs from bf16 operands (preferred_element_type), as lax
        y = matmul_always(xb, wb, (s, s), pads, dimension_numbers=DIMS,
                          preferred_element_type=jnp.float32)
        want = lax.conv_general_dilated(xb, wb, (s, s), pads, dimension_numbers=DIMS,
                                        preferred_element_type=jnp.float32)
        assert y.dtype == jnp.float32
        np.testing.assert_array_equal(y, want)


# Every form in every pass at least once (the passes are independent of each other).
# The last two also give the undifferentiated forward (Plan.infer) a form of its own.
PLANS = [conv_impl.Plan(*p) for p in (("im2col",) * 3, ("taps",) * 3,
                                      ("xla", "im2col", "taps", "im2col"),
                                      ("im2col", "taps", "im2col", "taps"))]


@pytest.mark.parametrize("case", MODEL_CASES, ids=lambda c: "k{}s{}p{}c{}-{}".format(*c))
def test_every_plan_matches_lax(case):
    """Each pass form (xla, im2col, taps for forward, input gradient and weight gradient)
    gives lax's forward and gradients to float32 round-off, on every
    geometry the model uses, even and odd sizes where the stride makes them differ."""
    k, s, p, cin, cout = case
    # 7x7: 49 taps per product form; two plans cover both forms of every pass (compile time).
    plans = PLANS if k < 7 else PLANS[:2]
    for size in SIZES if s > 1 and k < 7 else SIZES[:1]:
        x, w = _data(11, 2, *size, k, cin, cout)
        pads = ((p, p), (p, p))
        probe = jnp.asarray(np.random.default_rng(5).normal(size=_ref(x, w, s, pads).shape),
                            jnp.float32)
        def all_plans(x, w, s=s, pads=pads, probe=probe, plans=plans):  # one compile for all plans
            out = []
            for plan in (None, *plans):
                fn = (functools.partial(_ref, stride=s, pads=pads) if plan is None else
                      functools.partial(conv_impl.conv_general_dilated_planned,
                                        window_strides=(s, s), padding=pads,
                                        dimension_numbers=DIMS,
                                        planner=lambda g, plan=plan: plan))
                loss = lambda x, w, fn=fn: jnp.sum(fn(x, w) * probe)  # noqa: E731
                out.append((fn(x, w), *jax.grad(loss, (0, 1))(x, w)))
            return out

        ref, *got = jax.jit(all_plans)(x, w)
        for g in got:
            for a, b in zip(g, ref, strict=True):
                _close(a, b)


def test_matmul_and_auto_plans():
    """matmul runs every pass as products; auto (the measured rule) names valid forms for
    every geometry of the model; a plan with an unknown form is refused."""
    geo = conv_impl.Geometry(1, (40, 128), (3, 3), 256, 256, (1, 1), "float32")
    assert "xla" not in conv_impl.matmul_plan(geo)
    assert "xla" not in conv_impl.matmul_plan(geo._replace(kernel_hw=(7, 7), cin=3))
    for k, s, _, cin, cout in MODEL_CASES:
        for hw, b in (((80, 256), 1), ((20, 64), 8), ((3, 8), 1)):
            plan = conv_impl.measured_plan(
                conv_impl.Geometry(b, hw, (k, k), cin, cout, (s, s), "float32"))
            fwd, dx, dw, primal = plan.passes
            assert {fwd, dx, primal} <= set(conv_impl.PASS_FORMS)
            assert dw in conv_impl.DW_FORMS and (dw != "s2d" or s > 1)
    bad = functools.partial(conv_impl.conv_general_dilated_planned,
                            planner=lambda g: conv_impl.Plan("xla", "fft", "xla"))
    x, w = _data(1, 1, 6, 6, 3, 2, 2)
    with pytest.raises(ValueError, match="fft"):
        bad(x, w, (1, 1), "SAME", dimension_numbers=DIMS)


@pytest.mark.parametrize("case", [(7, 2, (3, 3), 3, 8), (3, 2, (1, 1), 4, 6),
                                  (1, 2, (0, 0), 20, 12), (5, 3, (2, 2), 3, 4),
                                  (4, 2, (1, 2), 3, 5)],
                         ids=lambda c: "k{}s{}p{}c{}-{}".format(*c))
def test_s2d_weight_gradient_matches_lax(case):
    """dw="s2d" (lax's weight gradient at stride 1 after space-to-depth) equals lax's
    strided weight gradient to float32 round-off: stride 2 and 3, kernels that the stride
    divides and that it does not, even and odd sizes, asymmetric padding."""
    k, s, (lo, hi), cin, cout = case
    plan = conv_impl.Plan("xla", "xla", "s2d")
    for size in ((17, 22), (16, 16)):
        x, w = _data(7, 2, *size, k, cin, cout)
        pads = ((lo, hi), (hi, lo))
        probe = jnp.asarray(np.random.default_rng(3).normal(size=_ref(x, w, s, pads).shape),
                            jnp.float32)
        fn = functools.partial(conv_impl.conv_general_dilated_planned, window_strides=(s, s),
                               padding=pads, dimension_numbers=DIMS, planner=lambda g: plan)
        got = _grads(fn, x, w, probe)
        want = _grads(lambda x, w, pads=pads: _ref(x, w, s, pads), x, w, probe)
        for a, b in zip(got, want, strict=True):
            _close(a, b)
    x, w = _data(7, 1, 8, 8, 3, 3, 4)
    for strides, dil in (((1, 1), None), ((2, 2), (2, 2))):
        bad = functools.partial(conv_impl.conv_general_dilated_planned, planner=lambda g: plan)
        with pytest.raises(ValueError, match="s2d"):
            bad(x, w, strides, "SAME", rhs_dilation=dil, dimension_numbers=DIMS)


@pytest.mark.parametrize("case", [(3, ((1, 1), (1, 1)), 1, 8, 9), (5, ((2, 1), (0, 3)), 1, 5, 4),
                                  (3, ((2, 2), (2, 2)), 2, 4, 3), (3, ((-1, 1), (1, 0)), 1, 3, 2)],
                         ids=["3x3", "5x5-asym", "dilated", "negative-pad"])
def test_gcol_weight_gradient_matches_lax(case):
    """dw="gcol" (one product of the padded input with the k*k shifts of the output
    gradient) equals lax's weight gradient to float32 round-off: 3x3 and 5x5, asymmetric
    and negative padding, kernel dilation, even and odd sizes; stride 2 is refused."""
    k, pads, dil, cin, cout = case
    plan = conv_impl.Plan("xla", "xla", "gcol")
    fn = functools.partial(conv_impl.conv_general_dilated_planned, window_strides=(1, 1),
                           padding=pads, rhs_dilation=(dil, dil), dimension_numbers=DIMS,
                           planner=lambda g: plan)

    def ref(x, w):
        return lax.conv_general_dilated(x, w, (1, 1), pads, rhs_dilation=(dil, dil),
                                        dimension_numbers=DIMS)

    for size in ((17, 22), (16, 16)):
        x, w = _data(9, 2, *size, k, cin, cout)
        probe = jnp.asarray(np.random.default_rng(4).normal(size=ref(x, w).shape),
                            jnp.float32)
        for a, b in zip(_grads(fn, x, w, probe), _grads(ref, x, w, probe), strict=True):
            _close(a, b)
    with pytest.raises(ValueError, match="gcol"):
        functools.partial(conv_impl.conv_general_dilated_planned, planner=lambda g: plan)(
            x, w, (2, 2), "SAME", dimension_numbers=DIMS)


@pytest.mark.parametrize("case", [(3, 1, ((1, 1), (1, 1)), 1, 8, 9),
                                  (3, 2, ((1, 1), (1, 1)), 1, 5, 4),
                                  (3, 1, ((2, 2), (2, 2)), 2, 4, 3),
                                  (1, 2, ((0, 0), (0, 0)), 1, 6, 5),
                                  (5, 3, ((2, 1), (0, 3)), 1, 3, 2)],
                         ids=["3x3", "stride2", "dilated", "1x1-stride2", "5x5-stride3-asym"])
def test_ctaps_weight_gradient_matches_lax(case):
    """dw="ctaps" (the taps of a channel-major copy of the input) equals lax's weight
    gradient to float32 round-off: strides 1-3, kernel dilation, 1x1 to 5x5, asymmetric
    padding, batch 2, even and odd sizes; and within bfloat16 rounding from bf16 operands."""
    k, s, pads, dil, cin, cout = case
    plan = conv_impl.Plan("xla", "xla", "ctaps")
    fn = functools.partial(conv_impl.conv_general_dilated_planned, window_strides=(s, s),
                           padding=pads, rhs_dilation=(dil, dil), dimension_numbers=DIMS,
                           planner=lambda g: plan)

    def ref(x, w):
        return lax.conv_general_dilated(x, w, (s, s), pads, rhs_dilation=(dil, dil),
                                        dimension_numbers=DIMS)

    for size in ((17, 22), (16, 16)):
        x, w = _data(13, 2, *size, k, cin, cout)
        probe = jnp.asarray(np.random.default_rng(6).normal(size=ref(x, w).shape),
                            jnp.float32)
        got, want = _grads(fn, x, w, probe), _grads(ref, x, w, probe)
        for a, b in zip(got, want, strict=True):
            _close(a, b)
    bf = _grads(fn, x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), probe)
    assert bf[2].dtype == jnp.bfloat16
    _close(bf[2], want[2], rel=1e-2)


def test_measured_rule():
    """auto's CPU rule on the cases it was measured on (docs/performance.md)."""
    G, P = conv_impl.Geometry, conv_impl.Plan
    # every 1x1: one product per pass
    assert conv_impl.measured_plan(G(1, (80, 256), (1, 1), 64, 256, (1, 1), "float32")) == \
        P("im2col", "im2col", "im2col")
    # the stem on RGB: lax's forward; its weight gradient at stride 1 after space-to-depth
    # (21.8 against 92-135 ms in any other form, on XLA's own kernels)
    assert conv_impl.measured_plan(G(1, (320, 1024), (7, 7), 3, 64, (2, 2), "float32")) == \
        P("xla", "xla", "s2d")
    # CBAM's 2-channel 7x7 at stride 1: lax's throughout
    assert conv_impl.measured_plan(G(1, (40, 128), (7, 7), 2, 1, (1, 1), "float32")) == \
        conv_impl.XLA_PLAN
    # the P3 head conv: lax's forward and input gradient, per-tap weight gradient; lax's
    # forward in inference too (no Plan.infer: measured faster in the whole model)
    p3 = conv_impl.measured_plan(G(1, (40, 128), (3, 3), 256, 256, (1, 1), "float32"))
    assert p3 == P("xla", "xla", "taps") and p3.primal == "xla"
    # the heads' output layers at P3 (256 -> 9 / 36): one product over dy's shifts; 72
    # output channels keep the per-tap products
    for cout, dw in ((9, "gcol"), (36, "gcol"), (72, "taps")):
        assert conv_impl.measured_plan(G(1, (40, 128), (3, 3), 256, cout, (1, 1),
                                         "float32")) == P("xla", "xla", dw)
    # a map smaller than the kernel (P7 at 160x512): no lax forward or input gradient
    assert conv_impl.measured_plan(G(8, (2, 4), (3, 3), 256, 256, (1, 1), "float32")) == \
        P("taps", "taps", "im2col")
    # bfloat16: the training forward in inference too
    assert conv_impl.measured_plan(
        G(1, (40, 128), (3, 3), 256, 256, (1, 1), "bfloat16")).primal == "xla"
    # layer1 at batch 8: lax's forward and input gradient, per-tap weight gradient
    assert conv_impl.measured_plan(G(8, (80, 256), (3, 3), 64, 64, (1, 1), "float32")) == \
        P("xla", "xla", "taps")


def test_inference_forward_is_the_primal():
    """Plan.infer runs when nothing differentiates the convolution, Plan.fwd under grad:
    with fwd=xla, infer=im2col and product gradients, only the differentiated program holds
    lax's convolution."""
    x, w = _data(3, 1, 8, 8, 3, 32, 16)
    fn = functools.partial(conv_impl.conv_general_dilated_planned, window_strides=(1, 1),
                           padding="SAME", dimension_numbers=DIMS,
                           planner=lambda g: conv_impl.Plan("xla", "im2col", "taps", "im2col"))
    primal = str(jax.make_jaxpr(fn)(x, w))
    trained = str(jax.make_jaxpr(jax.grad(lambda x, w: jnp.sum(fn(x, w) ** 2), (0, 1)))(x, w))
    assert "conv_general_dilated" not in primal
    assert "conv_general_dilated" in trained
    _close(fn(x, w), _ref(x, w, 1, ((1, 1), (1, 1))))


def test_auto_rule():
    assert conv_impl.use_matmul_wgrad((1, 1), 3, 8)  # every 1x1
    assert conv_impl.use_matmul_wgrad((3, 3), 256, 9)  # head outputs
    assert conv_impl.use_matmul_wgrad((3, 3), 64, 128)
    assert not conv_impl.use_matmul_wgrad((7, 7), 3, 64)  # stem
    assert not conv_impl.use_matmul_wgrad((3, 3), 64, 64)  # layer1
    assert not conv_impl.use_matmul_wgrad((3, 3), 256, 256, "xla")
    assert conv_impl.use_matmul_wgrad((7, 7), 3, 64, "matmul")
    with pytest.raises(ValueError, match="wgrad"):
        conv_impl.use_matmul_wgrad((3, 3), 8, 8, "fast")


def test_jit_vmap_precision():
    x, w = _data(5, 2, 8, 8, 3, 4, 4)
    pads = ((1, 1), (1, 1))
    f = jax.jit(jax.grad(lambda w: jnp.sum(matmul_always(
        x, w, (1, 1), pads, dimension_numbers=DIMS, precision=lax.Precision.HIGHEST) ** 2)))
    g_ref = jax.grad(lambda w: jnp.sum(_ref(x, w, 1, pads) ** 2))(w)
    _close(f(w), g_ref)
    # vmap over an outer axis (a stack of kernels)
    ws = jnp.stack([w, 2 * w])
    gv = jax.vmap(jax.grad(lambda w: jnp.sum(
        matmul_always(x, w, (1, 1), pads, dimension_numbers=DIMS) ** 2)))(ws)
    _close(gv[1], 2 * g_ref)  # the gradient is linear in w


@pytest.mark.parametrize("kwargs,match", [
    (dict(feature_group_count=2), "grouped"),
    (dict(batch_group_count=2), "grouped"),
    (dict(lhs_dilation=(2, 2)), "input dilation"),
    (dict(dimension_numbers=None), "dimension_numbers"),  # lax's default NCHW
    (dict(dimension_numbers=("NCHW", "OIHW", "NCHW")), "dimension_numbers"),
])
def test_unsupported_arguments_raise(kwargs, match):
    x, w = _data(5, 2, 8, 8, 3, 4, 4)
    kw = {"dimension_numbers": DIMS, **kwargs}
    with pytest.raises(ValueError, match=match) as err:
        conv_general_dilated_matmul_wgrad(x, w, (1, 1), ((1, 1), (1, 1)), **kw)
    assert "conv_impl='xla'" in str(err.value)  # says what to do


def test_unsupported_through_nn_conv_and_channels():
    x = jnp.zeros((1, 8, 8, 4))
    grouped = nn.Conv(4, (3, 3), feature_group_count=2,
                      conv_general_dilated=conv_general_dilated_matmul_wgrad)
    with pytest.raises(ValueError, match="grouped"):
        grouped.init(jax.random.key(0), x)
    one_d = nn.Conv(4, (3,), conv_general_dilated=conv_general_dilated_matmul_wgrad)
    with pytest.raises(ValueError, match="2-D only"):
        one_d.init(jax.random.key(0), x[0])
    with pytest.raises(ValueError, match="channels"):
        conv_general_dilated_matmul_wgrad(x, jnp.zeros((3, 3, 5, 4)), (1, 1), "SAME",
                                          dimension_numbers=DIMS)


CONV_KW = [
    dict(features=8, kernel_size=(3, 3), strides=(2, 2), padding=((1, 1), (1, 1))),
    dict(features=8, kernel_size=(1, 1), use_bias=False, padding=((0, 0), (0, 0))),
    dict(features=4, kernel_size=(7, 7), strides=(2, 2), padding=((3, 3), (3, 3)),
         kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
         bias_init=nn.initializers.constant(-4.6)),
    dict(features=6, kernel_size=(3, 3), padding="SAME", kernel_dilation=(2, 2)),
    dict(features=6, kernel_size=(3, 3), strides=2, padding=1),  # int stride and padding
]


@pytest.mark.parametrize("kw", CONV_KW, ids=range(len(CONV_KW)))
def test_nn_conv_field_same_params_output_gradients(kw):
    """nn.Conv(conv_general_dilated=matmul_wgrad): nn.Conv's parameters from the same rng,
    its output bit for bit, its gradients to float32 round-off."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 10, 13, 3)), jnp.float32)
    ref_mod, fast_mod = nn.Conv(**kw), nn.Conv(**kw, conv_general_dilated=matmul_always)
    key = jax.random.key(3)
    p_ref, p_fast = ref_mod.init(key, x), fast_mod.init(key, x)
    assert jax.tree.structure(p_ref) == jax.tree.structure(p_fast)
    for a, b in zip(jax.tree.leaves(p_ref), jax.tree.leaves(p_fast), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    p = jax.tree.map(lambda a: a + 0.1, p_ref)  # non-zero biases
    y_ref, vjp_ref = jax.vjp(lambda p: ref_mod.apply(p, x), p)
    y_fast, vjp_fast = jax.vjp(lambda p: fast_mod.apply(p, x), p)
    np.testing.assert_array_equal(y_fast, y_ref)
    ct = jnp.asarray(np.random.default_rng(1).normal(size=y_ref.shape), jnp.float32)
    for a, b in zip(jax.tree.leaves(vjp_fast(ct)), jax.tree.leaves(vjp_ref(ct)), strict=True):
        _close(a, b)


def test_nn_conv_bfloat16_model():
    """dtype=bfloat16: nn.Conv casts the float32 kernel to bf16 before the convolution, so
    its gradient is the bf16 weight gradient cast back: float32, within bf16 rounding of the
    float32 model's and of XLA's own bf16 gradient (measured 3.2-3.7e-3 of the largest value
    from float32's, as XLA's; the former in-VJP cast gave 2.0-2.9e-3)."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 12, 12, 24)), jnp.float32)
    kw = dict(features=16, kernel_size=(3, 3), padding=((1, 1), (1, 1)), dtype=jnp.bfloat16)
    params = nn.Conv(**kw).init(jax.random.key(0), x)

    def grads(mod):
        return jax.grad(lambda p: jnp.sum(jnp.sin(mod.apply(p, x).astype(jnp.float32))))(params)

    g_fast = grads(nn.Conv(**kw, conv_general_dilated=matmul_always))
    g_xla = grads(nn.Conv(**kw))
    g_f32 = grads(nn.Conv(**{**kw, "dtype": jnp.float32}))
    assert nn.Conv(**kw, conv_general_dilated=matmul_always).apply(params, x).dtype == \
        jnp.bfloat16
    assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(g_fast))
    fast, xla, f32 = (g["params"] for g in (g_fast, g_xla, g_f32))
    np.testing.assert_array_equal(fast["bias"], xla["bias"])  # the same bf16 forward
    _close(fast["kernel"], xla["kernel"], rel=1e-2)
    _close(fast["kernel"], f32["kernel"], rel=1e-2)


def test_conv_builds_nn_conv_with_the_named_callable():
    from distinajax.models.layers import conv

    for name, fn in conv_impl.CONV_GENERAL_DILATED.items():
        mod = conv(4, 3, conv_impl=name)
        assert type(mod) is layers.Conv and mod.conv_general_dilated is fn
        assert mod.conv_levels is None  # a list of inputs runs one by one
    assert conv(4, 3).conv_general_dilated is lax.conv_general_dilated  # default: xla
    auto = conv(4, 3, conv_impl="auto")  # the suite runs on CPU
    assert auto.conv_general_dilated is conv_tuner.conv_general_dilated_tuned
    assert auto.conv_levels is conv_tuner.conv_levels_tuned
    assert conv(4, 3, conv_impl="rule").conv_general_dilated \
        is conv_impl.conv_general_dilated_measured
    with pytest.raises(ValueError, match="conv_impl='cudnn'; valid"):
        conv(4, 3, conv_impl="cudnn")


def _conv_callables(model, x) -> dict[str, object]:
    """Module path -> conv_general_dilated of every nn.Conv the model runs (init, traced)."""
    seen: dict[str, object] = {}

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, nn.Conv):
            seen["/".join(context.module.path)] = context.module.conv_general_dilated
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        shapes = jax.eval_shape(lambda k: model.init(k, x, train=False), jax.random.key(0))
    kernels = {"/".join(str(k.key) for k in path[:-1])
               for path, leaf in jax.tree_util.tree_leaves_with_path(shapes["params"])
               if path[-1].key == "kernel" and leaf.ndim == 4}
    assert set(seen) == kernels  # every conv parameter belongs to an intercepted nn.Conv
    return seen


@pytest.mark.parametrize("head", ["cbam", "bottleneck", "dynamicbranching"])
def test_model_conv_impl_reaches_every_conv(head):
    """model.conv_impl is an explicit field down the tree: every nn.Conv of the backbone,
    FPN and all heads runs the configured callable ("auto" resolved by DistinaNet)."""
    from distinajax.config import ModelConfig
    from distinajax.models import build_model

    cfg = ModelConfig(depth=18, norm="batch", distance_head=head, fpn_channels=8,
                      head_channels=8, head_convs=1, levels=(3, 7))
    x = jnp.zeros((1, 32, 64, 3))
    for impl, want in [("xla", lax.conv_general_dilated),
                       ("matmul_wgrad", conv_general_dilated_matmul_wgrad),
                       ("matmul", conv_impl.conv_general_dilated_matmul),
                       ("auto", conv_tuner.conv_general_dilated_tuned)]:
        seen = _conv_callables(build_model(dataclasses.replace(cfg, conv_impl=impl)), x)
        assert len(seen) > 25 and all(fn is want for fn in seen.values()), (impl, seen)
    assert "backbone/layer2_0/downsample_0" in seen and "distance/head/output" in seen


@pytest.mark.slow
def test_distinanet_matmul_wgrad_same_params_and_gradients(monkeypatch):
    """The whole model with conv_impl=matmul_wgrad, matmul and auto: the same parameters from
    the same rng and the same gradients as with xla, to round-off accumulated through the
    network."""
    from distinajax.config import ModelConfig
    from distinajax.models import build_model

    # Every conv kind of the model (stem, both block strides, downsamples, FPN laterals,
    # outputs and P6/P7, head trunks and outputs, CBAM's 7x7) at a small width and canvas.
    cfg = ModelConfig(depth=18, norm="batch", distance_head="cbam", fpn_channels=16,
                      head_channels=16, head_convs=1, levels=(3, 7))
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 32, 64, 3)), jnp.float32)
    fast_compile = {"xla_backend_optimization_level": 0}  # compile time is most of the test
    key = jax.random.key(0)

    def init(model):
        fn = jax.jit(lambda k: model.init(k, x, train=False))
        return fn.lower(key).compile(compiler_options=fast_compile)(key)

    model = build_model(cfg)
    variables = init(model)

    custom_vjps = {}  # the xla model's count: its only custom VJP is the stem's max pool

    def grads(model, expect_custom_vjp: bool):
        def loss(params):
            out, _ = model.apply({**variables, "params": params}, x, train=True,
                                 mutable=["batch_stats"])
            return sum(jnp.sum(jnp.sin(v)) for v in out.values())

        lowered = jax.jit(jax.grad(loss)).lower(variables["params"])
        n = str(jax.make_jaxpr(loss)(variables["params"])).count("custom_vjp_call")
        if not expect_custom_vjp:
            custom_vjps.setdefault("xla", n)
            assert n == custom_vjps["xla"] == 1  # pooling.max_pool alone
        else:
            assert n > custom_vjps["xla"]  # the convolutions' own
        return lowered.compile(compiler_options=fast_compile)(variables["params"])

    configured = build_model(dataclasses.replace(cfg, conv_impl="matmul_wgrad"))
    v_cfg = init(configured)
    assert jax.tree.structure(v_cfg) == jax.tree.structure(variables)
    for a, b in zip(jax.tree.leaves(v_cfg), jax.tree.leaves(variables), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)  # same init order, same rng -> same values
    g_ref = grads(model, False)
    g_cfg = grads(configured, True)  # wgrad "auto"
    # Every conv forced onto the matmul weight gradient.
    monkeypatch.setitem(conv_impl.CONV_GENERAL_DILATED, "matmul_wgrad", matmul_always)
    g_fast = grads(build_model(dataclasses.replace(cfg, conv_impl="matmul_wgrad")), True)
    for g in (g_cfg, g_fast):
        for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), strict=True):
            _close(b, a, rel=1e-4)  # round-off accumulated through the whole network
    # matmul and auto change the forward's round-off too. Train-mode BatchNorm over this
    # canvas's 1x2 and 1x1 maps divides a near-zero variance into it (x 1/sqrt(eps)), so the
    # comparison runs with frozen statistics, where float32 round-off stays round-off.
    frozen = dataclasses.replace(cfg, norm="frozen")
    model = build_model(frozen)
    g_ref = grads(model, False)
    for impl in ("matmul", "auto"):
        g = grads(build_model(dataclasses.replace(frozen, conv_impl=impl)), True)
        for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), strict=True):
            _close(b, a, rel=1e-4)
    # Inference: auto's primal (its training forward), the same outputs.
    ref = jax.jit(lambda v: build_model(cfg).apply(v, x, train=False))(variables)
    got = jax.jit(lambda v: build_model(dataclasses.replace(cfg, conv_impl="auto")).apply(
        v, x, train=False))(variables)
    for k in ref:
        _close(got[k], ref[k], rel=1e-4)


def test_config_conv_impls_match():
    """ModelConfig.conv_impl's choices are conv_impl's callables and "auto"; `--set` and
    JSON round trip."""
    from distinajax import config

    # "measured" is the fitted rule's callable, named "rule" in configs; "auto" tunes
    assert set(config.CONV_IMPLS) == set(conv_impl.CONV_GENERAL_DILATED) - {"measured"} | {
        "auto", "rule"}
    assert conv_impl.resolve_conv_impl("auto") == "tuned"  # the suite runs on CPU
    assert conv_impl.resolve_conv_impl("rule") == "measured"
    assert conv_impl.resolve_conv_impl("xla") == "xla"
    cfg = config.apply_overrides(config.Config(), ["model.conv_impl=matmul_wgrad"])
    assert cfg.model.conv_impl == "matmul_wgrad"
    assert config.from_dict(config.to_dict(cfg)) == cfg
    with pytest.raises(config.ConfigError, match="conv_impl"):
        config.apply_overrides(config.Config(), ["model.conv_impl=cudnn"])
