"""Building blocks shared by the backbone, FPN and heads.

Convolutions use explicit symmetric padding (k // 2 on every side), as PyTorch does. XLA's
`SAME` pads stride-2 convolutions on even inputs only at the bottom/right, which shifts every
feature by half a pixel and silently breaks imported torchvision weights.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from distinajax.models.conv_tuner import conv_general_dilated_for, conv_levels_for

Dtype = Any

# torchvision initialises conv kernels with kaiming_normal_(mode="fan_out", relu).
kaiming_fan_out = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _keep_bias_float32(inputs, kernel, bias, dtype=None):
    """nn.Conv's `promote_dtype`, except that the bias stays float32 (see `Conv`)."""
    return inputs.astype(dtype), kernel.astype(dtype), bias


class Conv(nn.Conv):
    """`nn.Conv` that adds its float32 bias in float32 and returns `dtype`, and that takes a
    list of inputs (a head's pyramid levels) to run with the one kernel.

    nn.Conv rounds the bias to `dtype` and adds it there, so in a bfloat16 model the bias
    gradient is a bfloat16 sum over every output position. XLA's CPU compiler turns that
    into a scalar reduce-window tree instead of a library reduction: 5.6-6.9 ms for one head
    layer at P3 (40x128x256) against 0.4 ms for the same sum in float32 (AMD Zen 5). Here the
    sum is rounded to `dtype` once, the bias itself not at all, and the bias gradient sums in
    float32. In float32 nothing changes. Parameters, names and shapes are nn.Conv's.

    A list of inputs [B, H_l, W_l, Cin] gives the list of outputs, each as the call on that
    input alone would, with the same parameters. With `conv_levels` (conv_impl=auto) the
    kernel's weight gradient over all of them may run as one (conv_impl.conv_levels_planned).
    """

    promote_dtype: Any = _keep_bias_float32
    # conv_tuner.conv_levels_for(conv_impl): one kernel over several inputs; None: one by one
    conv_levels: Callable[..., list[jax.Array]] | None = None

    @nn.compact
    def __call__(self, inputs: jax.Array | Sequence[jax.Array]) -> Any:
        if isinstance(inputs, (list, tuple)):
            return self._levels(list(inputs))
        y = super().__call__(inputs)  # float32 where a float32 bias was added
        return y.astype(self.dtype or inputs.dtype)

    def _levels(self, xs: list[jax.Array]) -> list[jax.Array]:
        """nn.Conv's parameters (same names, shapes and init order) and its 2-D shared-weight
        convolution, for the forms this project's layers use (explicit padding pairs)."""
        if not xs:
            raise ValueError(f"{self.name}: an empty list of inputs")
        unsupported = (self.mask is not None or self.feature_group_count != 1
                       or not self.shared_weights or isinstance(self.padding, str)
                       or self.input_dilation not in (None, 1, (1, 1))
                       or self.kernel_dilation not in (None, 1, (1, 1)))
        if unsupported or any(x.ndim != 4 for x in xs):
            raise ValueError(f"{self.name}: a list of inputs takes 2-D [B, H, W, C] inputs "
                             "and a plain convolution (explicit padding, no mask, groups or "
                             "dilation); call it on each input instead")
        cin = xs[0].shape[-1]
        kernel = self.param("kernel", self.kernel_init, (*self.kernel_size, cin, self.features),
                            self.param_dtype)
        bias = (self.param("bias", self.bias_init, (self.features,), self.param_dtype)
                if self.use_bias else None)
        dtype = self.dtype or jnp.result_type(xs[0], kernel)
        kernel = kernel.astype(dtype)
        xs = [x.astype(dtype) for x in xs]
        strides = self.strides or 1
        strides = tuple(strides) if isinstance(strides, Sequence) else (strides,) * 2
        pad = self.padding
        pad = ((pad, pad),) * 2 if isinstance(pad, int) else pad
        args = (strides, pad)
        kw = dict(dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=self.precision)
        if self.conv_levels is not None:
            ys = self.conv_levels(xs, kernel, *args, **kw)
        else:
            run = self.conv_general_dilated or lax.conv_general_dilated
            ys = [run(x, kernel, *args, **kw) for x in xs]
        if bias is not None:
            ys = [y + bias for y in ys]  # float32 bias: float32 sums (see above)
        return [y.astype(dtype) for y in ys]


