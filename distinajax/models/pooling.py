"""Max pooling with a cheap gradient.

The forward is lax's `reduce_window` max (what `nn.max_pool` runs). Its automatic gradient,
`select_and_scatter`, is on XLA's CPU backend a variadic reduce-window over materialised
int32 index maps: at ResNet's stem (160x512x64 at a 320x1024 canvas) it took 107 ms and 147
MiB of temporaries against 34 ms and 20 MiB for the gradient below (docs/performance.md),
and it set the train step's memory peak.

The gradient here walks the k*k window offsets in row-major order. Each output's gradient
goes to the first offset whose input equals the output maximum, as `select_and_scatter`
(and PyTorch's MaxPool2d) route it. Each offset's share is scattered back with one
interior-padded `lax.pad`; XLA fuses the k*k pads and their sum into one pass. The selection
is the same; the sum over overlapping windows may round differently (float32 round-off).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence

import jax
import jax.numpy as jnp
from jax import lax

Pads = tuple[tuple[int, int], tuple[int, int]]


def max_pool(x: jax.Array, window: Sequence[int], strides: Sequence[int],
             padding: Sequence[tuple[int, int]]) -> jax.Array:
    """x [B, H, W, C] -> [B, Ho, Wo, C], the maximum over each window; padding with -inf
    (pairs (low, high) for H and W)."""
    pads = tuple((int(lo), int(hi)) for lo, hi in padding)
    if len(window) != 2 or len(strides) != 2 or len(pads) != 2 or x.ndim != 4:
        raise ValueError(f"max_pool is 2-D over NHWC input: got input {x.shape}, window "
                         f"{tuple(window)}, strides {tuple(strides)}, padding {pads}")
    return _max_pool(x, tuple(int(k) for k in window), tuple(int(s) for s in strides), pads)


def _reduce_max(x, window, strides, pads):
    return lax.reduce_window(x, jnp.array(-jnp.inf, x.dtype), lax.max, (1, *window, 1),
                             (1, *strides, 1), ((0, 0), *pads, (0, 0)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def _max_pool(x, window, strides, pads):
    return _reduce_max(x, window, strides, pads)


def _fwd(x, window, strides, pads):
    y = _reduce_max(x, window, strides, pads)
    return y, (x, y)


def _offsets(xp: jax.Array, window, strides, out_hw) -> Iterator[tuple[int, int, jax.Array]]:
    """(i, j, the inputs at window offset (i, j) of every output [B, Ho, Wo, C])."""
    (ho, wo), (sh, sw) = out_hw, strides
    b, _, _, c = xp.shape
    for i in range(window[0]):
        for j in range(window[1]):
            yield i, j, lax.slice(xp, (0, i, j, 0),
                                  (b, i + sh * (ho - 1) + 1, j + sw * (wo - 1) + 1, c),
                                  (1, sh, sw, 1))


def _bwd(window, strides, pads, res, g):
    x, y = res
    xp = jnp.pad(x, ((0, 0), *pads, (0, 0)), constant_values=-jnp.inf)
    ho, wo = y.shape[1:3]
    (sh, sw), hp, wp = strides, xp.shape[1], xp.shape[2]
    # The scatter-back sums in float32 whatever g's dtype: XLA's CPU code for this fusion in
    # bfloat16 took 106 ms against 12.5 ms in float32 at the stem (AMD Zen 5, 2026-12-24).
    out_dtype, g = g.dtype, g.astype(jnp.promote_types(g.dtype, jnp.float32))
    zero = jnp.zeros((), g.dtype)
    taken = jnp.zeros(y.shape, bool)  # outputs whose gradient has gone to an offset already
    dxp = jnp.zeros(xp.shape, g.dtype)
    for i, j, tap in _offsets(xp, window, strides, (ho, wo)):
        first = (tap == y) & ~taken
        taken = taken | first
        # scatter back: output (oh, ow) came from padded input (i + sh*oh, j + sw*ow)
        dxp = dxp + lax.pad(jnp.where(first, g, zero), zero, (
            (0, 0, 0), (i, hp - i - sh * (ho - 1) - 1, sh - 1),
            (j, wp - j - sw * (wo - 1) - 1, sw - 1), (0, 0, 0)))
    (pt, _), (pl, _) = pads
    return (dxp[:, pt:pt + x.shape[1], pl:pl + x.shape[2], :].astype(out_dtype),)


_max_pool.defvjp(_fwd, _bwd)
