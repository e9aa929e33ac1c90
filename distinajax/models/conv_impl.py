"""The convolution implementations a model can run, as `lax.conv_general_dilated` callables.

`flax.linen.Conv` takes its convolution as a field (`conv_general_dilated=`); `layers.conv`
passes the one named by `model.conv_impl`:

  "xla"           `lax.conv_general_dilated` itself: XLA's forward and both gradients.
  "matmul_wgrad"  `conv_general_dilated_matmul_wgrad`: XLA's forward and input gradient, the
                  weight gradient as plain matrix products (below).
  "auto"          `resolve_conv_impl`: matmul_wgrad on CPU, xla elsewhere.

Why: XLA's CPU backend runs the forward and input-gradient convolutions of a ResNet at a good
share of the machine's matmul speed, but the weight-gradient convolution (a convolution of the
input with the output gradient, contracted over batch and space) falls to a slow generic Eigen
path at a fraction of that. The matmul weight gradient is one product per kernel offset (i, j):

    dW[i, j] = X_ij^T @ G,   X_ij = x_padded[:, i*dh :: sh, j*dw :: sw, :]  [B*Ho*Wo, Cin]
                             G    = output gradient                        [B*Ho*Wo, Cout]

For a 1x1 convolution that is a single matmul. The k*k offsets run as a `lax.scan`, one
slice and one matmul per step, which keeps XLA from holding all k*k slice copies at once.
Where Cin is small (the 7x7 stem on RGB input, CBAM's 2-channel 7x7) the slices are instead
concatenated into one [N, k*k*Cin] patch matrix (im2col): one larger product for k*k thin
ones. `wgrad="auto"` (the default) uses the matmuls only where they were measured faster
than XLA's weight gradient on this project's 2-core AVX-512 CPU (`use_matmul_wgrad`).

Supported: NHWC input, HWIO kernel, NHWC output (what nn.Conv passes for 2-D input); padding
"SAME", "VALID" or (low, high) pairs (negative values crop, as in lax); any positive strides
and kernel dilation. Not supported (a ValueError): other layouts, input dilation,
`feature_group_count` or `batch_group_count` != 1.

Dtypes are lax's: the operands arrive in the compute dtype (nn.Conv's `promote_dtype` casts
a float32 kernel to bfloat16 in a bfloat16 model, outside this function), the weight-gradient
matmuls accumulate in float32 and return the kernel operand's dtype.

bfloat16, measured against the former FastConv (which cast inside its VJP and so returned
the float32 accumulation unrounded): the weight gradient is now rounded to bf16 once, as
XLA's own bf16 gradient is. Per layer (3x3 and 1x1, 64-256 channels, 24x40 input) it moves
by 2.4-2.9e-3 of the gradient's largest value; its error against float32 goes from
2.0-2.9e-3 to 3.2-3.7e-3, the same as XLA's bf16 gradient. Through the tiny preset's whole
model the bf16 forward dominates: kernel gradients are 3.9 % (median leaf, of its max) from
float32's, as with XLA (3.9 %), against 4.6 % before; float32 is unchanged bit for bit.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

Pads = tuple[tuple[int, int], tuple[int, int]]
ConvGeneralDilated = Callable[..., jax.Array]

DIMS = ("NHWC", "HWIO", "NHWC")
# Below this many input channels the weight gradient is one im2col matmul, not k*k thin ones.
IM2COL_MAX_CIN = 16
# wgrad="auto": the matmul weight gradient where it was measured faster than XLA's on the
# 2-core AVX-512 Xeon (docs/performance.md): every 1x1 convolution (one matmul, no slicing),
# and k x k ones with at least this many input or output channels. Below it (the 7x7 stem on
# RGB, ResNet layer1's 64 -> 64 3x3, CBAM's 2 -> 1 7x7) the k*k long-K matmuls over
# B*Ho*Wo rows lose to XLA's own weight-gradient convolution.
MATMUL_WGRAD_MIN_CHANNELS = 128
WGRAD_MODES = ("auto", "matmul", "xla")


def use_matmul_wgrad(kernel_hw: Sequence[int], cin: int, cout: int, mode: str = "auto") -> bool:
    """Whether the weight gradient of this convolution is formed as matmuls."""
    if mode not in WGRAD_MODES:
        raise ValueError(f"wgrad={mode!r}; valid: {list(WGRAD_MODES)}")
    if mode != "auto":
        return mode == "matmul"
    return tuple(kernel_hw) == (1, 1) or max(cin, cout) >= MATMUL_WGRAD_MIN_CHANNELS


def _pair(v: int | Sequence[int] | None, what: str) -> tuple[int, int]:
    if v is None:
        return 1, 1
    if isinstance(v, (int, np.integer)):
        return int(v), int(v)
    v = tuple(int(a) for a in v)
    if len(v) != 2:
        raise ValueError(f"{what} must be an int or 2 ints, got {v!r}")
    return v  # type: ignore[return-value]


def normalize_padding(
    padding: str | int | Sequence[int] | Sequence[tuple[int, int]],
    in_hw: Sequence[int],
    kernel_hw: Sequence[int],
    strides: tuple[int, int],
    dilation: tuple[int, int],
) -> Pads:
    """Any accepted padding form -> ((top, bottom), (left, right))."""
    if isinstance(padding, str):
        eff = [(k - 1) * d + 1 for k, d in zip(kernel_hw, dilation, strict=True)]
        pads = lax.padtype_to_pads(tuple(in_hw), eff, strides, padding.upper())
        return tuple((int(lo), int(hi)) for lo, hi in pads)  # type: ignore[return-value]
    if isinstance(padding, (int, np.integer)):
        p = int(padding)
        return ((p, p), (p, p))
    items = list(padding)
    if len(items) != 2:
        raise ValueError(f"padding needs one entry per spatial dimension, got {padding!r}")
    out = []
    for it in items:
        if isinstance(it, (int, np.integer)):
            out.append((int(it), int(it)))
        else:
            lo, hi = it
            out.append((int(lo), int(hi)))
    return tuple(out)  # type: ignore[return-value]


def _plain_conv(x, w, strides, pads, dilation, precision, preferred_element_type):
    """The forward convolution: lax's, as the "xla" implementation runs it."""
    return lax.conv_general_dilated(
        x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=DIMS,
        precision=precision, preferred_element_type=preferred_element_type,
    )


