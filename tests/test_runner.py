"""The evaluation runner: oracle consistency of the two distance paths, and evaluate_run
end to end on a tiny trained run, checked against an independent scoring of the same
checkpoint's predictions (predict.py's path), its plots against their inputs and its
printed tables against results.json; a tiny run with distance uncertainty evaluated with the
calibration keys."""

from __future__ import annotations

import json
import math
import re

import cv2
import jax
import numpy as np
import pytest
from conftest import FULL_WIDTH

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
    # At ResNet-18's full width: after 2 steps the tiny preset's quarter-width backbone
    # detects nothing yet, and these tests need true and false positives.
    cfg = config_lib.replace(cfg, data={"root": str(root), "synthetic_frames": 10},
                             model=FULL_WIDTH,
                             train={"max_steps": 2, "log_every": 1, "progress": False})
    workdir = tmp_path_factory.mktemp("runner_run")
    train_and_evaluate(cfg, workdir, log=lambda s: None)
    return workdir, root


@pytest.fixture(scope="module")
def evaluated(trained_run):
    from distinajax.evaluation.runner import evaluate_run

    workdir, _ = trained_run
    lines: list[str] = []
    results = evaluate_run(workdir, checkpoint="best", split="test", log=lines.append)
    saved = json.loads((workdir / "eval_test" / "results.json").read_text())
    return workdir, results, saved, "\n".join(lines)


@pytest.fixture(scope="module")
def predicted(trained_run):
    """The test frames (read from the split file) and the best checkpoint's detections of
    them through predict.py's Predictor: its own preprocessing (`preprocess_image` of the
    decoded image, not the grain pipeline), forward pass and decode, at the eval thresholds."""
    from distinajax.data.kitti import read_kitti
    from distinajax.inference.predictor import Predictor

    workdir, root = trained_run
    config = config_lib.load(workdir / "config.json")
    ec, dc = config.eval, config.data
    ids = (root / "test.txt").read_text().split()
    frames, _ = read_kitti(root, dc.classes, dc.class_map, dc.distance_target, frame_ids=ids)
    predictor = Predictor(workdir, "best", score_threshold=ec.score_threshold,
                          nms_iou=ec.nms_iou, max_detections=ec.max_detections)
    images = [cv2.cvtColor(cv2.imread(f.image_path), cv2.COLOR_BGR2RGB) for f in frames]
    return config, frames, list(predictor.predict(images)), predictor.step


