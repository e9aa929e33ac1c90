"""Strict reader for the official KITTI object layout.

    ROOT/image_2/XXXXXX.png   the image (any size; decoded once to verify it, on a thread
                              pool, unless verify_images=False: then only its header is read)
    ROOT/label_2/XXXXXX.txt   one object a line, 15 fields (16 with a score):
                              type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y
    ROOT/calib/XXXXXX.txt     optional; the P2 line becomes a [3, 4] matrix

Each kept object also keeps `truncated` and `occluded` (`FrameAnnotation.truncation` and
`.occlusion`), which with the box height place it in KITTI's difficulty levels
(`distinajax.evaluation.voc_matching.KITTI_LEVELS`). They are read as written, as the devkit
reads them; a truncation that is not finite becomes NaN and an occlusion that is not a whole
number KITTI's 3 ("unknown"), so such an object belongs to no level. Neither is an error:
the paper protocol and training do not use them.

Every problem is a `DataFormatError` naming file, 1-based line and field. With
`on_error="collect"` the bad object (or frame) is rejected, counted and recorded in the
`ReadSummary`, and reading goes on; a bad calib file costs only the frame's calibration
(`calib_p2` None, counted in `calib_problems`), not the frame.
"""

from __future__ import annotations

import contextlib
import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from distinajax.config import DISTANCE_TARGETS, KITTI_CLASSES, ConfigError
from distinajax.data.images import (
    checked_image_size,
    map_images,
)
from distinajax.data.records import DataFormatError, FrameAnnotation
from distinajax.data.summary import ReadSummary

LABEL_FIELDS = (
    "type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2",
    "h", "w", "l", "x", "y", "z", "rotation_y", "score",
)  # fmt: skip
DONTCARE = "DontCare"
IGNORE = "ignore"
DROP = "drop"
ON_ERROR = ("raise", "collect")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
OCCLUSION_UNKNOWN = 3  # KITTI's own code for "unknown"; outside every difficulty level

# ASCII decimal only: float() would also take "1_000", " 7", and non-ASCII digits.
_NUMBER = re.compile(
    r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|[+-]?(?:nan|inf|infinity)",
    re.IGNORECASE,
)


def _show(token: str, limit: int = 40) -> str:
    """repr() of a token, shortened so that garbage input cannot flood a message."""
    return repr(token if len(token) <= limit else token[:limit] + "...")


def parse_number(token: str, path: str, line: int, field: str) -> float:
    """Parses one decimal number (nan/inf spelled out are numbers; finiteness is checked later)."""
    if not _NUMBER.fullmatch(token):
        raise DataFormatError(path, line, field, f"{_show(token)} is not a number")
    return float(token)


def check_on_error(on_error: str) -> None:
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error={on_error!r}; choose one of {list(ON_ERROR)}")


# ---------------------------------------------------------------------------------------------
# Classes


def resolve_classes(
    classes: Sequence[str], class_map: Iterable[tuple[str, str]] = ()
) -> dict[str, int | str]:
    """Source class name -> label index into `classes`, or IGNORE / DROP / DONTCARE.

    Names not in the result are unknown (an error when met). `class_map` entries override
    the identity mapping of `classes`, so ("Van", "Car") merges vans into cars. DontCare is an
    ignore region unless mapped to "drop"; it can never become a positive.
    Raises ConfigError (a ValueError) for a mapping that is itself wrong: a
    configuration error (data.classes / data.class_map), not bad data.
    """
    classes = tuple(classes)
    if not classes:
        raise ConfigError("classes must name at least one class")
    if len(set(classes)) != len(classes):
        raise ConfigError(f"classes {list(classes)} contain duplicates")
    if DONTCARE in classes:
        raise ConfigError(f"{DONTCARE!r} marks ignore regions and cannot be a class")
    table: dict[str, int | str] = {name: i for i, name in enumerate(classes)}
    table[DONTCARE] = DONTCARE
    seen: set[str] = set()
    for pair in class_map:
        if len(pair) != 2:
            raise ConfigError(f"class_map entry {pair!r} must be a (source, target) pair")
        source, target = pair
        if source in seen:
            raise ConfigError(f"class_map maps {source!r} more than once")
        seen.add(source)
        if target in (IGNORE, DROP):
            table[source] = DONTCARE if (source == DONTCARE and target == IGNORE) else target
        elif target in classes:
            if source == DONTCARE:
                raise ConfigError(f"class_map: {DONTCARE!r} regions cannot become {target!r}")
            table[source] = classes.index(target)
        else:
            raise ConfigError(
                f"class_map target {target!r} (for {source!r}) is not a class; "
                f"choose one of {list(classes)} or {IGNORE!r} / {DROP!r}"
            )
    return table