def weight_grad(x, g, kernel_hw, strides, pads, dilation, precision=None):
    """dL/dW [kh, kw, Cin, Cout] (float32) of a convolution from its input x [B, H, W, Cin]
    and output gradient g [B, Ho, Wo, Cout], as plain matrix products."""
    kh, kw = kernel_hw
    b, _, _, cin = x.shape
    _, ho, wo, cout = g.shape
    sh, sw = strides
    dh, dw = dilation
    cdt = jnp.result_type(x.dtype, g.dtype)
    x, g = x.astype(cdt), g.astype(cdt)
    n = b * ho * wo
    g2 = g.reshape(n, cout)
    tn = (((0,), (0,)), ((), ()))  # contract the N rows of both: X^T @ G

    def mm(a):
        return lax.dot_general(a, g2, tn, precision=precision,
                               preferred_element_type=jnp.float32)

    if (kh, kw) == (1, 1) and (sh, sw) == (1, 1) and pads == ((0, 0), (0, 0)):
        return mm(x.reshape(n, cin)).reshape(1, 1, cin, cout)
    # lax.pad takes negative padding too (a crop), as the convolution does.
    xp = lax.pad(x, jnp.zeros((), cdt), ((0, 0, 0), (*pads[0], 0), (*pads[1], 0), (0, 0, 0)))

    win = (b, (ho - 1) * sh + 1, (wo - 1) * sw + 1, cin)

    def tap(i, j):  # [N, Cin]: the inputs that kernel offset (i, j) meets
        return lax.dynamic_slice(xp, (0, i * dh, j * dw, 0), win)[:, ::sh, ::sw, :].reshape(
            n, cin)

    if kh * kw == 1:
        return mm(tap(0, 0)).reshape(1, 1, cin, cout)
    if cin <= IM2COL_MAX_CIN:
        patches = jnp.concatenate([tap(i, j) for i in range(kh) for j in range(kw)], axis=1)
        return mm(patches).reshape(kh, kw, cin, cout)

    # One offset per scan step: XLA's CPU scheduler would otherwise start all k*k slice
    # copies at once (for overlap) and hold them together, 4x XLA's own temporary memory in
    # a 4-conv head; sequenced, the step is as fast and needs no more memory than XLA's.
    def body(carry, t):
        return carry, mm(tap(t // kw, t % kw))

    _, out = lax.scan(body, None, jnp.arange(kh * kw))
    return out.reshape(kh, kw, cin, cout)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5, 6, 7))
def _conv_core(x, w, strides, pads, dilation, precision, preferred_element_type, matmul_wgrad):
    return _plain_conv(x, w, strides, pads, dilation, precision, preferred_element_type)


def _core_fwd(x, w, strides, pads, dilation, precision, preferred_element_type, matmul_wgrad):
    y = _plain_conv(x, w, strides, pads, dilation, precision, preferred_element_type)
    return y, (x, w)


