"""Import PyTorch weights: torchvision ImageNet ResNets and whole RetinaNet / DistinaNet models.

Files: `.safetensors`, `.npz` (no pickles) and `.pth`/`.pt` (read by `interop.pth`'s
restricted unpickler, no torch needed, a file can never run code). `init_variables_from`
also takes the word `imagenet` (torchvision's published ImageNet weights for the
configured depth, downloaded once, verified and cached: `interop.weights`) and http(s) or
`file://` URLs.

How names map (flax path -> torch key), for a leaf of the target model's variables:

    params/backbone/conv1/kernel            conv1.weight            OIHW -> HWIO
    params/backbone/bn1/scale|bias          bn1.weight|bias
    batch_stats/backbone/bn1/mean|var       bn1.running_mean|var
    params/backbone/layer2_0/downsample_0   layer2.0.downsample.0
    params/fpn/P5_1/kernel|bias             fpn.P5_1.weight|bias
    params/classification/trunk/conv3       classificationModel.conv3
    params/classification/output            classificationModel.output
    params/regression/...                   regressionModel....
    params/distance/...                     distanceRegressionModel.<DISTANCE_HEAD_KEYS>
    Dense kernels [in, out]                 Linear weights [out, in]
    CBAM MLP Dense kernels [in, out]        1x1 Conv2d weights [out, in, 1, 1]

Backbone keys may sit at the top level (yhenon/pytorch-retinanet, torchvision) or under
`backbone.` (DistinaNet); `module.` (DataParallel) and `_orig_mod.` (torch.compile) prefixes
are stripped; a dict holding `model_state_dict`, `state_dict` or `model` is unwrapped.
"""

from __future__ import annotations

import dataclasses
import json
import re
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

# The errors live in interop.errors and stay importable from here, as before.
from distinajax.interop.errors import (  # noqa: F401
    MissingTorchError,
    WeightDownloadError,
    WeightFileError,
    WeightImportError,
)
from distinajax.models.resnet import RESNET_SPECS

MODES = ("full", "backbone", "detection", "auto")
TORCH_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt", ".tar")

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


