"""Feature pyramid as the PyTorch RetinaNet reference: P3-P5 top-down, P6/P7 from C5.

Layer names follow the reference (`P5_1` lateral, `P5_2` output, ..., `P6`, `P7_2`) so its
checkpoints map one to one. Only the requested levels are computed (and get parameters).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from distinajax.models.layers import conv

# PyTorch's default conv init is kaiming_uniform(a=sqrt(5)); a fan-in uniform of scale 1/3
# is that distribution.
torch_default_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def upsample_to(x: jax.Array, like: jax.Array) -> jax.Array:
    """Nearest-neighbour x2 upsampling of [B, h, w, C], cropped to `like`'s [H, W].

    On canvases that are multiples of 32 the crop is a no-op; on odd sizes it keeps the
    top-left aligned grid, which is what nearest upsampling followed by a crop means.
    """
    x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    return x[:, : like.shape[1], : like.shape[2], :]


class FPN(nn.Module):
    """C3, C4, C5 -> {"P3".."P7"} restricted to `levels`; every output has `channels`."""

    levels: Sequence[int] = (3, 4, 5, 6, 7)
    channels: int = 256
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)

    @nn.compact
    def __call__(self, feats: dict[str, jax.Array]) -> dict[str, jax.Array]:
        levels = set(self.levels)
        c = self.channels
        mk = lambda k, s, name: conv(  # noqa: E731
            c, k, s, name=name, dtype=self.dtype, kernel_init=torch_default_init,
            conv_impl=self.conv_impl,
        )
        out: dict[str, jax.Array] = {}
        need4 = bool(levels & {3, 4})
        need5 = bool(levels & {3, 4, 5})
        if need5:
            p5 = mk(1, 1, "P5_1")(feats["C5"])
            if 5 in levels:
                out["P5"] = mk(3, 1, "P5_2")(p5)
            if need4:
                p4 = mk(1, 1, "P4_1")(feats["C4"]) + upsample_to(p5, feats["C4"])
                if 4 in levels:
                    out["P4"] = mk(3, 1, "P4_2")(p4)
                if 3 in levels:
                    p3 = mk(1, 1, "P3_1")(feats["C3"]) + upsample_to(p4, feats["C3"])
                    out["P3"] = mk(3, 1, "P3_2")(p3)
        if levels & {6, 7}:
            p6 = mk(3, 2, "P6")(feats["C5"])
            if 6 in levels:
                out["P6"] = p6
            if 7 in levels:
                out["P7"] = mk(3, 2, "P7_2")(nn.relu(p6))
        return {f"P{lv}": out[f"P{lv}"] for lv in sorted(levels)}
