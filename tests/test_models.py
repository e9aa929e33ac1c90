"""Model structure: shapes for every head / variant / depth, anchor consistency, parameter
layout and counts, symmetric padding, output-layer init and the three norm kinds.

Whole models are only traced (`jax.eval_shape` builds the graph without computing it). Values
come from small pieces: the narrow model's FPN and heads on a stubbed backbone (once,
module-scoped), single heads, blocks and norm layers. tests/test_overfit.py initialises and
trains the real narrow ResNet-18 model.
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.traverse_util import flatten_dict

from distinajax.anchors import AnchorGenerator, grid_size
from distinajax.config import DEPTHS, DISTANCE_HEADS, ConfigError, ModelConfig
from distinajax.models import build_model, init_variables
from distinajax.models.heads import ClassificationHead, RegressionHead, make_distance_head
from distinajax.models.layers import FrozenBatchNorm, conv, norm
from distinajax.models.resnet import BasicBlock, Bottleneck, ResNet

KEY = jax.random.key(16)
CANVAS = (64, 128)
TINY = dict(depth=18, fpn_channels=32, head_channels=32)
NUM_CLASSES = ModelConfig().num_classes
CHANNELS = {"basic": (128, 256, 512), "bottleneck": (512, 1024, 2048)}  # C3, C4, C5


def shapes(config: ModelConfig, canvas: tuple[int, int] = CANVAS, batch: int = 2,
           capture_fpn: bool = False):
    """(outputs, variables) as ShapeDtypeStructs, traced only."""
    model = build_model(config)
    capture = (lambda mdl, _: mdl.name == "fpn") if capture_fpn else False
    return jax.eval_shape(
        lambda k: model.init_with_output(
            k, jnp.zeros((batch, *canvas, 3)), train=False, capture_intermediates=capture
        ),
        KEY,
    )


def flat(tree) -> dict[str, object]:
    return {"/".join(k): v for k, v in flatten_dict(tree).items()}


@functools.cache
def resnet_shapes(depth: int):
    """Full-width ResNet backbone alone: (features, variables) shapes at CANVAS."""
    return jax.eval_shape(
        lambda k: ResNet(depth=depth).init_with_output(k, jnp.zeros((1, *CANVAS, 3))), KEY
    )


@pytest.fixture(scope="module")
def tiny_heads():
    """(outputs, variables) at init of the narrow model with a stubbed backbone (see
    `heads_at_init`): real FPN and heads, bottleneck distance head, batch norm."""
    return heads_at_init(ModelConfig(**TINY, distance_bias_init=12.5), (70, 100))


def stub_backbone(next_fun, args, kwargs, context):
    """Replaces ResNet-18's forward by fixed random C3-C5 maps of the right shapes, so that
    a test of the FPN and heads does not compile the backbone."""
    if not (isinstance(context.module, ResNet) and context.method_name == "__call__"):
        return next_fun(*args, **kwargs)
    b, h, w, _ = args[0].shape
    keys = jax.random.split(jax.random.key(1), 3)
    return {
        f"C{lv}": jax.random.normal(k, (b, -(-h // 2**lv), -(-w // 2**lv), c))
        for k, lv, c in zip(keys, (3, 4, 5), CHANNELS["basic"], strict=True)
    }


def heads_at_init(config: ModelConfig, canvas: tuple[int, int]):
    """(outputs, variables) of init on a stubbed backbone, in one small compile."""
    model = build_model(config)
    x = jnp.zeros((1, *canvas, 3))

    @jax.jit
    def run(k):
        with nn.intercept_methods(stub_backbone):
            return model.init_with_output(k, x, train=False)

    return run(KEY)


# ------------------------------------------------------------------------------ shapes


HEAD_VARIANTS = [(h, "distinanet") for h in DISTANCE_HEADS] + [("bottleneck", "bboxext")]
# One parameter that only the requested head has (base has 4 trunk convs, deep 7).
HEAD_MARKERS = {
    "base": ("distance/trunk/conv4/kernel", "distance/trunk/conv5/kernel"),
    "deep": ("distance/trunk/conv7/kernel", "distance/trunk/conv8/kernel"),
    "bottleneck": ("distance/bn3/scale", "distance/trunk/conv1/kernel"),
    "cbam": ("distance/cbam4/spatial/kernel", "distance/trunk/conv1/kernel"),
    "dynamicbranching": ("distance/gate/kernel", "distance/trunk/conv1/kernel"),
}


@pytest.mark.parametrize("depth", DEPTHS)
@pytest.mark.parametrize(("head", "variant"), HEAD_VARIANTS)
def test_every_head_variant_and_depth_builds(head: str, variant: str, depth: int) -> None:
    config = ModelConfig(**dict(TINY, depth=depth), distance_head=head, variant=variant)
    out, variables = shapes(config)
    n = AnchorGenerator()(CANVAS).num
    assert out["cls_logits"].shape == (2, n, NUM_CLASSES)
    assert out["box_deltas"].shape == (2, n, 4)
    assert out["distance"].shape == (2, n)
    assert all(v.dtype == jnp.float32 for v in out.values())
    params = flat(variables["params"])
    reg = params["regression/output/kernel"].shape
    if variant == "bboxext":  # the box head carries the distance as a fifth value
        assert reg == (3, 3, 32, 9 * 5)
        assert not any(k.startswith("distance/") for k in params)
    else:
        assert reg == (3, 3, 32, 9 * 4)
        present, absent = HEAD_MARKERS[head]
        assert present in params and absent not in params
    assert params["classification/output/kernel"].shape == (3, 3, 32, 9 * NUM_CLASSES)


@pytest.mark.parametrize("canvas", [(64, 128), (70, 100), (96, 160), (33, 65), (320, 1024)])
def test_anchor_count_matches_feature_grids(canvas: tuple[int, int]) -> None:
    out, variables = shapes(ModelConfig(**TINY), canvas, batch=1, capture_fpn=True)
    anchors = AnchorGenerator()(canvas)
    assert out["cls_logits"].shape[1] == anchors.num
    pyramid = variables["intermediates"]["fpn"]["__call__"][0]
    assert list(pyramid) == ["P3", "P4", "P5", "P6", "P7"]
    for lv, count in zip((3, 4, 5, 6, 7), anchors.counts, strict=True):
        _, h, w, c = pyramid[f"P{lv}"].shape
        assert (h, w) == grid_size(canvas, lv), (lv, canvas)
        assert h * w * 9 == count and c == 32


@pytest.mark.parametrize(
    ("levels", "fpn_present", "fpn_absent"),
    [
        ((3, 4, 5), {"P3_2", "P4_2", "P5_2"}, {"P6", "P7_2"}),
        ((5, 6, 7), {"P5_1", "P5_2", "P6", "P7_2"}, {"P4_1", "P3_1"}),
        ((3,), {"P5_1", "P4_1", "P3_1", "P3_2"}, {"P5_2", "P4_2", "P6", "P7_2"}),
        ((7,), {"P6", "P7_2"}, {"P5_1", "P5_2", "P3_2"}),
    ],
)
def test_level_subsets(levels, fpn_present, fpn_absent) -> None:
    canvas = (70, 100)
    out, variables = shapes(ModelConfig(**TINY, levels=levels), canvas, batch=1)
    anchors = AnchorGenerator(levels=levels)(canvas)
    assert out["box_deltas"].shape == (1, anchors.num, 4)
    assert anchors.num == sum(
        math.ceil(70 / 2**lv) * math.ceil(100 / 2**lv) * 9 for lv in levels
    )
    fpn = set(variables["params"]["fpn"])
    assert fpn_present <= fpn and not fpn & fpn_absent


def test_bfloat16_compute_keeps_float32_outputs_and_params() -> None:
    out, variables = shapes(ModelConfig(**TINY, dtype="bfloat16"))
    assert all(v.dtype == jnp.float32 for v in out.values())
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(variables["params"]))


def test_bad_model_config_raises() -> None:
    with pytest.raises(ConfigError, match="distance_head"):
        ModelConfig(distance_head="nope")
    with pytest.raises(ConfigError, match="levels"):
        ModelConfig(levels=(3, 8))
    with pytest.raises(ValueError, match="bottleneck"):
        make_distance_head("nope", 9)


# ---------------------------------------------------------------------------- backbone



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


def test_model_parameter_tree_follows_torchvision() -> None:
    _, variables = shapes(ModelConfig(**TINY), batch=1)
    # init_variables (what training calls) builds the same tree.
    model = build_model(ModelConfig(**TINY))
    same = jax.eval_shape(lambda k: init_variables(model, k, CANVAS), KEY)
    assert jax.tree.map(lambda v: v.shape, same) == jax.tree.map(lambda v: v.shape, variables)
    p, s = flat(variables["params"]), flat(variables["batch_stats"])
    assert p["backbone/conv1/kernel"].shape == (7, 7, 3, 64)
    assert "backbone/conv1/bias" not in p
    assert p["backbone/layer1_0/conv1/kernel"].shape == (3, 3, 64, 64)
    assert "backbone/layer1_0/downsample_0/kernel" not in p  # basic: 64 -> 64, no shortcut
    assert p["backbone/layer2_0/downsample_0/kernel"].shape == (1, 1, 64, 128)
    assert {"backbone/bn1/scale", "backbone/bn1/bias", "backbone/layer2_0/downsample_1/scale",
            "backbone/layer2_0/downsample_1/bias"} <= set(p)
    assert s["backbone/bn1/mean"].shape == (64,) and s["backbone/bn1/var"].shape == (64,)
    assert {"P3_1", "P3_2", "P4_1", "P4_2", "P5_1", "P5_2", "P6", "P7_2"} == set(
        variables["params"]["fpn"]
    )
    # Laterals read C3..C5 (128 / 256 / 512 channels); P6 is computed from C5, as the
    # reference does, and P7 from P6.
    assert p["fpn/P3_1/kernel"].shape == (1, 1, 128, 32)
    assert p["fpn/P4_1/kernel"].shape == (1, 1, 256, 32)
    assert p["fpn/P5_1/kernel"].shape == (1, 1, 512, 32)
    assert p["fpn/P6/kernel"].shape == (3, 3, 512, 32)
    assert p["fpn/P7_2/kernel"].shape == (3, 3, 32, 32)


# -------------------------------------------------------------------- output-layer init


def test_output_layer_init(tiny_heads) -> None:
    _, variables = tiny_heads
    p = flat(variables["params"])
    # Focal-loss prior: sigmoid(bias) = 0.01, i.e. bias = -log((1 - 0.01) / 0.01) = -log 99.
    np.testing.assert_allclose(p["classification/output/bias"], -math.log(99), rtol=1e-6)
    assert p["classification/output/bias"].shape == (9 * NUM_CLASSES,)
    np.testing.assert_array_equal(p["classification/output/kernel"], 0.0)
    np.testing.assert_array_equal(p["regression/output/kernel"], 0.0)
    np.testing.assert_array_equal(p["regression/output/bias"], 0.0)
    np.testing.assert_allclose(p["distance/head/output/bias"], 12.5)  # distance_bias_init
    kernel = np.asarray(p["distance/head/output/kernel"])
    assert 0.005 < kernel.std() < 0.015  # normal(0.01)
    # The trunks are not all zero (kaiming init).
    assert np.asarray(p["classification/trunk/conv1/kernel"]).std() > 0


def test_outputs_at_init(tiny_heads) -> None:
    out, variables = tiny_heads
    assert "backbone" not in variables["params"]  # stubbed
    n = AnchorGenerator()((70, 100)).num
    # Zero output kernels: every anchor starts at the prior and at zero box deltas.
    assert out["cls_logits"].shape == (1, n, NUM_CLASSES)
    np.testing.assert_allclose(out["cls_logits"], -math.log(99), rtol=1e-5)
    np.testing.assert_array_equal(out["box_deltas"], 0.0)
    # The distance output is the bias plus a small (normal(0.01) kernel) perturbation.
    d = np.asarray(out["distance"])
    assert d.shape == (1, n) and np.all(np.abs(d - 12.5) < 5.0) and d.std() > 0


def test_bboxext_splits_box_and_distance() -> None:
    """BBoxExt's fifth box-head value per anchor is the distance: at init the box deltas are
    0 and the distance is exactly distance_bias_init."""
    config = ModelConfig(**TINY, variant="bboxext", distance_bias_init=7.0)
    out, variables = heads_at_init(config, CANVAS)
    n = AnchorGenerator()(CANVAS).num
    assert out["box_deltas"].shape == (1, n, 4) and out["distance"].shape == (1, n)
    np.testing.assert_array_equal(out["box_deltas"], 0.0)
    np.testing.assert_allclose(out["distance"], 7.0)
    bias = np.asarray(variables["params"]["regression"]["output"]["bias"]).reshape(9, 5)
    np.testing.assert_array_equal(bias, np.tile([0, 0, 0, 0, 7.0], (9, 1)))
    assert "distance" not in variables["params"]


def test_retinanet_has_no_distance_head_and_no_distance_output() -> None:
    """`model.variant=retinanet`: the reference RetinaNet's tree (backbone, fpn,
    classification, regression with 4 values per anchor), no distance output, and no
    variable that would map onto a torch distance-head key (so a reference RetinaNet
    checkpoint converts without a dummy head)."""
    from distinajax.interop.torch_import import leaf_maps
    from distinajax.models.distinanet import has_distance

    config = ModelConfig(**TINY, variant="retinanet")
    assert not has_distance(config) and has_distance(ModelConfig(**TINY))
    out, variables = shapes(config)
    n = AnchorGenerator()(CANVAS).num
    assert set(out) == {"cls_logits", "box_deltas"}
    assert out["box_deltas"].shape == (2, n, 4)
    assert set(variables["params"]) == {"backbone", "fpn", "classification", "regression"}
    assert flat(variables["params"])["regression/output/kernel"].shape == (3, 3, 32, 9 * 4)
    maps = leaf_maps(variables)
    torch_keys = [k for lm in maps for k in lm.torch]
    assert maps and not any(lm.path[1] == "distance" for lm in maps)
    assert not any(k.startswith("distanceRegressionModel.") for k in torch_keys)
    assert "regressionModel.output.weight" in torch_keys
    # The same tree as DistinaNet's minus its distance head.
    _, full = shapes(ModelConfig(**TINY))
    rest = {k: v.shape for k, v in flat(full["params"]).items() if not k.startswith("distance/")}
    assert {k: v.shape for k, v in flat(variables["params"]).items()} == rest


def test_head_outputs_at_init() -> None:
    """The heads alone on a small map: constant outputs, bboxext's fifth value = bias."""
    x = jax.random.normal(KEY, (1, 4, 5, 8))
    cls = ClassificationHead(9, 3, channels=8, depth=1)
    reg = RegressionHead(9, 5, channels=8, depth=1, distance_bias_init=20.0)

    @jax.jit  # one small compile instead of many eager ops
    def run(k, x):
        return cls.init_with_output(k, x)[0], reg.init_with_output(k, x)

    logits, (out, variables) = run(KEY, x)
    assert logits.shape == (1, 4 * 5 * 9, 3)
    np.testing.assert_allclose(logits, -math.log(99), rtol=1e-6)
    assert out.shape == (1, 4 * 5 * 9, 5)
    np.testing.assert_allclose(out[..., :4], 0.0)
    np.testing.assert_allclose(out[..., 4], 20.0)
    assert variables["params"]["output"]["kernel"].shape == (3, 3, 8, 45)