@dataclasses.dataclass
class ImportReport:
    """What a conversion did. Paths are flax paths `collection/module/.../leaf`."""

    source: str = ""
    mode: str = "full"
    loaded: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (flax, torch)
    fresh: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (flax, why)
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (torch, why)
    notes: list[str] = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ImportReport:
        return cls(source=d.get("source", ""), mode=d.get("mode", "full"),
                   loaded=[tuple(x) for x in d.get("loaded", [])],
                   fresh=[tuple(x) for x in d.get("fresh", [])],
                   skipped=[tuple(x) for x in d.get("skipped", [])],
                   notes=list(d.get("notes", [])))

    def summary(self) -> str:
        """A few lines: counts per model part, every distinct reason, and the notes."""

        def by_part(paths: Iterable[str]) -> str:
            counts: dict[str, int] = {}
            for p in paths:
                part = p.split("/")[1] if "/" in p else p
                counts[part] = counts.get(part, 0) + 1
            return ", ".join(f"{k} {v}" for k, v in counts.items()) or "none"

        lines = [f"import from {self.source or '<state dict>'} (mode {self.mode}): "
                 f"{len(self.loaded)} arrays loaded ({by_part(f for f, _ in self.loaded)})"]
        if self.fresh:
            reasons: dict[str, list[str]] = {}
            for f, why in self.fresh:
                reasons.setdefault(why, []).append(f)
            lines.append(f"{len(self.fresh)} arrays freshly initialised:")
            for why, fs in reasons.items():
                lines.append(f"  {by_part(fs)}: {why}")
        if self.skipped:
            reasons = {}
            for k, why in self.skipped:
                reasons.setdefault(why, []).append(k)
            lines.append(f"{len(self.skipped)} checkpoint arrays not used:")
            for why, ks in reasons.items():
                shown = ", ".join(ks[:4]) + (f", ... ({len(ks)} in all)" if len(ks) > 4 else "")
                lines.append(f"  {shown}: {why}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


# --------------------------------------------------------------------------- reading files


def _to_numpy(value: Any) -> np.ndarray:
    """A tensor or array -> numpy; floating point always float32 (fp16/bf16 checkpoints)."""
    if hasattr(value, "detach"):  # a torch.Tensor: no torch import needed to recognise it
        value = value.detach().cpu()
        if value.is_floating_point():
            value = value.float()
        value = value.numpy()
    arr = np.asarray(value)
    if arr.dtype.kind == "f" or arr.dtype.name == "bfloat16":
        arr = arr.astype(np.float32)
    return arr


def _is_array(value: Any) -> bool:
    return hasattr(value, "shape") and hasattr(value, "dtype")


def unwrap_state_dict(obj: Any) -> dict[str, Any]:
    """Finds the flat `{name: tensor}` mapping inside a loaded checkpoint (dict wrappers)."""
    if isinstance(obj, Mapping) and not obj:
        raise ValueError("holds no arrays (an empty state dict)")
    for _ in range(3):  # wrappers nest at most a couple of levels in practice
        if not isinstance(obj, Mapping):
            break
        if obj and all(_is_array(v) for v in obj.values()):
            return dict(obj)
        inner = next((obj[k] for k in ("model_state_dict", "state_dict", "model")
                      if isinstance(obj.get(k), Mapping)), None)
        if inner is None:
            break
        obj = inner
    if isinstance(obj, Mapping):
        bad = [k for k, v in obj.items() if not _is_array(v)]
        raise WeightImportError(
            [], bad, [], hints=[
                "expected a flat {name: tensor} state dict, or a dict holding one under "
                "'model_state_dict', 'state_dict' or 'model'; these entries are not tensors"])
    raise TypeError(
        f"expected a state dict (a mapping of names to tensors), got {type(obj).__name__}; "
        "if this is a whole pickled nn.Module (torch.save(model)), load it where you trust "
        "the file and save model.state_dict() instead")


def _strip_prefixes(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for p in ("module.", "_orig_mod."):
            if key.startswith(p):
                key, changed = key[len(p):], True
    return key


def _read_safetensors(path: Path) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, TypeError) as e:
        raise WeightFileError(path, f"not a readable safetensors file ({e}); write it again "
                                    "(safetensors.numpy.save_file) or copy it again") from None


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        z = np.load(path, allow_pickle=False)  # no pickles: data only
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("a single .npy array, not an .npz archive of named arrays")
        with z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        what = ("holds pickled objects, not plain arrays" if "allow_pickle" in str(e)
                else f"not a readable .npz archive ({e})")
        raise WeightFileError(path, f"{what}; write it again with numpy.savez") from None


def load_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Reads `.safetensors`, `.npz` or `.pth`/`.pt` -> flat {torch name: array} (floats as
    float32, integer arrays kept as they are, for the checks in `convert_state_dict`).

    Wrappers (`model_state_dict`, `state_dict`, `model`) are unwrapped and `module.` /
    `_orig_mod.` prefixes stripped; the names are otherwise the file's own. A file that
    cannot be read as weights (damaged, truncated, empty, another format, a pickle of more
    than tensors) raises `WeightFileError`, one line naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} not found" + (
            " (a folder, but not one written by distinajax.convert or train.py)"
            if path.is_dir() else ""))
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        raw: Any = _read_safetensors(path)
    elif suffix == ".npz":
        raw = _read_npz(path)
    elif suffix in TORCH_SUFFIXES:
        from distinajax.interop.pth import read_pth

        raw = read_pth(path)
    else:
        raise WeightFileError(path, f"unknown weights format {suffix!r}; use .safetensors, "
                                    f".npz or one of {list(TORCH_SUFFIXES)}")
    try:
        flat = unwrap_state_dict(raw)
    except WeightImportError as e:
        raise WeightFileError(path, "holds entries that are not tensors: "
                                    f"{', '.join(map(str, e.unexpected[:5]))}; "
                                    f"{e.hints[0] if e.hints else ''}") from None
    except (TypeError, ValueError) as e:
        raise WeightFileError(path, str(e)) from None
    out: dict[str, np.ndarray] = {}
    for k, v in flat.items():
        k2 = _strip_prefixes(str(k))
        if k2 in out:
            raise WeightImportError([], [k], [], source=str(path),
                                    hints=[f"{k!r} and another key both mean {k2!r}"])
        out[k2] = _to_numpy(v)
    return out


