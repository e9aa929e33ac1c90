"""Anchor coverage: hand-built cases with known answers, the pipeline's own resize, the
size-factor search and the `python -m distinajax.data anchors` command."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from distinajax.commands.data import main as data_main
from distinajax.data import coverage as cov
from distinajax.data import pipeline
from distinajax.data.records import FrameAnnotation

# One level (P3, stride 8), one square anchor shape: anchors are size_factor * 8 px squares
# centred on (4 + 8i, 4 + 8j).
ONE_SHAPE = {"levels": (3,), "ratios": (1.0,), "scales": (1.0,)}


def _anchors(size_factor: float, canvas=(32, 32)) -> np.ndarray:
    return cov.anchor_boxes(size_factor=size_factor, canvas=canvas, **ONE_SHAPE)


def _objects(boxes, labels=None, distances=None) -> cov.CanvasObjects:
    b = np.asarray(boxes, np.float32)
    n = b.shape[0]
    return cov.CanvasObjects(
        b, np.asarray(labels if labels is not None else [0] * n, np.int32),
        np.asarray(distances if distances is not None else [10.0] * n, np.float32))


def test_best_anchor_iou_hand_built():
    anchors = _anchors(2.0)  # 16x16 squares, one centred on (12, 12)
    boxes = np.array([
        [4, 4, 20, 20],    # exactly the anchor at (12, 12): IoU 1
        [8, 8, 16, 16],    # 8x8 inside a 16x16 anchor: 64 / 256
        [8, 8, 24, 24],    # 16x16 half a stride off every anchor: 144 / 368
    ], np.float32)
    np.testing.assert_allclose(cov.best_anchor_iou(boxes, anchors), [1.0, 0.25, 144 / 368],
                               rtol=1e-6)
    best, positives = cov.anchor_iou_stats(boxes, anchors, 0.5)
    assert positives.tolist() == [1, 0, 0]


def test_best_anchor_iou_matches_brute_force_across_chunks(monkeypatch):
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 300, (37, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(4, 120, (37, 2))], 1).astype(np.float32)
    anchors = cov.anchor_boxes((3, 4, 5), (0.5, 1.0, 2.0), (1.0, 1.26), 3.0, (96, 320))
    lt = np.maximum(boxes[:, None, :2], anchors[None, :, :2])
    rb = np.minimum(boxes[:, None, 2:], anchors[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), -1)
    area = lambda b: (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])  # noqa: E731
    iou = inter / (area(boxes)[:, None] + area(anchors)[None] - inter)
    # 5 objects per call: 8 chunks, the last one padded with zero boxes
    monkeypatch.setattr(cov, "_PAIRS_PER_CALL", 5 * anchors.shape[0])
    best, count = cov.anchor_iou_stats(boxes, anchors, 0.5)
    np.testing.assert_allclose(best, iou.max(1), rtol=1e-5, atol=1e-6)
    assert count.tolist() == (iou >= 0.5).sum(1).tolist()


def test_report_counts_by_class_height_and_distance():
    objects = _objects([[4, 4, 20, 20], [8, 8, 16, 16], [12, 4, 28, 20], [0, 0, 40, 60]],
                       labels=[0, 1, 0, 1], distances=[5.0, 15.0, 25.0, 65.0])
    best = np.array([1.0, 0.25, 0.6, 0.49], np.float32)
    r = cov.coverage_report(objects, best, 0.5, ("Car", "Pedestrian"), 2.0,
                            height_bins=(0, 10, 20, np.inf), distance_bins=(0, 10, 20, np.inf))
    assert (r.overall.covered, r.overall.total) == (2, 4)
    assert [(g.name, g.covered, g.total) for g in r.by_class] == [
        ("Car", 2, 2), ("Pedestrian", 0, 2)]
    # heights 16, 8, 16, 60 px: a box of exactly 20 px would go to the next bin ([lo, hi))
    assert [(g.name, g.covered, g.total) for g in r.by_height] == [
        ("0-10 px", 0, 1), ("10-20 px", 2, 2), (">= 20 px", 0, 1)]
    assert [(g.covered, g.total) for g in r.by_distance] == [(1, 1), (0, 1), (1, 2)]
    assert r.by_distance[0].share == 1.0 and cov.Group("x", 0, 0).share is None


def test_canvas_objects_use_the_pipelines_resize():
    frame = FrameAnnotation(
        "000000", "unused.png", (375, 1242),
        boxes=np.array([[100, 50, 300, 200], [1200, 300, 1242, 375], [0, 0, 5, 7]], np.float32),
        labels=np.array([0, 2, 3], np.int32), distances=np.array([8.0, 30.0, 70.0], np.float32),
        ignore_boxes=np.zeros((0, 4), np.float32))
    params = pipeline.PipelineParams(min_side=608, max_side=1024, canvas=(320, 1024))
    targets = pipeline._targets(frame, params, 1024 / 1242, None)  # the eval transform
    objects = cov.canvas_objects([frame], 608, 1024, (320, 1024))
    np.testing.assert_array_equal(objects.boxes, targets["boxes"][targets["box_valid"]])
    assert objects.labels.tolist() == [0, 2, 3]
    np.testing.assert_allclose(objects.heights[0], 150 * 1024 / 1242, rtol=1e-6)
    assert cov.canvas_objects([], 608, 1024, (320, 1024)).num == 0


def test_search_finds_the_size_factor_a_hand_built_set_needs():
    # 16x16 boxes on anchor centres: covered by 16 px anchors (factor 2) only; 32 px anchors
    # (factor 4) reach 256 / 1024 = 0.25, 24 px ones (factor 3) 256 / 576 = 0.44
    objects = _objects([[4, 4, 20, 20], [12, 12, 28, 28], [4, 12, 20, 28]])
    search = cov.search_size_factor(objects, canvas=(32, 32), fg_iou=0.5,
                                    grid=(2.0, 3.0, 4.0), **ONE_SHAPE)
    assert [(p.size_factor, p.coverage) for p in search] == [(2.0, 1.0), (3.0, 0.0),
                                                             (4.0, 0.0)]
    assert search[0].positives == 1.0
    assert cov.best_factor(search, current=4.0) == 2.0
    # equal coverage: the factor nearest the current one wins
    tied = [cov.SearchPoint(2.0, 0.5, 1), cov.SearchPoint(3.0, 0.5, 1),
            cov.SearchPoint(5.0, 0.5, 1)]
    assert cov.best_factor(tied, current=3.5) == 3.0
    with pytest.raises(ValueError, match="grid is empty"):
        cov.best_factor([], 3.0)


def test_parse_grid():
    assert cov.parse_grid("2:3:0.5") == (2.0, 2.5, 3.0)
    assert cov.parse_grid("2.0:5.0:0.25")[-1] == 5.0 and len(cov.parse_grid("1:5:0.25")) == 17
    assert cov.parse_grid("3,2.5") == (3.0, 2.5)
    for bad in ("2:1:0.5", "a:b:c", "0,1", "2:3:0"):
        with pytest.raises(argparse.ArgumentTypeError, match="--grid"):
            cov.parse_grid(bad)


def test_anchors_command_on_generated_frames(tiny_synthetic_root, capsys):
    rc = data_main(["anchors", str(tiny_synthetic_root), "--config", "tiny",
                    "--grid", "2:4:1"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "24 frames" in out and "objects with an anchor at IoU >= 0.5" in out
    assert "by class" in out and "by box height on the canvas" in out and "by distance" in out
    assert "<- current" in out  # the config's own factor (4.0) is on the grid
    assert ("already the best" in out
            or f"--config tiny --data {tiny_synthetic_root} --set anchors.size_factor=" in out)


def test_anchors_command_on_real_kitti_frames(shared_data, capsys):
    root = shared_data / "kitti_sample"
    assert data_main(["anchors", str(root), "--config", "distinanet", "--grid", "2,4"]) == 0
    out = capsys.readouterr().out
    # 95 objects of the 8 classes; at the reference's factor 4, 78 reach IoU 0.5 (measured)
    assert "30 frames, 95 objects, canvas 320x1024" in out
    assert "  all                   95    82.1%" in out
    assert "--set anchors.size_factor=2" in out


def test_anchors_command_errors_name_the_root(tmp_path, capsys):
    assert data_main(["anchors", str(tmp_path), "--config", "tiny"]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path) in err and "no label_2/" in err
    with pytest.raises(SystemExit):
        data_main(["anchors", str(tmp_path), "--grid", "5:1:1"])
    assert "--grid '5:1:1'" in capsys.readouterr().err


def test_anchors_command_reads_a_csv_dataset(tmp_path, capsys):
    import cv2

    assert cv2.imwrite(str(tmp_path / "a.png"), np.zeros((96, 320, 3), np.uint8))
    # 96x320 is the tiny canvas itself (scale 1): a 32x32 box at (12, 12)-(44, 44) is a
    # P3 anchor of factor 4 exactly; a 4x4 box is too small for any anchor
    (tmp_path / "ann.csv").write_text("a.png,12,12,44,44,Car,10\na.png,0,0,4,4,Car,50\n"
                                      "a.png,1,1,9,9,Bus,20\n")  # not a class: rejected
    (tmp_path / "classes.csv").write_text("Car,0\n")
    rc = data_main(["anchors", str(tmp_path / "ann.csv"), "--csv-classes",
                    str(tmp_path / "classes.csv"), "--config", "tiny", "--grid", "4",
                    "--set", "data.max_boxes=1"])
    out = capsys.readouterr().out
    assert rc == 0 and "1 frames, 2 objects" in out
    assert "0 frames and 1 objects rejected and left out; `python -m distinajax.data check" in out
    assert "1 objects in 1 frames are beyond data.max_boxes=1" in out
    assert "  Car                    2    50.0%" in out
    assert "is already the best of the grid" in out
    assert data_main(["anchors", str(tmp_path / "ann.csv"), "--config", "tiny"]) == 2
    assert "--csv-classes" in capsys.readouterr().err


def test_report_names_a_larger_factor_that_covers_as_many_and_the_grid_edge():
    objects = _objects([[4, 4, 20, 20]])
    rep = {f: cov.coverage_report(objects, np.array([1.0]), 0.5, ("Car",), f)
           for f in (1.5, 3.0)}
    search = [cov.SearchPoint(1.5, 0.755, 4.0), cov.SearchPoint(1.75, 0.752, 5.3),
              cov.SearchPoint(3.0, 0.594, 13.3)]
    text = cov.format_report(rep[3.0], rep[1.5], search, "python train.py --set x")
    assert "best anchors.size_factor=1.5" in text and "  python train.py --set x" in text
    assert "anchors.size_factor=1.75 covers 75.2% (within 0.5 points)" in text
    assert "1.5 is at the edge of the grid (1.5..3)" in text
