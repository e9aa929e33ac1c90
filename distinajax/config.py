"""Run configuration: frozen dataclasses, validation, overrides and (de)serialisation.

A run is described by one `Config`. Presets live in `configs/*.py` as `get_config()`;
the command line changes single fields with `--set section.key=value`, coerced to the
field's declared type. Every choice-valued field is validated at construction, and an
error lists the valid values.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from distinajax.config_checks import ConfigError as ConfigError  # where it always was
from distinajax.config_checks import check_choice, check_range
from distinajax.presets import PresetError, get_config_value, short_repr
from distinajax.presets import known_presets as known_presets  # where it always was
from distinajax.runtime import FORMER_CONFIG_FIELDS, moved_field_message, note_former_fields

KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")

DEPTHS = (18, 34, 50, 101, 152)
NORMS = ("frozen", "batch", "group")
# models/conv_tuner.conv_general_dilated_for
CONV_IMPLS = ("xla", "matmul_wgrad", "matmul", "auto", "rule")
DISTANCE_HEADS = ("base", "deep", "bottleneck", "cbam", "dynamicbranching")
VARIANTS = ("distinanet", "bboxext", "retinanet")
# the distribution whose log-scale the distance head also predicts (losses.DISTANCE_NLLS)
DISTANCE_UNCERTAINTIES = ("none", "laplace", "gaussian")
DISTANCE_POSITIONS = ("none", "row")
# sigma (metres) is clamped to this range in the loss and the decode (losses.LOG_SCALE_*)
SIGMA_CLAMP = (0.1, 150.0)
DTYPES = ("float32", "bfloat16")
# model.remat: which parts recompute their activations in the backward pass instead of
# keeping them (less memory, one more forward of that part per step).
REMATS = ("none", "backbone", "heads", "all")
DISTANCE_TARGETS = ("z", "euclidean")
DATASETS = ("synthetic", "kitti", "csv")
SYNTHETIC_MIXES = ("kitti", "quickstart")  # distinajax.data.synthetic.layout.MIXES
SCHEDULES = ("constant", "cosine")
# Names of distinajax.losses.DISTANCE_LOSSES (kept here so configs import no jax; a test
# checks both lists agree).
DISTANCE_LOSS_NAMES = ("huber", "l1", "l2", "logcosh", "smoothl1")
# eval.nms: where NMS runs (distinajax.nms.resolve_nms).
NMS_SETTINGS = ("auto", "device", "host")


# Keys that validation writes (training/loop.validate); early stopping and the best
# checkpoint must name one of them, or patience would run out on a metric never seen.
VAL_METRICS = (
    "val/mAP", "val/loss", "val/cls", "val/box", "val/distance",
    "val/protocol_mae", "val/protocol_rmse", "val/protocol_mre", "val/protocol_rmsle",
    "val/mae", "val/rmse", "val/mre", "val/rmsle", "val/anchor_recall",
)
_HIGHER_IS_BETTER = ("val/mAP", "val/anchor_recall")


def metric_mode(metric: str, mode: str = "auto") -> str:
    """'min' or 'max' for a validation metric; 'auto' picks the one that means better
    (max for mAP and anchor recall, min for losses and errors)."""
    if mode != "auto":
        return mode
    return "max" if metric in _HIGHER_IS_BETTER else "min"


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    depth: int = 18
    norm: str = "batch"  # frozen | batch | group
    train_norm_affine: bool = True  # frozen BN: scale/bias trainable or not
    zero_init_residual: bool = False  # last norm of each block starts at 0 (from scratch)
    group_norm_groups: int = 32
    # channels of the ResNet's stem and first stage, doubled per stage (torchvision's and the
    # paper's 64; less is for tests and CPU trials: ImageNet weights need 64). GroupNorm
    # uses the largest divisor of a layer's channels up to group_norm_groups.
    backbone_width: int = 64
    levels: tuple[int, ...] = (3, 4, 5, 6, 7)
    distance_head: str = "bottleneck"
    variant: str = "distinanet"  # distinanet | bboxext
    num_classes: int = len(KITTI_CLASSES)
    fpn_channels: int = 256
    head_channels: int = 256
    head_convs: int = 4
    prior_prob: float = 0.01
    distance_bias_init: float = 0.0  # output bias of the distance head, metres
    # metres per unit of the distance head's last conv (1: the paper). With Adam every weight
    # moves about a learning rate per step, so a scale of 10 lets the output cover a 5-90 m
    # range ten times sooner; the initial output is distance_bias_init either way (at the
    # lowest level: see distance_level_factor).
    distance_output_scale: float = 1.0
    # Level l's distances are multiplied by this ** (lowest level - l) (1: the paper). The
    # heads share weights across levels, so they see an object and one twice its size (a
    # level up, half as far) alike; 2 gives the pinhole's 1 / size between levels. The
    # initial distance and sigma of level l are distance_bias_init and distance_sigma_init
    # times the same factor.
    distance_level_factor: float = 1.0
    # none (the paper) | row: the distance head's input gets a learned function of each
    # row's place (models/distinanet.py RowEmbedding, zero at the start): with one camera
    # over flat ground the bottom row tells distance. Assumes a fixed horizon row.
    distance_position: str = "none"
    # "imagenet" (torchvision's published weights for `depth`, fetched and cached), a
    # weights file, an http(s)/file URL or a run folder (docs/interop.md); "" for none.
    backbone_weights: str = ""
    dtype: str = "float32"  # compute dtype; parameters stay float32
    # Which convolution every layer runs (models/conv_impl.py; the same parameters, and the
    # same numerics to float32 round-off): xla | matmul_wgrad (weight gradients as matrix
    # products) | matmul (forward and both gradients as products) | auto (per convolution
    # shape, each pass in the form timed fastest on this CPU, cached per machine and
    # recorded in the run folder: models/conv_tuner.py; xla elsewhere) | rule (auto's
    # fitted rule, no timing). Speeds in docs/performance.md.
    conv_impl: str = "xla"
    # Rematerialisation (REMATS): none | backbone (each ResNet block) | heads (each head, per
    # level) | all. The same parameters and gradients, less peak memory, more compute
    # (docs/performance.md, "The settings").
    remat: str = "none"
    # none | laplace | gaussian: the distance head also predicts a log-scale per anchor
    # (sigma in metres) and the distance loss is that distribution's NLL (losses.py).
    distance_uncertainty: str = "none"
    # initial sigma (metres) of the log-scale output: its bias is log of this value
    distance_sigma_init: float = 3.0
    # The distance head predicts metres of a reference camera (focal `reference_focal` px
    # of the network input); loss, decode and export turn it into metres with each image's
    # own focal length: d = raw * focal_px / reference_focal (distinajax/camera.py). Off:
    # the paper's model. Needs a focal per image: KITTI calib P2[0, 0], a CSV `focal`
    # column, predict's --focal or an image's JSON sidecar (or data.default_focal).
    camera_aware: bool = False
    # pixels of the network input; 0: KITTI's 721.5377 px times the resize of a 375x1242
    # KITTI frame to this data.canvas, so a KITTI-calibrated image has focal scale 1
    reference_focal: float = 0.0

    def __post_init__(self) -> None:
        check_choice("model", "depth", self.depth, DEPTHS)
        check_choice("model", "norm", self.norm, NORMS)
        check_choice("model", "distance_head", self.distance_head, DISTANCE_HEADS)
        check_choice("model", "variant", self.variant, VARIANTS)
        check_choice("model", "dtype", self.dtype, DTYPES)
        check_choice("model", "conv_impl", self.conv_impl, CONV_IMPLS)
        check_choice("model", "remat", self.remat, REMATS)
        check_choice("model", "distance_uncertainty", self.distance_uncertainty,
                      DISTANCE_UNCERTAINTIES)
        check_choice("model", "distance_position", self.distance_position, DISTANCE_POSITIONS)
        if self.distance_position != "none" and self.variant != "distinanet":
            raise ConfigError(
                f"model.distance_position={self.distance_position!r} feeds the separate "
                f"distance head, which model.variant={self.variant} has not; set "
                "model.variant=distinanet or model.distance_position=none")
        if self.camera_aware and self.variant == "retinanet":
            raise ConfigError(
                "model.camera_aware=true needs a distance head, which model.variant=retinanet "
                "has not; set model.variant=distinanet or bboxext, or model.camera_aware=false")
        if self.distance_uncertainty != "none" and self.variant == "retinanet":
            raise ConfigError(
                f"model.distance_uncertainty={self.distance_uncertainty!r} needs a distance "
                "head, which model.variant=retinanet has not; set model.variant=distinanet "
                "or bboxext, or model.distance_uncertainty=none")
        if self.distance_output_scale != 1.0 and self.variant != "distinanet":
            raise ConfigError(
                f"model.distance_output_scale={self.distance_output_scale} scales the separate "
                f"distance head's output, which model.variant={self.variant} has not; set "
                "model.variant=distinanet or model.distance_output_scale=1")
        if self.distance_level_factor != 1.0 and self.variant == "retinanet":
            raise ConfigError(
                f"model.distance_level_factor={self.distance_level_factor} scales distances, "
                "which model.variant=retinanet does not predict; set model.variant=distinanet "
                "or bboxext, or model.distance_level_factor=1")
        levels = tuple(self.levels)
        if not levels or any(lv not in (3, 4, 5, 6, 7) for lv in levels):
            raise ConfigError(
                f"model.levels={levels!r}: each level must be one of [3, 4, 5, 6, 7]"
            )
        if len(set(levels)) != len(levels) or tuple(sorted(levels)) != levels:
            raise ConfigError(f"model.levels={levels!r} must be strictly increasing")
        check_range("model", self, {
            "num_classes": ">=1", "fpn_channels": ">=1", "head_channels": ">=1",
            "head_convs": ">=0", "group_norm_groups": ">=1", "prior_prob": "(0,1)",
            "backbone_width": ">=1",
            "distance_sigma_init": ">0", "reference_focal": ">=0", "distance_output_scale": ">0",
            "distance_level_factor": ">0"})
        if self.distance_uncertainty != "none" and self.distance_level_factor != 1.0:
            # each level's initial sigma must lie inside the clamp
            sig = [self.distance_sigma_init * self.distance_level_factor ** (self.levels[0] - lv)
                   for lv in self.levels]
            lo, hi = SIGMA_CLAMP
            if not lo <= min(sig) <= max(sig) <= hi:
                raise ConfigError(
                    f"model.distance_level_factor={self.distance_level_factor} starts the "
                    f"levels' sigma at {min(sig):.3g}-{max(sig):.3g} m, outside the loss' "
                    f"{lo:g}-{hi:g} m, where it gets no gradient; choose a factor or "
                    "model.distance_sigma_init that keeps every level inside")


@dataclasses.dataclass(frozen=True)
class AnchorConfig:
    ratios: tuple[float, ...] = (0.5, 1.0, 2.0)  # h / w
    scales: tuple[float, ...] = (1.0, 2.0 ** (1.0 / 3.0), 2.0 ** (2.0 / 3.0))
    size_factor: float = 4.0  # anchor size = size_factor * stride = 2 ** (level + 2)
    fg_iou: float = 0.5
    bg_iou: float = 0.4
    allow_low_quality: bool = False
    # A non-positive anchor whose own area is this much inside a DontCare (or other
    # ignore) region is ignored, as the evaluator does; 0: such anchors are background.
    ignore_iof: float = 0.5

    def __post_init__(self) -> None:
        if not self.ratios or not self.scales:
            raise ConfigError("anchors.ratios and anchors.scales need at least one value each")
        check_range("anchors", self, {"ratios": ">0", "scales": ">0", "size_factor": ">0",
                                      "ignore_iof": "[0,1]"})
        if not 0.0 < self.bg_iou <= self.fg_iou <= 1.0:
            raise ConfigError(
                f"anchors: need 0 < bg_iou <= fg_iou <= 1, got {self.bg_iou}, {self.fg_iou}"
            )

    @property
    def num_anchors(self) -> int:
        return len(self.ratios) * len(self.scales)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    distance_loss: str = "huber"  # a DISTANCE_LOSSES name or "package.module:function"
    distance_weight: float = 1.0  # gamma in L_cls + L_reg + gamma * L_dist
    huber_delta: float = 0.5
    smoothl1_beta: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    box_beta: float = 1.0 / 9.0

    def __post_init__(self) -> None:
        if ":" not in self.distance_loss:
            check_choice("loss", "distance_loss", self.distance_loss, DISTANCE_LOSS_NAMES)
        check_range("loss", self, {
            "distance_weight": ">=0", "huber_delta": ">0", "smoothl1_beta": ">0",
            "focal_alpha": "[0,1]", "focal_gamma": ">=0", "box_beta": ">0"})


@dataclasses.dataclass(frozen=True)
class DataConfig:
    dataset: str = "synthetic"  # synthetic | kitti | csv
    root: str = ""  # dataset root (KITTI layout) or CSV annotations file
    csv_classes: str = ""  # class list file for the CSV format
    cache_dir: str = "cache/synthetic"  # where generated scenes are written once
    synthetic_frames: int = 600
    # the objects of generated scenes: "kitti" (KITTI's classes, distances and counts) or
    # "quickstart" (60 % cars, 20 % each pedestrians and cyclists, at 4-32 m)
    synthetic_mix: str = "kitti"
    classes: tuple[str, ...] = KITTI_CLASSES
    # (source_name, target) pairs; target is a class name, "ignore" or "drop".
    class_map: tuple[tuple[str, str], ...] = ()
    distance_target: str = "z"  # z | euclidean
    split_dir: str = ""  # folder with train.txt/val.txt/test.txt; default: <root>
    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"
    # The train split may share frames with val/test only on purpose (fitting the same
    # frames); otherwise a score on trained frames would pass for one on new frames.
    allow_split_overlap: bool = False
    min_side: int = 608
    max_side: int = 1024
    canvas: tuple[int, int] = (320, 1024)  # (H, W) every image is padded to
    max_boxes: int = 32
    max_ignore: int = 16
    hflip_prob: float = 0.5
    photometric: bool = False
    # random resize factor per training image (scale augmentation); the focal length in
    # network pixels follows it, so only a model.camera_aware model may use it for distance
    scale_jitter: tuple[float, float] = (1.0, 1.0)
    # focal length (pixels of the original image) for frames that carry none, used only by
    # a model.camera_aware model (counted and reported); 0: such a frame is an error
    default_focal: float = 0.0
    workers: int = 0
    worker_buffer: int = 2

    def __post_init__(self) -> None:
        check_choice("data", "dataset", self.dataset, DATASETS)
        check_choice("data", "distance_target", self.distance_target, DISTANCE_TARGETS)
        check_choice("data", "synthetic_mix", self.synthetic_mix, SYNTHETIC_MIXES)
        h, w = self.canvas
        if h < 32 or w < 32 or h % 32 or w % 32:
            raise ConfigError(f"data.canvas={self.canvas!r}: both sides must be positive "
                              "multiples of 32 (the P5 stride), so every level has anchors")
        check_range("data", self, {
            "synthetic_frames": ">=1", "min_side": ">=1", "max_side": ">=1", "max_boxes": ">=1",
            "max_ignore": ">=0", "hflip_prob": "[0,1]", "scale_jitter": ">0", "workers": ">=0",
            "worker_buffer": ">=1", "default_focal": ">=0"})
        if self.scale_jitter[0] > self.scale_jitter[1]:
            raise ConfigError(f"data.scale_jitter={self.scale_jitter!r}: need low <= high")
        if self.min_side > self.max_side:
            raise ConfigError(f"data.min_side={self.min_side} > data.max_side={self.max_side}")
        if not self.classes:
            raise ConfigError("data.classes must name at least one class")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    learning_rate: float = 1e-4
    schedule: str = "constant"  # constant | cosine
    warmup_steps: int = 0
    clip_norm: float = 0.1
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        check_choice("optim", "schedule", self.schedule, SCHEDULES)
        # clip_norm 0 turns clipping off (distinajax/optim.py); negative values are errors.
        check_range("optim", self, {"learning_rate": ">0", "warmup_steps": ">=0",
                                     "clip_norm": ">=0", "weight_decay": ">=0"})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    seed: int = 16
    # Seed of parameter init, training-data order and augmentation; None: `seed`. Set it to
    # replicate a run on the same data, split and generated scenes (which follow `seed`).
    init_seed: int | None = None
    batch_size: int = 2
    epochs: int = 10
    max_steps: int = 0  # 0: epochs decide
    steps_per_epoch: int = 0  # 0: one pass over the training split
    eval_every_epochs: int = 1
    eval_every_steps: int = 0  # > 0: validate every N steps instead of every N epochs
    checkpoint_every_steps: int = 0  # > 0: also checkpoint every N steps (for resume)
    patience: int = 20  # validations without improvement; 0: never stop early
    # Picks the best checkpoint and drives early stopping. The default uses no ground truth
    # to choose predictions; "val/mae" (NMS-free: the best anchor per labelled object) and
    # "val/protocol_mae" (matched detections) stay available by name (config.VAL_METRICS).
    early_stop_metric: str = "val/mAP"
    early_stop_mode: str = "auto"  # auto (max for mAP/recall, min otherwise) | min | max
    log_every: int = 10
    skip_nonfinite: bool = False
    max_to_keep: int = 1  # latest checkpoints kept besides the best one
    progress: bool = True
    # The XLA compiler's scheduler and kernel library are no fields here: they are choices
    # of the machine, not of the run (distinajax.runtime: --xla-scheduler, --xla-ynnpack).

    def __post_init__(self) -> None:
        check_choice("train", "early_stop_mode", self.early_stop_mode, ("auto", "min", "max"))
        check_choice("train", "early_stop_metric", self.early_stop_metric, VAL_METRICS)
        check_range("train", self, {
            "seed": ">=0", "batch_size": ">=1", "epochs": ">=1", "max_steps": ">=0",
            "steps_per_epoch": ">=0", "eval_every_epochs": ">=1", "eval_every_steps": ">=0",
            "checkpoint_every_steps": ">=0", "patience": ">=0", "log_every": ">=1",
            "max_to_keep": ">=0"})
        if self.init_seed is not None:
            check_range("train", self, {"init_seed": ">=0"})


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    score_threshold: float = 0.05
    nms_iou: float = 0.5
    max_detections: int = 100
    pre_nms_topk: int = 1000
    match_iou: float = 0.5
    distance_bin: float = 5.0
    batch_size: int = 4
    max_frames: int = 0  # 0: the whole split
    # NMS of evaluation and predict: on the device (distinajax.nms), on the host (OpenCV),
    # or auto: per backend, whichever measured at least as fast (distinajax.nms.AUTO_NMS).
    nms: str = "auto"

    def __post_init__(self) -> None:
        check_choice("eval", "nms", self.nms, NMS_SETTINGS)
        check_range("eval", self, {
            "score_threshold": "[0,1]", "nms_iou": "[0,1]", "max_detections": ">=1",
            "pre_nms_topk": ">=1", "match_iou": "(0,1]", "distance_bin": ">0",
            "batch_size": ">=1", "max_frames": ">=0"})


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "default"
    model: ModelConfig = ModelConfig()
    anchors: AnchorConfig = AnchorConfig()
    loss: LossConfig = LossConfig()
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()


SECTIONS = tuple(f.name for f in dataclasses.fields(Config) if f.name != "name")


def validate_for_training(config: Config) -> None:
    """Checks that only matter when a config is trained (a converted detector's config with
    a frozen BN and no `backbone_weights` is fine to evaluate, its weights are in the run).
    Raises ConfigError naming the fields and the fix."""
    m = config.model
    if m.norm == "frozen" and not m.backbone_weights:
        raise ConfigError(
            "model.norm=frozen needs pretrained backbone weights: a frozen BatchNorm without "
            "them is an identity and the backbone trains without normalisation. Set "
            "model.backbone_weights=imagenet (or a weights file / run folder), or "
            "model.norm=group to train from scratch")
    if m.backbone_weights.strip().lower() == "imagenet" and m.backbone_width != 64:
        raise ConfigError(f"model.backbone_weights=imagenet is torchvision's ResNet, 64 wide; "
                          f"set model.backbone_width=64 (not {m.backbone_width})")
    if m.backbone_weights.strip().lower() == "imagenet" and m.norm == "group":
        raise ConfigError(
            "model.backbone_weights=imagenet holds BatchNorm statistics, which a "
            "model.norm=group backbone cannot use; set model.norm=frozen (the paper) or batch, "
            "or train from scratch with model.backbone_weights=")
    if tuple(config.data.scale_jitter) != (1.0, 1.0) and not m.camera_aware \
            and m.variant != "retinanet":
        raise ConfigError(
            f"data.scale_jitter={tuple(config.data.scale_jitter)!r} resizes training images "
            "without changing their distance targets: a resized object looks nearer or "
            "farther than it is, so the plain distance head would learn wrong distances. Set "
            "model.camera_aware=true (the focal length follows the resize) or "
            "data.scale_jitter=1,1")
    if m.num_classes != len(config.data.classes):
        raise ConfigError(
            f"model.num_classes={m.num_classes} but data.classes has "
            f"{len(config.data.classes)} names {list(config.data.classes)}; set data.classes "
            "(model.num_classes follows it) or fix model.num_classes")


def with_data_root(config: Config, root: str) -> Config:
    """`--data ROOT` of train.py and evaluate.py: read ROOT. A synthetic preset then reads it
    as KITTI (the generator's sets are in KITTI's layout); KITTI and CSV configs keep their
    kind. A `.csv` file is CSV annotations (data.dataset=csv, its class list from
    data.csv_classes). Never a generator's output folder: `--data` names data to read."""
    if str(root).lower().endswith(".csv"):
        kind = "csv"
    else:
        kind = "kitti" if config.data.dataset == "synthetic" else config.data.dataset
    return replace(config, data={"root": str(root), "dataset": kind})


