"""Detection heads. Each is applied to every pyramid level with the same weights.

Every head maps one level's features [B, H, W, C] to per-anchor outputs [B, H*W*A, D],
ordered row-major over positions, then the A anchors: the PyTorch reference's order. Given
the list of levels, a head returns the list of their outputs, each as the call on that level
alone gives: the convolutions then see every level at once, so that a layer's weight
gradient over the levels can run as one (layers.Conv, conv_impl=auto).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from distinajax.models.layers import conv, kaiming_fan_out, norm

zeros = nn.initializers.zeros


Levels = jax.Array | list[jax.Array]  # one level's features, or every level's


def _each(f: Callable[[jax.Array], Any], x: Levels) -> Any:
    """f on one level, or on each of a list of levels."""
    return [f(v) for v in x] if isinstance(x, (list, tuple)) else f(x)


def _flatten(x: Levels, per_anchor: int) -> Levels:
    """[B, H, W, A * D] -> [B, H * W * A, D] (float32 for losses), per level."""
    return _each(lambda v: v.reshape(v.shape[0], -1, per_anchor).astype(jnp.float32), x)


class ConvTrunk(nn.Module):
    """`depth` x (3x3 conv + ReLU), named conv1..convN as the reference."""

    depth: int = 4
    channels: int = 256
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)

    @nn.compact
    def __call__(self, x: Levels) -> Levels:
        for i in range(self.depth):
            x = _each(nn.relu, conv(self.channels, 3, name=f"conv{i + 1}", dtype=self.dtype,
                                    conv_impl=self.conv_impl)(x))
        return x


class ClassificationHead(nn.Module):
    """[B, H, W, C] -> logits [B, H*W*A, K]; output bias -log((1 - p) / p), kernel zero."""

    num_anchors: int
    num_classes: int
    channels: int = 256
    depth: int = 4
    prior_prob: float = 0.01
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)

    @nn.compact
    def __call__(self, x: Levels) -> Levels:
        x = ConvTrunk(self.depth, self.channels, self.dtype, self.conv_impl, name="trunk")(x)
        bias = -math.log((1.0 - self.prior_prob) / self.prior_prob)
        x = conv(
            self.num_anchors * self.num_classes, 3, name="output", dtype=self.dtype,
            kernel_init=zeros, bias_init=nn.initializers.constant(bias),
            conv_impl=self.conv_impl,
        )(x)
        return _flatten(x, self.num_classes)


class RegressionHead(nn.Module):
    """[B, H, W, C] -> [B, H*W*A, D]; D = 4 box deltas, 5 = deltas + distance (BBoxExt), or
    6 = deltas + distance + log-scale (BBoxExt with `model.distance_uncertainty`)."""

    num_anchors: int
    outputs: int = 4
    channels: int = 256
    depth: int = 4
    distance_bias_init: float = 0.0
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)
    log_scale_init: float = 0.0  # bias of the sixth channel (outputs == 6)

    @nn.compact
    def __call__(self, x: Levels) -> Levels:
        x = ConvTrunk(self.depth, self.channels, self.dtype, self.conv_impl, name="trunk")(x)
        bias = jnp.zeros((self.outputs,), jnp.float32)
        if self.outputs >= 5:  # the fifth channel of every anchor is the distance
            bias = bias.at[4].set(self.distance_bias_init)
        if self.outputs == 6:  # the sixth, its log-scale
            bias = bias.at[5].set(self.log_scale_init)
        bias_init = lambda key, shape, dtype=jnp.float32: jnp.tile(  # noqa: E731
            bias, shape[0] // self.outputs
        ).astype(dtype)
        x = conv(
            self.num_anchors * self.outputs, 3, name="output", dtype=self.dtype,
            kernel_init=zeros, bias_init=bias_init, conv_impl=self.conv_impl,
        )(x)
        return _flatten(x, self.outputs)


DistanceOut = jax.Array | tuple[jax.Array, jax.Array]


class _DistanceOutput(nn.Module):
    """The shared last layer of all distance heads: 3x3 conv to A values, metres.

    With `log_scale_init` (a float, `model.distance_uncertainty` on) a sibling 3x3 conv
    `log_scale` beside `output` gives A log-scales (log metres) from the same features, and
    the call returns (distance [B, N], log_scale [B, N]). A sibling rather than an extra
    channel of `output`: `output` keeps the paper's shape, so weights of a plain model
    (a reference .pth, a run folder) still load into it, and the log-scale gets its own
    initialisation (kernel 0, bias log(sigma_init): every anchor starts at sigma_init).
    """

    num_anchors: int
    bias_init: float = 0.0
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)
    log_scale_init: float | None = None  # None: no log-scale output (the paper)
    # metres per unit of the conv's output (model.distance_output_scale; 1 = the paper). Adam
    # moves every weight about a learning rate per step, so the output moves `scale` times
    # faster in metres; the initial output stays bias_init.
    output_scale: float = 1.0

    @nn.compact
    def __call__(self, x: Levels) -> DistanceOut | list[DistanceOut]:
        d = conv(
            self.num_anchors, 3, name="output", dtype=self.dtype,
            kernel_init=nn.initializers.normal(0.01),
            bias_init=nn.initializers.constant(self.bias_init / self.output_scale),
            conv_impl=self.conv_impl,
        )(x)
        d = _each(lambda v: v[..., 0], _flatten(d, 1))
        if self.output_scale != 1.0:  # the paper's program stays exactly as it was
            d = _each(lambda v: v * self.output_scale, d)
        if self.log_scale_init is None:
            return d
        s = conv(
            self.num_anchors, 3, name="log_scale", dtype=self.dtype, kernel_init=zeros,
            bias_init=nn.initializers.constant(self.log_scale_init), conv_impl=self.conv_impl,
        )(x)
        s = _each(lambda v: v[..., 0], _flatten(s, 1))
        return list(zip(d, s, strict=True)) if isinstance(d, list) else (d, s)


class BaseConvDistanceHead(nn.Module):
    """`base`: 4 x (conv + ReLU), then the output conv. `deep`: the same with 7."""

    num_anchors: int
    channels: int = 256
    depth: int = 4
    bias_init: float = 0.0
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)
    log_scale_init: float | None = None  # _DistanceOutput's; None: no log-scale
    output_scale: float = 1.0  # _DistanceOutput's: metres per unit of the last conv

    @nn.compact
    def __call__(self, x: Levels, train: bool = False) -> DistanceOut | list[DistanceOut]:
        x = ConvTrunk(self.depth, self.channels, self.dtype, self.conv_impl, name="trunk")(x)
        return _DistanceOutput(self.num_anchors, self.bias_init, self.dtype, self.conv_impl,
                               self.log_scale_init, self.output_scale, name="head")(x)


class BottleneckDistanceHead(nn.Module):
    """1x1 conv C->128 + ReLU, 3 x (3x3 conv + norm + ReLU) 128->256->256->256, output conv.

    The paper uses BatchNorm here; with a `group` backbone it follows as GroupNorm.
    """

    num_anchors: int
    channels: int = 256
    norm_kind: str = "batch"
    bias_init: float = 0.0
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)
    log_scale_init: float | None = None  # _DistanceOutput's; None: no log-scale
    output_scale: float = 1.0  # _DistanceOutput's: metres per unit of the last conv

    @nn.compact
    def __call__(self, x: Levels, train: bool = False) -> DistanceOut | list[DistanceOut]:
        x = _each(nn.relu, conv(128, 1, name="reduce", dtype=self.dtype,
                                conv_impl=self.conv_impl)(x))
        for i in range(3):
            x = conv(self.channels, 3, bias=False, name=f"conv{i + 1}", dtype=self.dtype,
                     conv_impl=self.conv_impl)(x)
            # one norm module over the levels in turn: a BatchNorm's statistics per level,
            # its running averages updated level after level, as per-level calls do
            bn = norm(self.norm_kind, train, name=f"bn{i + 1}", channels=self.channels,
                      dtype=self.dtype)
            x = _each(lambda v, bn=bn: nn.relu(bn(v)), x)
        return _DistanceOutput(self.num_anchors, self.bias_init, self.dtype, self.conv_impl,
                               self.log_scale_init, self.output_scale, name="head")(x)


class CBAM(nn.Module):
    """Channel attention (shared MLP C->16->C over avg and max pools) then spatial (7x7)."""

    reduced: int = 16
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        # No biases in the MLP or the spatial conv, as the reference's CBAM.
        fc1 = nn.Dense(self.reduced, use_bias=False, dtype=self.dtype, name="mlp_fc1")
        fc2 = nn.Dense(c, use_bias=False, dtype=self.dtype, name="mlp_fc2")
        mlp = lambda v: fc2(nn.relu(fc1(v)))  # noqa: E731
        avg = jnp.mean(x, axis=(1, 2), keepdims=True)
        mx = jnp.max(x, axis=(1, 2), keepdims=True)
        x = x * nn.sigmoid(mlp(avg) + mlp(mx))
        desc = jnp.concatenate(
            [jnp.mean(x, axis=-1, keepdims=True), jnp.max(x, axis=-1, keepdims=True)], axis=-1
        )
        att = conv(1, 7, bias=False, name="spatial", dtype=self.dtype,
                   kernel_init=kaiming_fan_out, conv_impl=self.conv_impl)(desc)
        return x * nn.sigmoid(att)


class CBAMDistanceHead(nn.Module):
    """4 x (3x3 conv + CBAM), then the output conv (the reference has no ReLU here: the
    attention's sigmoid gates are the only non-linearity between the convs)."""

    num_anchors: int
    channels: int = 256
    depth: int = 4
    bias_init: float = 0.0
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)
    log_scale_init: float | None = None  # _DistanceOutput's; None: no log-scale
    output_scale: float = 1.0  # _DistanceOutput's: metres per unit of the last conv

    @nn.compact
    def __call__(self, x: Levels, train: bool = False) -> DistanceOut | list[DistanceOut]:
        for i in range(self.depth):
            x = conv(self.channels, 3, name=f"conv{i + 1}", dtype=self.dtype,
                     conv_impl=self.conv_impl)(x)
            x = _each(CBAM(dtype=self.dtype, conv_impl=self.conv_impl, name=f"cbam{i + 1}"), x)
        return _DistanceOutput(self.num_anchors, self.bias_init, self.dtype, self.conv_impl,
                               self.log_scale_init, self.output_scale, name="head")(x)