def normalize_state_dict(
    state_dict: Mapping[str, Any],
) -> tuple[dict[str, np.ndarray], list[tuple[str, str]]]:
    """-> (canonical dict, skipped). Canonical: no wrapper/`module.`; backbone at the top
    level (a `backbone.` prefix removed); `num_batches_tracked` and the ImageNet classifier
    `fc.*` set aside as (key, reason)."""
    flat = unwrap_state_dict(state_dict)
    out: dict[str, np.ndarray] = {}
    skipped: list[tuple[str, str]] = []
    for key, value in flat.items():
        k = _strip_prefixes(str(key))
        if k.endswith("num_batches_tracked"):
            skipped.append((k, "BatchNorm step counter (unused)"))
            continue
        if k.startswith("backbone."):
            k = k[len("backbone."):]
        if k.startswith("fc."):
            skipped.append((str(key), "ImageNet classifier (no counterpart in a detector)"))
            continue
        if k in out:
            raise WeightImportError([], [str(key)], [], hints=[
                f"{key!r} duplicates {k!r} (backbone keys both at the top level and under "
                "'backbone.')"])
        out[k] = _to_numpy(value)
    return out, skipped


# --------------------------------------------------------------------------- name mapping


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


def infer_source_distance_head(state_dict: Mapping[str, Any]) -> str | None:
    """The distance head kind whose names a (canonical) state dict uses, or None."""
    prefix = PART_PREFIX["distance"]
    mods = {k[len(prefix):].rsplit(".", 1)[0] for k in state_dict if k.startswith(prefix)}
    if not mods:
        return None
    best, best_score = None, 0.0
    for kind, table in DISTANCE_HEAD_KEYS.items():
        accepted = {n for names in table.values() for n in names}
        hits = sum(any(n in mods for n in names) for names in table.values())
        extra = len(mods - accepted)
        score = hits / len(table) - extra / max(len(mods), 1)
        if score > best_score:
            best, best_score = kind, score
    return best


def infer_model_config(state_dict: Mapping[str, Any], num_anchors: int = 9) -> dict[str, Any]:
    """ModelConfig fields a checkpoint implies: depth, num_classes, variant, distance_head,
    fpn_channels, head_channels, head_convs (only those it determines). A 4-value box head
    with no distance head is variant `retinanet`, with one `distinanet`; 5 values `bboxext`."""
    sd, _ = normalize_state_dict(state_dict)
    out: dict[str, Any] = {}
    counts = []
    for stage in range(1, 5):
        blocks = {int(m[1]) for k in sd if (m := re.match(rf"layer{stage}\.(\d+)\.", k))}
        counts.append(max(blocks) + 1 if blocks else 0)
    kind = "bottleneck" if "layer1.0.conv3.weight" in sd else "basic"
    for depth, (k, c) in RESNET_SPECS.items():
        if k == kind and tuple(c) == tuple(counts):
            out["depth"] = depth
    if "fpn.P5_1.weight" in sd:
        out["fpn_channels"] = int(sd["fpn.P5_1.weight"].shape[0])
    cls_w = sd.get("classificationModel.output.weight")
    if cls_w is not None and cls_w.shape[0] % num_anchors == 0:
        out["num_classes"] = int(cls_w.shape[0]) // num_anchors
        out["head_channels"] = int(cls_w.shape[1])
        out["head_convs"] = sum(f"classificationModel.conv{i}.weight" in sd
                                for i in range(1, 20))
    reg_w = sd.get("regressionModel.output.weight")
    if reg_w is not None:
        per_anchor = int(reg_w.shape[0]) // num_anchors
        if per_anchor == 5:
            out["variant"] = "bboxext"
        elif per_anchor == 4:  # a plain RetinaNet, unless a distance head follows
            out["variant"] = "retinanet"
    head = infer_source_distance_head(sd)
    if head is not None:
        out["distance_head"] = head
        out["variant"] = "distinanet"
    return out


