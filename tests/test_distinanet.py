"""The whole model (models/distinanet.py): shapes for every head / variant / depth, anchor
consistency, level subsets, the parameter tree, output-layer init, BBoxExt and RetinaNet,
the init program, and model.remat (the same numbers with every choice).

Whole models are only traced (`jax.eval_shape` builds the graph without computing it). Values
come from the narrow model's FPN and heads on a stubbed backbone (once, module-scoped).
tests/test_overfit.py initialises and trains the real narrow ResNet-18 model.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_helpers import CANVAS, CHANNELS, KEY, TINY, flat, shapes

from distinajax.anchors import AnchorGenerator, grid_size
from distinajax.config import DEPTHS, DISTANCE_HEADS, REMATS, ConfigError, ModelConfig
from distinajax.models import build_model, init_variables
from distinajax.models.distinanet import RowEmbedding
from distinajax.models.heads import make_distance_head
from distinajax.models.resnet import ResNet

NUM_CLASSES = ModelConfig().num_classes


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


@pytest.mark.parametrize("variant", ["distinanet", "bboxext"])
def test_distance_level_factor_scales_each_level_and_nothing_else(variant: str) -> None:
    """model.distance_level_factor f: level l's distances are the paper model's times
    f ** (3 - l), from the same parameters; boxes and scores are untouched."""
    base = dict(TINY, variant=variant, distance_bias_init=20.0, distance_uncertainty="laplace")
    out1, v1 = heads_at_init(ModelConfig(**base), CANVAS)
    out2, v2 = heads_at_init(ModelConfig(**base, distance_level_factor=2.0), CANVAS)
    assert jax.tree_util.tree_map(jnp.shape, v1) == jax.tree_util.tree_map(jnp.shape, v2)
    factor = np.concatenate([np.full(n, 2.0 ** (3 - lv)) for lv, n in
                             zip((3, 4, 5, 6, 7), AnchorGenerator()(CANVAS).counts, strict=True)])
    np.testing.assert_allclose(out2["distance"], np.asarray(out1["distance"]) * factor,
                               rtol=1e-6)
    np.testing.assert_allclose(out2["distance_log_scale"],
                               np.asarray(out1["distance_log_scale"]) + np.log(factor),
                               rtol=1e-6, atol=1e-6)
    for key in ("cls_logits", "box_deltas"):
        np.testing.assert_array_equal(out1[key], out2[key])
    with pytest.raises(ConfigError, match="distance_level_factor"):
        ModelConfig(variant="retinanet", distance_level_factor=2.0)
    with pytest.raises(ConfigError, match="distance_level_factor"):
        ModelConfig(distance_level_factor=0.0)
    # P7's sigma would start at 3 m / 3^4 = 0.037 m, below the loss' clamp (no gradient)
    with pytest.raises(ConfigError, match="0.037-3 m, outside the loss' 0.1-150 m"):
        ModelConfig(distance_uncertainty="laplace", distance_level_factor=3.0)
    ModelConfig(distance_uncertainty="laplace", distance_level_factor=3.0, levels=(3, 4, 5))


def test_distance_position_row_starts_as_the_paper_model_and_varies_by_row_only() -> None:
    """model.distance_position=row: one zero-initialised row embedding per level in front of
    the distance head, so the outputs at init equal the paper model's bit for bit; once
    its kernel is non-zero the distance changes with the row, never with the column."""
    out1, v1 = heads_at_init(ModelConfig(**TINY), CANVAS)
    out2, v2 = heads_at_init(ModelConfig(**TINY, distance_position="row"), CANVAS)
    extra = sorted(set(v2["params"]) - set(v1["params"]))
    assert extra == [f"distance_position_P{lv}" for lv in (3, 4, 5, 6, 7)]
    for key in ("cls_logits", "box_deltas"):
        np.testing.assert_array_equal(out1[key], out2[key])
    # x + 0 is x, but the compiler may fuse the head's first conv differently: round-off
    np.testing.assert_allclose(out1["distance"], out2["distance"], rtol=1e-6, atol=1e-6)
    # The embedding alone: rows at the level's stride, r = 2 * centre / height - 1.
    emb = RowEmbedding(channels=3, stride=8)
    x = jnp.ones((2, 8, 5, 3))
    ev = emb.init(KEY, x, 64)
    ev = jax.tree_util.tree_map(lambda a: a + 0.3, ev)  # a non-zero kernel
    y = np.asarray(emb.apply(ev, x, 64))
    np.testing.assert_array_equal(y, np.broadcast_to(y[:1, :, :1], y.shape))  # rows only
    r = (np.arange(8) + 0.5) * 8 / 64 * 2 - 1
    k = np.pi * np.arange(1, 5)
    feats = np.concatenate([r[:, None], np.sin(r[:, None] * k), np.cos(r[:, None] * k)], -1)
    np.testing.assert_allclose(y[0, :, 0], 1 + feats @ np.full((9, 3), 0.3) + 0.3, rtol=1e-5)
    with pytest.raises(ConfigError, match="distance_position"):
        ModelConfig(variant="bboxext", distance_position="row")
    with pytest.raises(ConfigError, match="distance_position"):
        ModelConfig(distance_position="column")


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


# ----------------------------------------------------------------------------------- remat


# BatchNorm in the backbone and in the bottleneck distance head: remat has to carry the
# `train` flag and the batch_stats update through the recomputed blocks.
CFG = ModelConfig(depth=18, norm="batch", distance_head="bottleneck", fpn_channels=16,
                  head_channels=16, head_convs=1, levels=(3, 4))
FAST = {"xla_backend_optimization_level": 0}  # compile time is most of the test


def _run(cfg: ModelConfig, x: jax.Array):
    model = build_model(cfg)
    key = jax.random.key(0)
    variables = jax.jit(lambda k: model.init(k, x, train=False)).lower(key).compile(
        compiler_options=FAST)(key)

    def loss(params):
        out, upd = model.apply({**variables, "params": params}, x, train=True,
                               mutable=["batch_stats"])
        return sum(jnp.sum(jnp.sin(v)) for v in out.values()), upd

    step = jax.jit(jax.value_and_grad(loss, has_aux=True))
    (value, upd), grads = step.lower(variables["params"]).compile(
        compiler_options=FAST)(variables["params"])
    jaxpr = str(jax.make_jaxpr(loss)(variables["params"]))
    return variables, value, upd, grads, jaxpr


@pytest.mark.slow
def test_every_remat_choice_same_numbers():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 32, 64, 3)), jnp.float32)
    ref_vars, ref_value, ref_upd, ref_grads, ref_jaxpr = _run(CFG, x)
    assert "remat" not in ref_jaxpr and "checkpoint" not in ref_jaxpr
    # "all" runs both code paths (backbone blocks and heads); "backbone" and "heads" are its
    # halves, checked for their jaxpr only (a compile each would double the test's time).
    for choice in REMATS[1:3]:
        cfg = dataclasses.replace(CFG, remat=choice)
        model = build_model(cfg)
        params = jax.eval_shape(lambda k, m=model: m.init(k, x, train=False),
                                jax.random.key(0))["params"]
        jaxpr = str(jax.make_jaxpr(lambda p, m=model: m.apply(
            {"params": p, "batch_stats": ref_upd["batch_stats"]}, x, train=True,
            mutable=["batch_stats"]))(params))
        assert "checkpoint" in jaxpr or "remat" in jaxpr, choice
    for choice in ("all",):
        variables, value, upd, grads, jaxpr = _run(dataclasses.replace(CFG, remat=choice), x)
        assert "checkpoint" in jaxpr or "remat" in jaxpr, choice
        assert jax.tree.structure(variables) == jax.tree.structure(ref_vars)
        for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(ref_vars), strict=True):
            np.testing.assert_array_equal(a, b)  # same names, same rng order
        np.testing.assert_allclose(value, ref_value, rtol=1e-6)
        for a, b in zip(jax.tree.leaves((upd, grads)), jax.tree.leaves((ref_upd, ref_grads)),
                        strict=True):
            scale = max(float(np.max(np.abs(b))), 1e-30)
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * scale)


def test_remat_value_checked():
    with pytest.raises(ConfigError, match="remat"):
        ModelConfig(remat="blocks")