def _box_overlap(box: np.ndarray, others: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(IoU, intersection over the area of `box`) of one box against [N, 4], in float64."""
    b, o = box.astype(np.float64), others.astype(np.float64).reshape(-1, 4)
    w = np.clip(np.minimum(b[2], o[:, 2]) - np.maximum(b[0], o[:, 0]), 0, None)
    h = np.clip(np.minimum(b[3], o[:, 3]) - np.maximum(b[1], o[:, 1]), 0, None)
    inter = w * h
    area_b = max(b[2] - b[0], 0) * max(b[3] - b[1], 0)
    area_o = np.clip(o[:, 2] - o[:, 0], 0, None) * np.clip(o[:, 3] - o[:, 1], 0, None)
    union = area_b + area_o - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1), 0)
    return iou, inter / area_b if area_b > 0 else np.zeros_like(inter)


def _score_by_hand(frames, detections, num_classes: int, pinhole_focal_heights):
    """The paper protocol written out directly, one detection at a time: the VOC rule (the
    max-IoU GT of the class, a TP when >= 0.5 and still free), a non-TP inside DontCare
    (>= 0.5 of its own area) dropped, all-point AP per class with GT, distance errors of
    the TPs (and of the pinhole prior f * H_class / h_box on the same TPs)."""
    ranked: list[list[tuple[float, bool]]] = [[] for _ in range(num_classes)]
    pairs, ignored = [], 0  # (predicted, pinhole, GT distance) per TP
    for frame, det in zip(frames, detections, strict=True):
        taken: set[int] = set()
        for k in np.argsort(-det.scores, kind="stable"):
            c = int(det.labels[k])
            same = np.flatnonzero(frame.labels == c)
            iou = _box_overlap(det.boxes[k], frame.boxes[same])[0]
            j = int(same[np.argmax(iou)]) if same.size else -1
            if j >= 0 and iou.max() >= 0.5 and j not in taken:
                taken.add(j)
                ranked[c].append((float(det.scores[k]), True))
                h_box = max(float(det.boxes[k, 3] - det.boxes[k, 1]), 1.0)
                pairs.append((float(det.distances[k]),
                              pinhole_focal_heights(frame, c) / h_box, float(frame.distances[j])))
            elif frame.ignore_boxes.size and \
                    _box_overlap(det.boxes[k], frame.ignore_boxes)[1].max() >= 0.5:
                ignored += 1
            else:
                ranked[c].append((float(det.scores[k]), False))
    num_gt = np.bincount(np.concatenate([f.labels for f in frames]), minlength=num_classes)
    ap = {}
    for c in range(num_classes):
        if num_gt[c] == 0:
            continue
        # Python's sort is stable: equal scores stay in (image, rank in image) order.
        tp = np.array([t for _, t in sorted(ranked[c], key=lambda x: -x[0])], bool)
        hits = np.cumsum(tp)
        precision, recall = hits / np.arange(1, tp.size + 1), hits / num_gt[c]
        prev, total = 0.0, 0.0
        for i in range(tp.size):
            if tp[i]:  # recall rises here: add that step times the best precision to come
                total += (recall[i] - prev) * precision[i:].max()
                prev = recall[i]
        ap[c] = total
    pred, pinhole, gt = np.array(pairs, np.float64).reshape(-1, 3).T
    return {
        "AP": ap, "num_tp": sum(t for r in ranked for _, t in r),
        "num_fp": sum(not t for r in ranked for _, t in r), "num_ignored": ignored,
        "num_gt": int(num_gt.sum()),
        "MAE": np.mean(np.abs(pred - gt)), "RMSE": np.sqrt(np.mean((pred - gt) ** 2)),
        "MRE": np.mean(np.abs(pred - gt) / gt), "pinhole_MAE": np.mean(np.abs(pinhole - gt)),
    }  # fmt: skip


def test_results_json_equals_an_independent_scoring_of_the_predictions(evaluated, predicted):
    """results.json holds the numbers a direct scoring of what predict.py finds with the same
    checkpoint gives: a wrong checkpoint, split, frame order, padding element counted,
    scale back to original pixels or matching rule in the runner would change them."""
    from distinajax.evaluation.runner import KITTI_MEAN_HEIGHTS

    _, _, saved, _ = evaluated
    config, frames, detections, step = predicted
    names = list(config.data.classes)

    def focal_height(frame, c: int) -> float:
        return float(frame.calib_p2[0, 0]) * KITTI_MEAN_HEIGHTS[names[c]]

    own = _score_by_hand(frames, detections, len(names), focal_height)
    assert own["num_tp"] > 0 and own["num_fp"] > 0  # both kinds, so the counts say something
    assert saved["run"] == {**saved["run"], "step": step, "split": "test", "frames": 2}
    assert saved["num_images"] == len(frames) == 2
    assert saved["num_detections"] == sum(len(d) for d in detections)
    for key in ("num_gt", "num_tp", "num_fp", "num_ignored"):
        assert saved[key] == own[key], key
    assert {n: v for n, v in saved["AP"].items() if v is not None} == pytest.approx(
        {names[c]: v for c, v in own["AP"].items()}, rel=1e-6)
    assert saved["mAP"] == pytest.approx(np.mean(list(own["AP"].values())), rel=1e-6)
    pooled = saved["distance"]["pooled"]
    assert pooled["count"] == own["num_tp"]
    for key in ("MAE", "RMSE", "MRE"):
        assert pooled[key] == pytest.approx(own[key], rel=1e-5), key
    pinhole = saved["pinhole_baseline"]["distance"]["pooled"]
    assert pinhole["MAE"] == pytest.approx(own["pinhole_MAE"], rel=1e-5)
    # The NMS-free path sees every test object with a distance: found or missed.
    with_distance = sum(int(np.sum(f.distances > 0)) for f in frames)
    assert saved["nms_free"]["count"] + saved["nms_free"]["missed"] == with_distance
    assert "pr_curves" not in saved  # the curves go to the plot only


def test_evaluate_run_timing_present(evaluated):
    _, results, _, _ = evaluated
    t = results["timing"]
    # Two test frames make one batch: the runner times it again once compiled.
    assert t is not None and t["mean_seconds_per_image"] > 0
    assert t["batch_size"] == 2 and t["timed_batches"] == 1


def _pixels(path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image


def test_plots_show_the_results_and_change_with_them(evaluated, tmp_path):
    """Each PNG is the drawing of this evaluation's numbers (redrawn from the returned
    results it is pixel-identical), and other numbers draw other pixels."""
    import copy

    from distinajax.evaluation import plots

    workdir, results, _, _ = evaluated
    first_bin = next(i for i, r in enumerate(results["by_distance_bin"]) if r["count"])
    level = next(k for k, v in results["by_level"].items() if v["count"])
    changes = {
        "pr_curves": lambda r: r["pr_curves"]["Car"].update(
            precision=[1.0] * len(r["pr_curves"]["Car"]["precision"])),
        "mae_by_distance": lambda r: r["by_distance_bin"][first_bin].update(
            MAE=2 * r["by_distance_bin"][first_bin]["MAE"] + 1),
        "mae_by_level": lambda r: r["by_level"][level].update(
            MAE=2 * r["by_level"][level]["MAE"] + 1),
    }
    for name, change in changes.items():
        draw = getattr(plots, f"plot_{name}")
        written = _pixels(workdir / "eval_test" / f"{name}.png")
        again = _pixels(draw(results, tmp_path / f"{name}.png"))
        np.testing.assert_array_equal(written, again, err_msg=name)
        other = copy.deepcopy(results)
        change(other)
        changed = _pixels(draw(other, tmp_path / f"{name}_changed.png"))
        assert changed.shape != written.shape or np.any(changed != written), name


def _numbers(line: str) -> list[str]:
    return re.findall(r"-?\d+\.\d+|-?\d+|n/a", line)


def test_printed_tables_hold_the_numbers_of_results_json(evaluated):
    workdir, _, saved, text = evaluated
    everything = text.splitlines()
    # the KITTI-level block comes after the paper protocol's tables and repeats class names
    assert saved["difficulty"]["available"], saved["difficulty"]
    cut = next(i for i, x in enumerate(everything) if x.startswith("KITTI level"))
    lines, level_lines = everything[:cut], everything[cut:]

    def row(prefix: str, where: list[str] | None = None) -> list[str]:
        (line,) = [x for x in (lines if where is None else where) if x.startswith(prefix)]
        return _numbers(line[len(prefix):])

    def value(x, digits: int) -> str:
        return "n/a" if x is None else f"{x:.{digits}f}"

    pooled = saved["distance"]["pooled"]
    header = lines.index(next(x for x in lines if x.split()[:2] == ["mAP", "MAE"]))
    summary = _numbers(lines[header + 2])
    assert summary == [value(saved["mAP"], 4), *(value(pooled[k], 4) for k in
                       ("MAE", "MRE", "RMSE", "RMSLE")),
                       value(saved["timing"]["mean_seconds_per_image"], 4)]  # fmt: skip
    for name, pc in saved["per_class"].items():
        assert row(name + " ") == [value(pc["AP"], 4), value(pc["MAE"], 4),
                                   str(pc["num_tp"]), str(pc["num_gt"])], name
    for prefix, m in (("model (paper protocol", pooled),
                      ("pinhole f*H/h", saved["pinhole_baseline"]["distance"]["pooled"]),
                      ("NMS-free", saved["nms_free"])):
        got = row(prefix, everything)[-6:]  # the label itself may hold digits
        want = [value(m[k], 3) for k in ("MAE", "RMSE", "MRE", "RMSLE", "delta1")]
        assert got == [*want, f"{m['count']:.0f}"], prefix
    for name, lv in [("all (paper)", saved), *saved["difficulty"]["levels"].items()]:
        lp = lv["distance"]["pooled"]
        assert row(name + " ", level_lines) == [
            value(lv["mAP"], 4), *(value(lp[k], 4) for k in ("MAE", "MRE", "RMSE", "RMSLE")),
            str(lv["num_tp"]), str(lv["num_gt"]), str(lv.get("num_gt_outside", 0))], name
    ms = saved["timing"]["mean_seconds_per_image"] * 1000
    assert f"inference {ms:.1f} ms/image" in text
    assert f"wrote {workdir / 'eval_test' / 'results.json'}" in text


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_evaluate_data_reads_a_generated_set_and_never_regenerates_it(evaluated, tmp_path):
    """evaluate.py --data OTHER on a run trained on generated scenes reads OTHER as KITTI, as
    train.py's --data does; before, it kept data.dataset=synthetic and regenerated OTHER in
    place with the run's settings (a x0.6-camera test set became in-domain scenes). Its
    results go beside the run's own (RUN/eval_test/results.json is the run's test result,
    for train.py and the sweep): eval_test_1, said in the log; evaluating the same thing
    again refreshes its own folder. Pointing data.root of the run's synthetic config at a
    set made with other settings is refused, and nothing in that folder changes."""
    from distinajax.data import synthetic
    from distinajax.data.records import DatasetError
    from distinajax.evaluation.runner import evaluate_run

    workdir, _, saved, _ = evaluated
    own = (workdir / "eval_test" / "results.json").read_text()
    other = tmp_path / "other_camera"
    synthetic.generate(other, frames=10, seed=17)
    before = _snapshot(other)
    logs: list[str] = []
    results = evaluate_run(workdir, split="test", data_root=str(other), log=logs.append)
    assert _snapshot(other) == before
    assert results["run"]["frames"] == len((other / "test.txt").read_text().split())
    assert (workdir / "eval_test" / "results.json").read_text() == own
    moved = json.loads((workdir / "eval_test_1" / "results.json").read_text())
    assert moved["run"]["data"]["root"] == str(other)
    assert any("holds another evaluation" in line for line in logs)
    evaluate_run(workdir, split="test", data_root=str(other), log=logs.append)  # refreshed
    assert not (workdir / "eval_test_2").exists()
    with pytest.raises(DatasetError, match="evaluation does not replace it") as err:
        evaluate_run(workdir, split="test", overrides=[f"data.root={other}"],
                     out_dir=tmp_path / "eval_refused", log=lambda s: None)
    assert f"--data {other}" in str(err.value)
    assert _snapshot(other) == before


# ------------------------------------------------------------- distance uncertainty


@pytest.fixture(scope="module")
def laplace_run(tmp_path_factory):
    """A 3-step tiny run with model.distance_uncertainty=laplace on 10 generated frames."""
    from distinajax.data import synthetic
    from distinajax.training.loop import train_and_evaluate

    root = tmp_path_factory.mktemp("uncertainty_data")
    synthetic.generate(root, frames=10, seed=16)
    cfg = config_lib.replace(
        config_lib.load_preset("tiny"), model={"distance_uncertainty": "laplace"},
        data={"root": str(root), "synthetic_frames": 10},
        train={"max_steps": 3, "log_every": 1, "progress": False})
    workdir = tmp_path_factory.mktemp("uncertainty_run")
    summary = train_and_evaluate(cfg, workdir, log=lambda s: None)
    return workdir, summary


def test_tiny_laplace_trains_and_evaluates_with_calibration(laplace_run):
    from distinajax.evaluation.runner import evaluate_run

    workdir, _ = laplace_run
    logs = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()
            if line.strip()]
    losses = [v for r in logs for k, v in r.items()
              if k.split("/")[-1] in ("loss", "distance") and isinstance(v, float)]
    assert losses and all(math.isfinite(v) for v in losses)
    lines: list[str] = []
    results = evaluate_run(workdir, checkpoint="latest", split="train", log=lines.append)
    saved = json.loads((workdir / "eval_train" / "results.json").read_text())
    cal = saved["calibration"]
    assert cal["distribution"] == "laplace"
    assert set(cal["coverage"]) == {"50", "90"} and len(cal["reliability"]["observed"]) == 9
    assert cal["count"] == results["distance"]["pooled"]["count"]
    assert math.isfinite(results["losses"]["distance"])
    assert (workdir / "eval_train" / "reliability.png").stat().st_size > 0
    assert "in 90% int." in "\n".join(lines)
