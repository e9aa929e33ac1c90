"""The CSV annotation format of the PyTorch reference implementation.

annotations file, one object a row (no header):
    img_path,x1,y1,x2,y2,class_name,distance
    img_path,,,,,,                              an image without objects
class list file, one class a row (no header):
    class_name,id

Labels index into the class list ordered by id. Relative image paths are resolved against
`base_dir`, by default the annotation file's folder. A `DontCare` row (distance may be empty)
becomes an ignore region unless DontCare is in the class list. Errors name file:line:field,
as in the KITTI reader; rows of the same image need not be adjacent.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from distinajax.data.kitti import (
    DONTCARE,
    check_box,
    check_distance,
    check_on_error,
    parse_number,
    read_image_size,
    verify_image,
)
from distinajax.data.records import DataFormatError, FrameAnnotation
from distinajax.data.summary import ReadSummary

CSV_FIELDS = ("img_path", "x1", "y1", "x2", "y2", "class_name", "distance")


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


def read_class_list(path: str | Path) -> tuple[str, ...]:
    """Class names of a `class_name,id` file, ordered by id (ids: unique integers >= 0)."""
    path = Path(path)
    name = str(path)
    entries: list[tuple[int, str]] = []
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
        if cls in seen_names:
            raise DataFormatError(
                name, line, "class_name", f"{cls!r} already listed on line {seen_names[cls]}"
            )
        if int(ident) in seen_ids:
            raise DataFormatError(
                name, line, "id", f"id {ident} already used on line {seen_ids[int(ident)]}"
            )
        seen_names[cls], seen_ids[int(ident)] = line, line
        entries.append((int(ident), cls))
    if not entries:
        raise DataFormatError(name, 0, "class_name", "class list is empty")
    return tuple(cls for _, cls in sorted(entries))


class _Frame:
    """Objects of one image while its rows are gathered."""

    def __init__(self, img_path: str, line: int):
        self.img_path = img_path
        self.line = line  # first row naming this image: where a missing image is reported
        self.rows: list[tuple[int, list[str]]] = []


def read_csv_dataset(
    annotations_csv: str | Path,
    classes_csv: str | Path,
    on_error: str = "raise",
    base_dir: str | Path | None = None,
    verify_images: bool = False,
) -> tuple[list[FrameAnnotation], ReadSummary]:
    """Reads the reference CSV format; frames in order of first appearance.

    frame_id is the image path as written in the CSV (unique within the file);
    calib_p2 is None (the format has no calibration).
    """
    check_on_error(on_error)
    annotations_csv = Path(annotations_csv)
    name = str(annotations_csv)
    classes = read_class_list(classes_csv)
    index = {cls: i for i, cls in enumerate(classes)}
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
            if len(row) != len(CSV_FIELDS):
                field = CSV_FIELDS[len(row)] if len(row) < len(CSV_FIELDS) else "row"
                reject(DataFormatError(
                    name, line, field,
                    f"expected {len(CSV_FIELDS)} fields {','.join(CSV_FIELDS)}, found {len(row)}",
                ))  # fmt: skip
                continue
            if not img_path:
                reject(DataFormatError(name, line, "img_path", "empty image path"))
                continue
            frame = frames_by_path.setdefault(img_path, _Frame(img_path, line))
            if any(cell.strip() for cell in row[1:]):
                frame.rows.append((line, row))
    except DataFormatError as e:  # an unreadable file: nothing after it can be trusted
        if on_error == "raise":
            raise
        summary.add_problem(e)

    frames: list[FrameAnnotation] = []
    for frame in frames_by_path.values():
        path = Path(frame.img_path)
        path = path if path.is_absolute() else base / path
        try:
            if not path.is_file():
                raise DataFormatError(name, frame.line, "img_path", f"no image at {path}")
            image_size = read_image_size(path)
            if verify_images:
                verify_image(path, image_size)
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
            )
        )
        summary.frames += 1
        summary.frames_without_objects += not labels
    return frames, summary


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
            path, line, "class_name", f"unknown class {cls!r}; the class list has {list(index)}"
        )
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
