"""Evaluation protocol (evaluation/metrics.py, its evaluator, AP, table and plots) against
cases worked by hand; the distance metrics alone: test_distance_metrics.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from distinajax.evaluation import (
    DetectionEvaluator,
    Detections,
    GroundTruth,
    box_ioa,
    box_iou,
    evaluate,
    format_table,
    voc_ap,
)
from distinajax.evaluation.plots import plot_mae_by_distance, plot_mae_by_level, plot_pr_curves
from distinajax.evaluation.table import format_calibration

NAMES = ["Car", "Pedestrian", "Cyclist"]


def box(x: float, y: float = 0.0, s: float = 10.0) -> list[float]:
    """A square box of side s at (x, y)."""
    return [x, y, x + s, y + s]


def dets(boxes, scores, labels=None, distances=None, levels=None) -> Detections:
    n = len(boxes)
    return Detections(
        boxes=np.array(boxes, np.float32).reshape(-1, 4),
        scores=np.array(scores, np.float32),
        labels=np.zeros(n, np.int32) if labels is None else np.array(labels, np.int32),
        distances=np.full(n, 10.0, np.float32) if distances is None else np.array(distances),
        levels=levels,
    )


def gts(boxes, labels=None, distances=None, ignore=None) -> GroundTruth:
    m = len(boxes)
    return GroundTruth(
        boxes=np.array(boxes, np.float32).reshape(-1, 4),
        labels=np.zeros(m, np.int32) if labels is None else np.array(labels, np.int32),
        distances=np.full(m, 10.0, np.float32) if distances is None else np.array(distances),
        ignore_boxes=ignore,
    )


def run(pairs, num_classes: int = 1, **kw) -> dict:
    ev = DetectionEvaluator(num_classes, NAMES[:num_classes], **kw)
    for d, g in pairs:
        ev.add(d, g)
    return ev.compute()


def strict_json(results: dict) -> None:
    json.dumps(results, allow_nan=False)  # raises on NaN / numpy types


# --- boxes ----------------------------------------------------------------------------------


def test_box_overlaps():
    a = np.array([box(0)], np.float32)
    b = np.array([box(5), box(100)], np.float32)
    # Overlap 5x10 = 50; union 100 + 100 - 50 = 150.
    np.testing.assert_allclose(box_iou(a, b), [[50 / 150, 0.0]])
    # Intersection over a's own area: 50 / 100.
    np.testing.assert_allclose(box_ioa(a, b), [[0.5, 0.0]])
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 2)


# --- AP ---------------------------------------------------------------------------------------


def test_perfect_detections():
    gt_boxes = [box(0), box(20), box(40)]
    labels = [0, 1, 2]
    dist = [5.0, 12.5, 40.0]
    pairs = [
        (dets(gt_boxes, [0.9, 0.8, 0.7], labels, dist, [3, 4, 5]), gts(gt_boxes, labels, dist)),
        (dets([box(0)], [0.6], [0], [7.0], [3]), gts([box(0)], [0], [7.0])),
    ]
    r = run(pairs, num_classes=3)
    assert r["mAP"] == 1.0
    assert r["AP"] == {"Car": 1.0, "Pedestrian": 1.0, "Cyclist": 1.0}
    pooled = r["distance"]["pooled"]
    assert pooled == {"MAE": 0.0, "RMSE": 0.0, "MRE": 0.0, "RMSLE": 0.0, "delta1": 1.0,
                      "count": 4, "num_tp": 4}  # fmt: skip
    assert (r["num_gt"], r["num_tp"], r["num_fp"], r["num_detections"]) == (4, 4, 0, 4)
    assert r["classes_without_gt"] == []
    strict_json(r)


def test_hand_ranked_list_t_f_t_f_t():
    # 3 GT, 5 detections with falling scores; ranks 2 and 4 hit nothing -> T F T F T.
    g = gts([box(0), box(20), box(40)])
    d = dets([box(0), box(200), box(20), box(300), box(40)], [0.9, 0.8, 0.7, 0.6, 0.5])
    r = run([(d, g)])
    # rank  TP-cum  precision  recall
    #   1     1     1/1        1/3
    #   2     1     1/2        1/3
    #   3     2     2/3        2/3
    #   4     2     2/4        2/3
    #   5     3     3/5        3/3
    curve = r["pr_curves"]["Car"]
    np.testing.assert_allclose(curve["precision"], [1, 1 / 2, 2 / 3, 2 / 4, 3 / 5])
    np.testing.assert_allclose(curve["recall"], [1 / 3, 1 / 3, 2 / 3, 2 / 3, 1])
    # Envelope (max precision at recall >= r): r=1/3 -> 1, r=2/3 -> max(2/3, 1/2, 3/5) = 2/3,
    # r=1 -> 3/5. AP = 1/3 * 1 + 1/3 * 2/3 + 1/3 * 3/5 = (15 + 10 + 9) / 45 = 34/45.
    assert r["AP"]["Car"] == pytest.approx(34 / 45, abs=1e-12)
    assert r["mAP"] == pytest.approx(34 / 45, abs=1e-12)
    assert (r["num_tp"], r["num_fp"]) == (3, 2)


def test_voc_ap_envelope_direct():
    # recall [0.5, 0.5, 1.0], precision [1, 0.5, 2/3]: the dip to 0.5 is lifted by the
    # envelope to [1, 2/3, 2/3]. Recall steps 0 -> 0.5 (at precision 1) and 0.5 -> 1 (at 2/3):
    # AP = 0.5 * 1 + 0.5 * 2/3 = 5/6.
    assert voc_ap(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(5 / 6)
    assert voc_ap(np.zeros(0), np.zeros(0)) == 0.0


def test_duplicate_is_false_positive():
    # GT A, B; detections: A (0.9), A again (0.8), B (0.7) -> T F T.
    # precision [1, 1/2, 2/3], recall [1/2, 1/2, 1]; AP = 1/2 * 1 + 1/2 * 2/3 = 5/6.
    g = gts([box(0), box(50)])
    d = dets([box(0), box(0.5), box(50)], [0.9, 0.8, 0.7])
    r = run([(d, g)])
    assert r["AP"]["Car"] == pytest.approx(5 / 6)
    assert (r["num_tp"], r["num_fp"]) == (1 + 1, 1)


def test_voc_rule_max_iou_gt_already_matched_is_fp():
    # GT1 = [0,0,10,10], GT2 = [2,0,12,10]. det2 = [0.5,0,10.5,10]:
    #   IoU(det2, GT1) = 95 / 105 = 0.905, IoU(det2, GT2) = 85 / 115 = 0.739 (>= 0.5 too).
    # VOC takes the max-IoU GT (GT1), already matched by det1 -> FP; GT2 is not tried.
    g = gts([box(0), box(2)])
    d = dets([box(0), box(0.5)], [0.9, 0.8])
    r = run([(d, g)])
    assert (r["num_tp"], r["num_fp"]) == (1, 1)
    # precision [1, 1/2], recall [1/2, 1/2] -> AP = 1/2 * 1.
    assert r["AP"]["Car"] == pytest.approx(0.5)


def test_iou_threshold_is_inclusive():
    # det [0,0,10,10] vs GT [0,0,15,10]: IoU = 100 / 150 = 2/3. Threshold 2/3 -> TP; above -> FP.
    g = gts([[0, 0, 15, 10]])
    d = dets([box(0)], [0.9])
    assert run([(d, g)], iou_threshold=2 / 3)["num_tp"] == 1
    assert run([(d, g)], iou_threshold=0.7)["num_tp"] == 0


def test_wrong_class_is_fp_and_class_without_gt_left_out():
    # Image: a Car GT with a correct Car detection, plus a Pedestrian detection on the same box.
    g = gts([box(0)], [0])
    d = dets([box(0), box(0)], [0.9, 0.95], [0, 1])
    r = run([(d, g)], num_classes=3)
    assert r["AP"]["Car"] == 1.0
    # Pedestrian and Cyclist have no GT: AP None, out of mAP (mean over Car only).
    assert r["AP"]["Pedestrian"] is None and r["AP"]["Cyclist"] is None
    assert r["classes_without_gt"] == ["Pedestrian", "Cyclist"]
    assert r["per_class"]["Pedestrian"]["num_fp"] == 1
    assert r["per_class"]["Pedestrian"]["has_gt"] is False
    assert r["mAP"] == 1.0
    assert r["pr_curves"]["Pedestrian"] == {"precision": [], "recall": []}

    # Only the wrong-class detection: Car has GT but no detection -> AP 0, and mAP 0.
    r = run([(dets([box(0)], [0.9], [1]), g)], num_classes=3)
    assert r["AP"]["Car"] == 0.0 and r["mAP"] == 0.0
    assert r["num_fp"] == 1 and r["num_tp"] == 0


def test_dontcare_detection_is_neither_tp_nor_fp():
    # GT A, B; detections A (0.9), X on a DontCare region (0.8), B (0.7).
    g_dc = gts([box(0), box(50)], ignore=[box(200, s=20)])
    d = dets([box(0), box(205), box(50)], [0.9, 0.8, 0.7])
    r = run([(d, g_dc)])
    # X is dropped: ranked list T T -> AP 1.
    assert r["AP"]["Car"] == 1.0
    assert (r["num_tp"], r["num_fp"], r["num_ignored"], r["num_detections"]) == (2, 0, 1, 3)
    # Same as removing X altogether.
    r_removed = run([(dets([box(0), box(50)], [0.9, 0.7]), g_dc)])
    assert r_removed["AP"] == r["AP"]
    # Without the DontCare region X is an FP: T F T -> AP 5/6.
    r_plain = run([(d, gts([box(0), box(50)]))])
    assert r_plain["AP"]["Car"] == pytest.approx(5 / 6)


def test_dontcare_criterion_iof_vs_iou():
    # Detection [100,100,110,110] inside DontCare [90,90,150,150]:
    #   intersection over the detection's area = 100 / 100 = 1 -> ignored under "iof" (default);
    #   IoU = 100 / 3600 = 0.028 -> still an FP under "iou".
    g = gts([box(0)], ignore=[[90, 90, 150, 150]])
    d = dets([box(0), box(100, 100)], [0.9, 0.8])
    r_iof = run([(d, g)])
    r_iou = run([(d, g)], ignore_criterion="iou")
    assert (r_iof["num_fp"], r_iof["num_ignored"]) == (0, 1)
    assert (r_iou["num_fp"], r_iou["num_ignored"]) == (1, 0)
    # Half inside ([80,100,100,120], DontCare starts at x=90): iof = 10*20 / (20*20) = 0.5 ->
    # ignored (threshold inclusive).
    r_half = run([(dets([[80, 100, 100, 120]], [0.9]), g)])
    assert r_half["num_ignored"] == 1


def test_true_positive_on_dontcare_stays_tp():
    # A GT inside a DontCare region: its detection is a TP (DontCare only drops non-TPs).
    g = gts([box(100, 100)], ignore=[[90, 90, 150, 150]])
    r = run([(dets([box(100, 100)], [0.9]), g)])
    assert (r["num_tp"], r["num_ignored"], r["AP"]["Car"]) == (1, 0, 1.0)


def test_ranking_is_global_and_stable_across_images():
    # Image 1: one GT and its TP at score 0.5. Image 2: no GT, one detection at score 0.5.
    tp_image = (dets([box(0)], [0.5]), gts([box(0)]))
    fp_image = (dets([box(0)], [0.5]), gts([]))
    # Equal scores keep the order of add(): FP first -> F T -> precision [0, 1/2],
    # recall [0, 1] -> AP = 1 * 1/2.
    assert run([fp_image, tp_image])["AP"]["Car"] == pytest.approx(0.5)
    # TP first -> T F -> recall reaches 1 at precision 1 -> AP 1.
    assert run([tp_image, fp_image])["AP"]["Car"] == 1.0
    # An FP with a higher score in another image goes first whatever the add order.
    fp_high = (dets([box(0)], [0.9]), gts([]))
    assert run([tp_image, fp_high])["AP"]["Car"] == pytest.approx(0.5)


def test_image_without_gt_or_detections():
    r = run([(dets([], []), gts([]))], num_classes=3)
    assert r["mAP"] is None
    assert all(v is None for v in r["AP"].values())
    assert r["classes_without_gt"] == NAMES
    assert r["distance"]["pooled"]["count"] == 0
    assert all(r["distance"]["pooled"][k] is None for k in ("MAE", "RMSE", "MRE", "RMSLE"))
    assert r["by_distance_bin"] == []
    assert (r["num_images"], r["num_gt"], r["num_detections"]) == (1, 0, 0)
    strict_json(r)
    text = format_table(r)
    assert "n/a" in text


def test_detections_without_gt_are_all_fp():
    r = run([(dets([box(0), box(30)], [0.9, 0.3], [0, 1]), gts([]))], num_classes=2)
    assert (r["num_fp"], r["num_tp"]) == (2, 0)
    assert r["mAP"] is None  # no class has GT
    assert r["distance"]["pooled"] == {**{k: None for k in
                                          ("MAE", "RMSE", "MRE", "RMSLE", "delta1")},
                                       "count": 0, "num_tp": 0}  # fmt: skip
    strict_json(r)


def test_bad_labels_raise():
    ev = DetectionEvaluator(2, ["a", "b"])
    with pytest.raises(ValueError, match="labels"):
        ev.add(dets([box(0)], [0.9], [2]), gts([]))
    with pytest.raises(ValueError, match="labels"):
        ev.add(dets([], []), gts([box(0)], [-1]))


def test_evaluator_reports_calibration_only_when_asked():
    det = Detections(boxes=[[0, 0, 10, 10], [20, 0, 30, 10]], scores=[0.9, 0.8],
                     labels=[0, 0], distances=[11.0, 25.0], sigmas=[2.0, 1.0])
    gt = GroundTruth(boxes=[[0, 0, 10, 10], [20, 0, 30, 10]], labels=[0, 0],
                     distances=[10.0, 20.0], truncation=[0, 0], occlusion=[0, 0])
    ev = DetectionEvaluator(1, ["Car"], distance_uncertainty="laplace")
    ev.add(det, gt)
    cal = ev.compute()["calibration"]
    # |err| 1 with b 2 (inside 50 %: 1.39), |err| 5 with b 1 (outside 90 %: 2.30)
    assert cal["coverage"] == {"50": 0.5, "90": 0.5} and cal["count"] == 2
    assert "in 50% int." in format_calibration({"calibration": cal})
    plain = DetectionEvaluator(1, ["Car"])
    plain.add(det, gt)
    assert "calibration" not in plain.compute()
    with pytest.raises(ValueError, match="distance_uncertainty='beta'"):
        DetectionEvaluator(1, ["Car"], distance_uncertainty="beta")


def test_distance_uses_matched_gt():
    # Two GT at 10 m and 30 m; detections predict 12 and 27. Only TPs count; the FP's distance
    # (99) is not used. Per class and pooled agree with one class.
    g = gts([box(0), box(50)], distances=[10.0, 30.0])
    d = dets([box(50), box(0), box(300)], [0.9, 0.8, 0.7], distances=[27.0, 12.0, 99.0])
    r = run([(d, g)])
    pooled = r["distance"]["pooled"]
    assert pooled["MAE"] == pytest.approx((3 + 2) / 2)
    assert pooled["MRE"] == pytest.approx((3 / 30 + 2 / 10) / 2)
    assert pooled["count"] == 2
    assert r["distance"]["per_class"]["Car"] == pooled
    assert r["per_class"]["Car"]["MAE"] == pytest.approx(2.5)


# --- breakdowns -----------------------------------------------------------------------------


def test_by_distance_bin_and_by_level():
    # Five GT at 3, 7, 8, 12, 17 m; the one at 17 m is missed.
    # TPs (d, d_hat, level): (3, 4, P3), (7, 5, P3), (8, 8, P4), (12, 12, unknown).
    g = gts([box(0), box(20), box(40), box(60), box(80)], distances=[3.0, 7.0, 8.0, 12.0, 17.0])
    d = dets([box(0), box(20), box(40), box(60)], [0.9, 0.8, 0.7, 0.6],
             distances=[4.0, 5.0, 8.0, 12.0], levels=[3, 3, 4, -1])  # fmt: skip
    r = run([(d, g)])
    bins = r["by_distance_bin"]
    assert [(b["lo"], b["hi"]) for b in bins] == [(0, 5), (5, 10), (10, 15), (15, 20)]
    assert [b["num_gt"] for b in bins] == [1, 2, 1, 1]
    assert [b["num_tp"] for b in bins] == [1, 2, 1, 0]
    # [0,5): |4-3| = 1.  [5,10): (|5-7| + |8-8|) / 2 = 1.  [10,15): 0.  [15,20): no TP.
    assert [b["MAE"] for b in bins] == [1.0, 1.0, 0.0, None]
    assert [b["recall"] for b in bins] == [1.0, 1.0, 1.0, 0.0]
    lv = r["by_level"]
    assert list(lv) == ["3", "4", "5", "6", "7", "unknown"]
    # P3: (1 + 2) / 2 = 1.5 over 2 TPs; P4: 0 over 1; P5..P7 empty; unknown: 0 over 1.
    assert (lv["3"]["MAE"], lv["3"]["count"]) == (1.5, 2)
    assert (lv["4"]["MAE"], lv["4"]["count"]) == (0.0, 1)
    assert (lv["5"]["MAE"], lv["5"]["count"]) == (None, 0)
    assert (lv["unknown"]["MAE"], lv["unknown"]["count"]) == (0.0, 1)
    strict_json(r)


def test_compute_without_curves_and_evaluate_helper():
    g = gts([box(0)])
    d = dets([box(0)], [0.9])
    r = evaluate([d], [g], 1, ["Car"], include_curves=False)
    assert "pr_curves" not in r and r["mAP"] == 1.0
    with pytest.raises(ValueError):
        evaluate([d], [], 1)


def test_format_table_columns():
    r = run([(dets([box(0)], [0.9], distances=[11.0]), gts([box(0)], distances=[10.0]))])
    text = format_table(r, mit_seconds=0.0421)
    header = text.splitlines()[0].split()
    assert header == ["mAP", "MAE", "MRE", "RMSE", "RMSLE", "MIT"]
    assert text.splitlines()[2].split() == ["1.0000", "1.0000", "0.1000", "1.0000",
                                            f"{abs(math.log(12 / 11)):.4f}", "0.0421"]  # fmt: skip
    assert "Car" in text and "TPs" in text
    assert format_table(r).splitlines()[2].split()[-1] == "n/a"


# --- plots ----------------------------------------------------------------------------------


def test_plots_write_png(tmp_path):
    g = gts([box(0), box(20), box(40)], [0, 0, 1], distances=[4.0, 16.0, 33.0])
    d = dets([box(0), box(20), box(200), box(40)], [0.9, 0.8, 0.7, 0.6], [0, 0, 0, 1],
             distances=[5.0, 14.0, 50.0, 30.0], levels=[3, 4, 5, 5])  # fmt: skip
    r = run([(d, g)], num_classes=3)
    for fn, name in [(plot_pr_curves, "pr.png"), (plot_mae_by_distance, "bins.png"),
                     (plot_mae_by_level, "sub/levels.png")]:  # fmt: skip
        path = fn(r, tmp_path / name)
        with open(path, "rb") as f:
            data = f.read()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    # Empty results still plot.
    empty = run([(dets([], []), gts([]))])
    plot_mae_by_distance(empty, tmp_path / "e1.png")
    plot_pr_curves(empty, tmp_path / "e2.png")
    with pytest.raises(ValueError, match="pr_curves"):
        plot_pr_curves({"AP": {}}, tmp_path / "x.png")
