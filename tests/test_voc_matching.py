"""KITTI's easy / moderate / hard levels beside the paper protocol (evaluation/voc_matching.py's
KITTI_LEVELS, through the evaluator and the printed table): the GT filter, the devkit's
ignore rules on hand-built cases, the output, and the counts on real frames. The VOC rule
itself is tested in test_metrics.py."""

from __future__ import annotations

import collections
import json

import cv2
import numpy as np
import pytest

from distinajax.config import KITTI_CLASSES
from distinajax.data import read_kitti
from distinajax.data.csv_format import read_csv_dataset
from distinajax.evaluation.evaluator import DetectionEvaluator
from distinajax.evaluation.table import format_table
from distinajax.evaluation.voc_matching import (
    FP,
    IGNORED,
    KITTI_LEVELS,
    TP,
    gt_in_level,
    level_status,
)
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.inference.postprocess import to_detections

EASY, MODERATE, HARD = KITTI_LEVELS


def box(x: float, h: float, w: float = 20.0, y: float = 0.0) -> list[float]:
    """A box w wide and h tall with its top-left corner at (x, y)."""
    return [x, y, x + w, y + h]


def test_gt_filter_bounds_are_inclusive_and_nested():
    #            easy at the bounds     too low   occluded  truncated   unknown  NaN
    heights = np.array([40.0, 39.99, 25.0, 40.0, 40.0, 40.0, 60.0, 60.0])
    trunc = np.array([0.15, 0.0, 0.0, 0.0, 0.30, 0.151, 0.0, np.nan])
    occ = np.array([0, 0, 1, 2, 0, 0, 3, 0])
    assert gt_in_level(heights, trunc, occ, EASY).tolist() == [1, 0, 0, 0, 0, 0, 0, 0]
    assert gt_in_level(heights, trunc, occ, MODERATE).tolist() == [1, 1, 1, 0, 1, 1, 0, 0]
    assert gt_in_level(heights, trunc, occ, HARD).tolist() == [1, 1, 1, 1, 1, 1, 0, 0]


def test_level_status_relabels_the_paper_match():
    status = np.array([TP, TP, FP, FP, IGNORED])
    gt_index = np.array([0, 1, -1, -1, -1])
    boxes = np.array([box(0, 50), box(50, 50), box(100, 50), box(150, 30), box(200, 10)])
    out = level_status(status, gt_index, boxes, np.array([True, False]), min_height=40)
    # TP on an outside GT -> ignored; tall FP stays FP; FP below 40 px -> ignored.
    assert out.tolist() == [TP, IGNORED, FP, IGNORED, IGNORED]
    assert status.tolist() == [TP, TP, FP, FP, IGNORED]  # the input is not changed


def hand_built() -> tuple[Detections, GroundTruth]:
    """One image, class Car. GTs: A easy (50 px, visible), B only hard (30 px, occlusion 2,
    truncation 0.4), C in no level (occlusion 3). Detections, by score:
      d4 0.95 FP, 50 px tall        d1 0.90 on A       d2 0.80 on B      d3 0.70 on C
      d5 0.50 FP, 30 px tall        d6 0.40 FP, 10 px  d7 0.35 FP inside a DontCare region
      d8 0.30 duplicate on B (30 px)"""
    gt = GroundTruth(
        boxes=np.array([box(0, 50), box(100, 30), box(200, 60)], np.float32),
        labels=np.zeros(3, np.int32),
        distances=np.array([10.0, 20.0, 30.0], np.float32),
        ignore_boxes=np.array([[600, 0, 700, 100]], np.float32),
        truncation=np.array([0.0, 0.4, 0.0]),
        occlusion=np.array([0, 2, 3]),
    )
    det = Detections(
        boxes=np.array([box(400, 50), box(0, 50), box(100, 30), box(200, 60), box(450, 30),
                        box(500, 10), box(610, 50), box(101, 30)], np.float32),
        scores=np.array([0.95, 0.9, 0.8, 0.7, 0.5, 0.4, 0.35, 0.3], np.float32),
        labels=np.zeros(8, np.int32),
        distances=np.array([5.0, 11.0, 22.0, 33.0, 5.0, 5.0, 5.0, 21.0], np.float32),
    )  # fmt: skip
    return det, gt


