"""The CSV annotation format of the PyTorch reference implementation.

annotations file, one object a row (no header):
    img_path,x1,y1,x2,y2,class_name,distance
    img_path,,,,,,                              an image without objects
    img_path,x1,y1,x2,y2,class_name,distance,focal   optional 8th column: the image's focal
                                                length in pixels (`model.camera_aware`); rows
                                                of one image that give it must agree
class list file, one class a row (no header):
    class_name,id

Ids keep the reference's meaning: a label is its class id and there are max(id) + 1 classes,
so sparse ids are allowed (an id without a name is the class `class_<id>`, which no row can
name). Relative image paths are resolved against `base_dir`, by default the annotation
file's folder. A `DontCare` row (distance may be empty) becomes an ignore region (DontCare
cannot be a class). Errors name file:line:field, as in the KITTI reader; rows of the same
image need not be adjacent. Every image is decoded once unless verify_images=False.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from distinajax.data.focal_sources import check_focal
from distinajax.data.images import checked_image_size, map_images
from distinajax.data.kitti import (
    DONTCARE,
    check_box,
    check_distance,
    check_on_error,
    parse_number,
)
from distinajax.data.records import DataFormatError, FrameAnnotation
from distinajax.data.summary import ReadSummary

CSV_FIELDS = ("img_path", "x1", "y1", "x2", "y2", "class_name", "distance")
FOCAL_FIELD = "focal"  # the optional 8th column
# Class ids make max(id) + 1 classes: a typo such as 10000 for 1 would build a head of 10001
# classes without a word, so ids are bounded.
MAX_CLASS_ID = 9999


def _rows(path: Path) -> Iterator[tuple[int, list[str]]]:
    """Yields (line, row) of a CSV file; line is where the row ends (quoted fields may span)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DataFormatError(str(path), 0, "file", f"cannot read: {e}") from e
    try:
        text = data.decode("utf-8-sig")  # -sig: spreadsheet programs like to add a BOM
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise DataFormatError(str(path), line, "row", f"not UTF-8 text: {e.reason}") from e
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        for row in reader:
            yield reader.line_num, row
    except csv.Error as e:
        raise DataFormatError(str(path), reader.line_num, "row", str(e)) from e


def read_class_ids(path: str | Path) -> dict[str, int]:
    """{class_name: id} of a `class_name,id` file, in file order (ids: unique integers in
    0..MAX_CLASS_ID; names unique, not DontCare). Errors name file:line:field."""
    path = Path(path)
    name = str(path)
    ids: dict[str, int] = {}
    seen_names: dict[str, int] = {}
    seen_ids: dict[int, int] = {}
    for line, row in _rows(path):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != 2:
            raise DataFormatError(name, line, "id", f"expected 'class_name,id', got {row!r}")
        cls, ident = row[0].strip(), row[1].strip()
        if not cls:
            raise DataFormatError(name, line, "class_name", "empty class name")
        if cls == DONTCARE:
            raise DataFormatError(name, line, "class_name", f"{DONTCARE!r} cannot be a class")
        if not ident.isascii() or not ident.isdigit():
            raise DataFormatError(name, line, "id", f"{ident!r} is not an integer >= 0")
        if int(ident) > MAX_CLASS_ID:
            raise DataFormatError(
                name, line, "id",
                f"id {int(ident)} would make {int(ident) + 1} classes (there are max(id) + 1); "
                f"number the classes from 0 (at most {MAX_CLASS_ID})",
            )  # fmt: skip
        if cls in seen_names:
            raise DataFormatError(
                name, line, "class_name", f"{cls!r} already listed on line {seen_names[cls]}"
            )
        if int(ident) in seen_ids:
            raise DataFormatError(
                name, line, "id", f"id {ident} already used on line {seen_ids[int(ident)]}"
            )
        seen_names[cls], seen_ids[int(ident)] = line, line
        ids[cls] = int(ident)
    if not ids:
        raise DataFormatError(name, 0, "class_name", "class list is empty")
    for cls, ident in ids.items():
        match = _PLACEHOLDER.fullmatch(cls)
        if match and int(match.group(1)) != ident and int(match.group(1)) not in seen_ids \
                and int(match.group(1)) <= max(seen_ids):
            raise DataFormatError(
                name, seen_names[cls], "class_name",
                f"{cls!r} is the name given to the unnamed id {match.group(1)}; rename it or "
                f"give id {match.group(1)} a name",
            )  # fmt: skip
    return ids


