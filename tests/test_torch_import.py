"""PyTorch weight import: names, layouts and numerics against an independent numpy model.

The reference computations below follow PyTorch's semantics (NCHW, symmetric padding,
BatchNorm in eval mode, nearest x2 upsampling, permute(0, 2, 3, 1) before the reshape)
and are keyed by the reference's own parameter names, written here independently of
`distinajax.interop`.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from pth_files import write_pth

from distinajax import config as config_lib
from distinajax.interop.torch_import import (
    DISTANCE_HEAD_KEYS,
    WeightImportError,
    convert_state_dict,
    infer_model_config,
    load_state_dict,
    model_variables,
    variables_to_state_dict,
)
from distinajax.models import build_model
from distinajax.models.fpn import FPN
from distinajax.models.heads import (
    BottleneckDistanceHead,
    CBAMDistanceHead,
    ClassificationHead,
    DynamicBranchingDistanceHead,
    RegressionHead,
    make_distance_head,
)
from distinajax.models.resnet import BasicBlock, Bottleneck, ResNet
from distinajax.runs.folder import init_variables_from

A = 9  # anchors per position

# ----------------------------------------------------------------- numpy reference (NCHW)


def np_conv(x, w, b=None, stride=1, pad=0):
    """x [N, C, H, W], w [O, C, kh, kw] -> [N, O, Ho, Wo]; PyTorch's Conv2d."""
    n, _, h, wd = x.shape
    _, _, kh, kw = w.shape
    xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    ho, wo = (h + 2 * pad - kh) // stride + 1, (wd + 2 * pad - kw) // stride + 1
    out = np.zeros((n, w.shape[0], ho, wo))
    for dy in range(kh):
        for dx in range(kw):
            patch = xp[:, :, dy:dy + stride * ho:stride, dx:dx + stride * wo:stride]
            out += np.einsum("nchw,oc->nohw", patch, w[:, :, dy, dx])
    if b is not None:
        out += b[None, :, None, None]
    return out


def np_bn(x, sd, p, eps=1e-5):
    """BatchNorm2d in eval mode with running statistics."""
    inv = sd[p + "weight"] / np.sqrt(sd[p + "running_var"] + eps)
    return (x - sd[p + "running_mean"][None, :, None, None]) * inv[None, :, None, None] + \
        sd[p + "bias"][None, :, None, None]


def np_maxpool(x):
    """MaxPool2d(3, stride=2, padding=1): padding never wins (-inf)."""
    n, c, h, w = x.shape
    xp = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    out = np.full((n, c, ho, wo), -np.inf)
    for dy in range(3):
        for dx in range(3):
            out = np.maximum(out, xp[:, :, dy:dy + 2 * ho:2, dx:dx + 2 * wo:2])
    return out


relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
up2 = lambda x: x.repeat(2, axis=2).repeat(2, axis=3)  # noqa: E731  nn.Upsample(2, nearest)
sigmoid = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731

# torchvision's table, restated here so the test does not lean on the code under test.
TV_SPECS = {18: ("basic", (2, 2, 2, 2)), 34: ("basic", (3, 4, 6, 3)),
            50: ("bottleneck", (3, 4, 6, 3)), 101: ("bottleneck", (3, 4, 23, 3)),
            152: ("bottleneck", (3, 8, 36, 3))}


def np_block(x, sd, p, kind, stride):
    if kind == "basic":
        out = relu(np_bn(np_conv(x, sd[p + "conv1.weight"], stride=stride, pad=1), sd, p + "bn1."))
        out = np_bn(np_conv(out, sd[p + "conv2.weight"], pad=1), sd, p + "bn2.")
    else:  # torchvision v1.5: the stride sits on the 3x3
        out = relu(np_bn(np_conv(x, sd[p + "conv1.weight"]), sd, p + "bn1."))
        out = relu(np_bn(np_conv(out, sd[p + "conv2.weight"], stride=stride, pad=1), sd,
                         p + "bn2."))
        out = np_bn(np_conv(out, sd[p + "conv3.weight"]), sd, p + "bn3.")
    short = x
    if p + "downsample.0.weight" in sd:
        short = np_bn(np_conv(x, sd[p + "downsample.0.weight"], stride=stride), sd,
                      p + "downsample.1.")
    return relu(out + short)


def np_resnet(sd, x, depth, prefix=""):
    kind, counts = TV_SPECS[depth]
    x = np_conv(x, sd[prefix + "conv1.weight"], stride=2, pad=3)
    x = np_maxpool(relu(np_bn(x, sd, prefix + "bn1.")))
    feats = []
    for stage, n in enumerate(counts):
        for b in range(n):
            x = np_block(x, sd, f"{prefix}layer{stage + 1}.{b}.", kind,
                         2 if stage > 0 and b == 0 else 1)
        feats.append(x)
    return feats[1:]  # C3, C4, C5