def test_head_flatten_order_is_position_then_anchor() -> None:
    """[B, H, W, A * K] -> [B, H * W * A, K]: row-major positions, then the A anchors, the
    order AnchorGenerator lays its boxes out in."""
    h, w, a, k = 3, 4, 9, 2
    x = jax.random.normal(KEY, (1, h, w, 8))
    cls = ClassificationHead(a, k, channels=8, depth=1)

    @jax.jit
    def run(x):
        variables = cls.init(KEY, x)
        # A non-zero output kernel, so that every output differs.
        variables = jax.tree_util.tree_map_with_path(
            lambda path, v: jax.random.normal(KEY, v.shape) if "output" in str(path) else v,
            variables,
        )
        out, inter = cls.apply(variables, x, capture_intermediates=True)
        return out, inter["intermediates"]["output"]["__call__"][0]

    out, raw = run(x)
    out, raw = np.asarray(out), np.asarray(raw)
    assert raw.shape == (1, h, w, a * k)
    for y, xx, anchor, c in [(0, 1, 0, 0), (1, 0, 3, 1), (2, 3, 8, 1)]:
        assert out[0, (y * w + xx) * a + anchor, c] == raw[0, y, xx, anchor * k + c]


# ------------------------------------------------------------------ symmetric padding


def numpy_conv(x: np.ndarray, k: np.ndarray, stride: int, pad: tuple[int, int]) -> np.ndarray:
    """NHWC x HWIO cross-correlation, pad = (before, after) on both spatial axes."""
    x = np.pad(x, ((0, 0), pad, pad, (0, 0)))
    kh, kw = k.shape[:2]
    oh = (x.shape[1] - kh) // stride + 1
    ow = (x.shape[2] - kw) // stride + 1
    out = np.zeros((x.shape[0], oh, ow, k.shape[3]))
    for i in range(oh):
        for j in range(ow):
            patch = x[:, i * stride : i * stride + kh, j * stride : j * stride + kw, :]
            out[:, i, j] = np.einsum("bhwc,hwco->bo", patch, k)
    return out