_PLACEHOLDER = re.compile(r"class_([0-9]+)")


def class_names(ids: dict[str, int]) -> tuple[str, ...]:
    """The class list of {name: id}: max(id) + 1 names, index = id, `class_<id>` for gaps."""
    names = [f"class_{i}" for i in range(max(ids.values()) + 1)]
    for cls, ident in ids.items():
        names[ident] = cls
    return tuple(names)


def read_class_list(path: str | Path) -> tuple[str, ...]:
    """Class names of a `class_name,id` file, index = id: max(id) + 1 names, the reference's
    meaning (sparse ids allowed; an unnamed id is `class_<id>`)."""
    return class_names(read_class_ids(path))


class _Frame:
    """Objects of one image while its rows are gathered."""

    def __init__(self, img_path: str, line: int):
        self.img_path = img_path
        self.line = line  # first row naming this image: where a missing image is reported
        self.rows: list[tuple[int, list[str]]] = []
        self.focal: float | None = None
        self.focal_line = 0


def read_csv_dataset(
    annotations_csv: str | Path,
    classes_csv: str | Path,
    on_error: str = "raise",
    base_dir: str | Path | None = None,
    verify_images: bool = True,
) -> tuple[list[FrameAnnotation], ReadSummary]:
    """Reads the reference CSV format; frames in order of first appearance.

    frame_id is the image path as written in the CSV (unique within the file); labels are
    class ids (index into `read_class_list(classes_csv)`); calib_p2 is None (the format has
    no calibration). verify_images: decode every image once (else only PNG headers).
    """
    check_on_error(on_error)
    annotations_csv = Path(annotations_csv)
    name = str(annotations_csv)
    index = read_class_ids(classes_csv)  # name -> id: only listed names can be labels
    classes = class_names(index)
    base = (Path(base_dir) if base_dir is not None else annotations_csv.parent).absolute()
    summary = ReadSummary(classes=classes)

    def reject(error: DataFormatError, cls: str = "?") -> None:
        if on_error == "raise":
            raise error
        summary.add_problem(error)
        summary.rejected[cls] += 1

    frames_by_path: dict[str, _Frame] = {}
    try:
        for line, row in _rows(annotations_csv):
            if not any(cell.strip() for cell in row):
                continue
            img_path = row[0].strip()
            if len(row) not in (len(CSV_FIELDS), len(CSV_FIELDS) + 1):
                field = CSV_FIELDS[len(row)] if len(row) < len(CSV_FIELDS) else "row"
                reject(DataFormatError(
                    name, line, field,
                    f"expected {len(CSV_FIELDS)} fields {','.join(CSV_FIELDS)} (and "
                    f"optionally an 8th, {FOCAL_FIELD}), found {len(row)}",
                ))  # fmt: skip
                continue
            if not img_path:
                reject(DataFormatError(name, line, "img_path", "empty image path"))
                continue
            frame = frames_by_path.setdefault(img_path, _Frame(img_path, line))
            if len(row) > len(CSV_FIELDS) and row[-1].strip():
                try:
                    _set_focal(frame, row[-1].strip(), name, line)
                except DataFormatError as e:
                    reject(e)
                    continue
                row = row[:-1]
            if any(cell.strip() for cell in row[1:len(CSV_FIELDS)]):
                frame.rows.append((line, row[:len(CSV_FIELDS)]))
    except DataFormatError as e:  # an unreadable file: nothing after it can be trusted
        if on_error == "raise":
            raise
        summary.add_problem(e)

    frames: list[FrameAnnotation] = []
    paths = {}
    for frame in frames_by_path.values():
        path = Path(frame.img_path)
        paths[frame.img_path] = path if path.is_absolute() else base / path
    # a symlink that leads to no file is read too, so its error names the loop or target
    present = [p for p in paths.values() if p.is_file() or p.is_symlink()]
    sizes = dict(zip(present, map_images(lambda p: checked_image_size(p, verify_images),
                                         present), strict=True))  # fmt: skip
    for frame in frames_by_path.values():
        path = paths[frame.img_path]
        try:
            if path not in sizes:
                raise DataFormatError(name, frame.line, "img_path", f"no image at {path}")
            image_size = sizes[path]
            if isinstance(image_size, DataFormatError):
                raise image_size
        except DataFormatError as e:
            if on_error == "raise":
                raise
            summary.add_problem(e)
            summary.rejected_frames += 1
            continue
        boxes, labels, distances, ignore = [], [], [], []
        for line, row in frame.rows:
            cls = row[5].strip()
            try:
                kind, box, distance, clipped = _parse_row(row, name, line, index, image_size)
            except DataFormatError as e:
                reject(e, cls if cls in index or cls == DONTCARE else "?")
                continue
            if clipped:
                summary.clipped[cls] += 1
            if kind is None:
                ignore.append(box)
                summary.dontcare += 1
            else:
                boxes.append(box)
                labels.append(kind)
                distances.append(distance)
                summary.kept[cls] += 1
                summary.distances.append(distance)
        frames.append(
            FrameAnnotation(
                frame_id=frame.img_path,
                image_path=str(path),
                image_size=image_size,
                boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
                labels=np.asarray(labels, np.int32),
                distances=np.asarray(distances, np.float32),
                ignore_boxes=np.asarray(ignore, np.float32).reshape(-1, 4),
                focal=frame.focal,
            )
        )
        summary.frames += 1
        summary.frames_without_objects += not labels
    return frames, summary