# ---------------------------------------------------------------------------------------------
# Boxes


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_box(
    values: Sequence[float],
    path: str,
    line: int,
    image_size: tuple[int, int] | None,
    fields: Sequence[str] = ("x1", "y1", "x2", "y2"),
) -> tuple[tuple[float, float, float, float], bool]:
    """Validates x1 y1 x2 y2 and clips it to [0, w] x [0, h]; returns (box, was_clipped)."""
    x1, y1, x2, y2 = values
    for value, field in zip(values, fields, strict=True):
        # Boxes are stored as float32: 1e39 is finite here but would become inf there.
        if not (math.isfinite(value) and abs(value) <= _FLOAT32_MAX):
            raise DataFormatError(path, line, field, f"box coordinate {value} is not finite")
    if x2 < x1:
        raise DataFormatError(path, line, fields[2], f"x2={x2:g} < x1={x1:g}")
    if y2 < y1:
        raise DataFormatError(path, line, fields[3], f"y2={y2:g} < y1={y1:g}")
    if image_size is None:
        return (x1, y1, x2, y2), False
    h, w = image_size
    # Name the coordinate that puts the box wholly outside: clipping would leave nothing.
    for outside, field in ((x1 >= w, 0), (y1 >= h, 1), (x2 <= 0, 2), (y2 <= 0, 3)):
        if outside:
            raise DataFormatError(
                path, line, fields[field],
                f"box ({x1:g}, {y1:g}, {x2:g}, {y2:g}) lies outside the {w}x{h} image",
            )  # fmt: skip
    box = (min(max(x1, 0.0), w), min(max(y1, 0.0), h), min(max(x2, 0.0), w), min(max(y2, 0.0), h))
    return box, box != (x1, y1, x2, y2)


def check_distance(value: float, path: str, line: int, field: str) -> float:
    """A distance target in metres, returned as the float32 value the model will see."""
    # Checked after the float32 cast too: 1e39 overflows to inf, 1e-50 underflows to 0.
    if not (math.isfinite(value) and abs(value) <= _FLOAT32_MAX):
        raise DataFormatError(path, line, field, f"distance {value} is not finite")
    value32 = float(np.float32(value))
    if value32 <= 0:
        raise DataFormatError(path, line, field, f"distance {value:g} m is not positive")
    return value32


def _boxes(rows: list[tuple[float, float, float, float]]) -> np.ndarray:
    return np.asarray(rows, np.float32).reshape(-1, 4)


def difficulty_fields(truncated: float, occluded: float) -> tuple[float, int]:
    """KITTI's `truncated` and `occluded` as the difficulty levels use them.

    Values stay as written (the devkit compares them as read); a truncation that is not
    finite becomes NaN and an occlusion that is not a whole number (or beyond int32)
    OCCLUSION_UNKNOWN, so the object is outside every level.
    """
    truncation = truncated if math.isfinite(truncated) else math.nan
    whole = math.isfinite(occluded) and occluded.is_integer() and abs(occluded) < 2**31
    return truncation, int(occluded) if whole else OCCLUSION_UNKNOWN


class LabelObjects(NamedTuple):
    """What one label file holds (M kept objects, D ignore regions)."""

    boxes: np.ndarray  # [M, 4] float32 x1 y1 x2 y2, pixels of the original image
    labels: np.ndarray  # [M] int32
    distances: np.ndarray  # [M] float32 metres
    ignore_boxes: np.ndarray  # [D, 4] float32
    truncation: np.ndarray  # [M] float64 (see difficulty_fields)
    occlusion: np.ndarray  # [M] int32


# ---------------------------------------------------------------------------------------------
# Label files


def _split_lines(text: str | bytes) -> list[str | bytes]:
    # Split on "\n" only: str.splitlines() also breaks at \x0b, \x1c, \u2028 ..., which would
    # make our line numbers disagree with an editor's.
    if isinstance(text, bytes):
        return [ln[:-1] if ln.endswith(b"\r") else ln for ln in text.split(b"\n")]
    return [ln[:-1] if ln.endswith("\r") else ln for ln in text.split("\n")]