# --------------------------------------------------------------------------- conversion


def _part_of_torch_key(key: str) -> str:
    for part, prefix in PART_PREFIX.items():
        if prefix and key.startswith(prefix):
            return part
    return "backbone"


def is_backbone_only(state_dict: Mapping[str, Any]) -> bool:
    """Whether a state dict holds a ResNet and nothing of a detector (an ImageNet file)."""
    sd, _ = normalize_state_dict(state_dict)
    return bool(sd) and all(_part_of_torch_key(k) == "backbone" for k in sd)


def _compile(patterns: Sequence[str] | str) -> list[re.Pattern]:
    if isinstance(patterns, str):
        patterns = (patterns,)
    return [re.compile(p) for p in patterns]


def _is_abstract(x: Any) -> bool:
    return isinstance(x, jax.ShapeDtypeStruct)


def convert_state_dict(
    state_dict: Mapping[str, Any],
    variables_template: Mapping[str, Any],
    *,
    mode: str = "full",
    dont_load: Sequence[str] | str = (),
    strict: bool = True,
    distance_head: str | None = None,
    source: str = "",
    fresh_init: Callable[[], Mapping[str, Any]] | None = None,
) -> tuple[dict[str, Any], ImportReport]:
    """Fills a model's variables from a torch-named state dict.

    state_dict: {torch name: array} (wrappers and prefixes are normalised here).
    variables_template: the target model's {'params', 'batch_stats'} tree. Arrays that stay
      freshly initialised are taken from it, so it must hold real arrays wherever something
      is left fresh (a `jax.eval_shape` tree is enough when everything loads).
    mode: `full` (every variable from the checkpoint; a checkpoint without any distance
      head, i.e. a plain RetinaNet, leaves the distance head fresh and says so),
      `backbone` (only the ResNet; the rest stays fresh), `detection` (everything that
      fits; the heads may differ: a head variable that is missing or of another shape,
      e.g. another number of classes, stays fresh and is reported; backbone and FPN must
      fit), or `auto` (`backbone` when the checkpoint has only backbone keys, else
      `detection`).
    dont_load: regexes; a variable whose flax path without the collection
      (`classification/output/kernel`) or canonical torch key fully matches one stays fresh.
    strict: raise `WeightImportError` on any missing, unexpected or mis-shaped key of the
      parts that must fit, and on values that cannot be weights (NaN/inf, an integer or
      bool dtype, a negative BatchNorm variance; `bad_values` names each key); with False
      these are reported and left fresh/unused instead.
    fresh_init: with an abstract template, called (once) for real initial values only if
      something stays fresh, so a checkpoint that fits whole never pays for an init.
    -> (variables with the template's structure and dtypes, report).
    """
    if mode not in MODES:
        raise ValueError(f"mode={mode!r}; valid: {list(MODES)}")
    sd, skipped_pre = normalize_state_dict(state_dict)
    if mode == "auto":
        mode = "backbone" if all(_part_of_torch_key(k) == "backbone" for k in sd) else "detection"
    report = ImportReport(source=source, mode=mode, skipped=list(skipped_pre))
    kind = distance_head or infer_distance_head(variables_template)
    maps = leaf_maps(variables_template, kind)
    flat_t = traverse_util.flatten_dict(dict(variables_template))
    patterns = _compile(dont_load)
    lenient = set(HEAD_PARTS) if mode == "detection" else set()
    if not strict:
        lenient = set(PART_PREFIX) | {lm.part for lm in maps}

    src_kind = infer_source_distance_head(sd)
    has_distance = any(lm.part == "distance" for lm in maps)
    no_distance_in_source = has_distance and src_kind is None
    kind_mismatch = has_distance and src_kind is not None and src_kind != kind
    if no_distance_in_source and mode != "backbone":
        report.notes.append(
            "the checkpoint has no distance head (a plain RetinaNet?): detection weights "
            f"loaded, the {kind} distance head is freshly initialised")
    if kind_mismatch and "distance" in lenient:
        report.notes.append(f"the checkpoint's distance head is {src_kind!r}, the model's "
                            f"{kind!r}: the distance head is freshly initialised")

    used: set[str] = set()
    missing: list[str] = []
    mis_shaped: list[tuple[str, tuple, tuple]] = []
    bad_values: list[tuple[str, str]] = []
    values: dict[tuple[str, ...], Any] = {}
    fold_targets: dict[str, tuple[str, ...]] = {}  # torch conv bias key -> flax bn mean path
    for conv, bn in (FOLDED_CONV_BIAS.get(kind or "", {}) if has_distance else {}).items():
        conv_torch = _module_torch_names(("distance", conv), kind)[0]
        fold_targets[f"{conv_torch}.bias"] = ("batch_stats", "distance", bn, "mean")

    def fresh(lm: LeafMap, why: str) -> None:
        report.fresh.append((lm.name, why))

    for lm in maps:
        rel = "/".join(lm.path[1:])
        if any(p.fullmatch(rel) or p.fullmatch(lm.torch[0]) for p in patterns):
            fresh(lm, "dont_load")
            for k in lm.torch:
                if k in sd:
                    used.add(k)
                    report.skipped.append((k, "dont_load"))
            continue
        if mode == "backbone" and lm.part != "backbone":
            fresh(lm, "mode=backbone: only the backbone is imported")
            continue
        if lm.part == "distance" and no_distance_in_source:
            fresh(lm, "no distance head in the checkpoint")
            continue
        if lm.part == "distance" and kind_mismatch and "distance" in lenient:
            fresh(lm, f"checkpoint distance head is {src_kind!r}, model's {kind!r}")
            continue
        present = [k for k in lm.torch if k in sd]
        if not present:
            if lm.part in lenient:
                fresh(lm, "not in the checkpoint")
            else:
                missing.append(lm.torch[0])
            continue
        if len(present) > 1:  # two spellings of one array: which one is meant is unknowable
            raise WeightImportError([], present[1:], [], source=source, hints=[
                f"{present} all name {lm.name}; keep one"])
        key = present[0]
        used.add(key)
        arr = sd[key]
        want = _torch_shape(flat_t[lm.path].shape, lm.layout)
        if not _fits(arr.shape, want, lm.layout):
            if lm.part in lenient:
                fresh(lm, f"shape {list(arr.shape)} in the checkpoint, {list(want)} in the "
                          "model")
                report.skipped.append((key, "shape differs from the model's"))
            else:
                mis_shaped.append((key, tuple(arr.shape), want))
            continue
        why = _bad_value(key, arr)
        if why is not None:
            if strict:
                bad_values.append((key, why))
            else:
                fresh(lm, why)
                report.skipped.append((key, why))
            continue
        values[lm.path] = to_flax_layout(arr, lm.layout)
        report.loaded.append((lm.name, key))

    fresh_names = {f for f, _ in report.fresh}
    for bias_key, mean_path in fold_targets.items():
        if bias_key not in sd:
            continue
        bias = sd[bias_key]
        if mean_path in values:
            used.add(bias_key)
            if bias.shape != values[mean_path].shape:
                mis_shaped.append((bias_key, tuple(bias.shape), values[mean_path].shape))
                continue
            why = _bad_value(bias_key, bias)
            if why is not None:  # (non-strict: the running mean stays unfolded, reported)
                (bad_values if strict else report.skipped).append((bias_key, why))
                continue
            values[mean_path] = values[mean_path] - bias
            report.notes.append(f"{bias_key} folded into {'/'.join(mean_path)} "
                                "(mean - bias: exact for a conv followed by BatchNorm)")
        elif "/".join(mean_path) in fresh_names:
            used.add(bias_key)
            report.skipped.append((bias_key, "its norm stays freshly initialised"))
        # else: no running mean to fold into (GroupNorm): left to the unexpected-key rules

    unexpected: list[str] = []
    for key in sd:
        if key in used:
            continue
        part = _part_of_torch_key(key)
        if mode == "backbone" and part != "backbone":
            report.skipped.append((key, "mode=backbone"))
        elif part == "distance" and kind_mismatch and "distance" in lenient:
            report.skipped.append((key, f"{src_kind} distance head (model has {kind})"))
        elif part in lenient:
            why = ("the model has no distance head (variant bboxext or retinanet)"
                   if part == "distance" and not has_distance else "not used by the model")
            report.skipped.append((key, why))
        else:
            unexpected.append(key)

    if missing or unexpected or mis_shaped or bad_values:
        raise WeightImportError(missing, unexpected, mis_shaped, source=source,
                                bad_values=bad_values,
                                hints=_hints(sd, variables_template, kind, src_kind,
                                             unexpected, mis_shaped, mode))

    if fresh_init is not None and any(_is_abstract(flat_t[lm.path]) for lm in maps
                                      if lm.path not in values):
        flat_t = traverse_util.flatten_dict(dict(fresh_init()))
    variables: dict[tuple[str, ...], Any] = {}
    for lm in maps:
        t = flat_t[lm.path]
        if lm.path in values:
            variables[lm.path] = jnp.asarray(values[lm.path], dtype=t.dtype)
        elif _is_abstract(t):
            raise ValueError(
                f"{lm.name} stays freshly initialised but the template is abstract "
                "(jax.eval_shape): pass really initialised variables (e.g. "
                "distinajax.models.init_variables) as variables_template")
        else:
            variables[lm.path] = t
    return traverse_util.unflatten_dict(variables), report


