"""Run configuration: frozen dataclasses, validation, overrides and (de)serialisation.

A run is described by one `Config`. Presets live in `configs/*.py` as `get_config()`;
the command line changes single fields with `--set section.key=value`, coerced to the
field's declared type. Every choice-valued field is validated at construction, and an
error lists the valid values.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

KITTI_CLASSES = (
    "Car",
    "Van",
    "Truck",
    "Pedestrian",
    "Person_sitting",
    "Cyclist",
    "Tram",
    "Misc",
)

DEPTHS = (18, 34, 50, 101, 152)
NORMS = ("frozen", "batch", "group")
CONV_IMPLS = ("xla", "matmul_wgrad", "auto")  # fast_conv.IMPLS, and "auto"
DISTANCE_HEADS = ("base", "deep", "bottleneck", "cbam", "dynamicbranching")
VARIANTS = ("distinanet", "bboxext")
DTYPES = ("float32", "bfloat16")
DISTANCE_TARGETS = ("z", "euclidean")
DATASETS = ("synthetic", "kitti", "csv")
SCHEDULES = ("constant", "cosine")
# Names of distinajax.losses.DISTANCE_LOSSES (kept here so configs import no jax; a test
# checks both lists agree).
DISTANCE_LOSS_NAMES = ("huber", "l1", "l2", "logcosh", "smoothl1")


class ConfigError(ValueError):
    """A configuration value is unknown or invalid; the message lists valid choices."""


def _check_choice(section: str, name: str, value: Any, choices: Sequence[Any]) -> None:
    if value not in choices:
        raise ConfigError(
            f"{section}.{name}={value!r} is not valid; choose one of {list(choices)}"
        )


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    depth: int = 18
    norm: str = "batch"  # frozen | batch | group
    train_norm_affine: bool = True  # frozen BN: scale/bias trainable or not
    zero_init_residual: bool = False  # last norm of each block starts at 0 (from scratch)
    group_norm_groups: int = 32
    levels: tuple[int, ...] = (3, 4, 5, 6, 7)
    distance_head: str = "bottleneck"
    variant: str = "distinanet"  # distinanet | bboxext
    num_classes: int = len(KITTI_CLASSES)
    fpn_channels: int = 256
    head_channels: int = 256
    head_convs: int = 4
    prior_prob: float = 0.01
    distance_bias_init: float = 0.0  # output bias of the distance head, metres
    backbone_weights: str = ""  # converted ImageNet weights (see distinajax.convert)
    dtype: str = "float32"  # compute dtype; parameters stay float32
    # xla | matmul_wgrad (weight gradients as plain matmuls, models/fast_conv.py: the same
    # parameters and numerics to round-off, 1.5-1.7x faster training on CPU at 320x1024,
    # docs/performance.md) | auto (matmul_wgrad on CPU, xla elsewhere).
    conv_impl: str = "xla"

    def __post_init__(self) -> None:
        _check_choice("model", "depth", self.depth, DEPTHS)
        _check_choice("model", "norm", self.norm, NORMS)
        _check_choice("model", "distance_head", self.distance_head, DISTANCE_HEADS)
        _check_choice("model", "variant", self.variant, VARIANTS)
        _check_choice("model", "dtype", self.dtype, DTYPES)
        _check_choice("model", "conv_impl", self.conv_impl, CONV_IMPLS)
        levels = tuple(self.levels)
        if not levels or any(lv not in (3, 4, 5, 6, 7) for lv in levels):
            raise ConfigError(
                f"model.levels={levels!r}: each level must be one of [3, 4, 5, 6, 7]"
            )
        if len(set(levels)) != len(levels) or tuple(sorted(levels)) != levels:
            raise ConfigError(f"model.levels={levels!r} must be strictly increasing")
        if self.num_classes < 1:
            raise ConfigError(f"model.num_classes={self.num_classes} must be >= 1")


@dataclasses.dataclass(frozen=True)
class AnchorConfig:
    ratios: tuple[float, ...] = (0.5, 1.0, 2.0)  # h / w
    scales: tuple[float, ...] = (1.0, 2.0 ** (1.0 / 3.0), 2.0 ** (2.0 / 3.0))
    size_factor: float = 4.0  # anchor size = size_factor * stride = 2 ** (level + 2)
    fg_iou: float = 0.5
    bg_iou: float = 0.4
    allow_low_quality: bool = False

    def __post_init__(self) -> None:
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
            _check_choice("loss", "distance_loss", self.distance_loss, DISTANCE_LOSS_NAMES)
        if self.distance_weight < 0:
            raise ConfigError(f"loss.distance_weight={self.distance_weight} must be >= 0")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    dataset: str = "synthetic"  # synthetic | kitti | csv
    root: str = ""  # dataset root (KITTI layout) or CSV annotations file
    csv_classes: str = ""  # class list file for the CSV format
    cache_dir: str = "cache/synthetic"  # where generated scenes are written once
    synthetic_frames: int = 600
    classes: tuple[str, ...] = KITTI_CLASSES
    # (source_name, target) pairs; target is a class name, "ignore" or "drop".
    class_map: tuple[tuple[str, str], ...] = ()
    distance_target: str = "z"  # z | euclidean
    split_dir: str = ""  # folder with train.txt/val.txt/test.txt; default: <root>
    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"
    min_side: int = 608
    max_side: int = 1024
    canvas: tuple[int, int] = (320, 1024)  # (H, W) every image is padded to
    max_boxes: int = 32
    max_ignore: int = 16
    hflip_prob: float = 0.5
    photometric: bool = False
    scale_jitter: tuple[float, float] = (1.0, 1.0)
    workers: int = 0
    worker_buffer: int = 2

    def __post_init__(self) -> None:
        _check_choice("data", "dataset", self.dataset, DATASETS)
        _check_choice("data", "distance_target", self.distance_target, DISTANCE_TARGETS)
        h, w = self.canvas
        if h % 32 or w % 32:
            raise ConfigError(f"data.canvas={self.canvas!r}: both sides must be multiples of 32")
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
        _check_choice("optim", "schedule", self.schedule, SCHEDULES)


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
    patience: int = 20
    early_stop_metric: str = "val/mae"
    early_stop_mode: str = "min"  # min | max
    log_every: int = 10
    skip_nonfinite: bool = False
    max_to_keep: int = 1  # latest checkpoints kept besides the best one
    progress: bool = True

    def __post_init__(self) -> None:
        _check_choice("train", "early_stop_mode", self.early_stop_mode, ("min", "max"))
        if self.batch_size < 1:
            raise ConfigError(f"train.batch_size={self.batch_size} must be >= 1")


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


def apply_overrides(config: Config, overrides: Sequence[str]) -> Config:
    """Applies `section.key=value` strings, each coerced to the field's declared type."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        path, value = item.split("=", 1)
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