class LabelParser:
    """Parses KITTI label text for a fixed class table and distance target."""

    def __init__(
        self,
        classes: Sequence[str] = KITTI_CLASSES,
        class_map: Iterable[tuple[str, str]] = (),
        distance_target: str = "z",
    ):
        if distance_target not in DISTANCE_TARGETS:
            raise ConfigError(
                f"distance_target={distance_target!r}; choose one of {list(DISTANCE_TARGETS)}"
            )
        self.classes = tuple(classes)
        self.table = resolve_classes(self.classes, class_map)
        self.distance_target = distance_target

    def parse(
        self,
        text: str | bytes,
        path: str | Path,
        image_size: tuple[int, int] | None = None,
        summary: ReadSummary | None = None,
        on_error: str = "raise",
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Returns boxes [M, 4] f32, labels [M] i32, distances [M] f32, ignore_boxes [D, 4] f32."""
        objects = self.parse_objects(text, path, image_size, summary, on_error)
        return objects.boxes, objects.labels, objects.distances, objects.ignore_boxes

    def parse_objects(
        self,
        text: str | bytes,
        path: str | Path,
        image_size: tuple[int, int] | None = None,
        summary: ReadSummary | None = None,
        on_error: str = "raise",
    ) -> LabelObjects:
        """`parse`, plus each kept object's truncation and occlusion."""
        check_on_error(on_error)
        path = str(path)
        summary = summary if summary is not None else ReadSummary(classes=self.classes)
        boxes: list[tuple[float, float, float, float]] = []
        labels: list[int] = []
        distances: list[float] = []
        truncation: list[float] = []
        occlusion: list[int] = []
        ignore: list[tuple[float, float, float, float]] = []
        for line, raw in enumerate(_split_lines(text), start=1):
            tokens: list[str] = []
            try:
                if isinstance(raw, bytes):
                    try:
                        raw = raw.decode("utf-8")
                    except UnicodeDecodeError as e:
                        raise DataFormatError(path, line, "type", f"not UTF-8 text: {e}") from e
                tokens = raw.split()
                if not tokens:
                    continue  # blank lines (e.g. the one after a final newline) hold no object
                kind, box, distance, clipped, difficulty = self._parse_line(
                    tokens, path, line, image_size
                )
            except DataFormatError as e:
                if on_error == "raise":
                    raise
                summary.add_problem(e)
                known = bool(tokens) and tokens[0] in self.table
                summary.rejected[tokens[0] if known else "?"] += 1
                recovered = self._readable_box(tokens, path, line, image_size)
                if recovered is not None:
                    ignore.append(recovered)
                    summary.rejected_as_ignore += 1
                continue
            source = tokens[0]
            if clipped:
                summary.clipped[source] += 1
            if isinstance(kind, int):
                boxes.append(box)
                labels.append(kind)
                distances.append(distance)
                truncation.append(difficulty[0])
                occlusion.append(difficulty[1])
                summary.kept[self.classes[kind]] += 1
                summary.distances.append(distance)
            elif kind == DONTCARE:
                ignore.append(box)
                summary.dontcare += 1
            elif kind == IGNORE:
                ignore.append(box)
                summary.ignored[source] += 1
            else:
                summary.dropped[source] += 1
        return LabelObjects(
            _boxes(boxes),
            np.asarray(labels, np.int32),
            np.asarray(distances, np.float32),
            _boxes(ignore),
            np.asarray(truncation, np.float64),
            np.asarray(occlusion, np.int32),
        )

    @staticmethod
    def _readable_box(
        tokens: list[str], path: str, line: int, image_size: tuple[int, int] | None
    ) -> tuple[float, float, float, float] | None:
        """The box of a rejected line when its four box fields are still valid, else None."""
        if len(tokens) not in (15, 16):
            return None
        try:
            values = [parse_number(t, path, line, f) for t, f in
                      zip(tokens[4:8], LABEL_FIELDS[4:8], strict=True)]
            box, _ = check_box(values, path, line, image_size)
        except DataFormatError:
            return None
        return box

    def _parse_line(
        self, tokens: list[str], path: str, line: int, image_size: tuple[int, int] | None
    ) -> tuple[int | str, tuple[float, float, float, float], float, bool, tuple[float, int]]:
        """One object line -> (label index or IGNORE/DROP/DONTCARE, box, distance, clipped,
        (truncation, occlusion))."""
        if len(tokens) not in (15, 16):
            # Too few: name the first missing field; too many: no field is to blame.
            field = LABEL_FIELDS[len(tokens)] if len(tokens) < 15 else "fields"
            raise DataFormatError(
                path, line, field, f"expected 15 fields (16 with a score), found {len(tokens)}"
            )
        name = tokens[0]
        kind = self.table.get(name)
        if kind is None:
            raise DataFormatError(
                path, line, "type",
                f"unknown class {_show(name)}; known: {list(self.classes)} "
                f"(+ {DONTCARE!r}); map it to a class, 'ignore' or 'drop' with class_map",
            )  # fmt: skip
        values = [
            parse_number(tok, path, line, field)
            for tok, field in zip(tokens[1:], LABEL_FIELDS[1:], strict=False)
        ]
        box, clipped = check_box(values[3:7], path, line, image_size)
        distance = 0.0
        if isinstance(kind, int):
            x, y, z = values[10:13]
            if self.distance_target == "z":
                distance = check_distance(z, path, line, "z")
            else:
                for value, field in zip((x, y, z), "xyz", strict=True):
                    if not math.isfinite(value):
                        raise DataFormatError(path, line, field, f"location {value} not finite")
                distance = check_distance(math.hypot(x, y, z), path, line, "z")
        return kind, box, distance, clipped, difficulty_fields(values[0], values[1])


def parse_label_text(
    text: str | bytes,
    path: str | Path,
    classes: Sequence[str] = KITTI_CLASSES,
    class_map: Iterable[tuple[str, str]] = (),
    distance_target: str = "z",
    image_size: tuple[int, int] | None = None,
    summary: ReadSummary | None = None,
    on_error: str = "raise",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Parses one KITTI label file's text (str, or bytes decoded as UTF-8 line by line).

    Returns boxes [M, 4] f32 (x1 y1 x2 y2), labels [M] i32, distances [M] f32 (metres) and
    ignore_boxes [D, 4] f32. Boxes are clipped to `image_size` (h, w) when given. Object
    counts go into `summary` (frame counts are the caller's). Blank lines are skipped.
    """
    parser = LabelParser(classes, class_map, distance_target)
    return parser.parse(text, path, image_size=image_size, summary=summary, on_error=on_error)


# ---------------------------------------------------------------------------------------------
# Calibration and images


def read_calib_p2(path: str | Path) -> np.ndarray:
    """The P2 projection matrix of a KITTI calib file: [3, 4] float64."""
    name = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DataFormatError(name, 0, "P2", f"cannot read calib file: {e}") from e
    for line, raw in enumerate(text.split("\n"), start=1):
        key, sep, rest = raw.partition(":")
        if not sep or key.strip() != "P2":
            continue
        tokens = rest.split()
        if len(tokens) != 12:
            raise DataFormatError(name, line, "P2", f"expected 12 numbers, found {len(tokens)}")
        values = [parse_number(t, name, line, "P2") for t in tokens]
        if not all(math.isfinite(v) for v in values):
            raise DataFormatError(name, line, "P2", "P2 has a non-finite entry")
        return np.asarray(values, np.float64).reshape(3, 4)
    raise DataFormatError(name, 0, "P2", "no 'P2:' line")


def find_image(image_dir: Path, frame_id: str) -> Path | None:
    """The frame's image file; a symlink that leads to none (a loop, a missing target) is
    returned too, so that reading it names the link's problem rather than "no image"."""
    links = []
    for suffix in IMAGE_SUFFIXES:
        candidate = image_dir / f"{frame_id}{suffix}"
        if candidate.is_file():
            return candidate
        if candidate.is_symlink():
            links.append(candidate)
    return links[0] if links else None


# ---------------------------------------------------------------------------------------------
# Whole dataset


def list_frame_ids(root: str | Path) -> list[str]:
    """Sorted ids of the label files in ROOT/label_2."""
    label_dir = Path(root) / "label_2"
    if not label_dir.is_dir():
        raise DataFormatError(
            str(label_dir), 0, "label_2", "folder not found (expected ROOT/label_2/XXXXXX.txt)"
        )
    return sorted(p.stem for p in label_dir.glob("*.txt"))


def read_kitti(
    root: str | Path,
    classes: Sequence[str] = KITTI_CLASSES,
    class_map: Iterable[tuple[str, str]] = (),
    distance_target: str = "z",
    frame_ids: Iterable[str | int] | None = None,
    on_error: str = "raise",
    verify_images: bool = True,
) -> tuple[list[FrameAnnotation], ReadSummary]:
    """Reads ROOT/{label_2,image_2,calib}. frame_ids None: every label file, sorted by id.

    A frame-level problem (missing label or image, an image that does not decode) rejects
    the frame in collect mode; a bad label line rejects only that object; a bad calib file
    only the frame's calibration (`calib_p2` None, `summary.calib_problems`). verify_images:
    decode every image once (threads; about 15 ms a KITTI frame on one core), else read only
    PNG headers and a damaged image is found when training reaches it.
    """
    check_on_error(on_error)
    parser = LabelParser(classes, class_map, distance_target)
    root = Path(root).expanduser().absolute()
    all_ids = list_frame_ids(root)
    image_dir, label_dir, calib_dir = root / "image_2", root / "label_2", root / "calib"
    summary = ReadSummary(classes=parser.classes)
    if frame_ids is None:
        ids = all_ids
        if image_dir.is_dir():
            labelled = set(all_ids)
            summary.unlabelled_images = sum(
                1
                for p in image_dir.iterdir()
                if p.suffix.lower() in IMAGE_SUFFIXES and p.stem not in labelled
            )
    else:
        # Integer ids get KITTI's zero padding: 7 -> "000007".
        ids = [f"{i:06d}" if isinstance(i, int) else str(i) for i in frame_ids]
    frames: list[FrameAnnotation] = []
    image_paths = [find_image(image_dir, frame_id) for frame_id in ids]
    sizes = map_images(lambda p: checked_image_size(p, verify_images),
                       [p for p in image_paths if p is not None])  # fmt: skip
    with contextlib.closing(sizes):
        for frame_id, image_path in zip(ids, image_paths, strict=True):
            try:
                size = next(sizes) if image_path is not None else None
                frame = _read_frame(parser, frame_id, image_dir, label_dir, calib_dir,
                                    summary, on_error, image_path, size)  # fmt: skip
            except DataFormatError as e:
                if on_error == "raise":
                    raise
                summary.add_problem(e)
                summary.rejected_frames += 1
                continue
            frames.append(frame)
            summary.frames += 1
            summary.frames_without_objects += frame.num_objects == 0
    return frames, summary


def _read_frame(
    parser: LabelParser,
    frame_id: str,
    image_dir: Path,
    label_dir: Path,
    calib_dir: Path,
    summary: ReadSummary,
    on_error: str,
    image_path: Path | None,
    image_size: tuple[int, int] | DataFormatError | None,
) -> FrameAnnotation:
    """One frame; image_size is `checked_image_size(image_path)`, or its error."""
    label_path = label_dir / f"{frame_id}.txt"
    try:
        text = label_path.read_bytes()
    except OSError as e:
        raise DataFormatError(str(label_path), 0, "label", f"cannot read label file: {e}") from e
    if image_path is None or image_size is None:
        raise DataFormatError(
            str(label_path), 0, "image", f"no image {image_dir / frame_id}.png for this label"
        )
    if isinstance(image_size, DataFormatError):
        raise image_size
    calib_path = calib_dir / f"{frame_id}.txt"
    calib = None
    if calib_path.is_file():
        try:
            calib = read_calib_p2(calib_path)
        except DataFormatError as e:
            if on_error == "raise":
                raise
            # Only the pinhole comparison needs P2: the frame and its labels stay.
            summary.add_problem(DataFormatError(
                e.path, e.line, e.field,
                f"{e.message} (frame kept without calibration: no pinhole comparison for it)",
            ))  # fmt: skip
            summary.calib_problems += 1
    # Frame-level checks are done: from here a bad line rejects only its object.
    objects = parser.parse_objects(
        text, label_path, image_size=image_size, summary=summary, on_error=on_error
    )
    return FrameAnnotation(
        frame_id=frame_id,
        image_path=str(image_path),
        image_size=image_size,
        boxes=objects.boxes,
        labels=objects.labels,
        distances=objects.distances,
        ignore_boxes=objects.ignore_boxes,
        calib_p2=calib,
        truncation=objects.truncation,
        occlusion=objects.occlusion,
    )