def _bad_value(key: str, arr: np.ndarray) -> str | None:
    """Why `arr` cannot be the weight `key` (None when it can): every variable of the
    model is floating point, finite, and a BatchNorm variance is >= 0."""
    if arr.dtype.kind != "f" and arr.dtype.name != "bfloat16":
        return f"dtype {arr.dtype} where floating point belongs"
    finite = np.isfinite(arr)
    if not finite.all():
        return f"{int((~finite).sum())} of {arr.size} values are NaN or inf"
    if key.endswith("running_var") and arr.size and arr.min() < 0:
        return f"negative BatchNorm variance (min {float(arr.min()):.3g})"
    return None


def _hints(sd: Mapping[str, np.ndarray], template: Mapping[str, Any], kind: str | None,
           src_kind: str | None, unexpected: Sequence[str],
           mis_shaped: Sequence[tuple[str, tuple, tuple]], mode: str) -> list[str]:
    """Likely causes of a mismatch, in words."""
    hints = []
    src = infer_model_config(sd)
    depth = _template_depth(template)
    if "depth" in src and depth is not None and src["depth"] != depth:
        hints.append(f"the checkpoint is a ResNet-{src['depth']}, the model a ResNet-{depth}: "
                     f"set model.depth={src['depth']} (CLI --depth)")
    if not template.get("batch_stats") and any(k.endswith("running_mean") for k in unexpected):
        hints.append("the model uses GroupNorm (no running statistics) but the checkpoint has "
                     "BatchNorm statistics: set model.norm=frozen or batch")
    if src_kind is not None and kind is not None and src_kind != kind:
        hints.append(f"the checkpoint's distance head looks like {src_kind!r}, the model's is "
                     f"{kind!r}: set model.distance_head={src_kind} (CLI --distance-head), or "
                     "mode='detection' to start the distance head afresh")
    if any(_part_of_torch_key(k) in HEAD_PARTS for k, _, _ in mis_shaped):
        hints.append("head shapes differ (e.g. another number of classes): mode='detection' "
                     "(CLI --mode detection) re-initialises those heads and reports them")
    if mode == "full" and sd and all(_part_of_torch_key(k) == "backbone" for k in sd):
        hints.append("this is a backbone-only (ImageNet) checkpoint: use mode='backbone' "
                     "(CLI --backbone-only)")
    return hints