def np_fpn(sd, c3, c4, c5, p="fpn."):
    """yhenon/pytorch-retinanet's PyramidFeatures."""
    def cv(x, name, stride=1):
        w = sd[p + name + ".weight"]
        return np_conv(x, w, sd[p + name + ".bias"], stride, w.shape[-1] // 2)

    p5 = cv(c5, "P5_1")
    p4 = cv(c4, "P4_1") + up2(p5)
    p3 = cv(c3, "P3_1") + up2(p4)
    p6 = cv(c5, "P6", 2)
    return [cv(p3, "P3_2"), cv(p4, "P4_2"), cv(p5, "P5_2"), p6, cv(relu(p6), "P7_2", 2)]


def np_head(sd, p, x, n_convs, per_anchor):
    """conv1..N + ReLU, output, permute(0, 2, 3, 1), view(B, -1, D)."""
    for i in range(1, n_convs + 1):
        x = relu(np_conv(x, sd[f"{p}conv{i}.weight"], sd[f"{p}conv{i}.bias"], pad=1))
    out = np_conv(x, sd[p + "output.weight"], sd[p + "output.bias"], pad=1)
    return out.transpose(0, 2, 3, 1).reshape(out.shape[0], -1, per_anchor)


# ---------------------------------------------------- independent reference key generators


def tv_resnet_shapes(depth: int) -> dict[str, tuple[int, ...]]:
    """Every key of torchvision's resnet<depth>().state_dict() with its shape."""
    kind, counts = TV_SPECS[depth]
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(name, c):
        for s in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.{s}"] = (c,)
        shapes[f"{name}.num_batches_tracked"] = ()

    shapes["conv1.weight"] = (64, 3, 7, 7)
    bn("bn1", 64)
    inplanes = 64
    for stage, (planes, n) in enumerate(zip((64, 128, 256, 512), counts, strict=True)):
        for b in range(n):
            p = f"layer{stage + 1}.{b}."
            stride = 2 if stage > 0 and b == 0 else 1
            if kind == "basic":
                shapes[p + "conv1.weight"] = (planes, inplanes, 3, 3)
                bn(p + "bn1", planes)
                shapes[p + "conv2.weight"] = (planes, planes, 3, 3)
                bn(p + "bn2", planes)
                out = planes
            else:
                shapes[p + "conv1.weight"] = (planes, inplanes, 1, 1)
                bn(p + "bn1", planes)
                shapes[p + "conv2.weight"] = (planes, planes, 3, 3)
                bn(p + "bn2", planes)
                shapes[p + "conv3.weight"] = (planes * 4, planes, 1, 1)
                bn(p + "bn3", planes * 4)
                out = planes * 4
            if b == 0 and (stride != 1 or inplanes != out):
                shapes[p + "downsample.0.weight"] = (out, inplanes, 1, 1)
                bn(p + "downsample.1", out)
            inplanes = out
    shapes["fc.weight"] = (1000, inplanes)
    shapes["fc.bias"] = (1000,)
    return shapes


def retinanet_shapes(depth, num_classes, fpn_ch, head_ch, head_convs, distance="base"):
    """A reference RetinaNet/DistinaNet state dict's keys (backbone under `backbone.`)."""
    shapes = {"backbone." + k: v for k, v in tv_resnet_shapes(depth).items()
              if not k.startswith("fc.")}
    c3, c4, c5 = (128, 256, 512) if TV_SPECS[depth][0] == "basic" else (512, 1024, 2048)
    f = fpn_ch
    for name, shape in {"P5_1": (f, c5, 1, 1), "P5_2": (f, f, 3, 3), "P4_1": (f, c4, 1, 1),
                        "P4_2": (f, f, 3, 3), "P3_1": (f, c3, 1, 1), "P3_2": (f, f, 3, 3),
                        "P6": (f, c5, 3, 3), "P7_2": (f, f, 3, 3)}.items():
        shapes[f"fpn.{name}.weight"], shapes[f"fpn.{name}.bias"] = shape, (f,)

    def head(p, n, out, first=f):
        for i in range(1, n + 1):
            shapes[f"{p}conv{i}.weight"] = (head_ch, first if i == 1 else head_ch, 3, 3)
            shapes[f"{p}conv{i}.bias"] = (head_ch,)
        shapes[p + "output.weight"], shapes[p + "output.bias"] = (out, head_ch, 3, 3), (out,)

    head("classificationModel.", head_convs, A * num_classes)
    head("regressionModel.", head_convs, A * 4)
    if distance == "base":
        head("distanceRegressionModel.", 4, A)
    return shapes


def random_state_dict(shapes, rng) -> dict[str, np.ndarray]:
    """Well-conditioned random values: unit-scale activations through deep stacks."""
    sd = {}
    for k, s in shapes.items():
        if k.endswith("num_batches_tracked"):
            sd[k] = np.asarray(7, np.int64)
        elif k.endswith("running_var"):
            sd[k] = rng.uniform(0.5, 1.5, s)
        elif k.endswith("running_mean"):
            sd[k] = rng.normal(0, 0.2, s)
        elif len(s) >= 2:
            sd[k] = rng.normal(0, 1.0 / np.sqrt(np.prod(s[1:])), s)
        elif re.search(r"(bn\d|downsample\.1)\.weight$", k):
            sd[k] = rng.uniform(0.5, 1.5, s)
        else:
            sd[k] = rng.normal(0, 0.1, s)
    return {k: np.asarray(v, np.float32) if v.dtype.kind == "f" else v for k, v in sd.items()}


def fill(abstract, rng):
    """Concrete arrays for an abstract tree (variances kept positive)."""
    def one(path, s):
        name = path[-1].key
        if name == "var":
            return rng.uniform(0.5, 1.5, s.shape).astype(np.float32)
        return rng.normal(0, 0.1, s.shape).astype(np.float32)

    return jax.tree_util.tree_map_with_path(one, abstract)


def assert_close(ours, ref, rtol=1e-4):
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, rtol=rtol, atol=rtol * np.abs(ref).max())


def same_tree(a, b) -> bool:
    fa, fb = traverse_util.flatten_dict(a), traverse_util.flatten_dict(b)
    return fa.keys() == fb.keys() and all(
        np.array_equal(np.asarray(fa[k]), np.asarray(fb[k])) for k in fa)


def narrow_config(**model) -> config_lib.Config:
    kw = dict(depth=18, norm="frozen", fpn_channels=16, head_channels=16, head_convs=2,
              num_classes=3, distance_head="base")
    kw.update(model)
    return config_lib.Config(model=config_lib.ModelConfig(**kw))


def abstract_head(kind: str, channels: int = 16):
    head = make_distance_head(kind, A, channels=channels, norm_kind="frozen", name="distance")
    x = jax.ShapeDtypeStruct((1, 8, 8, channels), jnp.float32)
    return jax.eval_shape(lambda x: head.init(jax.random.key(0), x, False), x)


