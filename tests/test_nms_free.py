"""The NMS-free distance path against a plain numpy loop (independent matcher and sums)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from distinajax.anchors import AnchorGenerator
from distinajax.evaluation.nms_free import add_stats, distance_stats, reduce_stats
from distinajax.matching import Matcher

CANVAS = (64, 192)
K = 3
B, M, D = 5, 6, 2
FG_IOU = 0.5


@pytest.fixture(scope="module")
def anchors() -> np.ndarray:
    return AnchorGenerator()(CANVAS).boxes


@pytest.fixture(scope="module")
def stats_fn(anchors):
    matcher = Matcher(fg_iou=FG_IOU, bg_iou=0.4)
    return jax.jit(lambda outputs, batch: distance_stats(outputs, batch, anchors, matcher))


def make_inputs(anchors: np.ndarray, seed: int = 1) -> tuple[dict, dict]:
    """Random outputs and a padded GT batch.

    Image 0-1: GT near random anchors (matched) plus a 4 px box (no anchor -> missed) and,
    in image 1, an object with distance 0 (no reference: in neither count). Image 2: GT, but
    a padding image (valid=False). Image 3: no objects. Image 4: one object, DontCare regions.
    """
    rng = np.random.default_rng(seed)
    a = anchors.shape[0]
    boxes = np.zeros((B, M, 4), np.float32)
    labels = np.full((B, M), -1, np.int32)
    dists = np.zeros((B, M), np.float32)
    valid = np.zeros((B, M), bool)
    h, w = CANVAS

    def near_anchor() -> np.ndarray:
        box = anchors[rng.integers(a)].astype(np.float64)
        size = box[2:] - box[:2]
        box = box + rng.uniform(-0.08, 0.08, 4) * np.concatenate([size, size])
        return np.clip(box, 0, [w, h, w, h])

    n_obj = {0: 5, 1: 4, 2: 3, 3: 0, 4: 1}
    for i, n in n_obj.items():
        for j in range(n):
            boxes[i, j] = near_anchor()
            labels[i, j] = rng.integers(K)
            dists[i, j] = rng.uniform(5.0, 45.0)
            valid[i, j] = True
    boxes[0, 4] = [100.0, 30.0, 104.0, 34.0]  # too small for any anchor: missed
    boxes[1, 3] = [20.0, 20.0, 23.0, 22.0]
    dists[1, 2] = 0.0  # no usable reference distance
    ignore = np.zeros((B, D, 4), np.float32)
    ignore_valid = np.zeros((B, D), bool)
    ignore[4] = [[0, 0, 60, 60], [120, 0, 190, 60]]
    ignore_valid[4] = True
    batch = {
        "boxes": boxes, "labels": labels, "distances": dists, "box_valid": valid,
        "ignore_boxes": ignore, "ignore_valid": ignore_valid,
        "valid": np.array([True, True, False, True, True]),
    }  # fmt: skip
    outputs = {
        "cls_logits": rng.normal(0.0, 2.0, (B, a, K)).astype(np.float32),
        "box_deltas": np.zeros((B, a, 4), np.float32),
        "distance": rng.uniform(0.5, 50.0, (B, a)).astype(np.float32),
    }
    return outputs, batch


def np_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N, 4] x [M, 4] -> [N, M] IoU in float64."""
    a, b = a.astype(np.float64)[:, None], b.astype(np.float64)[None]
    ix = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    iy = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = ix * iy
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    union = area(a) + area(b) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def reference(anchors: np.ndarray, outputs: dict, batch: dict) -> dict[str, float]:
    """Per image, per valid GT with a usable distance: the anchors whose best IoU (argmax over
    the image's GT) is >= FG_IOU and points at it; the best-scoring one for the GT's class."""
    pairs: list[tuple[float, float]] = []
    missed = 0
    for i in range(B):
        g = np.flatnonzero(batch["box_valid"][i])
        if not batch["valid"][i] or g.size == 0:
            continue
        iou = np_iou(anchors, batch["boxes"][i][g])  # [A, G]
        best, arg = iou.max(axis=1), iou.argmax(axis=1)
        for j, gi in enumerate(g):
            t = float(batch["distances"][i, gi])
            if not t > 0:
                continue
            cand = np.flatnonzero((best >= FG_IOU) & (arg == j))
            if cand.size == 0:
                missed += 1
                continue
            logits = outputs["cls_logits"][i, cand, batch["labels"][i, gi]].astype(np.float64)
            a = cand[np.argmax(1.0 / (1.0 + np.exp(-logits)))]
            pairs.append((float(outputs["distance"][i, a]), t))
    p, t = np.array(pairs).T
    err = p - t
    pc = np.maximum(p, 0.0)
    ratio = np.maximum(np.maximum(pc, 1e-6) / t, t / np.maximum(pc, 1e-6))
    sums = {
        "abs": np.abs(err).sum(), "sq": (err**2).sum(), "rel": (np.abs(err) / t).sum(),
        "sqlog": ((np.log1p(pc) - np.log1p(t)) ** 2).sum(), "delta1": (ratio < 1.25).sum(),
    }  # fmt: skip
    n = len(pairs)
    return {
        "count": n, "missed": missed, **sums,
        "MAE": sums["abs"] / n, "RMSE": np.sqrt(sums["sq"] / n), "MRE": sums["rel"] / n,
        "RMSLE": np.sqrt(sums["sqlog"] / n),
    }  # fmt: skip