def _template_depth(template: Mapping[str, Any]) -> int | None:
    backbone = template.get("params", {}).get("backbone")
    if not backbone:
        return None
    counts = []
    for stage in range(1, 5):
        blocks = [m for m in backbone if m.startswith(f"layer{stage}_")]
        counts.append(len(blocks))
    kind = "bottleneck" if "conv3" in backbone.get("layer1_0", {}) else "basic"
    for depth, (k, c) in RESNET_SPECS.items():
        if k == kind and tuple(c) == tuple(counts):
            return depth
    return None


# --------------------------------------------------------------------------- run folders


IMPORT_FILE = "import.json"


def model_variables(config: Any, rng: jax.Array | None = None, *,
                    abstract: bool = False) -> dict:
    """A DistinaNet's variables for `config` (a Config): real (jitted init) or abstract.

    Parameter shapes do not depend on the canvas, so a small one keeps the init cheap.
    """
    from distinajax.models import build_model, init_variables

    model = build_model(config.model, config.anchors.num_anchors)
    rng = jax.random.key(config.train.seed) if rng is None else rng
    if abstract:
        dummy = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
        return jax.eval_shape(lambda r, x: model.init(r, x, train=False), rng, dummy)
    return init_variables(model, rng, (64, 64))


def save_converted(directory: str | Path, variables: Mapping[str, Any], config: Any,
                   report: ImportReport | None = None) -> Path:
    """Writes a run-directory-like folder: config.json, an orbax TrainState at step 0
    (marked best, so `evaluate.py --workdir DIR` works) and import.json (the report)."""
    from distinajax import config as config_lib
    from distinajax.training.checkpoint import Checkpointer
    from distinajax.training.optim import make_optimizer
    from distinajax.training.state import TrainState

    directory = Path(directory)
    ckpt_dir = directory / "checkpoints"
    if ckpt_dir.exists() and any(ckpt_dir.iterdir()):
        raise FileExistsError(f"{ckpt_dir} already holds checkpoints; choose another --out "
                              "(or pass --overwrite to the CLI)")
    directory.mkdir(parents=True, exist_ok=True)
    config_lib.save(config, directory / "config.json")
    # The optimizer only shapes opt_state; it must be the one restore_run rebuilds.
    tx, _ = make_optimizer(config.optim, 1)
    params = variables["params"]
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params,
                       batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params))
    tc = config.train
    ckpt = Checkpointer(ckpt_dir, metric=tc.early_stop_metric, mode=tc.early_stop_mode)
    # The worst possible value: any trained checkpoint in this folder later counts as better.
    worst = 1e30 if tc.early_stop_mode == "min" else -1e30
    rep = report.to_dict() if report is not None else {}
    meta = {"step": 0, "config_name": config.name, "converted_from": rep.get("source", ""),
            "import_mode": rep.get("mode", "")}
    try:
        ckpt.save(0, state, {}, meta, metrics={tc.early_stop_metric: worst})
    finally:
        ckpt.close()
    (directory / IMPORT_FILE).write_text(json.dumps(rep, indent=1) + "\n")
    return directory