def with_head(abstract, kind: str):
    """The narrow model's abstract tree with another distance head swapped in."""
    head = abstract_head(kind)
    out = {"params": {**abstract["params"], "distance": head["params"]}}
    stats = {k: v for k, v in abstract.get("batch_stats", {}).items() if k != "distance"}
    if head.get("batch_stats"):
        stats["distance"] = head["batch_stats"]
    out["batch_stats"] = stats
    return out


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def narrow():
    """A narrow ResNet-18 DistinaNet (base head), its abstract variables, a reference state
    dict with random values and the jitted forward pass."""
    cfg = narrow_config()
    abstract = model_variables(cfg, abstract=True)
    sd = random_state_dict(retinanet_shapes(18, 3, 16, 16, 2), np.random.default_rng(0))
    model = build_model(cfg.model)
    forward = jax.jit(lambda v, x: model.apply(v, x, train=False))
    return cfg, abstract, sd, forward


# ----------------------------------------------------------------- numerics vs numpy


def test_full_model_matches_numpy_reference(narrow, tmp_path):
    """Stem, BasicBlocks with downsample, FPN and all three heads, through a file."""
    from safetensors.numpy import save_file

    cfg, abstract, sd, forward = narrow
    path = tmp_path / "distinanet.safetensors"
    save_file(sd, str(path))
    variables, report = convert_state_dict(load_state_dict(path), abstract, source=str(path))
    assert not report.fresh
    assert len(report.loaded) == len(traverse_util.flatten_dict(abstract))
    x = np.random.default_rng(1).normal(size=(2, 64, 64, 3)).astype(np.float32)
    out = forward(variables, x)
    c3, c4, c5 = np_resnet(sd, x.transpose(0, 3, 1, 2).astype(np.float64), 18, "backbone.")
    pyr = np_fpn(sd, c3, c4, c5)
    cls = np.concatenate([np_head(sd, "classificationModel.", p, 2, 3) for p in pyr], 1)
    box = np.concatenate([np_head(sd, "regressionModel.", p, 2, 4) for p in pyr], 1)
    dist = np.concatenate([np_head(sd, "distanceRegressionModel.", p, 4, 1) for p in pyr], 1)
    assert_close(out["cls_logits"], cls)
    assert_close(out["box_deltas"], box)
    assert_close(out["distance"], dist[..., 0])


def _sub_template(module, *args, part, name):
    """Abstract variables of one submodule placed where the full model has it."""
    v = jax.eval_shape(lambda: module.init(jax.random.key(0), *args))
    out = {"params": {part: {name: v["params"]} if name else v["params"]}}
    if v.get("batch_stats"):
        out["batch_stats"] = {part: {name: v["batch_stats"]} if name else v["batch_stats"]}
    return out


def _sub(variables, part, name=None):
    return {c: (t[part][name] if name else t[part]) for c, t in variables.items()}


@pytest.mark.parametrize("kind", ["basic", "bottleneck"])
def test_residual_block_with_downsample(kind):
    """A strided block on an odd-sized input: symmetric padding matters here."""
    rng = np.random.default_rng(2)
    cin, planes = 6, 4
    out_ch = planes * (4 if kind == "bottleneck" else 1)
    p = "layer2.0."
    shapes = {p + "downsample.0.weight": (out_ch, cin, 1, 1)}
    if kind == "basic":
        shapes |= {p + "conv1.weight": (planes, cin, 3, 3),
                   p + "conv2.weight": (planes, planes, 3, 3)}
        bns = {"bn1": planes, "bn2": planes}
        block = BasicBlock(planes=planes, stride=2, norm_kind="frozen")
    else:
        shapes |= {p + "conv1.weight": (planes, cin, 1, 1),
                   p + "conv2.weight": (planes, planes, 3, 3),
                   p + "conv3.weight": (out_ch, planes, 1, 1)}
        bns = {"bn1": planes, "bn2": planes, "bn3": out_ch}
        block = Bottleneck(planes=planes, stride=2, norm_kind="frozen")
    for b, c in {**bns, "downsample.1": out_ch}.items():
        for s in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{p}{b}.{s}"] = (c,)
    sd = random_state_dict(shapes, rng)
    x = rng.normal(size=(2, 9, 9, cin)).astype(np.float32)
    tmpl = _sub_template(block, x, False, part="backbone", name="layer2_0")
    variables, _ = convert_state_dict(sd, tmpl)
    ours = block.apply(_sub(variables, "backbone", "layer2_0"), x, False)
    ref = np_block(x.transpose(0, 3, 1, 2).astype(np.float64), sd, p, kind, 2)
    assert_close(ours, ref.transpose(0, 2, 3, 1))


def test_fpn_on_odd_c5():
    rng = np.random.default_rng(3)
    f, c3c, c4c, c5c = 8, 5, 6, 7
    shapes = {}
    for name, s in {"P5_1": (f, c5c, 1, 1), "P5_2": (f, f, 3, 3), "P4_1": (f, c4c, 1, 1),
                    "P4_2": (f, f, 3, 3), "P3_1": (f, c3c, 1, 1), "P3_2": (f, f, 3, 3),
                    "P6": (f, c5c, 3, 3), "P7_2": (f, f, 3, 3)}.items():
        shapes[f"fpn.{name}.weight"], shapes[f"fpn.{name}.bias"] = s, (f,)
    sd = random_state_dict(shapes, rng)
    feats = {"C3": rng.normal(size=(2, 12, 12, c3c)), "C4": rng.normal(size=(2, 6, 6, c4c)),
             "C5": rng.normal(size=(2, 3, 3, c5c))}
    feats = {k: v.astype(np.float32) for k, v in feats.items()}
    fpn = FPN(channels=f)
    variables, _ = convert_state_dict(sd, _sub_template(fpn, feats, part="fpn", name=None))
    ours = fpn.apply(_sub(variables, "fpn"), feats)
    nchw = {k: v.transpose(0, 3, 1, 2).astype(np.float64) for k, v in feats.items()}
    ref = np_fpn(sd, nchw["C3"], nchw["C4"], nchw["C5"])
    for lv, r in zip(range(3, 8), ref, strict=True):
        assert_close(ours[f"P{lv}"], r.transpose(0, 2, 3, 1))


