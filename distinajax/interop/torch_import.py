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
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from distinajax.interop.errors import (
    WeightImportError,
)
from distinajax.interop.files import (  # noqa: F401 - the public names stay importable here
    TORCH_SUFFIXES,
    load_state_dict,
    normalize_state_dict,
    unwrap_state_dict,
)
from distinajax.interop.names import (  # noqa: F401
    CONV_AS_DENSE,
    DISTANCE_HEAD_KEYS,
    FOLDED_CONV_BIAS,
    HEAD_PARTS,
    PART_PREFIX,
    LeafMap,
    _fits,
    _module_torch_names,
    _torch_shape,
    infer_distance_head,
    leaf_maps,
    to_flax_layout,
    to_torch_layout,
    variables_to_state_dict,
)
from distinajax.models.resnet import RESNET_SPECS

MODES = ("full", "backbone", "detection", "auto")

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
    """ModelConfig fields a checkpoint implies: depth, backbone_width, num_classes, variant,
    distance_head, fpn_channels, head_channels, head_convs (only those it determines). A
    4-value box head with no distance head is variant `retinanet`, with one `distinanet`; 5
    values `bboxext`."""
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
    if "conv1.weight" in sd:  # the stem's output channels: the backbone's width
        out["backbone_width"] = int(sd["conv1.weight"].shape[0])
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
    stem = template.get("params", {}).get("backbone", {}).get("conv1", {}).get("kernel")
    if "backbone_width" in src and stem is not None and src["backbone_width"] != stem.shape[-1]:
        hints.append(f"the checkpoint's ResNet is {src['backbone_width']} channels wide at the "
                     f"stem, the model's {stem.shape[-1]}: set "
                     f"model.backbone_width={src['backbone_width']} (CLI --set "
                     f"model.backbone_width={src['backbone_width']})")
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