def _is_run_dir(path: Path) -> bool:
    return path.is_dir() and (path / "config.json").exists() and (path / "checkpoints").is_dir()


def load_converted(directory: str | Path, checkpoint: str | int = "best") -> dict:
    """The {'params', 'batch_stats'} of a folder written by `distinajax.convert` (or any
    train.py run directory), from its `checkpoint` (best, latest or a step)."""
    from distinajax.evaluation.runner import restore_run

    directory = Path(directory)
    if not _is_run_dir(directory):
        raise FileNotFoundError(f"{directory} is not a converted/run folder (needs config.json "
                                "and checkpoints/)")
    try:
        _, _, state, _ = restore_run(directory, checkpoint)
    except FileNotFoundError:
        if checkpoint != "best":
            raise
        _, _, state, _ = restore_run(directory, "latest")  # a run that never validated
    return state.variables()


def read_import_report(directory: str | Path) -> ImportReport | None:
    p = Path(directory) / IMPORT_FILE
    return ImportReport.from_dict(json.loads(p.read_text())) if p.exists() else None


def init_variables_from(
    path: str | Path,
    config: Any,
    template_variables: Mapping[str, Any],
    *,
    mode: str = "auto",
    dont_load: Sequence[str] = (),
    strict: bool = True,
    log: Callable[[str], None] | None = print,
) -> dict:
    """Training-time initialisation from `path` -> variables shaped like the template.

    path: `imagenet` (torchvision's published ImageNet weights for `config.model.depth`:
      downloaded once, verified, cached and converted, see `interop.weights`; the backbone
      only), an http(s) or `file://` URL, a folder written by `python -m distinajax.convert`
      (or a train.py run: fine-tune from it), or a weights file (.safetensors, .npz,
      .pth/.pt; read without torch, a pickle can never run code).
    config: the run's Config (its depth names the ImageNet file, its distance head the
      table to use).
    template_variables: the freshly initialised {'params', 'batch_stats'} of the run's
      model; whatever the source does not provide stays as it is there.
    mode: see `convert_state_dict`; `auto` imports the backbone of an ImageNet file and
      everything that fits of a detector (heads of other shapes start fresh). From a
      converted folder, arrays that were random there (not imported) are never copied.
    """
    from distinajax.interop import weights as weights_lib

    spec = str(path)
    source = spec
    if weights_lib.is_remote(spec):
        depth = getattr(getattr(config, "model", None), "depth", None)
        path = weights_lib.resolve(spec, depth, log=log)
        if spec.strip().lower() == weights_lib.IMAGENET:
            mode = "backbone"  # an ImageNet classifier: nothing else of the detector
            source = f"imagenet ({weights_lib.imagenet_file(depth)}, cached at {path})"
    path = Path(path)
    if path.is_dir():
        source_vars = load_converted(path)
        # Through torch names, so one set of rules (modes, checks, report) serves both.
        sd = variables_to_state_dict(source_vars, backbone_prefix="", reference_biases=False)
        prior = read_import_report(path)
        if prior is not None:  # a converted folder: what was random there is not a weight
            src_names = {lm.name: lm.torch[0] for lm in leaf_maps(source_vars)}
            for flax_name, _ in prior.fresh:
                sd.pop(src_names.get(flax_name, ""), None)
    else:
        sd = load_state_dict(path)
        if source == spec:
            source = str(path)
    kind = infer_distance_head(template_variables)
    want = getattr(getattr(config, "model", None), "distance_head", kind)
    if kind is not None and want != kind:
        raise ValueError(f"template has a {kind!r} distance head but the config says {want!r}")
    variables, report = convert_state_dict(
        sd, template_variables, mode=mode, dont_load=dont_load, strict=strict,
        distance_head=kind, source=source)
    if log is not None:
        log(report.summary())
    return variables