def from_dict(data: Mapping[str, Any]) -> Config:
    """Inverse of `to_dict`; unknown keys fail (a config from a newer version says so)."""
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(Config):
        if f.name not in data:
            continue
        if f.name == "name":
            kwargs["name"] = data["name"]
            continue
        cls = type(getattr(Config(), f.name))
        hints = typing.get_type_hints(cls)
        values = dict(data[f.name])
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
    return Config(**kwargs)


def save(config: Config, path: str | Path) -> None:
    Path(path).write_text(json.dumps(to_dict(config), indent=2, sort_keys=True) + "\n")


def load(path: str | Path) -> Config:
    return from_dict(json.loads(Path(path).read_text()))


def load_preset(name_or_path: str) -> Config:
    """Loads `configs/<name>.py` (or a path to such a file) and calls its `get_config()`."""
    path = Path(name_or_path)
    if not path.suffix:
        root = Path(__file__).resolve().parent.parent / "configs"
        path = root / f"{name_or_path.replace('.', '/')}.py"
    if not path.exists():
        root = Path(__file__).resolve().parent.parent / "configs"
        known = sorted(p.stem for p in root.glob("*.py") if not p.stem.startswith("_"))
        raise ConfigError(f"config preset {name_or_path!r} not found; known presets: {known}")
    spec = importlib.util.spec_from_file_location(f"distinajax_preset_{path.stem}", path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    get_config: Callable[[], Config] = module.get_config
    return get_config()
