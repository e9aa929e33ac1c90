"""A 2-D convolution's three passes written as plain matrix products (no `lax.conv`).

All functions take NHWC input x [B, H, W, Cin], HWIO kernel w [kh, kw, Cin, Cout], NHWC output
gradient g [B, Ho, Wo, Cout], strides (sh, sw), explicit pads ((top, bottom), (left, right))
(negative values crop, as in lax) and kernel dilation (dh, dw). Every product accumulates in
float32 (`preferred_element_type`), so a bfloat16 model runs bfloat16 x bfloat16 -> float32
products; the results are cast back to the operands' dtype, as `lax.conv` returns them.

The "tap" of kernel offset (i, j) is the strided window of the padded input that this offset
meets: X_ij = x_padded[:, i*dh :: sh, j*dw :: sw, :]  [B, Ho, Wo, Cin], so that

    forward   y      = sum_ij X_ij @ W_ij                      W_ij = w[i, j]  [Cin, Cout]
    input     dX_ij  = G @ W_ij^T, added back at tap (i, j)'s positions (col2im)
    weight    dW_ij  = X_ij^T @ G

Forms (which one is fastest depends on the geometry and the CPU; models/conv_impl.py picks):

  "im2col"  the k*k taps concatenated into one [N, k*k*Cin] patch matrix and one product
            with K = k*k*Cin (N = B*Ho*Wo). Memory: k*k copies of the input at once.
  "taps"    one product per tap, accumulated (a `lax.scan` over taps, so XLA holds one tap
            copy at a time, not k*k).
  "ctaps"   (weight gradient only) the taps of a channel-major copy of the input
            [Cin, B, Hp, Wp]: each X_ij^T [Cin, N] is read from it in rows, so dW_ij is a
            plain [Cin, N] @ [N, Cout] product. XLA folds a transpose into the product's
            dimensions, and a bfloat16 product that contracts the rows of both operands (the
            "taps" form's X_ij^T @ G) is converted to float32 first: on a CPU with bfloat16
            dot products this form keeps them (40x128, 256 -> 256: 15.5 against 28.9 ms on
            an AMD Zen 5, 2026-12-24).

The input gradient of a stride-1 convolution is itself a forward convolution: of g, padded by
(eff_k - 1 - pad), with the kernel flipped in space and its channels swapped; it runs in the
forward forms. A strided one scatters each tap's product back with an interior-padded `lax.pad`
(zeros between the strided positions) and sums them.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import lax

Pads = tuple[tuple[int, int], tuple[int, int]]
FORMS = ("im2col", "taps")
WEIGHT_GRAD_FORMS = (*FORMS, "ctaps")


def out_hw(in_hw: Sequence[int], kernel_hw: Sequence[int], strides: Sequence[int], pads: Pads,
           dilation: Sequence[int]) -> tuple[int, int]:
    """(Ho, Wo) of the convolution."""
    out = []
    for n, k, s, (lo, hi), d in zip(in_hw, kernel_hw, strides, pads, dilation, strict=True):
        out.append((n + lo + hi - ((k - 1) * d + 1)) // s + 1)
    return out[0], out[1]


def _pad(x: jax.Array, pads: Pads) -> jax.Array:
    # lax.pad takes negative padding too (a crop), as the convolution does.
    return lax.pad(x, jnp.zeros((), x.dtype),
                   ((0, 0, 0), (*pads[0], 0), (*pads[1], 0), (0, 0, 0)))


def _tap_fn(xp: jax.Array, ho: int, wo: int, strides, dilation):
    """tap(i, j) -> [B, Ho, Wo, C] window of the padded input xp; i, j may be traced."""
    b, _, _, c = xp.shape
    sh, sw = strides
    dh, dw = dilation
    win = (b, (ho - 1) * sh + 1, (wo - 1) * sw + 1, c)

    def tap(i, j):
        return lax.dynamic_slice(xp, (0, i * dh, j * dw, 0), win)[:, ::sh, ::sw, :]

    return tap


def _dot(a: jax.Array, b: jax.Array, precision) -> jax.Array:
    return lax.dot_general(a, b, (((a.ndim - 1,), (0,)), ((), ())), precision=precision,
                           preferred_element_type=jnp.float32)


def forward(x, w, strides, pads, dilation, precision=None, form: str = "im2col",
            out_dtype=None) -> jax.Array:
    """y [B, Ho, Wo, Cout] = conv(x, w), as products in `form` ("im2col" | "taps")."""
    if form not in FORMS:
        raise ValueError(f"form={form!r}; valid: {list(FORMS)}")
    kh, kw, cin, cout = w.shape
    b = x.shape[0]
    ho, wo = out_hw(x.shape[1:3], (kh, kw), strides, pads, dilation)
    out_dtype = out_dtype or jnp.result_type(x.dtype, w.dtype)
    cdt = jnp.result_type(x.dtype, w.dtype)
    x, w = x.astype(cdt), w.astype(cdt)
    n = b * ho * wo
    tap = _tap_fn(_pad(x, pads), ho, wo, strides, dilation)
    if kh * kw == 1:
        y = _dot(tap(0, 0).reshape(n, cin), w.reshape(cin, cout), precision)
    elif form == "im2col":
        patches = jnp.concatenate([tap(i, j) for i in range(kh) for j in range(kw)], axis=-1)
        y = _dot(patches.reshape(n, kh * kw * cin), w.reshape(kh * kw * cin, cout), precision)
    else:
        wt = w.reshape(kh * kw, cin, cout)

        def body(acc, t):
            xt = tap(t // kw, t % kw).reshape(n, cin)
            return acc + _dot(xt, lax.dynamic_index_in_dim(wt, t, keepdims=False),
                              precision), None

        y, _ = lax.scan(body, jnp.zeros((n, cout), jnp.float32), jnp.arange(kh * kw))
    return y.reshape(b, ho, wo, cout).astype(out_dtype)


def input_grad(g, w, in_shape, strides, pads, dilation, precision=None,
               form: str = "im2col") -> jax.Array:
    """dL/dx [B, H, W, Cin] from the output gradient g [B, Ho, Wo, Cout], as products."""
    kh, kw, cin, cout = w.shape
    b, h, wd, _ = in_shape
    _, ho, wo, _ = g.shape
    sh, sw = strides
    dh, dw = dilation
    cdt = jnp.result_type(g.dtype, w.dtype)
    g, w = g.astype(cdt), w.astype(cdt)
    eff = ((kh - 1) * dh + 1, (kw - 1) * dw + 1)
    hp, wp = h + sum(pads[0]), wd + sum(pads[1])  # the padded input's size
    if (sh, sw) == (1, 1):
        # A forward convolution of g with the flipped, channel-swapped kernel, padded by
        # eff_k - 1 on both sides ("full"): the gradient of the padded input [B, Hp, Wp, Cin]
        # (hp - ho == eff_k - 1 at stride 1); the final crop removes the input's padding.
        w_t = jnp.flip(w, (0, 1)).transpose(0, 1, 3, 2)  # [kh, kw, Cout, Cin]
        full = ((eff[0] - 1, hp - ho), (eff[1] - 1, wp - wo))
        dxp = forward(g, w_t, (1, 1), full, dilation, precision, form, out_dtype=jnp.float32)
    else:
        n = b * ho * wo
        g2 = g.reshape(n, cout)
        dxp = jnp.zeros((b, hp, wp, cin), jnp.float32)
        for i in range(kh):
            for j in range(kw):
                c = _dot(g2, w[i, j].T, precision).reshape(b, ho, wo, cin)
                top, left = i * dh, j * dw
                dxp = dxp + lax.pad(c, jnp.zeros((), c.dtype), (
                    (0, 0, 0), (top, hp - top - ((ho - 1) * sh + 1), sh - 1),
                    (left, wp - left - ((wo - 1) * sw + 1), sw - 1), (0, 0, 0)))
    crop = ((-pads[0][0], -pads[0][1]), (-pads[1][0], -pads[1][1]))
    return _pad(dxp, crop).astype(cdt)


def weight_grad(x, g, kernel_hw, strides, pads, dilation, precision=None,
                form: str = "taps") -> jax.Array:
    """dL/dW [kh, kw, Cin, Cout] (float32) from the input x [B, H, W, Cin] and the output
    gradient g [B, Ho, Wo, Cout]: X_ij^T @ G per tap ("taps", a scan), the same from a
    channel-major copy of the input ("ctaps") or one [k*k*Cin, N] @ [N, Cout] product over
    the patch matrix ("im2col")."""
    if form not in WEIGHT_GRAD_FORMS:
        raise ValueError(f"form={form!r}; valid: {list(WEIGHT_GRAD_FORMS)}")
    kh, kw = kernel_hw
    b, _, _, cin = x.shape
    _, ho, wo, cout = g.shape
    cdt = jnp.result_type(x.dtype, g.dtype)
    x, g = x.astype(cdt), g.astype(cdt)
    n = b * ho * wo
    g2 = g.reshape(n, cout)
    tn = (((0,), (0,)), ((), ()))  # contract the N rows of both: X^T @ G

    def mm(a):
        return lax.dot_general(a, g2, tn, precision=precision,
                               preferred_element_type=jnp.float32)

    if form == "ctaps":
        return _weight_grad_ctaps(x, g2, (kh, kw), (ho, wo), strides, pads, dilation,
                                  precision)
    if (kh, kw) == (1, 1) and tuple(strides) == (1, 1) and pads == ((0, 0), (0, 0)):
        return mm(x.reshape(n, cin)).reshape(1, 1, cin, cout)
    tap = _tap_fn(_pad(x, pads), ho, wo, strides, dilation)
    if kh * kw == 1:
        return mm(tap(0, 0).reshape(n, cin)).reshape(1, 1, cin, cout)
    if form == "im2col":
        patches = jnp.concatenate([tap(i, j) for i in range(kh) for j in range(kw)], axis=-1)
        return mm(patches.reshape(n, kh * kw * cin)).reshape(kh, kw, cin, cout)

    # One offset per scan step: XLA's CPU scheduler would otherwise start all k*k slice
    # copies at once (for overlap) and hold them together, 4x XLA's own temporary memory in
    # a 4-conv head; sequenced, the step is as fast and needs no more memory than XLA's.
    def body(carry, t):
        return carry, mm(tap(t // kw, t % kw).reshape(n, cin))

    _, out = lax.scan(body, None, jnp.arange(kh * kw))
    return out.reshape(kh, kw, cin, cout)


def _weight_grad_ctaps(x, g2, kernel_hw, out_hw, strides, pads, dilation, precision):
    """The "ctaps" weight gradient: x [B, H, W, Cin], g2 [N, Cout] -> [kh, kw, Cin, Cout]."""
    (kh, kw), (ho, wo) = kernel_hw, out_hw
    sh, sw = strides
    dh, dw = dilation
    b, cin, n = x.shape[0], x.shape[-1], g2.shape[0]
    # XLA's CPU compiler fuses x's producer (a norm and activation) into this transposing
    # copy, its reads across the layout; the model computes block outputs once
    # (layers.materialize) so that a residual chain is not among them.
    xt = jnp.transpose(_pad(x, pads), (3, 0, 1, 2))  # [Cin, B, Hp, Wp]
    win = (cin, b, (ho - 1) * sh + 1, (wo - 1) * sw + 1)

    def body(carry, t):
        tap = lax.dynamic_slice(xt, (0, 0, (t // kw) * dh, (t % kw) * dw), win)
        tap = tap[:, :, ::sh, ::sw].reshape(cin, n)
        return carry, lax.dot_general(tap, g2, (((1,), (0,)), ((), ())), precision=precision,
                                      preferred_element_type=jnp.float32)

    _, out = lax.scan(body, None, jnp.arange(kh * kw))
    return out.reshape(kh, kw, cin, g2.shape[1])