def conv(
    features: int,
    kernel: int,
    stride: int = 1,
    *,
    bias: bool = True,
    name: str | None = None,
    dtype: Dtype = jnp.float32,
    kernel_init: Any = kaiming_fan_out,
    bias_init: Any = nn.initializers.zeros,
    padding: int | None = None,
    conv_impl: str = "xla",
) -> Conv:
    """A k x k `Conv` (nn.Conv) with PyTorch's symmetric padding; parameters stay float32.

    `conv_impl` names the convolution it runs (models/conv_impl.py: "xla", "matmul_wgrad",
    "auto"); only the gradients differ, the parameters (names, shapes, init) are the same.
    """
    pad = kernel // 2 if padding is None else padding
    return Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=bias,
        kernel_init=kernel_init,
        bias_init=bias_init,
        dtype=dtype,
        param_dtype=jnp.float32,
        conv_general_dilated=conv_general_dilated_for(conv_impl),
        conv_levels=conv_levels_for(conv_impl),
        name=name,
    )


class FrozenBatchNorm(nn.Module):
    """BatchNorm that always normalises with its running averages (torchvision's frozen BN).

    Batch statistics never enter: not in training, not in the running averages, which stay
    exactly as loaded. `scale`/`bias` are parameters; with `trainable=False` their gradient
    is stopped, so an optimiser leaves them as they are.
    """

    epsilon: float = 1e-5
    trainable: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if not self.trainable:
            scale, bias = jax.lax.stop_gradient(scale), jax.lax.stop_gradient(bias)
        # Fold into one multiply-add: cheaper than normalising then scaling.
        mul = scale * jax.lax.rsqrt(var.value + self.epsilon)
        add = bias - mean.value * mul
        # In float32, rounded to dtype once at the end: the scale and bias gradients then sum
        # in float32, which XLA's CPU compiler runs as a library reduction (a bfloat16 sum
        # becomes a slow reduce-window tree; see `Conv`).
        return (x.astype(jnp.float32) * mul + add).astype(self.dtype)


def norm(
    kind: str,
    train: bool,
    *,
    name: str,
    trainable_affine: bool = True,
    groups: int = 32,
    channels: int | None = None,
    zero_init: bool = False,
    dtype: Dtype = jnp.float32,
) -> nn.Module:
    """The configured normalisation layer: `frozen`, `batch` or `group`.

    All kinds keep torchvision's layout under one name (`scale`, `bias`, and `mean`/`var` in
    `batch_stats` for the BatchNorm kinds), so imported weights land without renaming.
    `zero_init` starts the last norm of a residual branch at zero (GroupNorm / batch BN from
    scratch), so each block starts as the identity.
    """
    scale_init = nn.initializers.zeros if zero_init else nn.initializers.ones
    if kind == "frozen":
        return FrozenBatchNorm(trainable=trainable_affine, dtype=dtype, name=name)
    if kind == "batch":
        return nn.BatchNorm(
            use_running_average=not train,
            momentum=0.9,  # PyTorch's momentum 0.1
            epsilon=1e-5,
            scale_init=scale_init,
            dtype=dtype,
            param_dtype=jnp.float32,
            name=name,
        )
    if kind == "group":
        g = groups
        if channels is not None:
            g = min(groups, channels)
            while channels % g:
                g -= 1
        return nn.GroupNorm(
            num_groups=g,
            epsilon=1e-5,
            scale_init=scale_init,
            dtype=dtype,
            param_dtype=jnp.float32,
            name=name,
        )
    raise ValueError(f"unknown norm {kind!r}; valid: ['frozen', 'batch', 'group']")


@jax.custom_jvp
def materialize(x: jax.Array) -> jax.Array:
    """x, computed once into memory on CPU: an identity (its derivative too) that XLA's CPU
    compiler does not recompute inside each consumer.

    That compiler drops `lax.optimization_barrier` before fusion and copies a cheap
    elementwise producer into every consumer. Across a ResNet stage the block outputs
    relu(bn(y) + shortcut) chain, so each consumer of a block output recomputes the
    stage's earlier blocks from their convolution outputs, and one that reads it transposed
    (the channel-major copy of a weight gradient, XLA's own weight-gradient convolution)
    does so with strided reads: on a 2-core AMD Zen 5, 658 ms of thunk time in ResNet-50's
    float32 train step at 320x1024 went to such copies (docs/machines.md). XLA's fusion
    does not copy an expensive op such as a division into several consumers, and
    x / (x * 0 + 1) is x for every finite x (an infinite one becomes NaN). Other
    platforms, and integer arrays, get x unchanged.
    """
    if not jnp.issubdtype(x.dtype, jnp.floating):
        return x
    return lax.platform_dependent(x, cpu=lambda v: v / (v * 0 + 1), default=lambda v: v)


@materialize.defjvp
def _materialize_jvp(primals: tuple[jax.Array], tangents: tuple[jax.Array]
                     ) -> tuple[jax.Array, jax.Array]:
    return materialize(primals[0]), tangents[0]
