"""The ResNet backbone (models/resnet.py): feature strides and channels, zero-init residual
blocks, torchvision's parameter counts and layout (traced with `jax.eval_shape`)."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import CANVAS, CHANNELS, KEY, TINY, flat, shapes

from distinajax.config import DEPTHS, ModelConfig
from distinajax.models.resnet import BasicBlock, Bottleneck, ResNet


@functools.cache
def resnet_shapes(depth: int):
    """Full-width ResNet backbone alone: (features, variables) shapes at CANVAS."""
    return jax.eval_shape(
        lambda k: ResNet(depth=depth).init_with_output(k, jnp.zeros((1, *CANVAS, 3))), KEY
    )


@pytest.mark.parametrize("depth", DEPTHS)
def test_resnet_features_strides_and_channels(depth: int) -> None:
    feats, variables = resnet_shapes(depth)
    assert sorted(feats) == ["C3", "C4", "C5"]
    channels = CHANNELS["basic" if depth < 50 else "bottleneck"]
    for (name, stride), c in zip((("C3", 8), ("C4", 16), ("C5", 32)), channels, strict=True):
        assert feats[name].shape == (1, CANVAS[0] // stride, CANVAS[1] // stride, c)
    # The block counts per stage are torchvision's.
    blocks = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3), 101: (3, 4, 23, 3),
              152: (3, 8, 36, 3)}[depth]
    names = set(variables["params"])
    for stage, count in enumerate(blocks, start=1):
        assert f"layer{stage}_{count - 1}" in names and f"layer{stage}_{count}" not in names


@pytest.mark.parametrize("kind", ["batch", "group"])
def test_zero_init_residual_blocks_start_as_identity(kind: str) -> None:
    x = jnp.abs(jax.random.normal(KEY, (1, 4, 4, 8)))  # post-ReLU input: relu(x) == x
    basic = BasicBlock(planes=8, norm_kind=kind, groups=4, zero_init_residual=True)
    bottleneck = Bottleneck(planes=4, norm_kind=kind, groups=2, zero_init_residual=True)
    wide = jnp.abs(jax.random.normal(KEY, (1, 4, 4, 16)))

    @jax.jit
    def run(k):
        return (basic.init_with_output(k, x, train=False)[0],
                bottleneck.init_with_output(k, wide, train=False)[0],
                bottleneck.init_with_output(k, x, train=False)[0])

    same_basic, same_bottleneck, projected = run(KEY)
    np.testing.assert_allclose(same_basic, x, rtol=1e-6)
    np.testing.assert_allclose(same_bottleneck, wide, rtol=1e-6)
    # With a downsample the shortcut is a projection, which is not zero-initialised.
    assert projected.shape == (1, 4, 4, 16) and float(jnp.abs(projected).max()) > 0
    # ModelConfig.zero_init_residual reaches every block.
    seen: list[bool] = []

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, (BasicBlock, Bottleneck)):
            seen.append(context.module.zero_init_residual)
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        shapes(ModelConfig(**TINY, norm=kind, zero_init_residual=True), batch=1)
    assert len(seen) == 8 and all(seen)


def torchvision_resnet_param_count(depth: int) -> int:
    """Parameters of torchvision's resnet<depth> without fc, counted from its architecture:
    conv weights (no biases) and two affine values (weight, bias) per BatchNorm channel."""
    basic = depth < 50
    blocks = {18: (2, 2, 2, 2), 50: (3, 4, 6, 3)}[depth]
    n = 7 * 7 * 3 * 64 + 2 * 64  # conv1 + bn1
    inplanes = 64
    for stage, (planes, count) in enumerate(zip((64, 128, 256, 512), blocks, strict=True)):
        for b in range(count):
            stride = 2 if stage > 0 and b == 0 else 1
            if basic:
                out = planes
                n += 9 * inplanes * planes + 2 * planes + 9 * planes * planes + 2 * planes
            else:
                out = 4 * planes
                n += inplanes * planes + 2 * planes  # conv1 1x1 + bn1
                n += 9 * planes * planes + 2 * planes  # conv2 3x3 + bn2
                n += planes * out + 2 * out  # conv3 1x1 + bn3
            if stride != 1 or inplanes != out:
                n += inplanes * out + 2 * out  # downsample conv 1x1 + bn
            inplanes = out
    return n


@pytest.mark.parametrize(("depth", "published", "fc_in"), [(18, 11_689_512, 512),
                                                            (50, 25_557_032, 2048)])
def test_resnet_parameter_count_is_torchvisions(depth: int, published: int, fc_in: int) -> None:
    expected = torchvision_resnet_param_count(depth)
    # torchvision's published totals include fc (fc_in x 1000 weights + 1000 biases).
    assert expected + fc_in * 1000 + 1000 == published
    if depth == 50:
        assert expected == 23_508_032
    _, variables = resnet_shapes(depth)
    assert sum(p.size for p in jax.tree.leaves(variables["params"])) == expected


def test_resnet50_parameter_layout() -> None:
    _, variables = resnet_shapes(50)
    p, s = flat(variables["params"]), flat(variables["batch_stats"])
    assert p["conv1/kernel"].shape == (7, 7, 3, 64)
    assert p["layer1_0/conv1/kernel"].shape == (1, 1, 64, 64)
    assert p["layer1_0/conv2/kernel"].shape == (3, 3, 64, 64)
    assert p["layer1_0/conv3/kernel"].shape == (1, 1, 64, 256)
    assert p["layer1_0/downsample_0/kernel"].shape == (1, 1, 64, 256)  # 64 -> 256 channels
    assert p["layer2_0/conv2/kernel"].shape == (3, 3, 128, 128)  # v1.5: stride in the 3x3
    assert p["layer2_0/downsample_0/kernel"].shape == (1, 1, 256, 512)
    assert "layer1_1/downsample_0/kernel" not in p
    assert p["layer4_2/bn3/scale"].shape == (2048,) and s["layer4_2/bn3/var"].shape == (2048,)
    assert not any(k.endswith("/bias") and "/conv" in k for k in p)  # convs have no bias


@pytest.mark.parametrize("depth", [18, 50])
def test_backbone_width_scales_every_stage_and_keeps_the_layers(depth: int) -> None:
    """model.backbone_width w: the same layers (names) with w / 64 of torchvision's
    channels at every stage, so about (w / 64)^2 of the parameters."""
    x = jnp.zeros((1, 64, 64, 3))
    full = jax.eval_shape(functools.partial(ResNet(depth=depth).init, train=False), KEY, x)
    narrow_model = ResNet(depth=depth, width=16)
    narrow = jax.eval_shape(functools.partial(narrow_model.init, train=False), KEY, x)
    assert flat(full).keys() == flat(narrow).keys()
    feats = jax.eval_shape(narrow_model.apply, narrow, x)
    assert [feats[k].shape[-1] for k in ("C3", "C4", "C5")] == [
        c // 4 for c in CHANNELS["basic" if depth == 18 else "bottleneck"]]
    count = lambda t: sum(np.prod(v.shape) for v in flat(t["params"]).values())  # noqa: E731
    assert 0.05 < count(narrow) / count(full) < 0.08  # (16 / 64)^2 = 0.0625, plus the stem


def test_backbone_width_is_checked() -> None:
    from distinajax import config as config_lib
    from distinajax.config import ConfigError

    ModelConfig(norm="group", group_norm_groups=32, backbone_width=16)  # largest divisor
    with pytest.raises(ConfigError, match="group_norm_groups"):
        ModelConfig(norm="group", group_norm_groups=0, backbone_width=16)
    with pytest.raises(ConfigError, match="backbone_width"):
        ModelConfig(backbone_width=0)
    cfg = config_lib.replace(config_lib.Config(), model={"backbone_weights": "imagenet",
                                                         "norm": "frozen", "backbone_width": 32})
    with pytest.raises(ConfigError, match="set model.backbone_width=64"):
        config_lib.validate_for_training(cfg)
