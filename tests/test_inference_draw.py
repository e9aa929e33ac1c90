"""Painting detections (inference/draw.py): boxes and labels, the distance text with its
sigma, and the sigma in predict's records."""

from __future__ import annotations

import numpy as np
import pytest

from distinajax.inference.detections import Detections, GroundTruth
from distinajax.inference.draw import (
    GT_COLOR,
    class_color,
    detection_text,
    draw_detections,
    format_distance,
)


def test_draw_detections_paints_box_and_label():
    img = np.full((120, 400, 3), 40, np.uint8)
    det = Detections(boxes=[[100.0, 50.0, 200.0, 110.0], [0.0, 0.0, 30.0, 20.0]],
                     scores=[0.9, 0.5], labels=[0, 3], distances=[12.34, 3.0])
    gt = GroundTruth(boxes=[[300.0, 30.0, 380.0, 80.0]], labels=[1], distances=[20.0])
    out = draw_detections(img, det, ["Car", "Van", "Truck", "Pedestrian"], ground_truth=gt)
    assert out.shape == img.shape and np.array_equal(img, np.full_like(img, 40))  # a copy
    assert tuple(out[80, 100]) == class_color(0)  # left edge of the Car box
    assert tuple(out[110, 150]) == class_color(0)  # bottom edge
    assert tuple(out[55, 340]) == (40, 40, 40)  # inside the GT box: untouched
    assert tuple(out[55, 300]) == GT_COLOR  # its left edge
    # Labels: filled in the class colour above the box / inside at the image top.
    label = out[30:50, 100:200].reshape(-1, 3)
    assert np.sum(np.all(label == class_color(0), axis=1)) > 200
    assert np.sum(np.all(out[0:20, 0:60].reshape(-1, 3) == class_color(3), axis=1)) > 50
    assert tuple(out[115, 10]) == (40, 40, 40)  # far from everything: untouched
    assert detection_text("Car", 0.9, 12.34) == "Car 0.90 12.3 m"
    assert format_distance(float("nan")) == "? m"


def test_painted_and_written_sigma():
    assert format_distance(12.34, 1.06) == "12.3 \u00b1 1.1 m"
    assert detection_text("Car", 0.87, 12.34, 1.06) == "Car 0.87 12.3 \u00b1 1.1 m"
    assert format_distance(12.34, float("nan")) == "12.3 m"
    assert format_distance(float("nan"), 1.0) == "? m"
    det = Detections([[10, 30, 120, 90]], [0.9], [0], [12.3], sigmas=[1.1])
    image = np.zeros((100, 200, 3), np.uint8)
    with_sigma = draw_detections(image, det, ["Car"])
    without = draw_detections(image, Detections([[10, 30, 120, 90]], [0.9], [0], [12.3]),
                              ["Car"])
    assert with_sigma.shape == image.shape and not np.array_equal(with_sigma, without)

    from distinajax.inference.predictor import detection_records

    (rec,) = detection_records(det, ["Car"])
    assert rec["sigma"] == pytest.approx(1.1, abs=1e-3)
    (plain,) = detection_records(Detections([[0, 0, 5, 5]], [0.9], [0], [12.3]), ["Car"])
    assert "sigma" not in plain