def replace(config: Config, **sections: Mapping[str, Any]) -> Config:
    """Returns `config` with fields of named sections replaced: replace(c, model={'depth': 50})."""
    updates: dict[str, Any] = {}
    for section, values in sections.items():
        if section == "name":
            updates["name"] = values
            continue
        if section not in SECTIONS:
            raise ConfigError(f"unknown config section {section!r}; valid: {list(SECTIONS)}")
        current = getattr(config, section)
        valid = {f.name for f in dataclasses.fields(current)}
        unknown = set(values) - valid
        moved = [f"{section}.{k}" for k in sorted(unknown)
                 if f"{section}.{k}" in FORMER_CONFIG_FIELDS]
        if moved:  # a runtime choice now: name its flag
            raise ConfigError(moved_field_message(moved[0]))
        if unknown:
            raise ConfigError(
                f"unknown key(s) {sorted(unknown)} in section {section!r}; valid: {sorted(valid)}"
            )
        hints = typing.get_type_hints(type(current))
        values = {k: _as_declared(v, hints[k]) for k, v in values.items()}
        updates[section] = dataclasses.replace(current, **values)
    return dataclasses.replace(config, **updates)


def _as_declared(value: Any, annotation: Any) -> Any:
    """An int given for a float field becomes a float (also inside tuples), so that equal
    configs are equal everywhere, e.g. in config.json and the sweep's row keys."""
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typing.get_origin(annotation) is tuple and isinstance(value, (tuple, list)):
        args = typing.get_args(annotation)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_as_declared(v, args[0]) for v in value)
        if len(args) == len(value):
            return tuple(_as_declared(v, a) for v, a in zip(value, args, strict=True))
    return value


