"""The reference CSV format: round trips, empty-image rows, path resolution, strict errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from distinajax.commands.data import main
from distinajax.config import KITTI_CLASSES
from distinajax.data import (
    DataFormatError,
    FrameAnnotation,
    read_class_list,
    read_csv_dataset,
    read_kitti,
    write_csv_dataset,
)

H, W = 40, 100


def write_image(path: Path, size=(H, W)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.zeros((*size, 3), np.uint8))


def dataset(tmp_path: Path, rows: list[str], classes: str = "Car,0\nPedestrian,1\n"):
    """annotations.csv + classes.csv in tmp_path, with images a.png and b.png in images/."""
    write_image(tmp_path / "images" / "a.png")
    write_image(tmp_path / "images" / "b.png", (50, 60))
    (tmp_path / "annotations.csv").write_text("".join(f"{r}\n" for r in rows))
    (tmp_path / "classes.csv").write_text(classes)
    return tmp_path / "annotations.csv", tmp_path / "classes.csv"


def assert_same_frames(a: list[FrameAnnotation], b: list[FrameAnnotation]) -> None:
    assert len(a) == len(b)
    for fa, fb in zip(a, b, strict=True):
        assert Path(fa.image_path).resolve() == Path(fb.image_path).resolve()
        assert fa.image_size == fb.image_size
        np.testing.assert_array_equal(fa.boxes, fb.boxes)
        np.testing.assert_array_equal(fa.labels, fb.labels)
        np.testing.assert_array_equal(fa.distances, fb.distances)


def test_reads_rows_empty_image_and_relative_paths(tmp_path):
    ann, cls = dataset(tmp_path, [
        "images/a.png,10,5,50,30,Car,12.5",
        "images/b.png,,,,,,",
        "images/a.png,1.5,2,3.25,4,Pedestrian,3",  # rows of one image need not be adjacent
    ])  # fmt: skip
    frames, summary = read_csv_dataset(ann, cls)
    assert [f.frame_id for f in frames] == ["images/a.png", "images/b.png"]
    a, b = frames
    assert a.image_path == str(tmp_path / "images" / "a.png") and a.image_size == (H, W)
    np.testing.assert_array_equal(a.boxes, [[10, 5, 50, 30], [1.5, 2, 3.25, 4]])
    assert a.labels.tolist() == [0, 1] and a.distances.tolist() == [12.5, 3.0]
    assert b.num_objects == 0 and b.boxes.shape == (0, 4) and b.image_size == (50, 60)
    assert a.calib_p2 is None
    assert summary.frames == 2 and summary.frames_without_objects == 1 and summary.ok
    assert summary.kept == {"Car": 1, "Pedestrian": 1}

    # base_dir overrides the CSV's folder.
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    (moved / "annotations.csv").write_bytes(ann.read_bytes())
    with pytest.raises(DataFormatError, match="no image"):
        read_csv_dataset(moved / "annotations.csv", cls)
    frames, _ = read_csv_dataset(moved / "annotations.csv", cls, base_dir=tmp_path)
    assert frames[0].image_path == str(tmp_path / "images" / "a.png")


def test_labels_follow_class_ids_not_file_order(tmp_path):
    ann, cls = dataset(
        tmp_path,
        ["images/a.png,1,1,5,5,Car,4", "images/a.png,1,1,5,5,Bus,4"],
        classes="Bus,2\nPedestrian,0\nCar,1\n",
    )
    assert read_class_list(cls) == ("Pedestrian", "Car", "Bus")
    frames, _ = read_csv_dataset(ann, cls)
    assert frames[0].labels.tolist() == [1, 2]


def test_sparse_ids_keep_the_reference_meaning(tmp_path):
    ann, cls = dataset(
        tmp_path,
        ["images/a.png,1,1,5,5,Car,4", "images/a.png,1,1,5,5,Bus,4", "images/b.png,,,,,,"],
        classes="Car,0\nBus,3\n",
    )
    # max(id) + 1 classes; an id without a name gets a placeholder no row can use.
    assert read_class_list(cls) == ("Car", "class_1", "class_2", "Bus")
    frames, _ = read_csv_dataset(ann, cls)
    assert frames[0].labels.tolist() == [0, 3]  # label = id, never a rank
    ann.write_text("images/a.png,1,1,5,5,class_1,4\n")
    with pytest.raises(DataFormatError) as info:
        read_csv_dataset(ann, cls)
    assert (info.value.path, info.value.line, info.value.field) == (str(ann), 1, "class_name")
    assert "unknown class 'class_1'" in str(info.value)


def test_truncated_image_is_skipped_and_counted(tmp_path):
    ann, cls = dataset(tmp_path, [GOOD, "images/b.png,1,1,5,5,Pedestrian,3"])
    image = tmp_path / "images" / "b.png"
    image.write_bytes(image.read_bytes()[:-20])  # header intact, end cut off
    frames, summary = read_csv_dataset(ann, cls, on_error="collect")
    assert [f.frame_id for f in frames] == ["images/a.png"]
    assert summary.rejected_frames == 1 and summary.problems[0][0] == str(image)
    with pytest.raises(DataFormatError) as info:
        read_csv_dataset(ann, cls)
    assert info.value.path == str(image)
    assert len(read_csv_dataset(ann, cls, verify_images=False)[0]) == 2  # header only


def test_truncated_jpeg_is_an_error(tmp_path):
    path = tmp_path / "images" / "a.jpg"
    path.parent.mkdir()
    noise = np.random.default_rng(0).integers(0, 255, (40, 100, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), noise)
    (tmp_path / "classes.csv").write_text("Car,0\n")
    (tmp_path / "ann.csv").write_text("images/a.jpg,1,1,5,5,Car,4\n")
    assert read_csv_dataset(tmp_path / "ann.csv", tmp_path / "classes.csv")[0][0].image_size == (
        40, 100)
    path.write_bytes(path.read_bytes()[:-2])  # only the end-of-image marker missing
    with pytest.raises(DataFormatError, match="end-of-image marker") as info:
        read_csv_dataset(tmp_path / "ann.csv", tmp_path / "classes.csv")
    assert info.value.path == str(path)


def test_round_trip_synthetic_with_empty_image_and_ignore(tmp_path):
    write_image(tmp_path / "img" / "x.png")
    write_image(tmp_path / "img" / "y, with comma.png")
    frames = [
        FrameAnnotation(
            frame_id="x", image_path=str(tmp_path / "img" / "x.png"), image_size=(H, W),
            boxes=np.array([[0.5, 1.25, 99.75, 40], [10, 10, 20, 20]], np.float32),
            labels=np.array([2, 0], np.int32), distances=np.array([8.41, 95.3], np.float32),
            ignore_boxes=np.array([[1, 2, 3, 4]], np.float32),
        ),
        FrameAnnotation(
            frame_id="y", image_path=str(tmp_path / "img" / "y, with comma.png"),
            image_size=(H, W), boxes=np.zeros((0, 4), np.float32),
            labels=np.zeros(0, np.int32), distances=np.zeros(0, np.float32),
            ignore_boxes=np.zeros((0, 4), np.float32),
        ),
    ]  # fmt: skip
    ann, cls = tmp_path / "out" / "ann.csv", tmp_path / "out" / "classes.csv"
    write_csv_dataset(frames, KITTI_CLASSES, ann, cls)
    text = ann.read_text()
    assert '"../img/y, with comma.png",,,,,,' not in text  # outside the CSV folder: absolute
    assert f'"{tmp_path}/img/y, with comma.png",,,,,,' in text
    assert ",Truck,8.41\n" in text  # shortest float32 text, not 8.40999984741211
    again, summary = read_csv_dataset(ann, cls)
    assert_same_frames(frames, again)
    assert again[0].ignore_boxes.shape == (0, 4) and summary.frames_without_objects == 1

    write_csv_dataset(frames, KITTI_CLASSES, tmp_path / "ann.csv", cls, include_ignore=True)
    assert "img/x.png,1,2,3,4,DontCare,\n" in (tmp_path / "ann.csv").read_text()  # relative
    again, summary = read_csv_dataset(tmp_path / "ann.csv", cls)
    assert_same_frames(frames, again)
    np.testing.assert_array_equal(again[0].ignore_boxes, frames[0].ignore_boxes)
    assert summary.dontcare == 1


@pytest.mark.real_data
def test_round_trip_real_kitti_sample(shared_data, tmp_path):
    frames, _ = read_kitti(shared_data / "kitti_sample")
    ann, cls = tmp_path / "ann.csv", tmp_path / "classes.csv"
    write_csv_dataset(frames, KITTI_CLASSES, ann, cls, include_ignore=True)
    assert cls.read_text().splitlines()[:2] == ["Car,0", "Van,1"]
    again, summary = read_csv_dataset(ann, cls)
    assert_same_frames(frames, again)
    for fa, fb in zip(frames, again, strict=True):
        np.testing.assert_array_equal(fa.ignore_boxes, fb.ignore_boxes)
    assert summary.objects == 95 and summary.dontcare == 95 and summary.ok
    assert main(["check", str(ann), "--csv-classes", str(cls), "--no-verify"]) == 0
    assert main(["check", str(ann), "--csv-classes", str(cls), "--distance", "euclidean"]) == 2
    assert main(["check", str(ann)]) == 2


GOOD = "images/a.png,10,5,50,30,Car,12.5"
BAD_ROWS = {
    "too_few_fields": ("images/a.png,10,5,50,30,Car", "distance"),
    "too_many_fields": (GOOD + ",700,7", "row"),  # the 8th field is the optional focal
    "not_a_number": ("images/a.png,10,five,50,30,Car,12.5", "y1"),
    "x2_before_x1": ("images/a.png,50,5,10,30,Car,12.5", "x2"),
    "y2_before_y1": ("images/a.png,10,30,50,5,Car,12.5", "y2"),
    "unknown_class": ("images/a.png,10,5,50,30,Bus,12.5", "class_name"),
    "negative_distance": ("images/a.png,10,5,50,30,Car,-2", "distance"),
    "nan_distance": ("images/a.png,10,5,50,30,Car,nan", "distance"),
    "empty_distance": ("images/a.png,10,5,50,30,Car,", "distance"),
    "partly_empty": ("images/a.png,10,,50,30,Car,12.5", "y1"),
    "empty_path": (",10,5,50,30,Car,12.5", "img_path"),
    "missing_image": ("images/zzz.png,10,5,50,30,Car,12.5", "img_path"),
    "outside_image": ("images/a.png,200,5,300,30,Car,12.5", "x1"),
}


@pytest.mark.parametrize("case", sorted(BAD_ROWS))
def test_bad_rows_name_file_line_and_field(tmp_path, case):
    bad, field = BAD_ROWS[case]
    ann, cls = dataset(tmp_path, [GOOD, "", bad, "images/b.png,1,1,5,5,Pedestrian,3"])
    with pytest.raises(DataFormatError) as info:
        read_csv_dataset(ann, cls)
    err = info.value
    assert (err.path, err.line, err.field) == (str(ann), 3, field)
    assert f"{ann}:3" in str(err)

    frames, summary = read_csv_dataset(ann, cls, on_error="collect")
    assert [p[:3] for p in summary.problems] == [(str(ann), 3, field)]
    assert not summary.ok and summary.objects == 2
    assert sum(summary.rejected.values()) + summary.rejected_frames == 1


def test_clipping_and_undecodable_image(tmp_path):
    ann, cls = dataset(tmp_path, ["images/a.png,-3,5,120,30,Car,12.5"])
    frames, summary = read_csv_dataset(ann, cls)
    np.testing.assert_array_equal(frames[0].boxes, [[0, 5, W, 30]])
    assert summary.clipped == {"Car": 1}
    (tmp_path / "images" / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
    with pytest.raises(DataFormatError) as info:
        read_csv_dataset(ann, cls)
    assert info.value.path == str(tmp_path / "images" / "a.png")


@pytest.mark.parametrize(
    ("classes", "line", "field"),
    [
        ("Car,0\nCar,1\n", 2, "class_name"),
        ("Car,0\nVan,0\n", 2, "id"),
        ("Car,0\nVan,one\n", 2, "id"),
        ("Car,0\nVan,-1\n", 2, "id"),
        ("Car,0,extra\n", 1, "id"),
        ("\n", 0, "class_name"),
        ("DontCare,0\n", 1, "class_name"),
        ("class_name,id\nCar,0\n", 1, "id"),  # a header row
        ("Car,0\nVan,10000\n", 2, "id"),  # 10001 classes: a typo, not a class list
        ("Car,0\nclass_1,2\n", 2, "class_name"),  # the placeholder of the unnamed id 1
    ],
)
def test_bad_class_list(tmp_path, classes, line, field):
    path = tmp_path / "classes.csv"
    path.write_text(classes)
    with pytest.raises(DataFormatError) as info:
        read_class_list(path)
    assert (info.value.path, info.value.line, info.value.field) == (str(path), line, field)


def test_unreadable_csv_is_reported(tmp_path):
    ann, cls = dataset(tmp_path, [GOOD])
    ann.write_bytes(GOOD.encode() + b"\n" + b"images/\xff.png,,,,,,\n")
    with pytest.raises(DataFormatError, match="UTF-8") as info:
        read_csv_dataset(ann, cls)
    assert (info.value.line, info.value.field) == (2, "row")
    _, summary = read_csv_dataset(ann, cls, on_error="collect")
    assert not summary.ok and len(summary.problems) == 1
    ann.write_text('images/a.png,1,1,5,5,"Car\n')  # an unterminated quote
    with pytest.raises(DataFormatError) as info:
        read_csv_dataset(ann, cls)
    assert (info.value.path, info.value.field) == (str(ann), "row")
    with pytest.raises(ValueError, match="on_error"):
        read_csv_dataset(ann, cls, on_error="ignore")


def test_symlink_loop_is_named_as_a_loop_not_a_missing_image(tmp_path):
    ann, cls = dataset(tmp_path, ["images/a.png,10,5,50,30,Car,12.5",
                                  "images/c.png,10,5,50,30,Car,12.5"])
    loop = tmp_path / "images" / "c.png"
    loop.symlink_to("c.png")
    with pytest.raises(DataFormatError, match=r"c\.png: field 'image': is a symlink loop"):
        read_csv_dataset(ann, cls)
    frames, summary = read_csv_dataset(ann, cls, on_error="collect")
    assert [f.frame_id for f in frames] == ["images/a.png"] and summary.rejected_frames == 1
    assert "symlink loop" in summary.format() and "no image" not in summary.format()


def test_csv_focal_column(tmp_path):
    import cv2

    for name in ("a.png", "b.png", "c.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((40, 100, 3), np.uint8))
    (tmp_path / "classes.csv").write_text("Car,0\n")
    ann = tmp_path / "ann.csv"
    ann.write_text("a.png,1,2,30,20,Car,12.5,700\na.png,5,5,20,20,Car,30,700\n"
                   "b.png,1,2,30,20,Car,8\nc.png,,,,,,,350.5\n")
    frames, _ = read_csv_dataset(ann, tmp_path / "classes.csv")
    assert [f.focal for f in frames] == [700.0, None, 350.5]
    assert frames[0].num_objects == 2 and frames[2].num_objects == 0
    ann.write_text("a.png,1,2,30,20,Car,12.5,700\na.png,5,5,20,20,Car,30,710\n")
    with pytest.raises(DataFormatError) as e:
        read_csv_dataset(ann, tmp_path / "classes.csv")
    assert (e.value.line, e.value.field) == (2, "focal") and "line 1" in e.value.message
    ann.write_text("a.png,1,2,30,20,Car,12.5,-3\n")
    with pytest.raises(DataFormatError) as e:
        read_csv_dataset(ann, tmp_path / "classes.csv")
    assert (e.value.path, e.value.line, e.value.field) == (str(ann), 1, "focal")