@pytest.mark.parametrize("part", ["classification", "regression"])
def test_head_output_order(part):
    """[B, H*W*A, K] in permute(0, 2, 3, 1) order, on a non-square map."""
    rng = np.random.default_rng(4)
    a, k, ch, cin = 3, 5 if part == "classification" else 4, 8, 6
    prefix = "classificationModel." if part == "classification" else "regressionModel."
    shapes = {prefix + "conv1.weight": (ch, cin, 3, 3), prefix + "conv1.bias": (ch,),
              prefix + "conv2.weight": (ch, ch, 3, 3), prefix + "conv2.bias": (ch,),
              prefix + "output.weight": (a * k, ch, 3, 3), prefix + "output.bias": (a * k,)}
    sd = random_state_dict(shapes, rng)
    head = (ClassificationHead(a, k, ch, 2) if part == "classification"
            else RegressionHead(a, 4, ch, 2))
    x = rng.normal(size=(2, 5, 7, cin)).astype(np.float32)
    variables, _ = convert_state_dict(sd, _sub_template(head, x, part=part, name=None))
    ours = head.apply(_sub(variables, part), x)
    ref = np_head(sd, prefix, x.transpose(0, 3, 1, 2).astype(np.float64), 2, k)
    assert_close(ours, ref)


def test_bottleneck_distance_head_reference_names_and_bias_fold():
    """The reference BottleneckDistModel's convs have biases: folded into the BN mean."""
    rng = np.random.default_rng(5)
    cin, ch = 6, 8
    p = "distanceRegressionModel."
    shapes = {p + "bottleneck.weight": (128, cin, 1, 1), p + "bottleneck.bias": (128,),
              p + "output_conv.weight": (A, ch, 3, 3), p + "output_conv.bias": (A,)}
    for i in range(1, 4):
        shapes[f"{p}conv{i}.weight"] = (ch, 128 if i == 1 else ch, 3, 3)
        shapes[f"{p}conv{i}.bias"] = (ch,)
        for s in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{p}bn{i}.{s}"] = (ch,)
    sd = random_state_dict(shapes, rng)
    head = BottleneckDistanceHead(A, ch, "batch", name="distance")
    x = rng.normal(size=(2, 5, 4, cin)).astype(np.float32)
    tmpl = _sub_template(head, x, False, part="distance", name=None)
    variables, report = convert_state_dict(sd, tmpl)
    assert any("folded" in n for n in report.notes)
    ours = head.apply(_sub(variables, "distance"), x, False)
    y = x.transpose(0, 3, 1, 2).astype(np.float64)
    y = relu(np_conv(y, sd[p + "bottleneck.weight"], sd[p + "bottleneck.bias"]))
    for i in range(1, 4):
        y = np_conv(y, sd[f"{p}conv{i}.weight"], sd[f"{p}conv{i}.bias"], pad=1)
        y = relu(np_bn(y, sd, f"{p}bn{i}."))
    y = np_conv(y, sd[p + "output_conv.weight"], sd[p + "output_conv.bias"], pad=1)
    assert_close(ours, y.transpose(0, 2, 3, 1).reshape(2, -1))


def test_dynamic_branching_head_linear_layout():
    """Linear [out, in] -> Dense [in, out]; the reference's gate Linear is `gate.2`."""
    rng = np.random.default_rng(6)
    ch = 8
    p = "distanceRegressionModel."
    shapes = {p + "local_conv1.weight": (ch, ch, 3, 3), p + "local_conv1.bias": (ch,),
              p + "local_conv2.weight": (ch, ch, 3, 3), p + "local_conv2.bias": (ch,),
              p + "global_fc1.weight": (128, ch), p + "global_fc1.bias": (128,),
              p + "global_fc2.weight": (ch, 128), p + "global_fc2.bias": (ch,),
              p + "gate.2.weight": (2, ch), p + "gate.2.bias": (2,),
              p + "output_conv.weight": (A, ch, 3, 3), p + "output_conv.bias": (A,)}
    sd = random_state_dict(shapes, rng)
    sd[p + "gate.2.weight"] *= 10  # a decisive gate, so a transposed one would show
    head = DynamicBranchingDistanceHead(A, ch, name="distance")
    x = rng.normal(size=(2, 4, 6, ch)).astype(np.float32)
    variables, _ = convert_state_dict(sd, _sub_template(head, x, False, part="distance",
                                                        name=None))
    ours = head.apply(_sub(variables, "distance"), x, False)
    y = x.transpose(0, 3, 1, 2).astype(np.float64)
    loc = relu(np_conv(y, sd[p + "local_conv1.weight"], sd[p + "local_conv1.bias"], pad=1))
    loc = relu(np_conv(loc, sd[p + "local_conv2.weight"], sd[p + "local_conv2.bias"], pad=1))
    pooled = y.mean(axis=(2, 3))
    g = relu(pooled @ sd[p + "global_fc1.weight"].T + sd[p + "global_fc1.bias"])
    g = g @ sd[p + "global_fc2.weight"].T + sd[p + "global_fc2.bias"]
    logits = pooled @ sd[p + "gate.2.weight"].T + sd[p + "gate.2.bias"]
    gate = np.exp(logits - logits.max(1, keepdims=True))
    gate /= gate.sum(1, keepdims=True)
    mixed = gate[:, 0, None, None, None] * loc + gate[:, 1, None, None, None] * g[:, :, None, None]
    out = np_conv(mixed, sd[p + "output_conv.weight"], sd[p + "output_conv.bias"], pad=1)
    assert_close(ours, out.transpose(0, 2, 3, 1).reshape(2, -1))


# ----------------------------------------------------------------- names and coverage


