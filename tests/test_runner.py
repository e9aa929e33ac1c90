"""The evaluation runner: oracle consistency of the two distance paths, and evaluate_run
end to end on a tiny trained run."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.anchors import AnchorGenerator
from distinajax.evaluation.metrics import DetectionEvaluator, Detections, GroundTruth
from distinajax.evaluation.nms_free import distance_stats, per_object_predictions, reduce_stats
from distinajax.matching import Matcher

CANVAS = (64, 192)
NAMES = ("Car", "Pedestrian", "Cyclist")
B, M = 4, 7


def _oracle_inputs(anchors: np.ndarray, seed: int = 3) -> tuple[dict, dict]:
    """GT boxes near random anchors (distinct boxes), some too small for any anchor, one with
    distance 0, an image without objects, DontCare regions; random network outputs."""
    rng = np.random.default_rng(seed)
    a = anchors.shape[0]
    h, w = CANVAS
    boxes = np.zeros((B, M, 4), np.float32)
    labels = np.full((B, M), -1, np.int32)
    dists = np.zeros((B, M), np.float32)
    valid = np.zeros((B, M), bool)
    for i, n in enumerate((7, 5, 0, 3)):
        for j in range(n):
            box = anchors[rng.integers(a)].astype(np.float64)
            size = np.tile(box[2:] - box[:2], 2)
            boxes[i, j] = np.clip(box + rng.uniform(-0.1, 0.1, 4) * size, 0, [w, h, w, h])
            labels[i, j] = rng.integers(len(NAMES))
            dists[i, j] = rng.uniform(3.0, 50.0)
            valid[i, j] = True
    boxes[0, 6] = [10.0, 10.0, 15.0, 14.0]  # no anchor
    boxes[1, 4] = [150.0, 40.0, 153.0, 44.0]  # no anchor
    dists[3, 1] = 0.0  # no usable reference: left out by both paths
    ignore = np.zeros((B, 2, 4), np.float32)
    ignore[1] = [[0, 0, 50, 64], [100, 0, 192, 30]]
    batch = {
        "boxes": boxes, "labels": labels, "distances": dists, "box_valid": valid,
        "ignore_boxes": ignore, "ignore_valid": np.tile([[True, True]], (B, 1)),
        "valid": np.ones((B,), bool),
    }  # fmt: skip
    outputs = {
        "cls_logits": rng.normal(0.0, 2.0, (B, a, len(NAMES))).astype(np.float32),
        "box_deltas": np.zeros((B, a, 4), np.float32),
        "distance": rng.uniform(1.0, 55.0, (B, a)).astype(np.float32),
    }
    return outputs, batch


def test_oracle_detections_give_the_nms_free_metrics():
    """Detections = the GT boxes themselves (score 1) carrying the NMS-free per-object
    prediction, for the objects that have an anchor: the paper protocol then matches each to
    its own GT, so its pooled distance metrics must equal the NMS-free ones."""
    anchors = AnchorGenerator()(CANVAS).boxes
    matcher = Matcher(0.5, 0.4)
    outputs, batch = _oracle_inputs(anchors)
    pred, has = jax.device_get(per_object_predictions(outputs, batch, anchors, matcher))
    nms_free = reduce_stats(jax.device_get(distance_stats(outputs, batch, anchors, matcher)))

    ev = DetectionEvaluator(len(NAMES), NAMES)
    for i in range(B):
        v = batch["box_valid"][i]
        keep = v & has[i]
        ev.add(
            Detections(batch["boxes"][i][keep], np.ones(keep.sum()), batch["labels"][i][keep],
                       pred[i][keep]),
            GroundTruth(batch["boxes"][i][v], batch["labels"][i][v], batch["distances"][i][v],
                        batch["ignore_boxes"][i]),
        )  # fmt: skip
    res = ev.compute(include_curves=False)
    pooled = res["distance"]["pooled"]
    n_has = int((has & batch["box_valid"]).sum())
    assert res["num_tp"] == n_has  # every oracle detection is a TP
    assert nms_free["missed"] == 2 and nms_free["count"] == n_has - 1  # minus distance 0
    assert pooled["count"] == nms_free["count"]
    for k in ("MAE", "RMSE", "MRE", "RMSLE", "delta1"):
        assert pooled[k] == pytest.approx(nms_free[k], rel=1e-5), k


# ------------------------------------------------------------------------------ end to end


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A 2-step tiny run on 10 generated frames (test split: 2 frames, one eval batch)."""
    from distinajax.data import synthetic
    from distinajax.training.loop import train_and_evaluate

    root = tmp_path_factory.mktemp("runner_data")
    synthetic.generate(root, frames=10, seed=16)
    cfg = config_lib.load_preset("tiny")
    cfg = config_lib.replace(cfg, data={"root": str(root), "synthetic_frames": 10},
                             train={"max_steps": 2, "log_every": 1, "progress": False})
    workdir = tmp_path_factory.mktemp("runner_run")
    train_and_evaluate(cfg, workdir, log=lambda s: None)
    return workdir


@pytest.fixture(scope="module")
def evaluated(trained_run):
    from distinajax.evaluation.runner import evaluate_run

    lines: list[str] = []
    results = evaluate_run(trained_run, checkpoint="best", split="test", log=lines.append)
    return trained_run, results, "\n".join(lines)


def test_evaluate_run_writes_results_json(evaluated):
    workdir, results, _ = evaluated
    path = workdir / "eval_test" / "results.json"
    saved = json.loads(path.read_text())
    for key in ("mAP", "AP", "per_class", "distance", "by_distance_bin", "by_level",
                "num_images", "num_gt", "num_tp", "settings", "nms_free",
                "pinhole_baseline", "timing", "run"):
        assert key in saved, key
    assert "pr_curves" not in saved  # curves go to the plot only
    assert saved["num_images"] == saved["run"]["frames"] == 2
    assert saved["run"]["step"] == 2 and saved["run"]["split"] == "test"
    assert set(saved["nms_free"]) >= {"MAE", "RMSE", "MRE", "RMSLE", "count", "missed"}
    assert saved["nms_free"]["count"] + saved["nms_free"]["missed"] > 0
    assert set(saved["distance"]["pooled"]) >= {"MAE", "RMSE", "MRE", "RMSLE", "count"}


def test_evaluate_run_timing_present(evaluated):
    _, results, _ = evaluated
    t = results["timing"]
    # Two test frames make one batch: the runner times it again once compiled.
    assert t is not None and t["mean_seconds_per_image"] > 0
    assert t["batch_size"] == 2 and t["timed_batches"] == 1


def test_evaluate_run_plots_are_png(evaluated):
    workdir, _, _ = evaluated
    for name in ("pr_curves.png", "mae_by_distance.png", "mae_by_level.png"):
        data = (workdir / "eval_test" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000, name


def test_evaluate_run_prints_the_table(evaluated):
    _, _, text = evaluated
    for word in ("mAP", "MAE", "MRE", "RMSE", "RMSLE", "MIT", "NMS-free", "pinhole",
                 "ms/image", "results.json"):
        assert word in text, word
