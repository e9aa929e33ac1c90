"""The strict KITTI reader: real frames, every kind of bad input, class maps, clipping, fuzzing."""

from __future__ import annotations

import collections
import csv
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from distinajax.commands.data import main
from distinajax.config import KITTI_CLASSES
from distinajax.data import (
    DataFormatError,
    LabelParser,
    ReadSummary,
    parse_label_text,
    read_calib_p2,
    read_image_size,
    read_kitti,
)
from distinajax.data.kitti import LABEL_FIELDS

PROJECT = Path(__file__).resolve().parents[1]
H, W = 40, 100  # synthetic image size: (h, w)


def line(cls="Car", box=(10, 5, 50, 30), xyz=(1.0, 1.5, 20.0), alpha="-0.20", score=None) -> str:
    """A KITTI label line; fields are text so tests can put anything in them."""
    x1, y1, x2, y2 = box
    x, y, z = xyz
    text = f"{cls} 0.00 0 {alpha} {x1} {y1} {x2} {y2} 1.50 1.60 3.90 {x} {y} {z} 0.01"
    return text if score is None else f"{text} {score}"


def write_image(path: Path, size=(H, W)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((*size, 3), 127, np.uint8))


def make_root(tmp_path: Path, labels: dict[str, str], size=(H, W)) -> Path:
    """A KITTI-layout folder with one synthetic image per label file."""
    root = tmp_path / "kitti"
    (root / "label_2").mkdir(parents=True)
    for frame_id, text in labels.items():
        (root / "label_2" / f"{frame_id}.txt").write_text(text)
        write_image(root / "image_2" / f"{frame_id}.png", size)
    return root


# ----------------------------------------------------------------------------------------------
# Real frames


def _raw_objects(sample: Path) -> dict[str, list[list[str]]]:
    """Independent of the reader: each label file split into lines, then into fields."""
    return {
        p.stem: [ln.split() for ln in p.read_text().splitlines() if ln.strip()]
        for p in sorted((sample / "label_2").glob("*.txt"))
    }


@pytest.mark.real_data
def test_real_sample_counts_and_values(shared_data):
    sample = shared_data / "kitti_sample"
    raw = _raw_objects(sample)
    frames, summary = read_kitti(sample)

    counts = collections.Counter(fields[0] for objs in raw.values() for fields in objs)
    # Totals checked by hand (`cut -d' ' -f1 label_2/*.txt | sort | uniq -c`).
    assert sum(counts.values()) == 190
    assert counts["Car"] == 64 and counts["DontCare"] == 95 and counts["Pedestrian"] == 12
    assert summary.frames == len(frames) == 30
    assert summary.ok and not summary.problems
    assert summary.dontcare == counts.pop("DontCare")
    assert {c: summary.kept[c] for c in KITTI_CLASSES} == {c: counts[c] for c in KITTI_CLASSES}
    assert summary.objects == 95 and sum(summary.clipped.values()) == 0
    assert summary.frames_without_objects == sum(
        all(f[0] == "DontCare" for f in objs) for objs in raw.values()
    )

    for frame in frames:
        objs = raw[frame.frame_id]
        kept = [f for f in objs if f[0] != "DontCare"]
        assert frame.boxes.dtype == np.float32 and frame.boxes.shape == (len(kept), 4)
        np.testing.assert_allclose(frame.boxes, [[float(v) for v in f[4:8]] for f in kept])
        np.testing.assert_allclose(frame.distances, [float(f[13]) for f in kept], rtol=1e-6)
        assert [KITTI_CLASSES[i] for i in frame.labels] == [f[0] for f in kept]
        # Kept for KITTI's difficulty levels, exactly as written (float64, int32).
        assert frame.truncation.dtype == np.float64 and frame.occlusion.dtype == np.int32
        assert frame.truncation.tolist() == [float(f[1]) for f in kept]
        assert frame.occlusion.tolist() == [int(f[2]) for f in kept]
        assert frame.ignore_boxes.shape == (len(objs) - len(kept), 4)
        assert frame.calib_p2 is not None and frame.calib_p2.shape == (3, 4)
        assert frame.calib_p2.dtype == np.float64
    sizes = {f.frame_id: f.image_size for f in frames}
    assert sizes["000000"] == (370, 1224) and sizes["000001"] == (375, 1242)
    assert len(set(sizes.values())) == 4  # no size is assumed
    assert frames[0].calib_p2[0, 0] == pytest.approx(707.0493)
    assert frames[0].calib_p2[1, 3] == pytest.approx(-0.3454157)
    distances = np.concatenate([f.distances for f in frames])
    assert distances.min() == pytest.approx(3.14) and distances.max() == pytest.approx(90.96)