def evaluate_one(det: Detections, gt: GroundTruth, **kw) -> dict:
    ev = DetectionEvaluator(1, ["Car"], **kw)
    ev.add(det, gt)
    return ev.compute()


def test_hand_built_counts_ap_and_distances_per_level():
    r = evaluate_one(*hand_built())
    # Paper protocol: every GT counts; ranking F T T T F F (d7 ignored by DontCare) F.
    assert (r["num_gt"], r["num_tp"], r["num_fp"], r["num_ignored"]) == (3, 3, 4, 1)
    assert r["mAP"] == pytest.approx(0.75)  # envelope 3/4 at every recall step
    assert r["distance"]["pooled"]["MAE"] == pytest.approx(2.0)
    lv = r["difficulty"]["levels"]
    assert r["difficulty"]["available"] and list(lv) == ["easy", "moderate", "hard"]
    expected = {  # (GT, GT ignored, TP, FP, ignored detections), AP, MAE
        # easy: only A; d2 d3 on outside GTs, d5 d6 d8 below 40 px, d7 DontCare. F T.
        "easy": ((1, 2, 1, 1, 6), 0.5, 1.0),
        # moderate: only A (B occluded 2); d5 and the duplicate d8 are 30 px: FPs. F T F F.
        "moderate": ((1, 2, 1, 3, 4), 0.5, 1.0),
        # hard: A and B; d3 on C and d6 (10 px) ignored, d7 DontCare. F T T F F.
        "hard": ((2, 1, 2, 3, 3), 2 / 3, 1.5),
    }
    for name, (counts, ap, mae) in expected.items():
        level = lv[name]
        got = tuple(level[k] for k in ("num_gt", "num_gt_outside", "num_tp", "num_fp",
                                       "num_ignored"))  # fmt: skip
        assert got == counts, name
        assert level["num_detections"] == 8
        assert level["AP"]["Car"] == pytest.approx(ap) and level["mAP"] == pytest.approx(ap)
        assert level["distance"]["pooled"]["MAE"] == pytest.approx(mae), name
        assert level["per_class"]["Car"]["num_tp"] == counts[2]
    assert (lv["easy"]["min_height"], lv["easy"]["max_occlusion"]) == (40.0, 0)
    assert lv["hard"]["max_truncation"] == 0.5
    json.dumps(r, allow_nan=False)


def test_levels_leave_the_paper_protocol_unchanged():
    det, gt = hand_built()
    with_levels = evaluate_one(det, gt)
    without = evaluate_one(det, gt, difficulties=())
    assert without["difficulty"] == {"available": False, "levels": {},
                                     "note": "no difficulty levels requested"}  # fmt: skip
    with_levels.pop("difficulty"), without.pop("difficulty")
    assert with_levels == without


def test_unknown_truncation_or_occlusion_reports_no_levels():
    det, gt = hand_built()
    plain = GroundTruth(gt.boxes, gt.labels, gt.distances, gt.ignore_boxes)  # a CSV frame
    empty = GroundTruth(np.zeros((0, 4)), [], [])  # no objects: nothing to know
    ev = DetectionEvaluator(1, ["Car"])
    ev.add(det, gt)
    ev.add(Detections(np.zeros((0, 4)), [], [], []), empty)
    assert ev.compute()["difficulty"]["available"]
    ev.add(det, plain)
    d = ev.compute()["difficulty"]
    assert not d["available"] and d["levels"] == {}
    assert "1 of 3 images" in d["note"] and "truncation/occlusion" in d["note"]
    assert "KITTI difficulty levels: n/a (1 of 3 images" in format_table(ev.compute())


def test_csv_frames_have_no_truncation_or_occlusion(tmp_path):
    assert cv2.imwrite(str(tmp_path / "a.png"), np.zeros((40, 100, 3), np.uint8))
    (tmp_path / "ann.csv").write_text("a.png,10,5,50,30,Car,12.5\n")
    (tmp_path / "classes.csv").write_text("Car,0\n")
    frames, _ = read_csv_dataset(tmp_path / "ann.csv", tmp_path / "classes.csv")
    assert frames[0].truncation is None and frames[0].occlusion is None
    assert not GroundTruth.from_annotation(frames[0]).difficulty_known


