"""A 2-D convolution whose weight gradient is a sum of plain matrix products.

XLA's CPU backend runs the forward and input-gradient convolutions of a ResNet at a good share
of the machine's matmul speed, but the weight-gradient convolution (a convolution of the input
with the output gradient, contracted over batch and space) falls to a slow generic Eigen path
at a fraction of that. `conv2d_matmul_wgrad` keeps XLA's forward and input gradient and forms
the weight gradient itself, with one matmul per kernel offset (i, j):

    dW[i, j] = X_ij^T @ G,   X_ij = x_padded[:, i*dh :: sh, j*dw :: sw, :]  [B*Ho*Wo, Cin]
                             G    = output gradient                        [B*Ho*Wo, Cout]

For a 1x1 convolution that is a single matmul. The k*k offsets run as a `lax.scan`, one
slice and one matmul per step, which keeps XLA from holding all k*k slice copies at once.
Where Cin is small (the 7x7 stem on RGB input, CBAM's 2-channel 7x7) the slices are instead
concatenated into one [N, k*k*Cin] patch matrix (im2col): one larger product for k*k thin
ones. `wgrad="auto"` (the default) uses the matmuls only where they were measured faster
than XLA's weight gradient on this project's 2-core AVX-512 CPU (`use_matmul_wgrad`).

Layout: NHWC input, HWIO kernel, NHWC output, as `flax.linen.Conv`. Padding: "SAME", "VALID",
an int, or per-dimension ints / (low, high) pairs (negative values crop, as in lax). Strides
and kernel dilation: any positive ints. Only `feature_group_count=1` and no input dilation.

`operand_dtype=jnp.bfloat16` casts both operands of all three products (forward, input
gradient, weight gradient) to bfloat16 and accumulates in float32 (preferred_element_type);
gradients come back in the primal dtypes, so a float32 kernel gets a float32 weight gradient.

`FastConv` is a drop-in for `flax.linen.Conv` (2-D, shared weights, groups 1): the same
parameter names, shapes, dtypes and initialisers, created in the same order, so the same rng
gives the same parameters and checkpoints load into either.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

Dtype = Any
Pads = tuple[tuple[int, int], tuple[int, int]]

_DIMS = ("NHWC", "HWIO", "NHWC")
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


def _pair(v: int | Sequence[int], what: str) -> tuple[int, int]:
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


def _plain_conv(x, w, strides, pads, dilation, operand_dtype, out_dtype):
    """lax.conv_general_dilated with the optional low-precision operands."""
    if operand_dtype is not None:
        x, w = x.astype(operand_dtype), w.astype(operand_dtype)
        y = lax.conv_general_dilated(
            x, w, strides, pads, rhs_dilation=dilation, dimension_numbers=_DIMS,
            preferred_element_type=jnp.float32,
        )
    else:
        dt = jnp.result_type(x.dtype, w.dtype)
        y = lax.conv_general_dilated(
            x.astype(dt), w.astype(dt), strides, pads, rhs_dilation=dilation,
            dimension_numbers=_DIMS,
        )
    return y.astype(out_dtype)


def _out_hw(in_hw, kernel_hw, strides, pads, dilation) -> tuple[int, int]:
    return tuple(  # type: ignore[return-value]
        (n + lo + hi - ((k - 1) * d + 1)) // s + 1
        for n, k, s, (lo, hi), d in zip(in_hw, kernel_hw, strides, pads, dilation, strict=True)
    )


def weight_grad(x, g, kernel_hw, strides, pads, dilation, operand_dtype=None):
    """dL/dW [kh, kw, Cin, Cout] (float32) of a convolution from its input x [B, H, W, Cin]
    and output gradient g [B, Ho, Wo, Cout], as plain matrix products."""
    kh, kw = kernel_hw
    b, _, _, cin = x.shape
    _, ho, wo, cout = g.shape
    sh, sw = strides
    dh, dw = dilation
    cdt = operand_dtype if operand_dtype is not None else jnp.result_type(x.dtype, g.dtype)
    x, g = x.astype(cdt), g.astype(cdt)
    n = b * ho * wo
    g2 = g.reshape(n, cout)
    tn = (((0,), (0,)), ((), ()))  # contract the N rows of both: X^T @ G

    def mm(a):
        return lax.dot_general(a, g2, tn, preferred_element_type=jnp.float32)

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


def input_grad(g, w, in_hw, strides, pads, dilation, operand_dtype):
    """dL/dx of a convolution, with low-precision operands and float32 accumulation.

    This is the convolution JAX's own transpose rule builds (output gradient dilated by the
    stride, kernel flipped with I/O swapped), written out because that rule upcasts the
    kernel to float32 when the forward had a preferred_element_type."""
    kh, kw = w.shape[:2]
    before, after = [], []
    for n, k, s, (lo, _), d, o in zip(in_hw, (kh, kw), strides, pads, dilation, g.shape[1:3],
                                      strict=True):
        dk = (k - 1) * d + 1
        pb = dk - 1 - lo
        before.append(pb)
        after.append(n + dk - 1 - ((o - 1) * s + 1) - pb)
    return lax.conv_general_dilated(
        g.astype(operand_dtype), lax.rev(w.astype(operand_dtype), (0, 1)), (1, 1),
        tuple(zip(before, after, strict=True)), lhs_dilation=strides, rhs_dilation=dilation,
        dimension_numbers=("NHWC", "HWOI", "NHWC"), preferred_element_type=jnp.float32,
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5, 6, 7))
def _conv_core(x, w, strides, pads, dilation, operand_dtype, out_dtype, matmul_wgrad):
    return _plain_conv(x, w, strides, pads, dilation, operand_dtype, out_dtype)


def _core_fwd(x, w, strides, pads, dilation, operand_dtype, out_dtype, matmul_wgrad):
    return _plain_conv(x, w, strides, pads, dilation, operand_dtype, out_dtype), (x, w)


def _core_bwd(strides, pads, dilation, operand_dtype, out_dtype, matmul_wgrad, res, g):
    x, w = res
    if operand_dtype is not None:
        dx = input_grad(g, w, x.shape[1:3], strides, pads, dilation, operand_dtype)
    else:  # XLA's own transpose of the plain convolution
        _, vjp = jax.vjp(
            lambda a: _plain_conv(a, w, strides, pads, dilation, None, out_dtype), x)
        (dx,) = vjp(g)
    if matmul_wgrad:
        dw = weight_grad(x, g, w.shape[:2], strides, pads, dilation, operand_dtype)
    else:  # XLA's weight-gradient convolution
        _, vjp_w = jax.vjp(
            lambda b: _plain_conv(x, b, strides, pads, dilation, operand_dtype, out_dtype), w)
        (dw,) = vjp_w(g)
    return dx.astype(x.dtype), dw.astype(w.dtype)


_conv_core.defvjp(_core_fwd, _core_bwd)


def conv2d_matmul_wgrad(
    x: jax.Array,
    w: jax.Array,
    strides: int | Sequence[int] = (1, 1),
    padding: str | int | Sequence[int] | Sequence[tuple[int, int]] = "SAME",
    dilation: int | Sequence[int] = (1, 1),
    *,
    operand_dtype: Dtype | None = None,
    out_dtype: Dtype | None = None,
    wgrad: str = "auto",
) -> jax.Array:
    """NHWC x [B, H, W, Cin] (*) HWIO w [kh, kw, Cin, Cout] -> NHWC [B, Ho, Wo, Cout].

    Forward and input gradient are lax.conv_general_dilated's; the weight gradient is k*k
    matmuls (see the module docstring) where `wgrad` says: "matmul" always, "xla" never
    (XLA's own), "auto" where it was measured faster (`use_matmul_wgrad`). `out_dtype`
    defaults to result_type(x, w).
    """
    if x.ndim != 4 or w.ndim != 4:
        raise ValueError(f"need NHWC x and HWIO w, got shapes {x.shape} and {w.shape}")
    if x.shape[-1] != w.shape[2]:
        raise ValueError(f"x has {x.shape[-1]} channels, kernel expects {w.shape[2]}")
    strides = _pair(strides, "strides")
    dilation = _pair(dilation, "dilation")
    pads = normalize_padding(padding, x.shape[1:3], w.shape[:2], strides, dilation)
    ho, wo = _out_hw(x.shape[1:3], w.shape[:2], strides, pads, dilation)
    if ho < 1 or wo < 1:
        raise ValueError(f"convolution output would be empty ({ho}x{wo})")
    od = None if operand_dtype is None else jnp.dtype(operand_dtype)
    out = jnp.dtype(out_dtype) if out_dtype is not None else jnp.result_type(x.dtype, w.dtype)
    mm = use_matmul_wgrad(w.shape[:2], w.shape[2], w.shape[3], wgrad)
    return _conv_core(x, w, strides, pads, dilation, od, out, mm)


def conv2d_xla(x, w, strides=(1, 1), padding="SAME", dilation=(1, 1), *,
               operand_dtype=None, out_dtype=None, wgrad: str = "xla") -> jax.Array:
    """The same convolution with XLA's own gradients (the reference for tests/benchmarks)."""
    strides = _pair(strides, "strides")
    dilation = _pair(dilation, "dilation")
    pads = normalize_padding(padding, x.shape[1:3], w.shape[:2], strides, dilation)
    od = None if operand_dtype is None else jnp.dtype(operand_dtype)
    out = jnp.dtype(out_dtype) if out_dtype is not None else jnp.result_type(x.dtype, w.dtype)
    return _plain_conv(x, w, strides, pads, dilation, od, out)


IMPLS = {"xla": conv2d_xla, "matmul_wgrad": conv2d_matmul_wgrad}


class FastConv(nn.Module):
    """`nn.Conv` (2-D, NHWC, groups 1) with the matmul weight gradient.

    Fields mirror nn.Conv's; `kernel_size`/`strides`/`kernel_dilation` also take one int for
    both dimensions. Parameters: `kernel` [kh, kw, Cin, features] and `bias` [features]
    (param_dtype, kernel first), exactly as nn.Conv. `dtype` is the compute/output dtype as
    in nn.Conv (None: promoted from input and parameters). `operand_dtype` (default: bfloat16
    when dtype is bfloat16, else none) is the dtype the products read, accumulated in float32;
    the kernel is cast inside the custom VJP, so its gradient stays in param_dtype.
    `impl="xla"` runs the same module with XLA's gradients; `wgrad` is passed on to
    conv2d_matmul_wgrad ("auto" | "matmul" | "xla").
    """

    features: int
    kernel_size: int | Sequence[int]
    strides: int | Sequence[int] = 1
    padding: str | int | Sequence[int] | Sequence[tuple[int, int]] = "SAME"
    kernel_dilation: int | Sequence[int] = 1
    use_bias: bool = True
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32
    kernel_init: Any = nn.linear.default_kernel_init
    bias_init: Any = nn.initializers.zeros_init()
    operand_dtype: Dtype | None = None
    impl: str = "matmul_wgrad"
    wgrad: str = "auto"

    @nn.compact
    def __call__(self, inputs: jax.Array) -> jax.Array:
        if self.impl not in IMPLS:
            raise ValueError(f"FastConv.impl={self.impl!r}; valid: {sorted(IMPLS)}")
        kh, kw = _pair(self.kernel_size, "kernel_size")
        squeeze = inputs.ndim == 3  # nn.Conv's allowance for unbatched input
        if squeeze:
            inputs = inputs[None]
        if inputs.ndim != 4:
            raise ValueError(f"FastConv takes NHWC (or HWC) input, got shape {inputs.shape}")
        cin = inputs.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (kh, kw, cin, self.features),
                            self.param_dtype)
        bias = (self.param("bias", self.bias_init, (self.features,), self.param_dtype)
                if self.use_bias else None)
        dtype = self.dtype
        if dtype is None:
            dtype = jnp.result_type(inputs.dtype, self.param_dtype)
        dtype = jnp.dtype(dtype)
        od = self.operand_dtype
        if od is None and dtype == jnp.bfloat16:
            od = jnp.bfloat16
        if od is None:  # plain path: operands in the compute dtype, as nn.Conv
            x, k = inputs.astype(dtype), kernel.astype(dtype)
        else:  # low-precision operands: the cast happens inside the VJP
            x, k = inputs, kernel
            if x.dtype not in (jnp.dtype(od), dtype):
                x = x.astype(dtype)
        y = IMPLS[self.impl](x, k, self.strides, self.padding, self.kernel_dilation,
                             operand_dtype=od, out_dtype=dtype, wgrad=self.wgrad)
        if bias is not None:
            y = y + bias.astype(dtype).reshape(1, 1, 1, -1)
        return y[0] if squeeze else y
