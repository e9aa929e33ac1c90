"""A 3x3 stride-1 convolution's three passes as Winograd F(2x2, 3x3) products (the "wino" form).

Each 2x2 tile of the output is computed from the 4x4 tile of the padded input under it:

    Y_t = A^T [ (G w G^T) * (B^T d_t B) ] A      (* elementwise over the 4x4 positions)

so the convolution becomes 16 independent products, one per position (a, b) of the
transformed tile: M[ab] = V[ab] @ U[ab], with V [16, T, Cin] the transformed input tiles
(T = B * ceil(Ho/2) * ceil(Wo/2)) and U [16, Cin, Cout] the transformed kernel. That is
16 * T * Cin * Cout multiply-adds against 9 * 4T * Cin * Cout for the direct convolution:
2.25x fewer, paid for by the transforms (additions over the tiles, memory-bound). The
transposed pipeline gives the gradients the same saving:

    input    dX = the forward with the flipped, channel-swapped kernel (stride 1)
    weight   dW = G^T [ sum_t (B^T d_t B) * (A dY_t A^T) ] G     16 products [Cin, T] @ [T, Cout]

The transforms run in float32 and their results are rounded to the operands' dtype before the
products (bfloat16 x bfloat16 -> float32 in a bfloat16 model), so a bfloat16 "wino"
convolution rounds transformed tiles where the direct one rounds the input: its error against
float32 is about 1.5x the direct bfloat16 convolution's (tests/test_winograd.py). In float32
the results agree with lax's to float32 round-off. F(2x2, 3x3)'s matrices hold only 0, +-1
and +-1/2; larger tiles (F(4x4, 3x3): 4x fewer multiply-adds) have entries up to 8 and lose
bfloat16's precision, so they are not offered.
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


def _tiles(n_out: int) -> int:
    return -(-n_out // 2)


def transform_input(x: jax.Array, pads: Pads, out_hw: Sequence[int], dtype,
                    channel_major: bool = False) -> jax.Array:
    """x [B, H, W, C] -> V [16, T, C] (or [16, C, T] with `channel_major`, for the weight
    gradient's products), T = B * th * tw tiles of the padded input, in `dtype`."""
    b, c = x.shape[0], x.shape[-1]
    th, tw = _tiles(out_hw[0]), _tiles(out_hw[1])
    (top, bottom), (left, right) = pads
    h, w = x.shape[1:3]
    # Pad (or crop) to the 2 * tiles + 2 rows and columns the tiles read.
    hi_h, hi_w = 2 * th + 2 - h - top, 2 * tw + 2 - w - left
    del bottom, right  # beyond the output's rows they would only be cropped again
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
    shape = (16, c, b * th * tw) if channel_major else (16, b * th * tw, c)
    return jnp.stack(v).reshape(shape).astype(dtype)


def transform_kernel(w: jax.Array, dtype, flip: bool = False) -> jax.Array:
    """w [3, 3, Cin, Cout] -> U = G w G^T [16, Cin, Cout] in `dtype`; with `flip`, of the
    kernel flipped in space (G's columns reversed: no copy of the kernel)."""
    g = G[:, ::-1] if flip else G
    wf = w.astype(jnp.float32)
    u = []
    for r in _combine(g, [wf[i] for i in range(3)]):
        u += _combine(g, [r[j] for j in range(3)])
    return jnp.stack(u).astype(dtype)


def transform_output(m: jax.Array, batch: int, out_hw: Sequence[int]) -> jax.Array:
    """M [16, T, Cout] (float32) -> Y [B, Ho, Wo, Cout] = A^T M A per tile."""
    ho, wo = out_hw
    th, tw = _tiles(ho), _tiles(wo)
    cout = m.shape[-1]
    m = m.reshape(4, 4, batch, th, tw, cout)
    ys = [jnp.stack(_combine(AT, [r[j] for j in range(4)]), axis=3)  # [B, th, tw, 2, Cout]
          for r in _combine(AT, [m[i] for i in range(4)])]
    y = jnp.stack(ys, axis=2).reshape(batch, 2 * th, 2 * tw, cout)  # (th, p, tw, q)
    return y[:, :ho, :wo]


def _out_hw(in_hw: Sequence[int], pads: Pads) -> tuple[int, int]:
    return (in_hw[0] + sum(pads[0]) - 2, in_hw[1] + sum(pads[1]) - 2)


def _products(v: jax.Array, u: jax.Array, u_dim: int, precision) -> jax.Array:
    """M[ab] = V[ab] @ U[ab] over the 16 positions, contracting U's dimension `u_dim`
    (1: [Cin, Cout] as it is; 2: its transpose), float32 results [16, T, ...]."""
    return lax.dot_general(v, u, (((2,), (u_dim,)), ((0,), (0,))), precision=precision,
                           preferred_element_type=jnp.float32)


def forward(x: jax.Array, w: jax.Array, pads: Pads, precision=None,
            out_dtype=None) -> jax.Array:
    """y [B, Ho, Wo, Cout] = conv(x [B, H, W, Cin], w [3, 3, Cin, Cout]), stride 1."""
    cdt = jnp.result_type(x.dtype, w.dtype)
    ho, wo = _out_hw(x.shape[1:3], pads)
    m = _products(transform_input(x, pads, (ho, wo), cdt), transform_kernel(w, cdt), 1,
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
    v = transform_input(g, full, (h, wd), cdt)  # [16, T, Cout]
    m = _products(v, transform_kernel(w, cdt, flip=True), 2, precision)  # [16, T, Cin]
    return transform_output(m, g.shape[0], (h, wd)).astype(cdt)


def weight_grad(x: jax.Array, g: jax.Array, pads: Pads, precision=None) -> jax.Array:
    """dL/dW [3, 3, Cin, Cout] (float32) from x [B, H, W, Cin] and g [B, Ho, Wo, Cout]."""
    b, ho, wo, cout = g.shape
    th, tw = _tiles(ho), _tiles(wo)
    cdt = jnp.result_type(x.dtype, g.dtype)
    vt = transform_input(x, pads, (ho, wo), cdt, channel_major=True)  # [16, Cin, T]
    gp = lax.pad(g.astype(jnp.float32), jnp.zeros((), jnp.float32),
                 ((0, 0, 0), (0, 2 * th - ho, 0), (0, 2 * tw - wo, 0), (0, 0, 0)))
    gt = gp.reshape(b, th, 2, tw, 2, cout)
    a = AT.T  # the output transform's transpose, [4, 2]
    dm = []
    for r in _combine(a, [gt[:, :, p] for p in range(2)]):  # [B, th, tw, 2, Cout]
        dm += _combine(a, [r[:, :, :, q] for q in range(2)])
    dm = jnp.stack(dm).reshape(16, b * th * tw, cout).astype(cdt)
    du = lax.dot_general(vt, dm, (((2,), (1,)), ((0,), (0,))), precision=precision,
                         preferred_element_type=jnp.float32)  # [16, Cin, Cout]
    du = du.reshape(4, 4, *du.shape[1:])
    dw = [jnp.stack(_combine(G.T, [r[j] for j in range(4)]))  # [3, Cin, Cout]
          for r in _combine(G.T, [du[i] for i in range(4)])]
    return jnp.stack(dw)