def _core_bwd(strides, pads, dilation, precision, preferred_element_type, matmul_wgrad, res, g):
    x, w = res
    # XLA's own transpose of the forward for the input gradient.
    _, vjp_x = jax.vjp(lambda a: _plain_conv(
        a, w, strides, pads, dilation, precision, preferred_element_type), x)
    (dx,) = vjp_x(g)
    if matmul_wgrad:
        dw = weight_grad(x, g, w.shape[:2], strides, pads, dilation, precision)
    else:  # XLA's weight-gradient convolution
        _, vjp_w = jax.vjp(lambda b: _plain_conv(
            x, b, strides, pads, dilation, precision, preferred_element_type), w)
        (dw,) = vjp_w(g)
    return dx.astype(x.dtype), dw.astype(w.dtype)


_conv_core.defvjp(_core_fwd, _core_bwd)


def _is_nhwc_hwio(lhs_shape, rhs_shape, dimension_numbers) -> bool:
    if dimension_numbers is None:  # lax's default is NCHW / OIHW
        return False
    want = lax.conv_dimension_numbers(lhs_shape, rhs_shape, DIMS)
    return lax.conv_dimension_numbers(lhs_shape, rhs_shape, dimension_numbers) == want


def conv_general_dilated_matmul_wgrad(
    lhs: jax.Array,
    rhs: jax.Array,
    window_strides: Sequence[int],
    padding: str | Sequence[tuple[int, int]],
    lhs_dilation: Sequence[int] | None = None,
    rhs_dilation: Sequence[int] | None = None,
    dimension_numbers: Any = None,
    feature_group_count: int = 1,
    batch_group_count: int = 1,
    precision: Any = None,
    preferred_element_type: Any = None,
    *,
    wgrad: str = "auto",
) -> jax.Array:
    """`lax.conv_general_dilated` (NHWC lhs [B, H, W, Cin], HWIO rhs [kh, kw, Cin, Cout] ->
    NHWC [B, Ho, Wo, Cout]) whose weight gradient is k*k matmuls where `wgrad` says:
    "matmul" always, "xla" never (XLA's own), "auto" where it was measured faster
    (`use_matmul_wgrad`). Forward and input gradient are lax's. Pass it to nn.Conv as
    `conv_general_dilated=`; `functools.partial(..., wgrad="matmul")` forces the matmuls.
    """
    if lhs.ndim != 4 or rhs.ndim != 4:
        raise ValueError(f"conv_impl matmul_wgrad is 2-D only (NHWC input, HWIO kernel), got "
                         f"shapes {lhs.shape} and {rhs.shape}; use conv_impl='xla'")
    if not _is_nhwc_hwio(lhs.shape, rhs.shape, dimension_numbers):
        raise ValueError(f"conv_impl matmul_wgrad needs dimension_numbers {DIMS} (as "
                         f"nn.Conv passes them), got {dimension_numbers!r}; use conv_impl='xla'")
    if feature_group_count != 1 or batch_group_count != 1:
        raise ValueError(f"conv_impl matmul_wgrad supports no grouped convolution "
                         f"(feature_group_count={feature_group_count}, batch_group_count="
                         f"{batch_group_count}); use conv_impl='xla'")
    if _pair(lhs_dilation, "lhs_dilation") != (1, 1):
        raise ValueError(f"conv_impl matmul_wgrad supports no input dilation (lhs_dilation="
                         f"{tuple(lhs_dilation)}); use conv_impl='xla'")
    if lhs.shape[-1] != rhs.shape[2]:
        raise ValueError(f"input has {lhs.shape[-1]} channels, kernel expects {rhs.shape[2]}")
    strides = _pair(window_strides, "window_strides")
    dilation = _pair(rhs_dilation, "rhs_dilation")
    pads = normalize_padding(padding, lhs.shape[1:3], rhs.shape[:2], strides, dilation)
    if isinstance(precision, list):  # a nondiff argument of the custom VJP: hashable
        precision = tuple(precision)
    pet = None if preferred_element_type is None else jnp.dtype(preferred_element_type)
    mm = use_matmul_wgrad(rhs.shape[:2], rhs.shape[2], rhs.shape[3], wgrad)
    return _conv_core(lhs, rhs, strides, pads, dilation, precision, pet, mm)


CONV_GENERAL_DILATED: dict[str, ConvGeneralDilated] = {
    "xla": lax.conv_general_dilated,
    "matmul_wgrad": conv_general_dilated_matmul_wgrad,
}


def resolve_conv_impl(impl: str) -> str:
    """"auto" -> the measured-faster implementation for the default backend."""
    if impl == "auto":
        return "matmul_wgrad" if jax.default_backend() == "cpu" else "xla"
    return impl


def conv_general_dilated_for(impl: str) -> ConvGeneralDilated:
    """The callable `model.conv_impl` names ("xla", "matmul_wgrad" or "auto")."""
    name = resolve_conv_impl(impl)
    if name not in CONV_GENERAL_DILATED:
        raise ValueError(f"conv_impl={impl!r}; valid: {[*CONV_GENERAL_DILATED, 'auto']}")
    return CONV_GENERAL_DILATED[name]