class DynamicBranchingDistanceHead(nn.Module):
    """A local branch (2 x conv + ReLU) and a global one (pool -> C->128->C), mixed by a
    per-image softmax gate over the two (dense C->2 on the pooled input), then output conv."""

    num_anchors: int
    channels: int = 256
    bias_init: float = 0.0
    dtype: Any = jnp.float32
    conv_impl: str = "xla"  # which convolution (models/conv_impl.py)
    log_scale_init: float | None = None  # _DistanceOutput's; None: no log-scale
    output_scale: float = 1.0  # _DistanceOutput's: metres per unit of the last conv

    @nn.compact
    def __call__(self, x: Levels, train: bool = False) -> DistanceOut | list[DistanceOut]:
        c = self.channels
        local = _each(nn.relu, conv(c, 3, name="local1", dtype=self.dtype,
                                    conv_impl=self.conv_impl)(x))
        local = _each(nn.relu, conv(c, 3, name="local2", dtype=self.dtype,
                                    conv_impl=self.conv_impl)(local))
        fc1 = nn.Dense(128, dtype=self.dtype, name="global_fc1")
        fc2 = nn.Dense(c, dtype=self.dtype, name="global_fc2")
        gate_fc = nn.Dense(2, dtype=self.dtype, name="gate")

        def mix(x: jax.Array, local: jax.Array) -> jax.Array:
            pooled = jnp.mean(x, axis=(1, 2))  # [B, C_in]
            glob = fc2(nn.relu(fc1(pooled)))  # [B, C]
            gate = nn.softmax(gate_fc(pooled), axis=-1)
            return (gate[:, None, None, 0:1] * local
                    + gate[:, None, None, 1:2] * glob[:, None, None, :])

        mixed = ([mix(a, b) for a, b in zip(x, local, strict=True)]
                 if isinstance(x, (list, tuple)) else mix(x, local))
        return _DistanceOutput(self.num_anchors, self.bias_init, self.dtype, self.conv_impl,
                               self.log_scale_init, self.output_scale, name="head")(mixed)