@pytest.mark.parametrize(("kernel", "pad"), [(3, 1), (7, 3)])
def test_stride2_conv_pads_symmetrically(kernel: int, pad: int) -> None:
    rng = np.random.default_rng(16)
    x = rng.normal(size=(1, 8, 10, 3)).astype(np.float32)  # even sizes: SAME is asymmetric
    w = rng.normal(size=(kernel, kernel, 3, 4)).astype(np.float32)
    dn = ("NHWC", "HWIO", "NHWC")

    @jax.jit
    def run(x, w):
        got = conv(4, kernel, 2, bias=False).apply({"params": {"kernel": w}}, x)
        sym = jax.lax.conv_general_dilated(x, w, (2, 2), ((pad, pad), (pad, pad)),
                                           dimension_numbers=dn)
        same = jax.lax.conv_general_dilated(x, w, (2, 2), "SAME", dimension_numbers=dn)
        return got, sym, same

    got, sym, same = (np.asarray(v) for v in run(x, w))
    np.testing.assert_allclose(got, sym, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got, numpy_conv(x, w, 2, (pad, pad)), rtol=1e-4, atol=1e-4)
    # XLA's SAME pads (pad - 1, pad) here: the same shape, different (shifted) values.
    assert same.shape == got.shape == (1, 4, 5, 4)
    assert np.abs(same - got).max() > 1e-1
    np.testing.assert_allclose(same, numpy_conv(x, w, 2, (pad - 1, pad)), rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------------- norms


class NormNet(nn.Module):
    """conv -> norm: the norm sees non-trivial per-channel statistics."""

    kind: str
    train: bool
    trainable_affine: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = conv(8, 3, name="conv")(x)
        return norm(self.kind, self.train, name="bn", trainable_affine=self.trainable_affine,
                    channels=8, groups=4)(x)


def run_norm(kind: str, train: bool, variables, x, trainable_affine: bool = True):
    """Jitted apply; in training also returns the batch_stats it would write back."""
    net = NormNet(kind, train, trainable_affine)
    if not train:
        return jax.jit(net.apply)(variables, x), None
    return jax.jit(lambda v, x: net.apply(v, x, mutable=["batch_stats"]))(variables, x)


def norm_batches():
    """Two batches that share their first sample and differ in the rest."""
    rng = np.random.default_rng(7)
    sample = rng.normal(size=(1, 6, 6, 3))
    a = np.concatenate([sample, 3.0 + rng.normal(size=(1, 6, 6, 3))])
    b = np.concatenate([sample, -2.0 + 4.0 * rng.normal(size=(2, 6, 6, 3))])
    return a.astype(np.float32), b.astype(np.float32)


def conv_out(variables, x) -> np.ndarray:
    """What the norm sees: the conv's output, in numpy."""
    return numpy_conv(x, np.asarray(variables["params"]["conv"]["kernel"]), 1, (1, 1)) + \
        np.asarray(variables["params"]["conv"]["bias"])


def norm_variables(kind: str) -> dict:
    """Generic values (filled by hand, no init compile); BN running stats far from the
    batch statistics, so a norm that used the wrong ones would show."""
    rng = np.random.default_rng(3)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    variables = {"params": {"conv": {"kernel": 0.3 * f(3, 3, 3, 8), "bias": 0.1 * f(8)},
                            "bn": {"scale": 1 + 0.1 * f(8), "bias": np.full(8, 0.3, np.float32)}}}
    if kind != "group":
        variables["batch_stats"] = {"bn": {"mean": f(8),
                                           "var": rng.uniform(0.5, 2, 8).astype(np.float32)}}
    return variables


@pytest.mark.parametrize("kind", ["frozen", "batch", "group"])
def test_norm_variable_layout_and_init(kind: str) -> None:
    a, _ = norm_batches()
    variables = jax.jit(NormNet(kind, False).init)(KEY, a)
    assert jax.tree.map(np.shape, variables) == jax.tree.map(np.shape, norm_variables(kind))
    # torchvision's starting values: weight 1, bias 0, running mean 0, running var 1.
    np.testing.assert_array_equal(variables["params"]["bn"]["scale"], 1.0)
    np.testing.assert_array_equal(variables["params"]["bn"]["bias"], 0.0)
    if kind != "group":
        np.testing.assert_array_equal(variables["batch_stats"]["bn"]["mean"], 0.0)
        np.testing.assert_array_equal(variables["batch_stats"]["bn"]["var"], 1.0)


def test_frozen_bn_uses_running_averages_in_training() -> None:
    a, b = norm_batches()
    variables = norm_variables("frozen")
    out_a, upd_a = run_norm("frozen", True, variables, a)
    out_b, upd_b = run_norm("frozen", True, variables, b)
    # The shared sample's output does not depend on what else is in the batch ...
    np.testing.assert_allclose(out_a[0], out_b[0], rtol=1e-6, atol=1e-6)
    # ... and the running averages come back exactly as they went in.
    for upd in (upd_a, upd_b):
        jax.tree.map(np.testing.assert_array_equal, upd["batch_stats"],
                     variables["batch_stats"])
    # It is the running-average formula, the same as in eval.
    st, pr = variables["batch_stats"]["bn"], variables["params"]["bn"]
    want = (conv_out(variables, a) - st["mean"]) / np.sqrt(st["var"] + 1e-5) * pr["scale"]
    np.testing.assert_allclose(out_a, want + pr["bias"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(run_norm("frozen", False, variables, a)[0], out_a,
                               rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("trainable", [False, True])
def test_frozen_bn_affine_gradient(trainable: bool) -> None:
    a, _ = norm_batches()
    variables = norm_variables("frozen")
    net = NormNet("frozen", train=True, trainable_affine=trainable)
    weights = np.random.default_rng(1).normal(size=(2, 6, 6, 8)).astype(np.float32)
    loss = lambda p: jnp.sum(net.apply({**variables, "params": p}, a) * weights)
    grads = jax.jit(jax.grad(loss))(variables["params"])
    assert np.abs(grads["conv"]["kernel"]).max() > 0  # the gradient itself flows through
    for name in ("scale", "bias"):
        g = np.abs(grads["bn"][name])
        assert (g.max() > 0) if trainable else np.all(g == 0), name


@pytest.mark.parametrize("trainable", [False, True])
@pytest.mark.parametrize("depth", [18, 50])
def test_model_config_reaches_every_frozen_norm(depth: int, trainable: bool) -> None:
    """ModelConfig(norm="frozen", train_norm_affine=...) reaches every backbone norm (bn1,
    each block's bns and downsample_1); recorded while tracing, without computing."""
    seen: list[tuple[str, bool]] = []

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, FrozenBatchNorm) and context.method_name == "__call__":
            seen.append(("/".join(context.module.path), context.module.trainable))
        return next_fun(*args, **kwargs)

    config = ModelConfig(**dict(TINY, depth=depth), norm="frozen", train_norm_affine=trainable)
    with nn.intercept_methods(record):
        _, variables = shapes(config, batch=1)
    # ResNet-18: bn1 + 8 blocks x 2 + 3 downsamples; ResNet-50: bn1 + 16 x 3 + 4.
    assert len(seen) == {18: 20, 50: 53}[depth]
    assert all(t == trainable for _, t in seen)
    names = {n for n, _ in seen}
    assert {"backbone/bn1", "backbone/layer2_0/downsample_1"} <= names
    assert all(n.startswith("backbone/") for n in names)
    # Frozen norms keep torchvision's running-average slots.
    assert set(variables["batch_stats"]["backbone"]["bn1"]) == {"mean", "var"}


def test_batch_norm_uses_batch_stats_in_training_running_in_eval() -> None:
    a, b = norm_batches()
    variables = norm_variables("batch")
    out_a, upd_a = run_norm("batch", True, variables, a)
    out_b, _ = run_norm("batch", True, variables, b)
    # Training: the shared sample is normalised with its batch's statistics.
    assert np.abs(np.asarray(out_a[0] - out_b[0])).max() > 1e-1
    y = conv_out(variables, a)
    mu, var = y.mean((0, 1, 2)), y.var((0, 1, 2))
    pr, old = variables["params"]["bn"], variables["batch_stats"]["bn"]
    np.testing.assert_allclose(out_a, (y - mu) / np.sqrt(var + 1e-5) * pr["scale"] + pr["bias"],
                               rtol=1e-4, atol=1e-4)
    # The running averages move: momentum 0.9 on the old value (PyTorch's 0.1 on the new).
    new = upd_a["batch_stats"]["bn"]
    np.testing.assert_allclose(new["mean"], 0.9 * old["mean"] + 0.1 * mu, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(new["var"], 0.9 * old["var"] + 0.1 * var, rtol=1e-4, atol=1e-5)
    # Eval: running averages, so the sample's output no longer depends on the batch.
    moved = {**variables, **upd_a}
    ea, _ = run_norm("batch", False, moved, a)
    eb, _ = run_norm("batch", False, moved, b)
    np.testing.assert_allclose(ea[0], eb[0], rtol=1e-6, atol=1e-6)
    want = (y - new["mean"]) / np.sqrt(new["var"] + 1e-5) * pr["scale"] + pr["bias"]
    np.testing.assert_allclose(ea, want, rtol=1e-4, atol=1e-4)


def test_group_norm_has_no_batch_stats() -> None:
    a, b = norm_batches()
    variables = norm_variables("group")
    out_a, upd = run_norm("group", True, variables, a)
    out_b, _ = run_norm("group", True, variables, b)
    assert upd == {}  # nothing to write back
    np.testing.assert_allclose(out_a[0], out_b[0], rtol=1e-5, atol=1e-5)  # per sample
    # Four groups of two channels: each normalised to mean 0 before scale / bias.
    pr = variables["params"]["bn"]
    z = (np.asarray(out_a) - pr["bias"]) / pr["scale"]
    np.testing.assert_allclose(z.reshape(2, -1, 4, 2).mean(axis=(1, 3)), 0.0, atol=1e-4)
    # Whole model: no BatchNorm anywhere, the bottleneck head follows the backbone.
    _, model_vars = shapes(ModelConfig(**TINY, norm="group"), batch=1)
    assert "batch_stats" not in model_vars
    assert "scale" in model_vars["params"]["distance"]["bn1"]


def test_init_program_holds_no_forward_pass() -> None:
    """model.init traces the forward, but its outputs are discarded: XLA drops them, so the
    compiled init costs the same at any input size (the random initialisers alone) and gives
    the same parameters."""
    cfg = ModelConfig(depth=18, norm="batch", distance_head="bottleneck", fpn_channels=16,
                      head_channels=16, head_convs=1, levels=(3, 4, 5))
    model = build_model(cfg)
    key = jax.random.key(16)
    fast = {"xla_backend_optimization_level": 0}  # as create_train_state compiles it

    def flops(compiled) -> float:
        cost = compiled.cost_analysis()
        return float((cost[0] if isinstance(cost, list | tuple) else cost)["flops"])

    got = {}
    for hw in ((64, 64), (128, 256)):
        dummy = jnp.zeros((1, *hw, 3), jnp.float32)
        init = jax.jit(lambda k, d=dummy: model.init(k, d, train=False)).lower(key).compile(fast)
        got[hw] = (flops(init), init(key))
    # a forward pass's FLOPs would grow 8x with the pixels; the init program's do not move
    assert got[(64, 64)][0] == got[(128, 256)][0] > 0
    for a, b in zip(jax.tree.leaves(got[(64, 64)][1]), jax.tree.leaves(got[(128, 256)][1]),
                    strict=True):
        np.testing.assert_array_equal(a, b)
