"""Max pooling with a cheap forward and gradient.

The forward is the maximum of the k*k strided slices of the input padded with -inf: the same
values as lax's `reduce_window` max (what `nn.max_pool` runs), which XLA's CPU backend runs as
a scalar loop per output (and, in bfloat16, after a float32 copy of the input). Its automatic
gradient, `select_and_scatter`, is there a variadic reduce-window over materialised int32
index maps that set the train step's memory peak.

The gradient routes each output's gradient to the first window offset, in row-major order,
whose input equals the output maximum, as `select_and_scatter` (and PyTorch's MaxPool2d)
route it. That offset is computed once per output. The input gradient is then built per
stride phase: the inputs at rows r = s*m + p and columns s*n + q receive only from the
offsets (i, j) with i = p, j = q mod s, each one output shifted by (i // s, j // s), so each
phase is a sum of at most ceil(k/s)^2 shifted arrays at the output's resolution, and the
phases interleave into the input's grid. The selection is lax's; the sum over overlapping
windows may round differently (float32 round-off).

At ResNet's stem (160x512x64 at a 320x1024 canvas; AMD Zen 5, medians of 20 in one process)
the forward took 2.7 ms against 4.2 for reduce_window in float32 and 4.9 against 12.7 in
bfloat16, the gradient 7.8 against 16.1 ms for the previous k*k interior-padded scatter
(itself 3x faster than select_and_scatter) in float32 and 8.6 against 33.1 in bfloat16.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence

import jax
import jax.numpy as jnp
from jax import lax

from distinajax.models.layers import materialize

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


def _padded(x, pads):
    return jnp.pad(x, ((0, 0), *pads, (0, 0)), constant_values=-jnp.inf)


def _out_hw(padded_hw, window, strides) -> tuple[int, int]:
    return tuple((n - k) // s + 1 for n, k, s in zip(padded_hw, window, strides, strict=True))


def _offsets(xp: jax.Array, window, strides, out_hw) -> Iterator[tuple[int, int, jax.Array]]:
    """(i, j, the inputs at window offset (i, j) of every output [B, Ho, Wo, C])."""
    (ho, wo), (sh, sw) = out_hw, strides
    b, _, _, c = xp.shape
    for i in range(window[0]):
        for j in range(window[1]):
            yield i, j, lax.slice(xp, (0, i, j, 0),
                                  (b, i + sh * (ho - 1) + 1, j + sw * (wo - 1) + 1, c),
                                  (1, sh, sw, 1))


def _reduce_max(x, window, strides, pads):
    xp = _padded(x, pads)
    y = None
    for _, _, tap in _offsets(xp, window, strides, _out_hw(xp.shape[1:3], window, strides)):
        y = tap if y is None else jnp.maximum(y, tap)
    return y


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def _max_pool(x, window, strides, pads):
    return _reduce_max(x, window, strides, pads)


def _fwd(x, window, strides, pads):
    y = _reduce_max(x, window, strides, pads)
    return y, (x, y)


def _bwd(window, strides, pads, res, g):
    x, y = res
    xp = _padded(x, pads)
    b, ho, wo, c = y.shape
    (sh, sw), (kh, kw) = strides, window
    # The first offset (i * kw + j) whose input is the maximum, once per output; float32 and
    # materialised, or XLA recomputes it inside every phase's terms.
    first = jnp.full(y.shape, kh * kw, jnp.float32)
    for i, j, tap in reversed(list(_offsets(xp, window, strides, (ho, wo)))):
        first = jnp.where(tap == y, jnp.float32(i * kw + j), first)
    first = materialize(first)
    # The sums in float32 whatever g's dtype: XLA's CPU code for bfloat16 sums is slower.
    out_dtype = g.dtype
    g = materialize(g.astype(jnp.promote_types(g.dtype, jnp.float32)))
    zero = jnp.zeros((), g.dtype)
    mh, mw = -(-xp.shape[1] // sh), -(-xp.shape[2] // sw)  # each phase's rows, columns
    rows = []
    for p in range(sh):
        phases = []
        for q in range(sw):
            acc = jnp.zeros((b, mh, mw, c), g.dtype)
            for i in range(p, kh, sh):
                for j in range(q, kw, sw):
                    # output (oh, ow) came from padded input (sh*oh + i, sw*ow + j): phase
                    # (p, q), index (oh + i // sh, ow + j // sw)
                    acc = acc + lax.pad(jnp.where(first == i * kw + j, g, zero), zero, (
                        (0, 0, 0), (i // sh, mh - ho - i // sh, 0),
                        (j // sw, mw - wo - j // sw, 0), (0, 0, 0)))
            phases.append(acc)
        rows.append(jnp.stack(phases, axis=3))  # [B, mh, mw, sw, C]
    dxp = jnp.stack(rows, axis=2).reshape(b, mh * sh, mw * sw, c)  # (mh, p, mw, q)
    (pt, _), (pl, _) = pads
    return (dxp[:, pt:pt + x.shape[1], pl:pl + x.shape[2], :].astype(out_dtype),)


_max_pool.defvjp(_fwd, _bwd)
