"""Name and layout maps between this project's flax variables and the reference PyTorch
models' state-dict keys (the table in `interop.torch_import`'s docstring)."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from flax import traverse_util

# Top-level flax module -> torch attribute prefix in the reference models.
PART_PREFIX = {
    "backbone": "",
    "fpn": "fpn.",
    "classification": "classificationModel.",
    "regression": "regressionModel.",
    "distance": "distanceRegressionModel.",
}
HEAD_PARTS = ("classification", "regression", "distance")


def _convs(n: int, flax_fmt: str = "conv{}") -> dict[str, tuple[str, ...]]:
    return {flax_fmt.format(i): (f"conv{i}",) for i in range(1, n + 1)}


# The torch names we accept for each of our five distance heads, under
# `distanceRegressionModel.`: our module path inside `distance/` -> accepted torch module
# names, the first being canonical (what `variables_to_state_dict` writes). The canonical
# names are the DistinaNet reference's (`distinanet/heads/distance_heads.py`) wherever our
# module computes the same function; the later ones are our own module names with dots.
DISTANCE_HEAD_KEYS: dict[str, dict[str, tuple[str, ...]]] = {
    # BaseConvDistModel / DeepConvDistModel: conv1..convN (+ReLU), output.
    "base": {**_convs(4, "trunk/conv{}"), "head/output": ("output",)},
    "deep": {**_convs(7, "trunk/conv{}"), "head/output": ("output",)},
    # BottleneckDistModel: its 1x1 is `bottleneck`, its last conv `output_conv`. Its 3x3
    # convs carry a bias that ours (followed by a norm) lack: the bias is folded into the
    # norm's running mean (see FOLDED_CONV_BIAS), which is exact.
    "bottleneck": {
        "reduce": ("bottleneck", "reduce"),
        **_convs(3),
        **{f"bn{i}": (f"bn{i}",) for i in range(1, 4)},
        "head/output": ("output_conv", "head.output"),
    },
    # CBAMDistModel: conv_i then CBAMBlock `cbam_i` (channel attention: a shared MLP of two
    # bias-free 1x1 convs, `fc.0` and `fc.2` of an nn.Sequential, over the average and max
    # pools; spatial attention: a bias-free 7x7 conv `conv1` over [mean, max]), no ReLU.
    # Ours holds the MLP as bias-free Dense layers: a 1x1 conv on a pooled [C, 1, 1] map is
    # that Dense (see CONV_AS_DENSE). The later names are our module names with dots.
    "cbam": {
        **_convs(4),
        **{
            f"cbam{i}/{m}": (f"cbam{i}.{ref}", f"cbam{i}.{m}")
            for i in range(1, 5)
            for m, ref in (("mlp_fc1", "channel_attention.fc.0"),
                           ("mlp_fc2", "channel_attention.fc.2"),
                           ("spatial", "spatial_attention.conv1"))
        },
        "head/output": ("output", "head.output"),
    },
    # DynamicBranchingDistModel: the gate's Linear is index 2 of its nn.Sequential.
    "dynamicbranching": {
        "local1": ("local_conv1", "local1"),
        "local2": ("local_conv2", "local2"),
        "global_fc1": ("global_fc1",),
        "global_fc2": ("global_fc2",),
        "gate": ("gate.2", "gate"),
        "head/output": ("output_conv", "head.output"),
    },
}
# Dense layers of ours that are 1x1 convs in the reference (on a [C, 1, 1] pooled map):
# torch [out, in, 1, 1] <-> flax [in, out]; a Linear-shaped [out, in] is accepted too.
CONV_AS_DENSE: dict[str, frozenset[str]] = {
    "cbam": frozenset(f"cbam{i}/mlp_fc{j}" for i in range(1, 5) for j in (1, 2)),
}
# Distance heads whose convs have no bias in our model but one in the reference:
# conv module -> the norm after it. BN(conv(x) + b) == BN'(conv(x)) with mean' = mean - b.
FOLDED_CONV_BIAS: dict[str, dict[str, str]] = {
    "bottleneck": {f"conv{i}": f"bn{i}" for i in range(1, 4)},
}

_LEAF_TO_TORCH = {
    ("params", "kernel"): "weight",
    ("params", "scale"): "weight",
    ("params", "bias"): "bias",
    ("batch_stats", "mean"): "running_mean",
    ("batch_stats", "var"): "running_var",
}


@dataclasses.dataclass(frozen=True)
class LeafMap:
    """One variable of the flax model and the torch keys that may fill it."""

    path: tuple[str, ...]  # (collection, module, ..., leaf)
    torch: tuple[str, ...]  # accepted torch keys; the first is canonical
    # "conv" (HWIO <-> OIHW), "dense" ([in,out] <-> [out,in]), "dense1x1" ([in,out] <->
    # [out,in,1,1]) or "plain"
    layout: str

    @property
    def name(self) -> str:
        return "/".join(self.path)

    @property
    def part(self) -> str:
        return self.path[1]


def _backbone_torch(mods: Sequence[str]) -> str:
    # layer2_0 -> layer2.0, downsample_1 -> downsample.1: torchvision's Sequential indices.
    out = []
    for m in mods:
        hit = re.fullmatch(r"(layer\d+|downsample)_(\d+)", m)
        out.append(f"{hit[1]}.{hit[2]}" if hit else m)
    return ".".join(out)


def infer_distance_head(variables: Mapping[str, Any]) -> str | None:
    """The distance head kind of a flax variables tree, from its module names (or None)."""
    params = variables.get("params", {})
    if "distance" not in params:
        return None
    mods = {"/".join(k[:-1]) for k in traverse_util.flatten_dict(params["distance"])}
    for kind, table in DISTANCE_HEAD_KEYS.items():
        if mods == set(table):
            return kind
    raise ValueError(f"distance head with modules {sorted(mods)} matches none of "
                     f"{list(DISTANCE_HEAD_KEYS)}")


def _module_torch_names(mods: tuple[str, ...], distance_head: str | None) -> tuple[str, ...]:
    part, rest = mods[0], mods[1:]
    prefix = PART_PREFIX.get(part, part + ".")
    if part == "backbone":
        return (_backbone_torch(rest),)
    if part in ("classification", "regression") and rest[:1] == ("trunk",):
        rest = rest[1:]  # the reference's heads have conv1..convN directly
    if part == "distance" and distance_head is not None:
        names = DISTANCE_HEAD_KEYS[distance_head].get("/".join(rest))
        if names is None:
            raise ValueError(f"no torch name for distance/{'/'.join(rest)} "
                             f"({distance_head} head)")
        return tuple(prefix + n for n in names)
    return (prefix + ".".join(rest),)


def leaf_maps(variables: Mapping[str, Any], distance_head: str | None = None) -> list[LeafMap]:
    """The torch key(s) and layout of every variable in a flax {'params', 'batch_stats'} tree."""
    if distance_head is None:
        distance_head = infer_distance_head(variables)
    out = []
    for path, leaf in traverse_util.flatten_dict(dict(variables)).items():
        coll, mods, name = path[0], path[1:-1], path[-1]
        suffix = _LEAF_TO_TORCH.get((coll, name))
        if suffix is None:
            raise ValueError(f"no torch counterpart for variable {'/'.join(path)}")
        names = _module_torch_names(mods, distance_head)
        ndim = len(leaf.shape)
        layout = "conv" if name == "kernel" and ndim == 4 else (
            "dense" if name == "kernel" and ndim == 2 else "plain")
        if (layout == "dense" and mods[0] == "distance"
                and "/".join(mods[1:]) in CONV_AS_DENSE.get(distance_head or "", ())):
            layout = "dense1x1"
        out.append(LeafMap(path, tuple(f"{n}.{suffix}" for n in names), layout))
    return out


def to_flax_layout(arr: np.ndarray, layout: str) -> np.ndarray:
    if layout == "conv":
        return np.ascontiguousarray(arr.transpose(2, 3, 1, 0))  # OIHW -> HWIO
    if layout == "dense1x1" and arr.ndim == 4:
        arr = arr[:, :, 0, 0]  # [out, in, 1, 1] -> [out, in], then as a Linear
    if layout in ("dense", "dense1x1"):
        return np.ascontiguousarray(arr.T)  # [out, in] -> [in, out]
    return arr


def to_torch_layout(arr: np.ndarray, layout: str) -> np.ndarray:
    if layout == "conv":
        return np.ascontiguousarray(arr.transpose(3, 2, 0, 1))  # HWIO -> OIHW
    if layout == "dense":
        return np.ascontiguousarray(arr.T)
    if layout == "dense1x1":
        return np.ascontiguousarray(arr.T[:, :, None, None])
    return arr


def _torch_shape(shape: Sequence[int], layout: str) -> tuple[int, ...]:
    s = tuple(int(x) for x in shape)
    if layout == "conv":
        return (s[3], s[2], s[0], s[1])
    if layout == "dense":
        return (s[1], s[0])
    if layout == "dense1x1":
        return (s[1], s[0], 1, 1)
    return s


def _fits(arr_shape: Sequence[int], want: tuple[int, ...], layout: str) -> bool:
    """Whether a checkpoint array has the torch shape `want` (a 1x1 conv standing for a
    Dense may also come Linear-shaped, [out, in])."""
    shape = tuple(int(x) for x in arr_shape)
    return shape == want or (layout == "dense1x1" and shape == want[:2])


def variables_to_state_dict(
    variables: Mapping[str, Any],
    *,
    distance_head: str | None = None,
    backbone_prefix: str = "backbone.",
    reference_biases: bool = True,
) -> dict[str, np.ndarray]:
    """flax variables -> a torch-named state dict in PyTorch layouts (canonical names).

    `backbone_prefix="backbone."` is DistinaNet's layout, `""` yhenon/pytorch-retinanet's
    and torchvision's. Bottleneck distance heads get the reference's zero conv biases, so
    the dict loads strictly into the reference module.
    """
    kind = distance_head or infer_distance_head(variables)
    flat = traverse_util.flatten_dict(dict(variables))
    out: dict[str, np.ndarray] = {}
    for lm in leaf_maps(variables, kind):
        key = lm.torch[0]
        if lm.part == "backbone":
            key = backbone_prefix + key
        out[key] = to_torch_layout(np.asarray(jax.device_get(flat[lm.path]), np.float32),
                                   lm.layout)
    for conv in FOLDED_CONV_BIAS.get(kind or "", {}) if reference_biases else ():
        kernel = flat.get(("params", "distance", conv, "kernel"))
        if kernel is not None:
            prefix = _module_torch_names(("distance", conv), kind)[0]
            out[f"{prefix}.bias"] = np.zeros((kernel.shape[-1],), np.float32)
    return out


