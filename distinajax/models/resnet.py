"""ResNet-18/34/50/101/152 backbone with torchvision's structure and parameter layout.

Parameter tree (torchvision key -> here): `conv1.weight` -> `conv1/kernel` (OIHW -> HWIO),
`bn1.weight/bias` -> `bn1/scale/bias`, `bn1.running_mean/var` -> batch_stats `bn1/mean/var`,
`layerL.B.convK` -> `layerL_B/convK`, `layerL.B.downsample.0/1` -> `layerL_B/downsample_0/1`.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from distinajax.models.layers import conv, materialize, norm
from distinajax.models.pooling import max_pool

# depth -> (block kind, blocks per stage)
RESNET_SPECS: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
    152: ("bottleneck", (3, 8, 36, 3)),
}


class BasicBlock(nn.Module):
    planes: int
    stride: int = 1
    norm_kind: str = "batch"
    trainable_affine: bool = True
    groups: int = 32
    zero_init_residual: bool = False
    dtype: Any = jnp.float32
    expansion: int = 1
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        kw = dict(trainable_affine=self.trainable_affine, groups=self.groups, dtype=self.dtype)
        out = conv(self.planes, 3, self.stride, bias=False, name="conv1", dtype=self.dtype,
                   conv_impl=self.conv_impl)(x)
        out = norm(self.norm_kind, train, name="bn1", channels=self.planes, **kw)(out)
        out = nn.relu(out)
        out = conv(self.planes, 3, 1, bias=False, name="conv2", dtype=self.dtype,
                   conv_impl=self.conv_impl)(out)
        out = norm(
            self.norm_kind, train, name="bn2", channels=self.planes,
            zero_init=self.zero_init_residual, **kw,
        )(out)
        shortcut = x
        if self.stride != 1 or x.shape[-1] != self.planes * self.expansion:
            shortcut = conv(
                self.planes * self.expansion, 1, self.stride, bias=False,
                name="downsample_0", dtype=self.dtype, conv_impl=self.conv_impl,
            )(x)
            shortcut = norm(
                self.norm_kind, train, name="downsample_1",
                channels=self.planes * self.expansion, **kw,
            )(shortcut)
        # Computed once: the next blocks read it (layers.materialize).
        return materialize(nn.relu(out + shortcut))


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (carries the stride, as torchvision's ResNet v1.5) -> 1x1 x4."""

    planes: int
    stride: int = 1
    norm_kind: str = "batch"
    trainable_affine: bool = True
    groups: int = 32
    zero_init_residual: bool = False
    dtype: Any = jnp.float32
    expansion: int = 4
    conv_impl: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        kw = dict(trainable_affine=self.trainable_affine, groups=self.groups, dtype=self.dtype)
        width, out_ch = self.planes, self.planes * self.expansion
        out = conv(width, 1, 1, bias=False, name="conv1", dtype=self.dtype,
                   conv_impl=self.conv_impl)(x)
        out = nn.relu(norm(self.norm_kind, train, name="bn1", channels=width, **kw)(out))
        out = conv(width, 3, self.stride, bias=False, name="conv2", dtype=self.dtype,
                   conv_impl=self.conv_impl)(out)
        out = nn.relu(norm(self.norm_kind, train, name="bn2", channels=width, **kw)(out))
        out = conv(out_ch, 1, 1, bias=False, name="conv3", dtype=self.dtype,
                   conv_impl=self.conv_impl)(out)
        out = norm(
            self.norm_kind, train, name="bn3", channels=out_ch,
            zero_init=self.zero_init_residual, **kw,
        )(out)
        shortcut = x
        if self.stride != 1 or x.shape[-1] != out_ch:
            shortcut = conv(
                out_ch, 1, self.stride, bias=False, name="downsample_0", dtype=self.dtype,
                conv_impl=self.conv_impl,
            )(x)
            shortcut = norm(
                self.norm_kind, train, name="downsample_1", channels=out_ch, **kw
            )(shortcut)
        # Computed once: the next blocks read it (layers.materialize).
        return materialize(nn.relu(out + shortcut))


class ResNet(nn.Module):
    """Returns {"C3", "C4", "C5"}: strides 8, 16, 32; NHWC."""

    depth: int = 18
    norm_kind: str = "batch"
    trainable_affine: bool = True
    groups: int = 32
    zero_init_residual: bool = False
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution every conv runs (models/conv_impl.py)
    width: int = 64  # the stem's and first stage's channels, doubled per stage (torchvision)
    # Recompute each block's activations in the backward pass (model.remat): the parameter
    # tree is unchanged (nn.remat keeps the module's name).
    remat: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        if self.depth not in RESNET_SPECS:
            raise ValueError(f"ResNet depth {self.depth} unknown; valid: {sorted(RESNET_SPECS)}")
        kind, counts = RESNET_SPECS[self.depth]
        block_cls = BasicBlock if kind == "basic" else Bottleneck
        if self.remat:  # `train` (argument 2, after self and x) selects code: static
            block_cls = nn.remat(block_cls, static_argnums=(2,))
        x = x.astype(self.dtype)
        w = self.width
        x = conv(w, 7, 2, bias=False, name="conv1", dtype=self.dtype,
                 conv_impl=self.conv_impl)(x)
        x = norm(
            self.norm_kind, train, name="bn1", channels=w,
            trainable_affine=self.trainable_affine, groups=self.groups, dtype=self.dtype,
        )(x)
        x = nn.relu(x)
        # PyTorch's MaxPool2d(3, 2, padding=1) pads with -inf, as max_pool does here;
        # pooling.max_pool: nn.max_pool's values, a faster forward and gradient (its docstring).
        x = max_pool(x, (3, 3), (2, 2), ((1, 1), (1, 1)))
        features = {}
        for stage, (planes, count) in enumerate(zip((w, 2 * w, 4 * w, 8 * w), counts, strict=True)):
            for b in range(count):
                stride = 2 if (stage > 0 and b == 0) else 1
                x = block_cls(
                    planes=planes,
                    stride=stride,
                    norm_kind=self.norm_kind,
                    trainable_affine=self.trainable_affine,
                    groups=self.groups,
                    zero_init_residual=self.zero_init_residual,
                    dtype=self.dtype,
                    conv_impl=self.conv_impl,
                    name=f"layer{stage + 1}_{b}",
                )(x, train)
            if stage >= 1:
                features[f"C{stage + 2}"] = x
        return features