@pytest.mark.parametrize("depth,suffix", [(18, ".npz"), (50, ".pth")])
def test_torchvision_imagenet_names(depth, suffix, tmp_path):
    """Every torchvision key lands (fc and num_batches_tracked skipped and reported); the
    .pth is laid out as torch.save writes it and read without torch."""
    resnet = ResNet(depth=depth, norm_kind="frozen")
    x = jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32)
    v = jax.eval_shape(lambda x: resnet.init(jax.random.key(0), x), x)
    tmpl = {c: {"backbone": t} for c, t in v.items()}
    shapes = tv_resnet_shapes(depth)
    sd = {k: np.zeros(s, np.int64 if k.endswith("tracked") else np.float32)
          for k, s in shapes.items()}
    path = tmp_path / f"resnet{suffix}"
    if suffix == ".npz":
        np.savez(path, **sd)
    else:
        write_pth(path, sd)
    variables, report = convert_state_dict(load_state_dict(path), tmpl, mode="backbone")
    assert len(report.loaded) == sum(not k.startswith("fc.") and "tracked" not in k
                                     for k in shapes)
    skipped = {k for k, _ in report.skipped}
    assert {"fc.weight", "fc.bias"} <= skipped
    assert sum("num_batches_tracked" in k for k in skipped) == sum("tracked" in k for k in shapes)
    assert variables["params"]["backbone"]["conv1"]["kernel"].shape == (7, 7, 3, 64)
    assert infer_model_config(sd)["depth"] == depth


def test_round_trip_reference_width_resnet18(tmp_path):
    """A reference-sized ResNet-18 DistinaNet: flax -> torch names -> file -> flax."""
    from safetensors.numpy import save_file

    cfg = config_lib.Config(model=config_lib.ModelConfig(depth=18, norm="frozen",
                                                         distance_head="bottleneck"))
    abstract = model_variables(cfg, abstract=True)
    vals = fill(abstract, np.random.default_rng(7))
    sd = variables_to_state_dict(vals)
    for k, shape in retinanet_shapes(18, 8, 256, 256, 4, distance=None).items():
        if "tracked" not in k:
            assert sd[k].shape == shape, k
    path = tmp_path / "w.safetensors"
    save_file(sd, str(path))
    back, report = convert_state_dict(load_state_dict(path), abstract)
    assert same_tree(back, vals)
    assert not report.fresh and not report.skipped
    inferred = infer_model_config(sd)
    assert inferred == dict(depth=18, backbone_width=64, fpn_channels=256, num_classes=8,
                            head_channels=256,
                            head_convs=4, variant="distinanet", distance_head="bottleneck")


@pytest.mark.parametrize("kind", list(DISTANCE_HEAD_KEYS))
def test_round_trip_each_distance_head(narrow, kind):
    _, abstract, _, _ = narrow
    tmpl = with_head(abstract, kind)
    vals = fill(tmpl, np.random.default_rng(8))
    sd = variables_to_state_dict(vals, backbone_prefix="")
    dist_keys = {k.split(".", 1)[1].rsplit(".", 1)[0] for k in sd
                 if k.startswith("distanceRegressionModel.")}
    canonical = {names[0] for names in DISTANCE_HEAD_KEYS[kind].values()}
    assert canonical <= dist_keys
    back, report = convert_state_dict(sd, tmpl)
    assert same_tree(back, vals)
    assert infer_model_config(sd)["distance_head"] == kind
    # Our own module names (the documented aliases) load as well.
    alias = {}
    for k, v in sd.items():
        for names in DISTANCE_HEAD_KEYS[kind].values():
            for n in names:
                pre = f"distanceRegressionModel.{n}."
                if k.startswith(pre) and names[-1] != n:
                    k = f"distanceRegressionModel.{names[-1]}.{k[len(pre):]}"
                    break
        alias[k] = v
    back2, _ = convert_state_dict(alias, tmpl)
    assert same_tree(back2, vals)


def test_mismatches_are_listed(narrow):
    cfg, abstract, sd, _ = narrow
    bad = dict(sd)
    del bad["backbone.layer1.0.conv1.weight"]
    bad["backbone.layer9.0.conv1.weight"] = np.zeros((1,), np.float32)
    bad["fpn.P3_2.weight"] = np.zeros((16, 15, 3, 3), np.float32)
    with pytest.raises(WeightImportError) as e:
        convert_state_dict(bad, abstract)
    err = e.value
    assert err.missing == ["layer1.0.conv1.weight"]
    assert err.unexpected == ["layer9.0.conv1.weight"]
    assert err.mis_shaped == [("fpn.P3_2.weight", (16, 15, 3, 3), (16, 16, 3, 3))]
    assert "layer1.0.conv1.weight" in str(err) and "mis-shaped" in str(err)
    # Non-strict: the same problems reported, not raised.
    variables, report = convert_state_dict(bad, fill(abstract, np.random.default_rng(0)),
                                           strict=False)
    fresh = dict(report.fresh)
    assert "params/backbone/layer1_0/conv1/kernel" in fresh
    assert "params/fpn/P3_2/kernel" in fresh
    assert ("layer9.0.conv1.weight", "not used by the model") in report.skipped


def test_wrappers_and_prefixes(narrow):
    _, abstract, sd, _ = narrow
    wrapped = {"epoch": 3, "model_state_dict": {"module." + k: v for k, v in sd.items()}}
    a, _ = convert_state_dict(wrapped, abstract)
    top = {k[len("backbone."):] if k.startswith("backbone.") else k: v for k, v in sd.items()}
    b, _ = convert_state_dict({"state_dict": top}, abstract)
    assert same_tree(a, b)
    both = dict(sd) | {"conv1.weight": sd["backbone.conv1.weight"]}
    with pytest.raises(WeightImportError, match="duplicates"):
        convert_state_dict(both, abstract)
    with pytest.raises(WeightImportError, match="not tensors"):
        convert_state_dict({"epoch": 3, "weights": {"a": 1}}, abstract)


def test_plain_retinanet_leaves_distance_head_fresh(narrow):
    _, abstract, sd, _ = narrow
    retina = {k: v for k, v in sd.items() if not k.startswith("distanceRegressionModel.")}
    tmpl = fill(abstract, np.random.default_rng(9))
    variables, report = convert_state_dict(retina, tmpl)
    assert same_tree(variables["params"]["distance"], tmpl["params"]["distance"])
    assert any("plain RetinaNet" in n for n in report.notes)
    assert all(f.startswith("params/distance/") for f, _ in report.fresh)
    assert "distance" in report.summary()
    with pytest.raises(ValueError, match="abstract"):  # fresh parts need real arrays
        convert_state_dict(retina, abstract)