def _set_focal(frame: _Frame, cell: str, path: str, line: int) -> None:
    """The image's focal from a row's 8th column; rows of one image must agree."""
    focal = check_focal(cell, path, line, FOCAL_FIELD)
    if frame.focal is not None and focal != frame.focal:
        raise DataFormatError(path, line, FOCAL_FIELD,
                              f"{focal:g} px, but line {frame.focal_line} gives this image "
                              f"{frame.focal:g} px: one focal length per image")
    if frame.focal is None:
        frame.focal, frame.focal_line = focal, line


def _parse_row(
    row: list[str], path: str, line: int, index: dict[str, int], image_size: tuple[int, int]
) -> tuple[int | None, tuple[float, float, float, float], float, bool]:
    """One object row -> (label index, or None for DontCare; box; distance; clipped)."""
    cells = [cell.strip() for cell in row]
    for cell, field in zip(cells[1:6], CSV_FIELDS[1:6], strict=True):
        if not cell:
            raise DataFormatError(path, line, field, "empty (only all six may be empty)")
    cls = cells[5]
    if cls in index:
        kind: int | None = index[cls]
    elif cls == DONTCARE:
        kind = None
    else:
        raise DataFormatError(
            path, line, "class_name",
            f"unknown class {cls!r}; the class list has {list(index)}: add it there or fix "
            "the row",
        )  # fmt: skip
    values = [
        parse_number(c, path, line, f) for c, f in zip(cells[1:5], CSV_FIELDS[1:5], strict=True)
    ]
    box, clipped = check_box(values, path, line, image_size)
    if kind is None:
        return kind, box, 0.0, clipped
    if not cells[6]:
        raise DataFormatError(path, line, "distance", "empty distance")
    distance = parse_number(cells[6], path, line, "distance")
    return kind, box, check_distance(distance, path, line, "distance"), clipped


def _format_float(value: float) -> str:
    # Shortest text that reads back to the same float32: "8.41", not "8.40999984741211".
    return np.format_float_positional(np.float32(value), trim="-")


def write_csv_dataset(
    frames: Sequence[FrameAnnotation],
    classes: Sequence[str],
    annotations_csv: str | Path,
    classes_csv: str | Path,
    include_ignore: bool = False,
) -> None:
    """Writes frames in the reference CSV format (image paths relative to the CSV's folder
    when below it). Ignore regions are written as DontCare rows only with `include_ignore`,
    since the reference reader does not know them."""
    annotations_csv, classes_csv = Path(annotations_csv), Path(classes_csv)
    annotations_csv.parent.mkdir(parents=True, exist_ok=True)
    classes_csv.parent.mkdir(parents=True, exist_ok=True)
    folder = annotations_csv.parent.absolute()
    with classes_csv.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerows((cls, i) for i, cls in enumerate(classes))
    with annotations_csv.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        for frame in frames:
            image = Path(frame.image_path).absolute()
            img = str(image.relative_to(folder)) if image.is_relative_to(folder) else str(image)
            objects = zip(frame.boxes, frame.labels, frame.distances, strict=True)
            rows = [
                [img, *map(_format_float, box), classes[int(label)], _format_float(dist)]
                for box, label, dist in objects
            ]
            if include_ignore:
                rows += [[img, *map(_format_float, b), DONTCARE, ""] for b in frame.ignore_boxes]
            writer.writerows(rows or [[img, "", "", "", "", "", ""]])