def test_printed_table_shows_the_levels():
    text = format_table(evaluate_one(*hand_built()))
    rows = {ln.split()[0]: ln.split() for ln in text.splitlines() if ln.strip()}
    assert "KITTI level" in text and "GT ignored" in text
    #                   mAP       MAE       MRE      RMSE      RMSLE   TPs GT ignored
    assert rows["easy"][1:3] == ["0.5000", "1.0000"] and rows["easy"][-3:] == ["1", "1", "2"]
    assert rows["hard"][1] == "0.6667" and rows["hard"][-3:] == ["2", "2", "1"]
    assert rows["all"][2] == "0.7500"  # "all (paper)": the paper protocol's mAP
    assert rows["Car"] == ["Car", "0.7500", "0.5000", "0.5000", "0.6667"]  # AP per level
    assert "min box height 40/25/25 px" in text and "max truncation 0.15/0.30/0.50" in text


def test_detection_heights_are_in_original_pixels():
    """A 30 px box on a canvas at scale 0.5 is 60 px in the image: an FP for easy."""
    canvas_box = np.array([[[100, 0, 120, 30]]], np.float32)
    decoded = {"boxes": canvas_box, "scores": np.array([[0.9]], np.float32),
               "labels": np.zeros((1, 1), np.int32), "distances": np.ones((1, 1), np.float32),
               "levels": np.full((1, 1), 3, np.int32)}  # fmt: skip
    (det,) = to_detections(decoded, np.array([0.5]), np.array([[400, 1000]]))
    assert det.boxes[0, 3] - det.boxes[0, 1] == 60.0
    gt = GroundTruth(np.array([box(0, 50)]), [0], [10.0], truncation=[0.0], occlusion=[0])
    easy = evaluate_one(det, gt)["difficulty"]["levels"]["easy"]
    assert (easy["num_fp"], easy["num_ignored"]) == (1, 0)


# --------------------------------------------------------------------------- real frames


def _expected_level_counts(sample) -> dict[str, collections.Counter]:
    """From the label files with plain Python, independent of the reader: per level, the
    objects of each class by the devkit's rule (height = y2 - y1 of the label)."""
    rules = {"easy": (40, 0, 0.15), "moderate": (25, 1, 0.30), "hard": (25, 2, 0.50)}
    counts = {name: collections.Counter() for name in rules}
    for path in sorted((sample / "label_2").glob("*.txt")):
        for ln in path.read_text().splitlines():
            f = ln.split()
            if not f or f[0] == "DontCare":
                continue
            height, trunc, occ = float(f[7]) - float(f[5]), float(f[1]), int(f[2])
            for name, (min_h, max_occ, max_trunc) in rules.items():
                if height >= min_h and occ <= max_occ and trunc <= max_trunc:
                    counts[name][f[0]] += 1
    return counts


@pytest.mark.real_data
def test_real_frames_counts_per_level(shared_data):
    sample = shared_data / "kitti_sample"
    expected = _expected_level_counts(sample)
    frames, _ = read_kitti(sample, verify_images=False)
    # A perfect detector: every GT found, so a level's TPs are exactly its objects.
    ev = DetectionEvaluator(len(KITTI_CLASSES), KITTI_CLASSES)
    for frame in frames:
        gt = GroundTruth.from_annotation(frame)
        n = len(gt)
        ev.add(Detections(gt.boxes, np.linspace(1, 0.5, n), gt.labels, gt.distances), gt)
    r = ev.compute(include_curves=False)
    assert r["num_gt"] == 95
    levels = r["difficulty"]["levels"]
    totals = {name: sum(c.values()) for name, c in expected.items()}
    # The sample's mix (checked by hand): most objects are moderate, some only hard.
    assert 0 < totals["easy"] < totals["moderate"] < totals["hard"] < 95
    for name, counter in expected.items():
        level = levels[name]
        got = {c: level["per_class"][c]["num_gt"] for c in KITTI_CLASSES}
        assert got == {c: counter[c] for c in KITTI_CLASSES}, name
        assert (level["num_gt"], level["num_gt_outside"]) == (totals[name], 95 - totals[name])
        assert (level["num_tp"], level["num_fp"]) == (totals[name], 0)
        assert level["num_ignored"] == 95 - totals[name]  # the hits on outside GTs
        assert all(level["AP"][c] == 1.0 for c in KITTI_CLASSES if counter[c])
        assert all(level["AP"][c] is None for c in KITTI_CLASSES if not counter[c])