def test_num_classes_mismatch(narrow):
    _, abstract, sd, _ = narrow
    cfg5 = narrow_config(num_classes=5)
    tmpl = fill(model_variables(cfg5, abstract=True), np.random.default_rng(10))
    with pytest.raises(WeightImportError) as e:
        convert_state_dict(sd, tmpl)
    assert {k for k, _, _ in e.value.mis_shaped} == {
        "classificationModel.output.weight", "classificationModel.output.bias"}
    assert any("mode='detection'" in h for h in e.value.hints)
    variables, report = convert_state_dict(sd, tmpl, mode="detection")
    fresh = {f for f, _ in report.fresh}
    assert fresh == {"params/classification/output/kernel", "params/classification/output/bias"}
    assert same_tree(variables["params"]["classification"]["output"],
                     tmpl["params"]["classification"]["output"])
    np.testing.assert_array_equal(
        variables["params"]["classification"]["trunk"]["conv1"]["kernel"],
        sd["classificationModel.conv1.weight"].transpose(2, 3, 1, 0))
    # big_vision style: name what to leave out instead.
    _, report2 = convert_state_dict(sd, tmpl, dont_load=[r"classification/output/.*"])
    assert {f for f, why in report2.fresh if why == "dont_load"} == fresh


def test_backbone_only_and_hints(narrow):
    _, abstract, sd, _ = narrow
    imagenet = random_state_dict(tv_resnet_shapes(18), np.random.default_rng(11))
    tmpl = fill(abstract, np.random.default_rng(12))
    variables, report = convert_state_dict(imagenet, tmpl, mode="backbone")
    assert {f.split("/")[1] for f, _ in report.fresh} == {"fpn", "classification",
                                                          "regression", "distance"}
    np.testing.assert_array_equal(variables["batch_stats"]["backbone"]["bn1"]["var"],
                                  imagenet["bn1.running_var"])
    with pytest.raises(WeightImportError) as e:  # full mode: it says what to do
        convert_state_dict(imagenet, tmpl)
    assert any("--backbone-only" in h for h in e.value.hints)
    r50 = {k: np.zeros(s, np.float32) for k, s in tv_resnet_shapes(50).items()}
    with pytest.raises(WeightImportError) as e:
        convert_state_dict(r50, tmpl, mode="backbone")
    assert any("ResNet-50" in h for h in e.value.hints)
    gn = fill(model_variables(narrow_config(norm="group"), abstract=True),
              np.random.default_rng(0))
    with pytest.raises(WeightImportError) as e:
        convert_state_dict(imagenet, gn, mode="backbone")
    assert any("GroupNorm" in h for h in e.value.hints)
    narrow16 = fill(model_variables(narrow_config(backbone_width=16), abstract=True),
                    np.random.default_rng(0))
    with pytest.raises(WeightImportError) as e:
        convert_state_dict(imagenet, narrow16, mode="backbone")
    assert any("--set model.backbone_width=64" in h for h in e.value.hints)


def test_other_distance_head_in_detection_mode(narrow):
    """A checkpoint with another distance head: full mode fails, detection starts it fresh."""
    _, abstract, sd, _ = narrow
    bott = variables_to_state_dict(fill(with_head(abstract, "bottleneck"),
                                        np.random.default_rng(13)))
    tmpl = fill(abstract, np.random.default_rng(14))
    with pytest.raises(WeightImportError) as e:
        convert_state_dict(bott, tmpl)
    assert any("'bottleneck'" in h for h in e.value.hints)
    variables, report = convert_state_dict(bott, tmpl, mode="detection")
    assert {f.split("/")[1] for f, _ in report.fresh} == {"distance"}
    assert same_tree(variables["params"]["distance"], tmpl["params"]["distance"])


def test_strict_import_refuses_values_that_cannot_be_weights(narrow):
    """NaN/inf, integer or bool dtypes and negative BN variances: each key named; with
    strict=False those variables stay fresh and are reported."""
    _, abstract, sd, _ = narrow
    bad = dict(sd)
    bad["backbone.conv1.weight"] = sd["backbone.conv1.weight"].copy()
    bad["backbone.conv1.weight"][0, 0, 0, 0] = np.nan
    bad["fpn.P6.bias"] = np.full_like(sd["fpn.P6.bias"], np.inf)
    bad["backbone.bn1.running_var"] = sd["backbone.bn1.running_var"] - 2.0
    bad["classificationModel.output.bias"] = sd["classificationModel.output.bias"].astype(
        np.int64)
    bad["regressionModel.output.bias"] = sd["regressionModel.output.bias"] > 0
    with pytest.raises(WeightImportError) as e:
        convert_state_dict(bad, abstract)
    reasons = dict(e.value.bad_values)
    assert set(reasons) == {"conv1.weight", "fpn.P6.bias", "bn1.running_var",
                            "classificationModel.output.bias", "regressionModel.output.bias"}
    assert "NaN or inf" in reasons["conv1.weight"] and "NaN or inf" in reasons["fpn.P6.bias"]
    assert "negative BatchNorm variance" in reasons["bn1.running_var"]
    assert "int64" in reasons["classificationModel.output.bias"]
    assert "bool" in reasons["regressionModel.output.bias"]
    assert "bn1.running_var: negative" in str(e.value)
    tmpl = fill(abstract, np.random.default_rng(20))
    variables, report = convert_state_dict(bad, tmpl, strict=False)
    fresh = dict(report.fresh)
    assert "NaN" in fresh["params/backbone/conv1/kernel"]
    assert same_tree(variables["params"]["backbone"]["conv1"], tmpl["params"]["backbone"]["conv1"])
    ok, _ = convert_state_dict(sd, abstract)  # the clean checkpoint still loads
    assert np.isfinite(np.asarray(ok["params"]["backbone"]["conv1"]["kernel"])).all()