def make_distance_head(
    kind: str,
    num_anchors: int,
    *,
    channels: int = 256,
    norm_kind: str = "batch",
    bias_init: float = 0.0,
    dtype: Any = jnp.float32,
    conv_impl: str = "xla",
    log_scale_init: float | None = None,
    output_scale: float = 1.0,
    name: str = "distance_head",
    remat: bool = False,
) -> nn.Module:
    """Builds one of the five distance heads by its config name. With `log_scale_init` the
    head returns (distance, log_scale), both [B, N] (see _DistanceOutput). `remat`: the
    head recomputes its activations in the backward pass (same parameters)."""
    kw: dict[str, Any] = dict(dtype=dtype, conv_impl=conv_impl, log_scale_init=log_scale_init,
                              output_scale=output_scale, name=name)
    if kind == "bottleneck":
        head_norm = "group" if norm_kind == "group" else "batch"
        cls, args = BottleneckDistanceHead, (num_anchors, channels, head_norm, bias_init)
    else:
        cls, args = {
            "base": (BaseConvDistanceHead, (num_anchors, channels, 4, bias_init)),
            "deep": (BaseConvDistanceHead, (num_anchors, channels, 7, bias_init)),
            "cbam": (CBAMDistanceHead, (num_anchors, channels, 4, bias_init)),
            "dynamicbranching": (DynamicBranchingDistanceHead,
                                 (num_anchors, channels, bias_init)),
        }.get(kind, (None, ()))
    if cls is not None:
        if remat:  # `train` (argument 2, after self and x) selects code: static
            cls = nn.remat(cls, static_argnums=(2,))
        return cls(*args, **kw)
    raise ValueError(
        f"unknown distance head {kind!r}; valid: "
        "['base', 'deep', 'bottleneck', 'cbam', 'dynamicbranching']"
    )