@pytest.fixture(scope="module")
def case(anchors, stats_fn):
    outputs, batch = make_inputs(anchors, seed=1)
    return outputs, batch, jax.device_get(stats_fn(outputs, batch))


def test_sums_match_numpy_loop(anchors, case):
    outputs, batch, stats = case
    ref = reference(anchors, outputs, batch)
    # The case exercises every branch: matched, missed, inside and outside delta1.
    assert ref["count"] == 7 and ref["missed"] == 2 and 0 < ref["delta1"] < ref["count"]
    assert float(stats["count"]) == ref["count"]
    assert float(stats["missed"]) == ref["missed"]
    for k in ("abs", "sq", "rel", "sqlog", "delta1"):
        np.testing.assert_allclose(float(stats[k]), ref[k], rtol=2e-5, err_msg=k)
    red = reduce_stats(stats)
    for k in ("MAE", "RMSE", "MRE", "RMSLE"):
        assert red[k] == pytest.approx(ref[k], rel=2e-5), k
    assert red["delta1"] == pytest.approx(ref["delta1"] / ref["count"])
    assert red["anchor_recall"] == pytest.approx(ref["count"] / (ref["count"] + ref["missed"]))


def test_jit_is_deterministic(anchors, stats_fn, case):
    outputs, batch, stats = case
    again = jax.device_get(stats_fn(outputs, batch))
    for k in stats:
        assert np.asarray(stats[k]).tobytes() == np.asarray(again[k]).tobytes(), k


def test_batches_add_up(anchors, stats_fn, case):
    """Sums over two halves (as the runner accumulates batches) equal the whole batch."""
    outputs, batch, stats = case
    parts = None
    for sl in (slice(0, 2), slice(2, 5)):
        o = {k: v[sl] for k, v in outputs.items()}
        b = {k: v[sl] for k, v in batch.items()}
        parts = add_stats(parts, jax.device_get(stats_fn(o, b)))
    for k in stats:
        np.testing.assert_allclose(float(parts[k]), float(stats[k]), rtol=1e-5, err_msg=k)


def test_image_without_objects(anchors, stats_fn, case):
    outputs, batch, _ = case
    empty = dict(batch, box_valid=np.zeros_like(batch["box_valid"]))
    stats = jax.device_get(stats_fn(outputs, empty))
    assert all(float(v) == 0.0 for v in stats.values())
    red = reduce_stats(stats)
    assert red["count"] == 0 and red["missed"] == 0
    assert red["MAE"] is None and red["RMSE"] is None and red["anchor_recall"] is None


def test_without_distance_output_only_the_anchor_recall_remains(anchors, stats_fn, case):
    """A RetinaNet: the same objects found and missed, no error sums (`pairs` 0), distance
    metrics None, never numbers."""
    outputs, batch, stats = case
    plain = {k: v for k, v in outputs.items() if k != "distance"}
    got = jax.device_get(stats_fn(plain, batch))
    assert float(got["count"]) == float(stats["count"]) > 0
    assert float(got["missed"]) == float(stats["missed"])
    assert float(got["pairs"]) == 0.0 and float(stats["pairs"]) == float(stats["count"])
    assert all(float(got[k]) == 0.0 for k in ("abs", "sq", "rel", "sqlog", "delta1"))
    red = reduce_stats(got)
    assert all(red[k] is None for k in ("MAE", "RMSE", "MRE", "RMSLE", "delta1"))
    assert red["anchor_recall"] == pytest.approx(reduce_stats(stats)["anchor_recall"])