def test_reference_cbam_head_imports_and_computes_the_same():
    """The reference CBAMDistModel: conv_i -> CBAMBlock (channel attention: a shared MLP of
    two bias-free 1x1 convs `fc.0`/`fc.2` over avg and max pools; spatial attention: a
    bias-free 7x7 `conv1` over [mean, max]), no ReLU. At the reference width (256 channels,
    so C // 16 = 16) its state dict loads strictly and gives the same distances."""
    rng = np.random.default_rng(21)
    ch, red = 256, 16
    p = "distanceRegressionModel."
    shapes = {p + "output.weight": (A, ch, 3, 3), p + "output.bias": (A,)}
    for i in range(1, 5):
        shapes[f"{p}conv{i}.weight"] = (ch, ch, 3, 3)
        shapes[f"{p}conv{i}.bias"] = (ch,)
        shapes[f"{p}cbam{i}.channel_attention.fc.0.weight"] = (red, ch, 1, 1)
        shapes[f"{p}cbam{i}.channel_attention.fc.2.weight"] = (ch, red, 1, 1)
        shapes[f"{p}cbam{i}.spatial_attention.conv1.weight"] = (1, 2, 7, 7)
    sd = random_state_dict(shapes, rng)
    head = CBAMDistanceHead(A, ch, name="distance")
    x = rng.normal(size=(2, 4, 5, ch)).astype(np.float32)
    tmpl = _sub_template(head, x, False, part="distance", name=None)
    variables, report = convert_state_dict(sd, tmpl)
    assert not report.fresh and not report.skipped
    ours = head.apply(_sub(variables, "distance"), x, False)
    y = x.transpose(0, 3, 1, 2).astype(np.float64)
    for i in range(1, 5):
        y = np_conv(y, sd[f"{p}conv{i}.weight"], sd[f"{p}conv{i}.bias"], pad=1)
        fc0 = sd[f"{p}cbam{i}.channel_attention.fc.0.weight"]
        fc2 = sd[f"{p}cbam{i}.channel_attention.fc.2.weight"]
        mlp = lambda v, fc0=fc0, fc2=fc2: np_conv(relu(np_conv(v, fc0)), fc2)  # noqa: E731
        y = y * sigmoid(mlp(y.mean((2, 3), keepdims=True)) + mlp(y.max((2, 3), keepdims=True)))
        desc = np.concatenate([y.mean(1, keepdims=True), y.max(1, keepdims=True)], axis=1)
        y = y * sigmoid(np_conv(desc, sd[f"{p}cbam{i}.spatial_attention.conv1.weight"], pad=3))
    out = np_conv(y, sd[p + "output.weight"], sd[p + "output.bias"], pad=1)
    assert_close(ours, out.transpose(0, 2, 3, 1).reshape(2, -1))
    assert infer_model_config(sd)["distance_head"] == "cbam"
    # Exported back under the reference's names and 1x1-conv shapes, it loads as it was.
    back = variables_to_state_dict(variables)
    for k, v in sd.items():
        assert back[k].shape == v.shape, k
        np.testing.assert_allclose(back[k], v, rtol=1e-6)


def test_against_torch_modules(tmp_path):
    """With torch and torchvision: our ResNet-18 features equal torchvision's, via .pth."""
    torch = pytest.importorskip("torch")
    tv = pytest.importorskip("torchvision")
    net = tv.models.resnet18().eval()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.2)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    path = tmp_path / "r18.pth"
    torch.save({"model_state_dict": net.state_dict()}, path)
    resnet = ResNet(depth=18, norm_kind="frozen")
    x = np.random.default_rng(0).normal(size=(1, 64, 64, 3)).astype(np.float32)
    v = jax.eval_shape(lambda: resnet.init(jax.random.key(0), x))
    variables, _ = convert_state_dict(load_state_dict(path),
                                      {c: {"backbone": t} for c, t in v.items()},
                                      mode="backbone")
    ours = resnet.apply(_sub(variables, "backbone"), x)["C5"]
    with torch.no_grad():
        t = torch.from_numpy(x.transpose(0, 3, 1, 2))
        t = net.maxpool(net.relu(net.bn1(net.conv1(t))))
        t = net.layer4(net.layer3(net.layer2(net.layer1(t))))
    assert_close(ours, t.numpy().transpose(0, 2, 3, 1))


# ----------------------------------------------------------------- CLI and run folders


def test_a_reference_detector_gets_the_papers_distance_output_whatever_the_preset(narrow):
    """The PyTorch reference's distance outputs are plain metres at every level: importing
    it with a preset that rescales them (quickstart) sets those fields back to the paper's
    (and the row embedding off, which the reference has not) and says so;
    a --set still decides, and a backbone-only file leaves them to the preset."""
    from distinajax.commands import convert

    _, _, sd, _ = narrow
    parse = convert._import_parser().parse_args
    logs: list[str] = []
    cfg = convert.resolve_import_config(
        parse(["x.pth", "--out", "o", "--config", "quickstart", "--norm", "frozen"]), sd,
        log=logs.append)
    assert (cfg.model.distance_output_scale, cfg.model.distance_level_factor,
            cfg.model.distance_position) == (1.0, 1.0, "none")
    assert ("distance_output_scale=1.0, distance_level_factor=1.0, distance_position=none"
            in logs[0])
    cfg = convert.resolve_import_config(
        parse(["x.pth", "--out", "o", "--config", "quickstart", "--norm", "frozen",
               "--set", "model.distance_level_factor=2"]), sd, log=logs.append)
    assert cfg.model.distance_level_factor == 2.0
    backbone = {k: v for k, v in sd.items() if k.startswith("backbone.")}
    cfg = convert.resolve_import_config(
        parse(["x.pth", "--out", "o", "--config", "quickstart"]), backbone, log=logs.append)
    assert cfg.model.distance_level_factor == 2.0 and cfg.model.backbone_width == 64


