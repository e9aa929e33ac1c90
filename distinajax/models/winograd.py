"""A 3x3 stride-1 convolution's three passes as Winograd F(2x2, 3x3) products (the "wino" form).

Each 2x2 tile of the output is computed from the 4x4 tile of the padded input under it:

    Y_t = A^T [ (G w G^T) * (B^T d_t B) ] A      (* elementwise over the 4x4 positions)

so the convolution becomes 16 independent products, one per position (a, b) of the
transformed tile: M[ab] = V[ab] @ U[ab], with V[ab] [T, Cin] the transformed input tiles
(T = B * ceil(Ho/2) * ceil(Wo/2)) and U[ab] [Cin, Cout] the transformed kernel. That is
16 * T * Cin * Cout multiply-adds against 9 * 4T * Cin * Cout for the direct convolution:
2.25x fewer, paid for by the transforms (additions over the tiles, memory-bound). The
transposed pipeline gives the gradients the same saving:

    input    dX = the forward with the flipped, channel-swapped kernel (stride 1)
    weight   dW = G^T [ sum_t (B^T d_t B) * (A dY_t A^T) ] G     16 products [Cin, T] @ [T, Cout]

The transforms run in float32 and their results are rounded to the operands' dtype before the
products (bfloat16 x bfloat16 -> float32 in a bfloat16 model), so a bfloat16 "wino"
convolution rounds transformed tiles where the direct one rounds the input: its error against
float32 is 1.0-1.7x the direct bfloat16 convolution's (tests/test_winograd.py). In float32
the results agree with lax's to float32 round-off. The 16 products run as one batched product
in float32 and as 16 separate ones in bfloat16 (`batched`). F(2x2, 3x3)'s matrices hold only
0, +-1 and +-1/2; larger tiles (F(4x4, 3x3): 4x fewer multiply-adds) have entries up to 8 and
lose bfloat16's precision, so they are not offered.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

Pads = tuple[tuple[int, int], tuple[int, int]]

BT = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float32)
G = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32)
AT = np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float32)


def applies(kernel_hw: Sequence[int], strides: Sequence[int],
            dilation: Sequence[int] = (1, 1)) -> bool:
    """Whether the "wino" form runs this convolution: a 3x3 kernel, stride 1, no dilation."""
    return tuple(kernel_hw) == (3, 3) and tuple(strides) == (1, 1) and tuple(dilation) == (1, 1)


def _combine(mat: np.ndarray, xs: list[jax.Array]) -> list[jax.Array]:
    """[sum_u mat[a, u] * xs[u] for each row a]: the transforms' small constant matrices
    applied as additions (a product with K = 3 or 4 would run far below the machine's speed)."""
    out = []
    for row in mat:
        acc = None
        for m, x in zip(row, xs, strict=True):
            if m == 0:
                continue
            t = x if m == 1 else -x if m == -1 else float(m) * x
            acc = t if acc is None else acc + t
        out.append(acc)
    return out


def _combine_planes(mat: np.ndarray, planes: Sequence[jax.Array]) -> list[list[jax.Array]]:
    """4x4 planes (planes[4 * i + j]) with `mat` applied along i: [row a][j]."""
    cols = [_combine(mat, [planes[4 * i + j] for i in range(4)]) for j in range(4)]
    return [[cols[j][a] for j in range(4)] for a in range(mat.shape[0])]


def _tiles(n_out: int) -> int:
    return -(-n_out // 2)


def _input_tiles(x: jax.Array, pads: Pads, out_hw: Sequence[int], dtype,
                 channel_major: bool = False) -> list[jax.Array]:
    """x [B, H, W, C] -> the 16 transformed tile planes V[ab], each [T, C] (or [C, T] with
    `channel_major`, for the weight gradient's products), T = B * th * tw, in `dtype`."""
    b, c = x.shape[0], x.shape[-1]
    th, tw = _tiles(out_hw[0]), _tiles(out_hw[1])
    (top, _), (left, _) = pads
    h, w = x.shape[1:3]
    # Pad (or crop) to the 2 * tiles + 2 rows and columns the tiles read; rows beyond the
    # input's own padding meet only output rows that are cropped again.
    hi_h, hi_w = 2 * th + 2 - h - top, 2 * tw + 2 - w - left
    xf = x.astype(jnp.float32)
    if channel_major:  # [C, B, Hp, Wp]: each V[ab] comes out as [C, T] rows
        xf = jnp.transpose(xf, (3, 0, 1, 2))
        cfg = ((0, 0, 0), (0, 0, 0), (top, hi_h, 0), (left, hi_w, 0))
    else:
        cfg = ((0, 0, 0), (top, hi_h, 0), (left, hi_w, 0), (0, 0, 0))
    xp = lax.pad(xf, jnp.zeros((), jnp.float32), cfg)
    hax = 2 if channel_major else 1
    rows = _combine(BT, [lax.slice_in_dim(xp, u, u + 2 * th - 1, 2, hax) for u in range(4)])
    v = []
    for r in rows:
        v += _combine(BT, [lax.slice_in_dim(r, u, u + 2 * tw - 1, 2, hax + 1) for u in range(4)])
    shape = (c, b * th * tw) if channel_major else (b * th * tw, c)
    return [t.reshape(shape).astype(dtype) for t in v]


def transform_kernel(w: jax.Array, dtype, flip: bool = False) -> jax.Array | list[jax.Array]:
    """w [3, 3, Cin, Cout] -> U = G w G^T [16, Cin, Cout] in `dtype`, stacked where the
    products are batched (`batched`), else its 16 planes; with `flip`, of the kernel flipped
    in space (G's columns reversed: no copy of the kernel)."""
    g = G[:, ::-1] if flip else G
    wf = w.astype(jnp.float32)
    u = []
    for r in _combine(g, [wf[i] for i in range(3)]):
        u += _combine(g, [r[j] for j in range(3)])
    if not batched(dtype):  # no stack to copy (see `batched`)
        return [t.astype(dtype) for t in u]
    return jnp.stack(u).astype(dtype)


def transform_output(m: jax.Array | Sequence[jax.Array], batch: int,
                     out_hw: Sequence[int]) -> jax.Array:
    """M [16, T, Cout] (float32; or its 16 planes) -> Y [B, Ho, Wo, Cout] = A^T M A per
    tile."""
    ho, wo = out_hw
    th, tw = _tiles(ho), _tiles(wo)
    cout = m[0].shape[-1]
    planes = [m[k].reshape(batch, th, tw, cout) for k in range(16)]
    ys = [jnp.stack(_combine(AT, r), axis=3)  # [B, th, tw, 2, Cout]
          for r in _combine_planes(AT, planes)]
    y = jnp.stack(ys, axis=2).reshape(batch, 2 * th, 2 * tw, cout)  # (th, p, tw, q)
    return y[:, :ho, :wo]


def _out_hw(in_hw: Sequence[int], pads: Pads) -> tuple[int, int]:
    return (in_hw[0] + sum(pads[0]) - 2, in_hw[1] + sum(pads[1]) - 2)


def batched(dtype) -> bool:
    """Whether the 16 products run as one batched product over stacked planes (float32) or
    as 16 products of separate planes (bfloat16). Stacking the planes is a copy XLA's CPU
    fusion writes slowly (P3's 16 x [1280, 256]: 2.7-3.4 ms for the stack alone against
    0.3-0.5 ms for the separate planes, Zen 5); bfloat16's faster products make it weigh:
    P3's 3x3 256 -> 256 forward 6.5 against 8.2 ms, 80x256 64 -> 64 3.7 against 6.1, while
    float32 ran as fast either way (11.9 / 12.2, 3.1 / 3.0) or slower separate (5.6 / 4.7).
    In bfloat16 the transformed kernel stays 16 planes too: layer4's 3x3 512 -> 512 forward
    at 10x32 took 3.0-4.3 ms against 6.0-7.0 with the kernel's planes stacked."""
    return jnp.dtype(dtype) != jnp.bfloat16


def _products(v: Sequence[jax.Array], u: jax.Array | Sequence[jax.Array], u_contract: int,
              precision, stack: bool | None = None) -> list[jax.Array]:
    """M[ab] = V[ab] @ U[ab] for the 16 positions: v the 16 planes [T, K], u 16 planes (or
    their stack) whose dimension `u_contract` (0, or 1: transposed) holds K -> 16 float32
    planes, as one batched product or as 16 (`stack`; None: `batched`)."""
    if batched(v[0].dtype) if stack is None else stack:
        us = u if isinstance(u, jax.Array) else jnp.stack(u)
        m = lax.dot_general(jnp.stack(v), us, (((2,), (u_contract + 1,)), ((0,), (0,))),
                            precision=precision, preferred_element_type=jnp.float32)
        return [m[k] for k in range(16)]
    dn = (((1,), (u_contract,)), ((), ()))
    return [lax.dot_general(v[k], u[k], dn, precision=precision,
                            preferred_element_type=jnp.float32) for k in range(16)]


def forward(x: jax.Array, w: jax.Array, pads: Pads, precision=None,
            out_dtype=None) -> jax.Array:
    """y [B, Ho, Wo, Cout] = conv(x [B, H, W, Cin], w [3, 3, Cin, Cout]), stride 1."""
    cdt = jnp.result_type(x.dtype, w.dtype)
    ho, wo = _out_hw(x.shape[1:3], pads)
    m = _products(_input_tiles(x, pads, (ho, wo), cdt), transform_kernel(w, cdt), 0,
                  precision)
    return transform_output(m, x.shape[0], (ho, wo)).astype(out_dtype or cdt)


def input_grad(g: jax.Array, w: jax.Array, in_shape: Sequence[int], pads: Pads,
               precision=None) -> jax.Array:
    """dL/dx [B, H, W, Cin] from g [B, Ho, Wo, Cout]: the forward of g with the flipped,
    channel-swapped kernel over the "full" padding, cropped by the input's padding. The
    kernel is transformed flipped and contracted over its output channels: no transposed copy
    of it (a strided copy of a 3x3 x 512 x 512 kernel cost more than the products)."""
    h, wd = in_shape[1:3]
    cdt = jnp.result_type(g.dtype, w.dtype)
    # The gradient at input row r gathers output rows r - top - 2 .. r - top.
    full = ((2 - pads[0][0], 2 - pads[0][1]), (2 - pads[1][0], 2 - pads[1][1]))
    v = _input_tiles(g, full, (h, wd), cdt)  # 16 x [T, Cout]
    m = _products(v, transform_kernel(w, cdt, flip=True), 1, precision)  # 16 x [T, Cin]
    return transform_output(m, g.shape[0], (h, wd)).astype(cdt)


def weight_grad(x: jax.Array, g: jax.Array, pads: Pads, precision=None) -> jax.Array:
    """dL/dW [3, 3, Cin, Cout] (float32) from x [B, H, W, Cin] and g [B, Ho, Wo, Cout]."""
    return weight_grad_levels([x], [g], [pads], precision)


def weight_grad_levels(xs: Sequence[jax.Array], gs: Sequence[jax.Array], pads: Sequence[Pads],
                       precision=None) -> jax.Array:
    """dL/dW [3, 3, Cin, Cout] (float32) of one kernel applied to several inputs (a head's
    pyramid levels): the sum of every input's weight gradient, as 16 products over the tiles
    of all of them ([Cin, sum T] @ [sum T, Cout]) and one kernel transform, rather than 16
    products and a transform per input and a sum of their results."""
    cdt = jnp.result_type(xs[0].dtype, gs[0].dtype)
    vts, dms = [], []
    a = AT.T  # the output transform's transpose, [4, 2]
    for x, g, pad in zip(xs, gs, pads, strict=True):
        b, ho, wo, cout = g.shape
        th, tw = _tiles(ho), _tiles(wo)
        vts.append(_input_tiles(x, pad, (ho, wo), cdt, channel_major=True))  # 16 x [Cin, T]
        gp = lax.pad(g.astype(jnp.float32), jnp.zeros((), jnp.float32),
                     ((0, 0, 0), (0, 2 * th - ho, 0), (0, 2 * tw - wo, 0), (0, 0, 0)))
        gt = gp.reshape(b, th, 2, tw, 2, cout)
        dm = []
        for r in _combine(a, [gt[:, :, p] for p in range(2)]):  # [B, th, tw, 2, Cout]
            dm += [t.reshape(b * th * tw, cout).astype(cdt)
                   for t in _combine(a, [r[:, :, :, q] for q in range(2)])]
        dms.append(dm)
    vt = [_concat([v[k] for v in vts], 1) for k in range(16)]
    dm = [_concat([d[k] for d in dms], 0) for k in range(16)]
    # Over several inputs the planes are concatenations already: stacking them as well (a
    # second copy) cost float32 more than the batched product saves (a head layer at
    # 320x1024 over P3-P7, forward and both gradients: 97.0 against 62.5 ms, Zen 5).
    planes = _products(vt, dm, 0, precision, stack=None if len(xs) == 1 else False)
    dw = [jnp.stack(_combine(G.T, r))  # [3, Cin, Cout]
          for r in _combine_planes(G.T, planes)]
    return jnp.stack(dw)


def _concat(parts: list[jax.Array], axis: int) -> jax.Array:
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis)