def _coerce(text: str, annotation: Any, where: str) -> Any:
    """Parses a command-line string into the type named by a dataclass annotation."""
    origin = typing.get_origin(annotation)
    if annotation is bool:
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{where}={text!r}: expected a boolean (true/false)")
    if annotation in (int, float, str):
        try:
            return annotation(text)
        except ValueError as e:
            raise ConfigError(f"{where}={text!r}: expected {annotation.__name__}") from e
    if origin is tuple:
        args = typing.get_args(annotation)
        text = text.strip()
        if text.startswith(("[", "(")):
            try:
                items = json.loads("[" + text[1:-1] + "]")
            except json.JSONDecodeError:
                items = [t.strip() for t in text[1:-1].split(",") if t.strip()]
        else:
            items = [t.strip() for t in text.split(",") if t.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(str(i), args[0], where) for i in items)
        if len(items) != len(args):
            raise ConfigError(f"{where}={text!r}: expected {len(args)} comma-separated values")
        return tuple(_coerce(str(i), a, where) for i, a in zip(items, args, strict=True))
    if isinstance(annotation, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(members) == 1 and len(typing.get_args(annotation)) == 2:  # X | None
            if text.strip().lower() in ("none", "null", ""):
                return None
            return _coerce(text, members[0], where)
        raise ConfigError(f"{where}: union-typed fields cannot be set from the command line")
    raise ConfigError(f"{where}: unsupported field type {annotation!r}")


# What evaluate.py and `convert export` may change on a trained run (`--set`): where the data
# is and how evaluation runs; not what the model was trained on (anchors, resize, canvas,
# classes, distance target, the seed that made the split), which would still restore and
# then give wrong boxes and distances without an error.
EVAL_OVERRIDES = (
    "data.dataset", "data.root", "data.csv_classes", "data.cache_dir", "data.split_dir",
    "data.train_split", "data.val_split", "data.test_split", "data.allow_split_overlap",
    "data.class_map", "data.default_focal", "data.max_boxes", "data.max_ignore",
    "data.workers", "data.worker_buffer", "model.conv_impl", "model.dtype",
)


def check_eval_overrides(overrides: Sequence[str], tool: str = "evaluate.py") -> None:
    """Raises ConfigError for a `--set` of a trained run that is not eval.* or EVAL_OVERRIDES."""
    for item in overrides:
        path = item.split("=", 1)[0].strip()
        if path in FORMER_CONFIG_FIELDS:  # a runtime choice now: name its flag
            raise ConfigError(moved_field_message(path, item.partition("=")[2] or None))
        if path.startswith("eval.") or path in EVAL_OVERRIDES:
            continue
        raise ConfigError(
            f"{tool} --set {item}: {path} is part of what the run was trained with (the "
            "checkpoint would restore and then give wrong boxes or distances); a trained run "
            f"can change eval.* and {', '.join(EVAL_OVERRIDES)}. To change {path}, train a "
            "new run")


def apply_overrides(config: Config, overrides: Sequence[str]) -> Config:
    """Applies `section.key=value` strings, each coerced to the field's declared type."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        path, value = item.split("=", 1)
        if path.strip() in FORMER_CONFIG_FIELDS:  # a runtime choice now: name its flag
            raise ConfigError(moved_field_message(path.strip(), value))
        if path == "name":
            config = dataclasses.replace(config, name=value)
            continue
        if "." not in path:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        section, key = path.split(".", 1)
        if section not in SECTIONS:
            raise ConfigError(f"unknown config section {section!r}; valid: {list(SECTIONS)}")
        sub = getattr(config, section)
        hints = typing.get_type_hints(type(sub))
        if key not in hints:
            raise ConfigError(
                f"unknown key {key!r} in section {section!r}; valid: {sorted(hints)}"
            )
        if key == "class_map":
            pairs = tuple(
                tuple(p.split(":", 1)) for p in value.split(",") if p.strip()
            )
            config = replace(config, **{section: {key: pairs}})
            continue
        config = replace(config, **{section: {key: _coerce(value, hints[key], path)}})
    return config


def to_dict(config: Config) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(data: Mapping[str, Any], source: str = "config") -> Config:
    """Inverse of `to_dict`; unknown keys fail (a config from a newer version says so).
    Fields of earlier versions that are runtime choices now (FORMER_CONFIG_FIELDS) are
    dropped, with one log line per `source` when they held other than the default."""
    kwargs: dict[str, Any] = {}
    dropped: dict[str, Any] = {}
    for f in dataclasses.fields(Config):
        if f.name not in data:
            continue
        if f.name == "name":
            kwargs["name"] = data["name"]
            continue
        cls = type(getattr(Config(), f.name))
        hints = typing.get_type_hints(cls)
        values = dict(data[f.name])
        dropped.update({f"{f.name}.{k}": values.pop(k) for k in list(values)
                        if f"{f.name}.{k}" in FORMER_CONFIG_FIELDS})
        unknown = set(values) - set(hints)
        if unknown:
            raise ConfigError(f"unknown key(s) {sorted(unknown)} in section {f.name!r}")
        for k, v in values.items():
            if typing.get_origin(hints[k]) is tuple and isinstance(v, list):
                values[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kwargs[f.name] = cls(**values)
    unknown_sections = set(data) - {f.name for f in dataclasses.fields(Config)}
    if unknown_sections:
        raise ConfigError(f"unknown config section(s) {sorted(unknown_sections)}")
    note_former_fields(source, dropped)
    return Config(**kwargs)


def save(config: Config, path: str | Path) -> None:
    """Writes config.json atomically (a kill never leaves half a file)."""
    from distinajax.files import atomic_write_text

    atomic_write_text(path, json.dumps(to_dict(config), indent=2, sort_keys=True) + "\n")


def load(path: str | Path) -> Config:
    """Reads a config.json; a missing, unreadable or invalid file is a ConfigError naming it."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path} is not a readable config JSON ({e}); restore it from "
                          "the run's copy or rerun with a preset (--config)") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object of config sections")
    try:
        return from_dict(data, source=str(path))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{path}: invalid config ({e})") from None


def load_preset(name_or_path: str) -> Config:
    """Calls `get_config()` of the preset `distinajax.configs.<name>` (installed with the
    package, so any install has them) or of a `.py` file given by path
    (`distinajax.presets`). A file that does not compile, raises, or returns no Config is a
    ConfigError naming it."""
    try:
        config, where = get_config_value(name_or_path)
    except PresetError as e:
        raise ConfigError(str(e)) from None
    if not isinstance(config, Config):
        raise ConfigError(
            f"{where}: get_config() returned {type(config).__name__} {short_repr(config)}, "
            "not a distinajax.config.Config; return one, e.g. "
            "config.replace(config.load_preset('quickstart'), train={'epochs': 5})")
    return config
