"""conv2d_matmul_wgrad / FastConv against lax.conv and flax.linen.Conv."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from distinajax.models import fast_conv
from distinajax.models.fast_conv import FastConv, conv2d_matmul_wgrad

DIMS = ("NHWC", "HWIO", "NHWC")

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
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape and a.dtype == b.dtype
    scale = max(float(np.max(np.abs(b))), 1e-30)
    np.testing.assert_allclose(a, b, rtol=rel, atol=rel * scale)


def _grads(fn, x, w, probe):
    """(forward, dL/dx, dL/dw) of L = sum(fn(x, w) * probe), jitted."""
    loss = lambda x, w: jnp.sum(fn(x, w) * probe)  # noqa: E731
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
    fast = _grads(lambda x, w: conv2d_matmul_wgrad(x, w, (s, s), pads, wgrad=wgrad), x, w,
                  probe)
    ref = _grads(lambda x, w: _ref(x, w, s, pads), x, w, probe)
    for got, want in zip(fast, ref, strict=True):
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
        pads = fast_conv.normalize_padding(padding, x.shape[1:3], kernel, strides, dilation)
        y_ref = _ref(x, w, strides, pads, dilation)
        probe = jnp.asarray(np.random.default_rng(2).normal(size=y_ref.shape), jnp.float32)
        fast = _grads(lambda x, w: conv2d_matmul_wgrad(x, w, strides, padding, dilation,
                                                        wgrad="matmul"), x, w, probe)
        ref = _grads(lambda x, w, pads=pads: _ref(x, w, strides, pads, dilation), x, w, probe)
        for got, want in zip(fast, ref, strict=True):
            _close(got, want)


def test_bfloat16_operands_close_to_float32():
    """bf16 operands, f32 accumulation: every product within bf16 rounding of float32;
    gradients come back in the primal dtypes (f32 kernel -> f32 weight gradient)."""
    for k, s, p, cin, cout in [(3, 2, 1, 20, 12), (3, 1, 1, 4, 6), (1, 2, 0, 20, 12)]:
        x, w = _data(3, 2, 11, 12, k, cin, cout)
        pads = ((p, p), (p, p))
        probe = jnp.asarray(np.random.default_rng(4).normal(size=_ref(x, w, s, pads).shape),
                            jnp.float32)
        fast = _grads(lambda x, w, s=s, pads=pads: conv2d_matmul_wgrad(
            x, w, s, pads, operand_dtype=jnp.bfloat16, wgrad="matmul"), x, w, probe)
        ref = _grads(lambda x, w, s=s, pads=pads: _ref(x, w, s, pads), x, w, probe)
        for got, want in zip(fast, ref, strict=True):
            assert got.dtype == jnp.float32
            _close(got, want, rel=3e-2)
        # bf16 activations (a bfloat16 model): output and input gradient stay bf16
        xb = x.astype(jnp.bfloat16)
        yb, vjp = jax.vjp(lambda a, b, s=s, pads=pads: conv2d_matmul_wgrad(
            a, b, s, pads, operand_dtype=jnp.bfloat16, out_dtype=jnp.bfloat16,
            wgrad="matmul"), xb, w)
        dxb, dwb = vjp(probe.astype(jnp.bfloat16))
        assert (yb.dtype, dxb.dtype, dwb.dtype) == (jnp.bfloat16, jnp.bfloat16, jnp.float32)
        _close(np.asarray(dwb), ref[2], rel=3e-2)


def test_auto_rule():
    assert fast_conv.use_matmul_wgrad((1, 1), 3, 8)  # every 1x1
    assert fast_conv.use_matmul_wgrad((3, 3), 256, 9)  # head outputs
    assert fast_conv.use_matmul_wgrad((3, 3), 64, 128)
    assert not fast_conv.use_matmul_wgrad((7, 7), 3, 64)  # stem
    assert not fast_conv.use_matmul_wgrad((3, 3), 64, 64)  # layer1
    assert not fast_conv.use_matmul_wgrad((3, 3), 256, 256, "xla")
    assert fast_conv.use_matmul_wgrad((7, 7), 3, 64, "matmul")
    with pytest.raises(ValueError, match="wgrad"):
        fast_conv.use_matmul_wgrad((3, 3), 8, 8, "fast")


def test_second_call_jit_vmap_and_errors():
    x, w = _data(5, 2, 8, 8, 3, 4, 4)
    f = jax.jit(jax.grad(lambda w: jnp.sum(conv2d_matmul_wgrad(x, w, 1, 1, wgrad="matmul") ** 2)))
    g_ref = jax.grad(lambda w: jnp.sum(_ref(x, w, 1, ((1, 1), (1, 1))) ** 2))(w)
    _close(f(w), g_ref)
    # vmap over an outer axis (a stack of kernels)
    ws = jnp.stack([w, 2 * w])
    gv = jax.vmap(jax.grad(lambda w: jnp.sum(
        conv2d_matmul_wgrad(x, w, 1, 1, wgrad="matmul") ** 2)))(ws)
    _close(gv[1], 2 * g_ref)  # the gradient is linear in w
    with pytest.raises(ValueError, match="channels"):
        conv2d_matmul_wgrad(x, jnp.zeros((3, 3, 5, 4)), 1, 1)


CONV_KW = [
    dict(features=8, kernel_size=(3, 3), strides=(2, 2), padding=((1, 1), (1, 1))),
    dict(features=8, kernel_size=(1, 1), use_bias=False, padding=((0, 0), (0, 0))),
    dict(features=4, kernel_size=(7, 7), strides=(2, 2), padding=((3, 3), (3, 3)),
         kernel_init=nn.initializers.variance_scaling(2.0, "fan_out", "normal"),
         bias_init=nn.initializers.constant(-4.6)),
    dict(features=6, kernel_size=(3, 3), padding="SAME", kernel_dilation=(2, 2)),
]


@pytest.mark.parametrize("kw", CONV_KW, ids=range(len(CONV_KW)))
def test_fastconv_params_match_nn_conv(kw):
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 10, 13, 3)), jnp.float32)
    ref_mod, fast_mod = nn.Conv(**kw), FastConv(**kw, wgrad="matmul")
    key = jax.random.key(3)
    p_ref = ref_mod.init(key, x)
    p_fast = fast_mod.init(key, x)
    assert jax.tree.structure(p_ref) == jax.tree.structure(p_fast)
    for a, b in zip(jax.tree.leaves(p_ref), jax.tree.leaves(p_fast), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # same init, same rng
    # Interchangeable: nn.Conv's parameters in FastConv give nn.Conv's output and gradients.
    p_ref = jax.tree.map(lambda a: a + 0.1, p_ref)  # non-zero biases
    y_ref, vjp_ref = jax.vjp(lambda p: ref_mod.apply(p, x), p_ref)
    y_fast, vjp_fast = jax.vjp(lambda p: fast_mod.apply(p, x), p_ref)
    _close(y_fast, y_ref)
    ct = jnp.ones_like(y_ref)
    for a, b in zip(jax.tree.leaves(vjp_fast(ct)), jax.tree.leaves(vjp_ref(ct)), strict=True):
        _close(a, b)


def test_fastconv_dtypes_and_xla_impl():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 9, 9, 4)), jnp.float32)
    kw = dict(features=5, kernel_size=3, padding=1)
    params = nn.Conv(features=5, kernel_size=(3, 3), padding=1).init(jax.random.key(0), x)
    y32 = FastConv(**kw).apply(params, x)
    _close(FastConv(**kw, impl="xla").apply(params, x), y32)
    yb = FastConv(**kw, dtype=jnp.bfloat16).apply(params, x)
    assert yb.dtype == jnp.bfloat16
    _close(np.asarray(yb.astype(jnp.float32)), y32, rel=3e-2)
    ymix = FastConv(**kw, operand_dtype=jnp.bfloat16).apply(params, x)
    assert ymix.dtype == jnp.float32
    _close(ymix, y32, rel=3e-2)
    g = jax.grad(lambda p: jnp.sum(FastConv(**kw, dtype=jnp.bfloat16).apply(p, x)
                                   .astype(jnp.float32)))(params)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(g))
    with pytest.raises(ValueError, match="impl"):
        FastConv(**kw, impl="nope").init(jax.random.key(0), x)


@pytest.mark.slow
def test_distinanet_with_fastconv_same_params_and_gradients(monkeypatch):
    """The whole model built with FastConv: the same parameter tree (names, shapes, dtypes)
    and the same gradients as with nn.Conv (values from one rng: test_fastconv_params_*)."""
    from distinajax.config import ModelConfig
    from distinajax.models import build_model, fpn, heads, layers, resnet

    def fast(features, kernel, stride=1, *, bias=True, name=None, dtype=jnp.float32,
             kernel_init=layers.kaiming_fan_out, bias_init=nn.initializers.zeros,
             padding=None):
        pad = kernel // 2 if padding is None else padding
        return FastConv(features, (kernel, kernel), strides=stride, padding=pad,
                        use_bias=bias, kernel_init=kernel_init, bias_init=bias_init,
                        dtype=dtype, name=name, wgrad="matmul")

    # Every conv kind of the model (stem, both block strides, downsamples, FPN laterals,
    # outputs and P6/P7, head trunks and outputs, CBAM's 7x7) at a small width and canvas.
    cfg = ModelConfig(depth=18, norm="batch", distance_head="cbam", fpn_channels=16,
                      head_channels=16, head_convs=1, levels=(3, 7))
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 32, 64, 3)), jnp.float32)
    fast_compile = {"xla_backend_optimization_level": 0}  # compile time is most of the test
    model = build_model(cfg)
    key = jax.random.key(0)
    init = jax.jit(lambda k: model.init(k, x, train=False))
    variables = init.lower(key).compile(compiler_options=fast_compile)(key)

    def grads(model, expect_custom_vjp: bool):
        def loss(params):
            out, _ = model.apply({**variables, "params": params}, x, train=True,
                                 mutable=["batch_stats"])
            return sum(jnp.sum(jnp.sin(v)) for v in out.values())

        lowered = jax.jit(jax.grad(loss)).lower(variables["params"])
        assert ("custom_vjp" in str(jax.make_jaxpr(loss)(variables["params"]))) \
            == expect_custom_vjp
        return lowered.compile(compiler_options=fast_compile)(variables["params"])

    def same_tree(model):
        shapes = jax.eval_shape(lambda k: model.init(k, x, train=False), key)
        assert jax.tree.structure(shapes) == jax.tree.structure(variables)
        for a, b in zip(jax.tree.leaves(shapes), jax.tree.leaves(variables), strict=True):
            assert (a.shape, a.dtype) == (b.shape, b.dtype)

    g_ref = grads(model, False)
    # The user-facing switch: model.conv_impl (wgrad "auto").
    configured = build_model(dataclasses.replace(cfg, conv_impl="matmul_wgrad"))
    same_tree(configured)
    g_cfg = grads(configured, True)
    # Every conv forced onto the matmul weight gradient.
    for m in (layers, resnet, fpn, heads):
        monkeypatch.setattr(m, "conv", fast)
    same_tree(model)
    g_fast = grads(model, True)
    for g in (g_cfg, g_fast):
        for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), strict=True):
            _close(b, a, rel=1e-4)  # round-off accumulated through the whole network


def test_config_conv_impls_match():
    """ModelConfig.conv_impl's choices are fast_conv's IMPLS; `--set` and JSON round trip."""
    from distinajax import config
    from distinajax.models.distinanet import resolve_conv_impl

    assert set(config.CONV_IMPLS) == set(fast_conv.IMPLS) | {"auto"}
    assert resolve_conv_impl("auto") == "matmul_wgrad"  # the suite runs on CPU
    assert resolve_conv_impl("xla") == "xla"
    cfg = config.apply_overrides(config.Config(), ["model.conv_impl=matmul_wgrad"])
    assert cfg.model.conv_impl == "matmul_wgrad"
    assert config.from_dict(config.to_dict(cfg)) == cfg
    with pytest.raises(config.ConfigError, match="conv_impl"):
        config.apply_overrides(config.Config(), ["model.conv_impl=cudnn"])