def test_cli_converts_to_a_run_folder(narrow, tmp_path):
    """convert -> run folder restore_run can read -> training-time init from it."""
    from safetensors.numpy import save_file

    from distinajax.commands import convert
    from distinajax.runs.folder import restore_run

    cfg, abstract, sd, _ = narrow
    retina = {k: v for k, v in sd.items() if not k.startswith("distanceRegressionModel.")}
    src = tmp_path / "retinanet.safetensors"
    save_file(retina, str(src))
    out = tmp_path / "run"
    logs: list[str] = []
    # tiny uses GroupNorm: BN statistics cannot go there (fails on shapes, before any init).
    assert convert.main([str(src), "--out", str(out), "--config", "tiny"]) == 2
    # A plain RetinaNet becomes variant retinanet unless a DistinaNet is asked for.
    plain = tmp_path / "plain"
    assert convert.import_main([str(src), "--out", str(plain), "--config", "tiny", "--norm",
                                "frozen"], log=logs.append) == 0
    assert "variant=retinanet" in logs[0]
    plain_cfg, _, plain_state, _ = restore_run(plain, "best")
    assert plain_cfg.model.variant == "retinanet" and "distance" not in plain_state["params"]
    logs.clear()
    argv = [str(src), "--out", str(out), "--config", "tiny", "--norm", "frozen",
            "--variant", "distinanet"]
    assert convert.import_main(argv, log=logs.append) == 0
    text = "\n".join(logs)
    assert "num_classes=3" in text and "plain RetinaNet" in text
    config, _, state, step = restore_run(out, "best")  # what evaluate.py does
    assert step == 0 and config.model.fpn_channels == 16 and config.model.num_classes == 3
    assert len(config.data.classes) == 3
    # Training-time init: the distance head was random in the folder, so it is not copied.
    tmpl = fill(model_variables(config, abstract=True), np.random.default_rng(15))
    msgs: list[str] = []
    init = init_variables_from(out, config, tmpl, log=msgs.append)
    np.testing.assert_array_equal(init["params"]["fpn"]["P5_1"]["kernel"],
                                  sd["fpn.P5_1.weight"].transpose(2, 3, 1, 0))
    assert same_tree(init["params"]["backbone"], state["params"]["backbone"])
    assert same_tree(init["params"]["distance"], tmpl["params"]["distance"])
    assert "plain RetinaNet" in msgs[0]
    run_cfg = config
    # From an ImageNet file, auto mode imports the backbone only.
    imagenet = tmp_path / "r18.npz"
    np.savez(imagenet, **random_state_dict(tv_resnet_shapes(18), np.random.default_rng(16)))
    init2 = init_variables_from(imagenet, run_cfg, tmpl, log=None)
    assert same_tree(init2["params"]["fpn"], tmpl["params"]["fpn"])
    assert not same_tree(init2["params"]["backbone"], tmpl["params"]["backbone"])
    init3 = init_variables_from(imagenet.as_uri(), run_cfg, tmpl, log=None)  # file:// URL
    assert same_tree(init3, init2)
    assert convert.import_main(argv, log=logs.append) == 2  # never overwrites silently
    # --overwrite moves the old folder aside whole (it may be a training run's), never deletes
    old_files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert convert.import_main([*argv, "--overwrite"], log=logs.append) == 0
    aside = [p for p in out.parent.iterdir() if p.name.startswith(out.name + ".replaced-")]
    assert len(aside) == 1
    assert sorted(p.relative_to(aside[0]) for p in aside[0].rglob("*") if p.is_file()) \
        == old_files
    assert (out / "config.json").exists() and any((out / "checkpoints").iterdir())


def test_convert_refuses_a_folder_holding_the_users_files(tmp_path, capsys):
    """Before, `convert --out DIR` replaced the user's own DIR/config.json, exit 0."""
    from distinajax.commands import convert

    imagenet = random_state_dict(tv_resnet_shapes(18), np.random.default_rng(17))
    src = write_pth(tmp_path / "resnet18-imagenet.pth", imagenet)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "config.json").write_text('{"my": "settings"}\n')
    argv = [str(src), "--out", str(out), "--config", "tiny", "--norm", "frozen"]
    assert convert.import_main(argv, log=lambda s: None) == 2
    err = capsys.readouterr().err
    assert "not empty (holds config.json)" in err and "--overwrite" in err
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]
    assert (out / "config.json").read_text() == '{"my": "settings"}\n'
    assert convert.import_main([*argv, "--overwrite"], log=lambda s: None) == 0
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("mine.replaced-")]
    assert len(aside) == 1 and (aside[0] / "config.json").read_text() == '{"my": "settings"}\n'
    assert (out / "checkpoints").is_dir()


def test_cli_takes_an_imagenet_checkpoint_without_backbone_only(narrow, tmp_path):
    """A backbone-only .pth: the ResNet is imported, the rest starts fresh, no flag needed;
    `--mode full` still refuses it with the hint."""
    from distinajax.commands import convert
    from distinajax.runs.folder import restore_run

    imagenet = random_state_dict(tv_resnet_shapes(18), np.random.default_rng(17))
    src = write_pth(tmp_path / "resnet18-imagenet.pth", imagenet)
    out = tmp_path / "run"
    logs: list[str] = []
    argv = [str(src), "--out", str(out), "--config", "tiny", "--norm", "frozen"]
    assert convert.import_main(argv, log=logs.append) == 0
    assert any("backbone-only" in line for line in logs)
    _, _, state, _ = restore_run(out, "best")
    np.testing.assert_array_equal(state["params"]["backbone"]["conv1"]["kernel"],
                                  imagenet["conv1.weight"].transpose(2, 3, 1, 0))
    full = [str(src), "--out", str(tmp_path / "full"), "--config", "tiny", "--norm",
            "frozen", "--mode", "full"]
    assert convert.import_main(full, log=logs.append) == 2


def test_flax_module_names_unchanged():
    """The table names modules that exist: a rename in heads.py must fail here."""
    for kind, table in DISTANCE_HEAD_KEYS.items():
        params = abstract_head(kind)["params"]
        mods = {"/".join(k[:-1]) for k in traverse_util.flatten_dict(params)}
        assert mods == set(table), kind