@pytest.mark.real_data
def test_check_command_reports_real_sample_clean(shared_data):
    sample = shared_data / "kitti_sample"
    result = subprocess.run(
        [sys.executable, "-m", "distinajax.data", "check", str(sample)],
        capture_output=True, text=True, cwd=PROJECT, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    out = result.stdout
    assert "frames: 30 read" in out and "95 kept" in out and "95 DontCare" in out
    assert "distance histogram" in out and "status: OK" in out
    car_row = next(ln for ln in out.splitlines() if ln.strip().startswith("Car "))
    assert car_row.split()[-1] == "64"


@pytest.mark.real_data
def test_full_kitti_label_table_at_scale(shared_data):
    """All 40,570 training labels through the parser: 8 real objects have location z <= 0
    (truncated, beside the camera), so "z" rejects exactly those and "euclidean" none."""
    table = shared_data / "kitti_labels" / "kitti_train_labels.csv"
    if not table.exists():
        pytest.skip(f"{table} not found")
    with table.open(newline="") as f:
        rows = list(csv.reader(f))[1:]
    by_frame: dict[str, list[str]] = collections.defaultdict(list)
    for row in rows:
        by_frame[row[1]].append(" ".join(row[2:17]))
    expected = collections.Counter(row[2] for row in rows)
    assert len(rows) == 40570 and len(by_frame) == 7481

    for target, rejected in (("z", 8), ("euclidean", 0)):
        parser, summary = LabelParser(distance_target=target), ReadSummary()
        for frame_id, lines in by_frame.items():
            parser.parse("\n".join(lines), f"{frame_id}.txt", summary=summary, on_error="collect")
        assert sum(summary.rejected.values()) == len(summary.problems) == rejected
        assert all(p[2] == "z" and "not positive" in p[3] for p in summary.problems)
        assert summary.kept + summary.rejected == expected


# ----------------------------------------------------------------------------------------------
# Bad input: each case names the file, the line and the field


BAD_LINES = {
    "too_few_fields": (line().rsplit(" ", 1)[0], "rotation_y"),
    "too_many_fields": (line(score="0.9") + " 7", "fields"),
    "not_a_number": (line(alpha="abc"), "alpha"),
    "underscore_number": (line(box=("1_0", 5, 50, 30)), "x1"),
    "x2_before_x1": (line(box=(50, 5, 10, 30)), "x2"),
    "y2_before_y1": (line(box=(10, 30, 50, 5)), "y2"),
    "nan_box": (line(box=("nan", 5, 50, 30)), "x1"),
    "box_right_of_image": (line(box=(200, 5, 300, 30)), "x1"),
    "box_above_image": (line(box=(10, -30, 50, -2)), "y2"),
    "nan_distance": (line(xyz=(1, 1, "nan")), "z"),
    "inf_distance": (line(xyz=(1, 1, "inf")), "z"),
    "zero_distance": (line(xyz=(1, 1, 0)), "z"),
    "negative_distance": (line(xyz=(1, 1, -4.5)), "z"),
    "float32_overflow_distance": (line(xyz=(1, 1, "1e39")), "z"),
    "float32_underflow_distance": (line(xyz=(1, 1, "1e-50")), "z"),
    "float32_overflow_box": (line(box=(10, 5, "1e39", 30)), "x2"),
    "unknown_class": (line(cls="Bus"), "type"),
    "bad_score": (line(score="high"), "score"),
}


@pytest.mark.parametrize("case", sorted(BAD_LINES))
def test_bad_line_names_file_line_and_field(tmp_path, case):
    bad, field = BAD_LINES[case]
    root = make_root(tmp_path, {"000007": f"{line()}\n{bad}\n{line('Van')}\n"})
    label = root / "label_2" / "000007.txt"
    with pytest.raises(DataFormatError) as info:
        read_kitti(root)
    err = info.value
    assert (err.path, err.line, err.field) == (str(label), 2, field)
    assert f"{label}:2" in str(err) and repr(field) in str(err)

    # Collect mode: only that object is rejected, counted and recorded; reading goes on.
    frames, summary = read_kitti(root, on_error="collect")
    assert len(frames) == 1 and frames[0].num_objects == 2
    assert [p[:3] for p in summary.problems] == [(str(label), 2, field)]
    assert sum(summary.rejected.values()) == 1 and not summary.ok
    assert summary.kept == {"Car": 1, "Van": 1}


def test_bad_values_on_dontcare_and_dropped_classes_are_not_distance_errors(tmp_path):
    text = "\n".join([
        "DontCare -1 -1 -10 10 5 50 30 -1 -1 -1 -1000 -1000 -1000 -10",
        line("Tram", xyz=(1, 1, "nan")),
        line("Misc", xyz=(1, 1, -3)),
    ])  # fmt: skip
    root = make_root(tmp_path, {"000000": text})
    frames, summary = read_kitti(root, class_map=(("Tram", "drop"), ("Misc", "ignore")))
    assert summary.ok and summary.dontcare == 1
    assert summary.dropped == {"Tram": 1} and summary.ignored == {"Misc": 1}
    assert frames[0].num_objects == 0 and frames[0].ignore_boxes.shape == (2, 4)
    assert summary.frames_without_objects == 1


def test_label_without_image(tmp_path):
    root = make_root(tmp_path, {"000000": line(), "000001": line()})
    (root / "image_2" / "000001.png").unlink()
    with pytest.raises(DataFormatError) as info:
        read_kitti(root)
    assert (info.value.path, info.value.line, info.value.field) == (
        str(root / "label_2" / "000001.txt"), 0, "image",
    )  # fmt: skip
    frames, summary = read_kitti(root, on_error="collect")
    assert [f.frame_id for f in frames] == ["000000"]
    assert summary.rejected_frames == 1 and summary.frames == 1 and not summary.ok


def test_image_that_does_not_decode(tmp_path):
    root = make_root(tmp_path, {"000000": line(), "000001": line()})
    garbage = root / "image_2" / "000000.png"
    garbage.write_bytes(b"this is not an image at all")
    truncated = root / "image_2" / "000001.png"
    truncated.write_bytes(truncated.read_bytes()[:60])  # header intact, pixel data cut

    with pytest.raises(DataFormatError) as info:
        read_kitti(root, frame_ids=["000000"])
    assert (info.value.path, info.value.field) == (str(garbage), "image")
    # The header is enough to size the truncated one; verification (the default) decodes it.
    frames, _ = read_kitti(root, frame_ids=["000001"], verify_images=False)
    assert frames[0].image_size == (H, W)
    with pytest.raises(DataFormatError) as info:
        read_kitti(root, frame_ids=["000001"])
    assert (info.value.path, info.value.field) == (str(truncated), "image")
    assert "truncated" in info.value.message

    frames, summary = read_kitti(root, on_error="collect")
    assert frames == [] and summary.rejected_frames == 2
    assert {p[0] for p in summary.problems} == {str(garbage), str(truncated)}
    assert "status: ERRORS" in summary.format()


def test_missing_label_for_requested_frame_and_missing_folder(tmp_path):
    root = make_root(tmp_path, {"000000": line()})
    with pytest.raises(DataFormatError) as info:
        read_kitti(root, frame_ids=["000000", "000009"])
    assert (info.value.path, info.value.field) == (str(root / "label_2" / "000009.txt"), "label")
    with pytest.raises(DataFormatError, match="label_2"):
        read_kitti(tmp_path / "nowhere")


def test_non_utf8_label_names_the_line(tmp_path):
    root = make_root(tmp_path, {"000000": ""})
    label = root / "label_2" / "000000.txt"
    label.write_bytes(line().encode() + b"\n" + b"Car \xff\xfe 0 0\n")
    with pytest.raises(DataFormatError) as info:
        read_kitti(root)
    assert (info.value.path, info.value.line) == (str(label), 2)


def test_calib_p2(tmp_path):
    root = make_root(tmp_path, {"000000": line()})
    calib = root / "calib" / "000000.txt"
    calib.parent.mkdir()
    p2 = np.arange(12, dtype=np.float64).reshape(3, 4) + 0.5
    calib.write_text("P0: " + " ".join(["0"] * 12) + "\nP2: " + " ".join(map(str, p2.ravel())))
    np.testing.assert_array_equal(read_calib_p2(calib), p2)
    frames, _ = read_kitti(root)
    np.testing.assert_array_equal(frames[0].calib_p2, p2)

    calib.write_text("P0: 1 2\nP2: 1 2 3 4 5 6 7 8 9 10 11\n")
    with pytest.raises(DataFormatError) as info:
        read_kitti(root)
    assert (info.value.path, info.value.line, info.value.field) == (str(calib), 2, "P2")
    calib.write_text("P2: 1 2 3 4 5 6 7 8 9 10 11 x\n")
    with pytest.raises(DataFormatError, match="not a number"):
        read_calib_p2(calib)
    calib.write_text("P1: 1 2 3 4 5 6 7 8 9 10 11 12\n")
    with pytest.raises(DataFormatError, match="no 'P2:' line"):
        read_calib_p2(calib)
    calib.unlink()  # calib is optional
    assert read_kitti(root)[0][0].calib_p2 is None


@pytest.mark.parametrize("garbled", [
    "P2: 1 2 3\n", "P2: 1 2 3 4 5 6 7 8 9 10 11 x\n", "P0: 1\n", b"P2: \xff\xfe\n",
    "P2: " + "nan " * 12,
])  # fmt: skip
def test_garbled_calib_drops_only_the_calibration(tmp_path, garbled):
    root = make_root(tmp_path, {"000000": line(), "000001": f"{line()}\n{line('Van')}\n"})
    (root / "calib").mkdir()
    calib = root / "calib" / "000001.txt"
    calib.write_bytes(garbled if isinstance(garbled, bytes) else garbled.encode())
    frames, summary = read_kitti(root, on_error="collect")
    assert [f.frame_id for f in frames] == ["000000", "000001"]  # the frame stays
    assert frames[1].num_objects == 2 and frames[1].calib_p2 is None
    assert summary.calib_problems == 1 and summary.rejected_frames == 0
    assert [p[0] for p in summary.problems] == [str(calib)] and not summary.ok
    assert "no pinhole comparison" in summary.problems[0][3]
    assert "unusable calib files (frames kept, without the pinhole comparison): 1" in (
        summary.format())
    merged = ReadSummary().merge(summary)
    assert merged.calib_problems == 1
    with pytest.raises(DataFormatError) as info:  # strict mode still names the file
        read_kitti(root)
    assert info.value.path == str(calib)


# ----------------------------------------------------------------------------------------------
# Valid edge cases


def test_empty_label_file_is_a_frame_without_objects(tmp_path):
    root = make_root(tmp_path, {"000000": "", "000001": "\n  \n", "000002": line()})
    frames, summary = read_kitti(root)
    assert [f.num_objects for f in frames] == [0, 0, 1]
    assert frames[0].boxes.shape == (0, 4) and frames[0].ignore_boxes.shape == (0, 4)
    assert frames[0].labels.shape == (0,) and frames[0].distances.dtype == np.float32
    assert summary.frames == 3 and summary.frames_without_objects == 2 and summary.ok


def test_clipping_is_applied_and_counted():
    summary = ReadSummary()
    text = "\n".join([
        line(box=(-5.5, 5, 50, 30)),
        line("Van", box=(10, -1, 120, 45)),
        line(box=(10, 5, 100, 40)),  # touches the border exactly: not clipped
        "DontCare -1 -1 -10 90 0 130 20 -1 -1 -1 -1000 -1000 -1000 -10",
    ])  # fmt: skip
    boxes, labels, distances, ignore = parse_label_text(
        text, "x.txt", image_size=(H, W), summary=summary
    )
    np.testing.assert_array_equal(boxes, [[0, 5, 50, 30], [10, 0, 100, 40], [10, 5, 100, 40]])
    np.testing.assert_array_equal(ignore, [[90, 0, 100, 20]])
    assert summary.clipped == {"Car": 1, "Van": 1, "DontCare": 1}
    assert "3 clipped" in summary.format()
    # Without an image size nothing is clipped.
    boxes, *_ = parse_label_text(text, "x.txt")
    assert boxes[0, 0] == -5.5


def test_truncation_and_occlusion_are_kept_per_object(tmp_path):
    objects = [
        "Car 0.15 0 -0.2 10 5 50 30 1.5 1.6 3.9 1 1.5 20 0.01",
        "DontCare -1 -1 -10 60 5 70 30 -1 -1 -1 -1000 -1000 -1000 -10",
        "Van 0.50 3 -0.2 10 5 50 30 1.5 1.6 3.9 1 1.5 20 0.01",
        "Car nan 1.0 -0.2 10 5 50 30 1.5 1.6 3.9 1 1.5 20 0.01",  # truncation not finite
        "Car 0.00 1.5 -0.2 10 5 50 30 1.5 1.6 3.9 1 1.5 20 0.01",  # occlusion not whole
        "Car -1 -1 -0.2 10 5 50 30 1.5 1.6 3.9 1 1.5 20 0.01",  # as written, as the devkit
        "Car 0.0 1e40 -0.2 10 5 50 30 1.5 1.6 3.9 1 1.5 20 0.01",  # beyond int32
    ]
    root = make_root(tmp_path, {"000000": "\n".join(objects)})
    (frame,), summary = read_kitti(root)
    assert summary.ok and frame.num_objects == 6 and frame.ignore_boxes.shape == (1, 4)
    np.testing.assert_array_equal(frame.truncation, [0.15, 0.5, np.nan, 0.0, -1.0, 0.0])
    assert frame.occlusion.tolist() == [0, 3, 1, 3, -1, 3]
    # In collect mode a rejected object leaves no entry: the arrays stay aligned with boxes.
    bad = objects[0].replace(" 20 ", " -4 ")  # z <= 0
    root2 = make_root(tmp_path / "b", {"000000": "\n".join([bad, objects[2]])})
    (frame,), summary = read_kitti(root2, on_error="collect")
    assert frame.num_objects == 1 and frame.truncation.tolist() == [0.5]
    assert frame.occlusion.tolist() == [3]


def test_euclidean_versus_z():
    text = line(xyz=(3, 4, 12)) + "\n" + line(xyz=(-2, 1.5, 30.25))
    _, _, z, _ = parse_label_text(text, "x.txt", distance_target="z")
    _, _, euclid, _ = parse_label_text(text, "x.txt", distance_target="euclidean")
    np.testing.assert_allclose(z, [12, 30.25])
    np.testing.assert_allclose(euclid, [13, math.sqrt(4 + 2.25 + 30.25**2)], rtol=1e-7)
    assert euclid.dtype == np.float32
    # Euclidean needs every coordinate finite, and names the bad one.
    with pytest.raises(DataFormatError) as info:
        parse_label_text(line(xyz=(1, "inf", 10)), "x.txt", distance_target="euclidean")
    assert info.value.field == "y"
    with pytest.raises(ValueError, match="distance_target"):
        parse_label_text(line(), "x.txt", distance_target="depth")


def test_class_map_merge_ignore_drop():
    text = "\n".join([
        line("Car"), line("Van"), line("Truck"), line("Misc"), line("Tram"), line("Bus"),
        "DontCare -1 -1 -10 1 1 5 5 -1 -1 -1 -1000 -1000 -1000 -10",
    ])  # fmt: skip
    classes = ("Car", "Truck")
    class_map = (("Van", "Car"), ("Misc", "ignore"), ("Tram", "drop"), ("Bus", "Truck"))
    summary = ReadSummary(classes=classes)
    boxes, labels, _, ignore = parse_label_text(
        text, "x.txt", classes=classes, class_map=class_map, summary=summary
    )
    assert labels.tolist() == [0, 0, 1, 1]
    assert boxes.shape == (4, 4) and ignore.shape == (2, 4)
    assert summary.kept == {"Car": 2, "Truck": 2}
    assert summary.ignored == {"Misc": 1} and summary.dropped == {"Tram": 1}
    assert summary.dontcare == 1 and summary.ok

    # Unmapped classes outside the list are errors; DontCare may be dropped, never kept.
    with pytest.raises(DataFormatError) as info:
        parse_label_text(text, "x.txt", classes=classes)
    assert (info.value.line, info.value.field) == (2, "type")
    _, _, _, ignore = parse_label_text(
        "DontCare -1 -1 -10 1 1 5 5 -1 -1 -1 -1000 -1000 -1000 -10", "x.txt",
        class_map=(("DontCare", "drop"),),
    )  # fmt: skip
    assert ignore.shape == (0, 4)
    for bad_map in ((("Van", "Lorry"),), (("Van", "Car"), ("Van", "drop")), (("DontCare", "Car"),)):
        with pytest.raises(ValueError, match="class_map"):
            parse_label_text(text, "x.txt", class_map=bad_map)


def test_score_column_crlf_and_blank_lines():
    text = f"{line(score='0.93')}\r\n\r\n{line('Van')}\r\n"
    boxes, labels, *_ = parse_label_text(text, "x.txt")
    assert labels.tolist() == [0, 1]
    with pytest.raises(DataFormatError) as info:
        parse_label_text(text + "Car 1 2\r\n", "x.txt")
    assert info.value.line == 4  # blank lines still count


def test_read_image_size_png_and_other_formats(tmp_path):
    write_image(tmp_path / "a.png", (371, 1230))
    write_image(tmp_path / "b.jpg", (37, 53))
    assert read_image_size(tmp_path / "a.png") == (371, 1230)
    assert read_image_size(tmp_path / "b.jpg") == (37, 53)  # via cv2
    (tmp_path / "c.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 4)
    with pytest.raises(DataFormatError, match="IHDR"):
        read_image_size(tmp_path / "c.png")
    with pytest.raises(DataFormatError):
        read_image_size(tmp_path / "missing.png")


def test_frame_ids_subset_and_jpg_images(tmp_path):
    root = make_root(tmp_path, {"000000": line(), "000001": line("Van"), "000002": ""})
    write_image(root / "image_2" / "000003.png")  # an image without a label is counted
    frames, summary = read_kitti(root, frame_ids=[1])
    assert [f.frame_id for f in frames] == ["000001"] and summary.kept == {"Van": 1}
    _, summary = read_kitti(root)
    assert summary.frames == 3 and summary.unlabelled_images == 1
    (root / "image_2" / "000000.png").unlink()
    write_image(root / "image_2" / "000000.jpg", (50, 60))
    frames, _ = read_kitti(root, frame_ids=["000000"])
    assert frames[0].image_size == (50, 60) and frames[0].image_path.endswith(".jpg")


def test_summary_merge_format_and_ok():
    a, b = ReadSummary(classes=KITTI_CLASSES), ReadSummary()
    parse_label_text(line(xyz=(0, 0, 4)) + "\n" + line("Van", xyz=(0, 0, 25)), "a.txt", summary=a)
    parse_label_text(line(xyz=(0, 0, -1)), "b.txt", summary=b, on_error="collect")
    a.frames, b.frames = 1, 1
    assert a.ok and not b.ok
    merged = a.merge(b)
    assert merged is a and a.frames == 2 and a.kept == {"Car": 1, "Van": 1} and not a.ok
    assert a.histogram() == [(0.0, 10.0, 1), (10.0, 20.0, 0), (20.0, 30.0, 1)]
    report = a.format()
    assert "b.txt:1: field 'z'" in report and "Person_sitting" in report
    assert "10-20 m" in report and "status: ERRORS" in report
    assert ReadSummary().histogram() == []


def test_check_command_fails_on_an_empty_label_folder(tmp_path, capsys):
    root = make_root(tmp_path, {})
    write_image(root / "image_2" / "000000.png")
    assert main(["check", str(root)]) == 1
    captured = capsys.readouterr()
    assert f"{root / 'label_2'} holds no frames to check" in captured.err
    assert "status: EMPTY (no frames read)" in captured.out and "status: OK" not in captured.out
    (root / "label_2").rmdir()
    assert main(["check", str(root)]) == 1
    assert "label_2" in capsys.readouterr().err
    assert main(["check", str(tmp_path / "nowhere")]) == 1
    assert main(["split", str(make_root(tmp_path / "b", {}))]) == 1
    assert "no split written" in capsys.readouterr().err
    assert not list((tmp_path / "b" / "kitti").glob("*.txt"))


def test_check_command_in_process(tmp_path, capsys):
    root = make_root(tmp_path, {"000000": line(), "000001": f"{line()}\n{line(cls='Bus')}\n"})
    assert main(["check", str(root)]) == 1
    out = capsys.readouterr().out
    assert f"{root / 'label_2' / '000001.txt'}:2: field 'type'" in out
    assert "status: ERRORS" in out and "1 rejected" in out
    assert main(["check", str(root), "--class-map", "Bus:drop", "--no-verify"]) == 0
    assert "1 dropped" in capsys.readouterr().out
    assert main(["check", str(root), "--classes", "Car,Bus", "--distance", "euclidean"]) == 0
    assert main(["check", str(tmp_path / "nowhere")]) == 1
    assert "label_2" in capsys.readouterr().err
    assert main(["check", str(root), "--class-map", "Bus:Lorry"]) == 2


# ----------------------------------------------------------------------------------------------
# Fuzzing: the parser either parses or raises DataFormatError with the path and a line number


SYNTHETIC_LINES = [
    line(),
    line("Pedestrian", box=(0, 0, 100, 40), xyz=(-3.2, 1.7, 7.25), score="0.5"),
    "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10",
    line("Misc", box=(99.5, 39, 100, 40), xyz=(0, 0, 0.01)),
]
SPECIAL_TOKENS = [
    "nan",
    "-inf",
    "0",
    "-1",
    "1e999",
    "-0",
    "",
    "1_0",
    "\u0661",
    "1e",
    ".",
    "+.5",
    "DontCare",
    "Car",
    "car",
    "\t",
    "\x00",
    "1,5",
    "0x10",
    "Infinity",
]
PATH = "fuzz/000123.txt"
CLASS_MAPS = [(), (("Misc", "ignore"), ("Tram", "drop"), ("Van", "Car"))]


@st.composite
def mutated_lines(draw, lines: list[str]) -> str:
    """A few lines, each a real/synthetic line with some tokens replaced, removed or added."""
    out = []
    for _ in range(draw(st.integers(1, 4))):
        tokens = draw(st.sampled_from(lines)).split()
        for _ in range(draw(st.integers(0, 3))):
            i = draw(st.integers(0, len(tokens)))
            op = draw(st.sampled_from(["replace", "delete", "insert", "swap", "garble"]))
            token = draw(st.sampled_from(SPECIAL_TOKENS) | st.text(max_size=6))
            if op == "insert" or not tokens:
                tokens.insert(i, token)
            elif op == "replace":
                tokens[min(i, len(tokens) - 1)] = token
            elif op == "delete":
                tokens.pop(min(i, len(tokens) - 1))
            elif op == "swap":
                j = draw(st.integers(0, len(tokens) - 1))
                k = min(i, len(tokens) - 1)
                tokens[j], tokens[k] = tokens[k], tokens[j]
            else:
                k = min(i, len(tokens) - 1)
                tokens[k] = tokens[k][: len(tokens[k]) // 2] + token
        out.append(draw(st.sampled_from([" ", "  ", "\t"])).join(tokens))
    return draw(st.sampled_from(["\n", "\r\n"])).join(out) + draw(st.sampled_from(["", "\n"]))


def _nonblank_lines(text: str | bytes) -> int:
    pieces = text.split(b"\n" if isinstance(text, bytes) else "\n")
    count = 0
    for piece in pieces:
        try:
            piece = piece.decode() if isinstance(piece, bytes) else piece
        except UnicodeDecodeError:
            count += 1
            continue
        count += bool(piece.split())
    return count


def check_parse(text: str | bytes, image_size, target: str, class_map) -> None:
    """The fuzzing contract, in both error modes."""
    num_lines = len(text.split(b"\n" if isinstance(text, bytes) else "\n"))
    try:
        boxes, labels, distances, ignore = parse_label_text(
            text, PATH, class_map=class_map, distance_target=target, image_size=image_size
        )
    except DataFormatError as e:
        assert e.path == PATH and 1 <= e.line <= num_lines
        assert e.field in LABEL_FIELDS or e.field == "fields"
        assert str(e).startswith(f"{PATH}:{e.line}: field ")
    else:
        m = len(labels)
        assert boxes.shape == (m, 4) and distances.shape == (m,) and ignore.shape[1] == 4
        assert boxes.dtype == ignore.dtype == distances.dtype == np.float32
        assert labels.dtype == np.int32 and np.all((labels >= 0) & (labels < len(KITTI_CLASSES)))
        assert np.all(np.isfinite(distances)) and np.all(distances > 0)
        assert np.all(boxes[:, 2] >= boxes[:, 0]) and np.all(boxes[:, 3] >= boxes[:, 1])
        if image_size is not None:
            h, w = image_size
            assert np.all((boxes >= 0) & (boxes <= [w, h, w, h]))

    # Collect mode never raises, and every non-blank line lands in exactly one count.
    summary = ReadSummary()
    parse_label_text(
        text, PATH, class_map=class_map, distance_target=target, image_size=image_size,
        summary=summary, on_error="collect",
    )  # fmt: skip
    accounted = (
        summary.objects
        + summary.dontcare
        + sum(summary.ignored.values())
        + sum(summary.dropped.values())
        + sum(summary.rejected.values())
    )
    assert accounted == _nonblank_lines(text)
    assert len(summary.problems) == sum(summary.rejected.values())
    assert all(p[0] == PATH and 1 <= p[1] <= num_lines for p in summary.problems)


IMAGE_SIZES = st.none() | st.tuples(st.integers(1, 400), st.integers(1, 1300))
TARGETS = st.sampled_from(["z", "euclidean"])
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(
    text=st.text() | st.binary(),
    image_size=IMAGE_SIZES,
    target=TARGETS,
    class_map=st.sampled_from(CLASS_MAPS),
)
def test_fuzz_random_text_and_bytes(text, image_size, target, class_map):
    check_parse(text, image_size, target, class_map)


@FUZZ
@given(
    data=st.data(),
    image_size=IMAGE_SIZES,
    target=TARGETS,
    class_map=st.sampled_from(CLASS_MAPS),
    as_bytes=st.booleans(),
)
def test_fuzz_mutated_synthetic_lines(data, image_size, target, class_map, as_bytes):
    text = data.draw(mutated_lines(SYNTHETIC_LINES))
    check_parse(text.encode() if as_bytes else text, image_size, target, class_map)


@pytest.mark.real_data
def test_fuzz_mutated_real_lines(shared_data):
    lines = [
        ln for p in sorted((shared_data / "kitti_sample" / "label_2").glob("*.txt"))
        for ln in p.read_text().splitlines() if ln.strip()
    ]  # fmt: skip

    @FUZZ
    @given(
        text=mutated_lines(lines),
        image_size=IMAGE_SIZES | st.just((375, 1242)),
        target=TARGETS,
        class_map=st.sampled_from(CLASS_MAPS),
    )
    def run(text, image_size, target, class_map):
        check_parse(text, image_size, target, class_map)

    run()


def test_split_command_never_replaces_split_files_silently(tmp_path, capsys):
    """`data split ROOT` over existing split files: refused, nothing changes; with
    --overwrite the old files are kept beside the new ones (runs may have trained on them)."""
    labels = {f"{i:06d}": "" for i in range(20)}
    root = make_root(tmp_path, labels)
    assert main(["split", str(root)]) == 0
    first = {p.name: p.read_text() for p in root.glob("*.txt")}
    assert sorted(first) == ["test.txt", "train.txt", "val.txt"]
    capsys.readouterr()
    assert main(["split", str(root), "--seed", "3"]) == 1
    err = capsys.readouterr().err
    assert "already exist" in err and "--overwrite" in err and "nothing was written" in err
    assert {p.name: p.read_text() for p in root.glob("*.txt")} == first
    assert main(["split", str(root), "--seed", "3", "--overwrite"]) == 0
    kept = sorted(root.glob("*.txt.replaced-*"))
    assert len(kept) == 3 and {p.name.split(".replaced-")[0]: p.read_text()
                               for p in kept} == first
    assert (root / "train.txt").read_text() != first["train.txt"]
