"""Anchor matching: thresholds, padding, DontCare, low-quality matches, batching, targets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distinajax.boxes import BoxCoder
from distinajax.config import AnchorConfig, ConfigError
from distinajax.matching import (
    BACKGROUND,
    IGNORE,
    Matcher,
    assign_targets,
    first_max,
)

GT = [0.0, 0.0, 10.0, 10.0]


def strip(h: float) -> list[float]:
    """An anchor (0, 0, 10, h) inside GT: IoU with GT = h / 10 exactly."""
    return [0.0, 0.0, 10.0, h]


def match(anchors, gt, valid=None, ignore=None, ignore_valid=None, **kw) -> np.ndarray:
    gt = jnp.asarray(gt, jnp.float32).reshape(-1, 4)
    valid = jnp.ones(gt.shape[0], bool) if valid is None else jnp.asarray(valid)
    if ignore is not None:
        ignore = jnp.asarray(ignore, jnp.float32).reshape(-1, 4)
        ignore_valid = (jnp.ones(ignore.shape[0], bool) if ignore_valid is None
                        else jnp.asarray(ignore_valid))
    # One jit per call: cheaper than dispatching the ops one by one.
    fn = jax.jit(Matcher(**kw).__call__)
    out = fn(jnp.asarray(anchors, jnp.float32), gt, valid, ignore, ignore_valid)
    assert out.dtype == jnp.int32
    return np.asarray(out)


def test_thresholds_on_hand_built_boxes() -> None:
    # IoUs 1, 0.5 (>= fg: positive), 0.4375 and exactly 0.4 (between: ignore),
    # 0.375 (< bg: background), 0 (background).
    anchors = [strip(10), strip(5), strip(4.375), strip(4), strip(3.75), [50, 50, 60, 60]]
    np.testing.assert_array_equal(
        match(anchors, [GT]), [0, 0, IGNORE, IGNORE, BACKGROUND, BACKGROUND]
    )
    assert (BACKGROUND, IGNORE) == (-1, -2)
    # Other thresholds move the boundaries.
    np.testing.assert_array_equal(
        match(anchors, [GT], fg_iou=0.6, bg_iou=0.3), [0, IGNORE, IGNORE, IGNORE, IGNORE,
                                                       BACKGROUND]
    )


def test_each_anchor_takes_its_best_ground_truth() -> None:
    gts = [GT, [20, 0, 30, 10]]
    anchors = [[20, 0, 30, 10], [0, 0, 10, 8], [21, 0, 30, 10]]
    np.testing.assert_array_equal(match(anchors, gts), [1, 0, 1])


def test_invalid_padded_ground_truth_is_never_matched() -> None:
    anchors = [GT, [20, 0, 30, 10]]
    # The padded row sits exactly on an anchor: with valid=False it must not count.
    gts = [GT, [20, 0, 30, 10]]
    np.testing.assert_array_equal(match(anchors, gts, valid=[True, False]), [0, BACKGROUND])
    np.testing.assert_array_equal(match(anchors, gts, valid=[False, True]), [BACKGROUND, 1])
    np.testing.assert_array_equal(
        match(anchors, gts, valid=[False, False]), [BACKGROUND, BACKGROUND]
    )
    # ... also not through the low-quality rule.
    np.testing.assert_array_equal(
        match(anchors, gts, valid=[False, False], allow_low_quality=True),
        [BACKGROUND, BACKGROUND],
    )
    # No ground-truth columns at all.
    assert np.all(match(anchors, np.zeros((0, 4))) == BACKGROUND)


def test_dontcare_makes_negative_anchors_ignored() -> None:
    anchors = [GT, [40, 0, 50, 10], [40, 0, 50, 5], [80, 0, 90, 10]]
    dontcare = [[40, 0, 50, 10]]
    # Anchors 1 and 2 lie inside the DontCare region (intersection over their own area 1)
    # and would be negatives: ignored instead.
    np.testing.assert_array_equal(
        match(anchors, [GT], ignore=dontcare), [0, IGNORE, IGNORE, BACKGROUND]
    )
    # A positive stays positive under a DontCare region.
    np.testing.assert_array_equal(match(anchors, [GT], ignore=[GT]), [0, BACKGROUND,
                                                                       BACKGROUND, BACKGROUND])
    # The overlap counts over the anchor's own area: a region covering 37.5 % of anchor 1
    # leaves it a negative, but 75 % of anchor 2 (IoU only 0.75) ignores it.
    np.testing.assert_array_equal(
        match(anchors, [GT], ignore=[[40, 0, 50, 3.75]]), [0, BACKGROUND, IGNORE, BACKGROUND]
    )
    # Padded (invalid) DontCare rows do nothing.
    np.testing.assert_array_equal(
        match(anchors, [GT], ignore=dontcare, ignore_valid=[False]),
        [0, BACKGROUND, BACKGROUND, BACKGROUND],
    )


def test_small_anchor_inside_large_dontcare_is_ignored_as_the_evaluator_would() -> None:
    """The rule is the evaluator's: a detection that is not a TP and covers >= 0.5 of its own
    area with a DontCare region is dropped, so training must not call such an anchor
    background (it has IoU 0.01 with the region: the old IoU rule trained it as one)."""
    from distinajax.evaluation.metrics import DONTCARE_IOF_THRESHOLD, box_ioa, match_image

    region = [0, 0, 200, 100]  # a large DontCare region (a group of far cars)
    gt = [[300, 0, 310, 10]]
    anchors = [
        [50, 50, 60, 60],      # small, fully inside: iof 1, IoU 0.005 -> ignored
        [195, 0, 205, 10],     # half inside: iof exactly 0.5 (the threshold) -> ignored
        [196, 0, 206, 10],     # 40 % inside -> background
        [250, 0, 260, 10],     # outside -> background
        [300, 0, 310, 10],     # on the object, which is positive even under a region
        [0, 0, 400, 400],      # a huge anchor over the region: iof 0.125 -> background
    ]
    m = Matcher()
    # the trainer's default is the evaluator's threshold (config.py imports no jax, so the
    # value is written in both places)
    assert m.ignore_iof == AnchorConfig().ignore_iof == DONTCARE_IOF_THRESHOLD
    want = [IGNORE, IGNORE, BACKGROUND, BACKGROUND, 0, BACKGROUND]
    np.testing.assert_array_equal(match(anchors, gt, ignore=[region, [300, 0, 310, 10]]), want)
    np.testing.assert_array_equal(match(anchors, gt, ignore=[region]), want)
    # Each anchor, as a detection of a class without GT, is dropped by the evaluator iff the
    # matcher ignores it (the positive anchor aside, which evaluation counts as a TP).
    status, _ = match_image(np.asarray(anchors, np.float32), np.ones(6), np.zeros(6),
                            np.zeros((0, 4)), np.zeros(0), np.asarray([region], np.float32))
    np.testing.assert_array_equal((status == 2)[:4], np.asarray(want[:4]) == IGNORE)
    np.testing.assert_allclose(box_ioa(np.asarray(anchors[:1]), np.asarray([region])), 1.0)
    # Another threshold moves the boundary.
    np.testing.assert_array_equal(
        match(anchors, gt, ignore=[region], ignore_iof=0.3),
        [IGNORE, IGNORE, IGNORE, BACKGROUND, 0, BACKGROUND],
    )
    # 0 turns the rule off (anchors.ignore_iof=0): every non-positive anchor is background.
    np.testing.assert_array_equal(
        match(anchors, gt, ignore=[region], ignore_iof=0.0),
        [BACKGROUND, BACKGROUND, BACKGROUND, BACKGROUND, 0, BACKGROUND],
    )
    assert Matcher.from_config(AnchorConfig(ignore_iof=0.0)).ignore_iof == 0.0
    with pytest.raises(ValueError, match="ignore_iof"):
        Matcher(ignore_iof=1.5)
    with pytest.raises(ConfigError, match="anchors.ignore_iof"):
        AnchorConfig(ignore_iof=-0.1)


def test_allow_low_quality_claims_best_anchors() -> None:
    # GT 1's best anchors (two ties at IoU 0.3) are below bg_iou.
    gts = [GT, [100, 0, 110, 10]]
    anchors = [GT, [100, 0, 110, 3], [100, 7, 110, 10], [100, 0, 110, 2], [200, 0, 210, 10]]
    np.testing.assert_array_equal(
        match(anchors, gts), [0, BACKGROUND, BACKGROUND, BACKGROUND, BACKGROUND]
    )
    np.testing.assert_array_equal(
        match(anchors, gts, allow_low_quality=True), [0, 1, 1, BACKGROUND, BACKGROUND]
    )


def test_bad_thresholds_raise() -> None:
    with pytest.raises(ValueError):
        Matcher(fg_iou=0.3, bg_iou=0.4)
    with pytest.raises(ValueError):
        Matcher(fg_iou=0.5, bg_iou=0.0)


@pytest.mark.parametrize("cols", [1, 2, 7])
def test_first_max_is_max_and_argmax(cols: int) -> None:
    # Values on a coarse grid, so that ties between columns are common.
    x = np.random.default_rng(cols).integers(0, 4, (300, cols)).astype(np.float32) / 4
    x[:5] = -1.0  # rows of padded columns only: every column ties
    best, idx = jax.jit(first_max)(jnp.asarray(x))
    assert idx.dtype == jnp.int32
    np.testing.assert_array_equal(best, x.max(1))
    np.testing.assert_array_equal(idx, x.argmax(1))  # numpy's argmax: the first maximum
    if cols > 1:
        assert np.any((x == x.max(1, keepdims=True)).sum(1) > 1)  # ties occurred
    best0, idx0 = first_max(jnp.zeros((4, 0)))
    np.testing.assert_array_equal(best0, -1.0)
    np.testing.assert_array_equal(idx0, 0)


# ------------------------------------------------- vmapped == per-image loop == numpy reference


def numpy_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Independent float64 IoU, [N, 4] x [M, 4] -> [N, M]."""
    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(a):
        for j, q in enumerate(b):
            iw = max(0.0, min(p[2], q[2]) - max(p[0], q[0]))
            ih = max(0.0, min(p[3], q[3]) - max(p[1], q[1]))
            inter = iw * ih
            union = (p[2] - p[0]) * (p[3] - p[1]) + (q[2] - q[0]) * (q[3] - q[1]) - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


def numpy_ioa(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Independent float64 intersection over the area of a's box, [N, 4] x [M, 4]."""
    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(a):
        for j, q in enumerate(b):
            iw = max(0.0, min(p[2], q[2]) - max(p[0], q[0]))
            ih = max(0.0, min(p[3], q[3]) - max(p[1], q[1]))
            area = (p[2] - p[0]) * (p[3] - p[1])
            out[i, j] = iw * ih / area if area > 0 else 0.0
    return out


def numpy_match(anchors, gt, valid, dc, dc_valid, fg=0.5, bg=0.4, low_quality=False,
                ignore_iof=0.5):
    """The matching rules written out anchor by anchor."""
    iou = numpy_iou(anchors, gt)
    dc_ioa = numpy_ioa(anchors, dc)
    out = np.empty(len(anchors), np.int64)
    best_per_gt = [max(iou[:, j]) if valid[j] else None for j in range(len(gt))]
    for i in range(len(anchors)):
        cands = [(iou[i, j], j) for j in range(len(gt)) if valid[j]]
        best, idx = -1.0, 0
        for v, j in cands:  # first index wins ties, as argmax
            if v > best:
                best, idx = v, j
        if best >= fg:
            out[i] = idx
        elif best < bg:
            out[i] = -1
        else:
            out[i] = -2
        if low_quality and any(
            valid[j] and best_per_gt[j] > 0 and iou[i, j] == best_per_gt[j]
            for j in range(len(gt))
        ):
            out[i] = idx
        dc_best = max([dc_ioa[i, k] for k in range(len(dc)) if dc_valid[k]], default=0.0)
        if out[i] < 0 and dc_best >= ignore_iof:
            out[i] = -2
    return out


def random_batch(seed: int, b: int = 3, m: int = 6, d: int = 3, a: int = 60):
    """Integer-pixel boxes (exact IoUs in float32 and float64) with random padding."""
    rng = np.random.default_rng(seed)

    def boxes(n: int, lead=()):
        xy = rng.integers(0, 48, (*lead, n, 2))
        wh = rng.integers(4, 24, (*lead, n, 2))
        return np.concatenate([xy, xy + wh], -1).astype(np.float32)

    anchors = boxes(a)
    # Ground truth: half jittered copies of anchors (so there are positives), half random.
    gt = boxes(m, (b,))
    pick = rng.integers(0, a, (b, m // 2))
    gt[:, : m // 2] = anchors[pick] + rng.integers(-2, 3, (b, m // 2, 4))
    gt[..., 2:] = np.maximum(gt[..., 2:], gt[..., :2] + 1)
    valid = rng.random((b, m)) < 0.7
    valid[-1] = False  # one image has no object at all
    gt[~valid] = 0.0  # padded rows are zeros, as the data pipeline writes them
    dc = boxes(d, (b,))
    dc_valid = rng.random((b, d)) < 0.6
    return anchors, gt, valid, dc, dc_valid


@pytest.mark.parametrize("low_quality", [False, True])
def test_vmapped_equals_loop_equals_numpy(low_quality: bool) -> None:
    anchors, gt, valid, dc, dc_valid = random_batch(16)
    matcher = Matcher(allow_low_quality=low_quality)
    batched = np.asarray(jax.jit(matcher.batched)(anchors, gt, valid, dc, dc_valid))
    single = jax.jit(matcher.__call__)
    loop = np.stack([
        np.asarray(single(jnp.asarray(anchors), gt[i], valid[i], dc[i], dc_valid[i]))
        for i in range(len(gt))
    ])
    ref = np.stack([
        numpy_match(anchors, gt[i], valid[i], dc[i], dc_valid[i], low_quality=low_quality)
        for i in range(len(gt))
    ])
    np.testing.assert_array_equal(batched, loop)
    np.testing.assert_array_equal(batched, ref)
    # The case is not trivial: positives, ignores (incl. DontCare) and negatives all occur.
    for value in (-2, -1):
        assert np.any(ref == value)
    assert np.any(ref >= 0)
    assert np.all(ref[-1] < 0)  # the image without objects
    # Without DontCare inputs the batched path takes the other branch.
    plain = np.asarray(matcher.batched(anchors, gt, valid))
    ref_plain = np.stack([
        numpy_match(anchors, gt[i], valid[i], dc[i][:0], dc_valid[i][:0],
                    low_quality=low_quality)
        for i in range(len(gt))
    ])
    np.testing.assert_array_equal(plain, ref_plain)
    # ... and the DontCare regions do ignore some anchors that would be negatives.
    assert np.any((ref == IGNORE) & (ref_plain == BACKGROUND))


# ----------------------------------------------------------------------------- assign_targets


def test_assign_targets_labels_boxes_distances() -> None:
    anchors = jnp.array([GT, strip(4.375), [40, 0, 50, 10], [80, 0, 90, 10], [0, 0, 10, 6]],
                        jnp.float32)
    batch = {
        "boxes": jnp.array([[GT, [41, 0, 51, 10]], [[80, 0, 90, 11], [0, 0, 0, 0]]],
                           jnp.float32),
        "labels": jnp.array([[3, 5], [1, 7]], jnp.int32),
        "distances": jnp.array([[12.5, 30.0], [45.0, 99.0]], jnp.float32),
        "box_valid": jnp.array([[True, True], [True, False]]),
        "ignore_boxes": jnp.array([[[0, 0, 0, 0]], [[0, 0, 10, 10]]], jnp.float32),
        "ignore_valid": jnp.array([[False], [True]]),
    }
    t = jax.jit(lambda a, b: assign_targets(a, b, Matcher()))(anchors, batch)
    # Image 0: anchors 0, 4 -> GT 0 (IoU 1, 0.6); 1 ignored (0.4375); 2 -> GT 1 (9/11); 3 bg.
    # Image 1: anchor 3 -> GT 0 (10/11); 0, 1, 4 sit on the DontCare region: ignored; 2 bg.
    np.testing.assert_array_equal(t["matches"], [[0, -2, 1, -1, 0], [-2, -2, -1, 0, -2]])
    np.testing.assert_array_equal(t["labels"], [[3, -2, 5, -1, 3], [-2, -2, -1, 1, -2]])
    np.testing.assert_allclose(t["distance"][0, [0, 2, 4]], [12.5, 30.0, 12.5])
    np.testing.assert_allclose(t["distance"][1, 3], 45.0)
    assert t["distance"].dtype == jnp.float32 and t["labels"].dtype == jnp.int32
    coder = BoxCoder()
    want = coder.encode(batch["boxes"][0, 1], anchors[2])
    np.testing.assert_allclose(t["box"][0, 2], want, rtol=1e-6)
    np.testing.assert_allclose(t["box"][0, 0], [0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(t["box"][1, 3], coder.encode(batch["boxes"][1, 0], anchors[3]),
                               rtol=1e-6)
    assert t["box"].shape == (2, 5, 4)
    assert np.all(np.isfinite(t["box"]))  # placeholders for non-positives are finite


def test_assign_targets_all_invalid_ground_truth() -> None:
    anchors = jnp.array([GT, [40, 0, 50, 10]], jnp.float32)
    batch = {
        "boxes": jnp.zeros((2, 3, 4)),
        "labels": jnp.zeros((2, 3), jnp.int32),
        "distances": jnp.zeros((2, 3)),
        "box_valid": jnp.zeros((2, 3), bool),
    }
    t = jax.jit(lambda a, b: assign_targets(a, b, Matcher()))(anchors, batch)
    np.testing.assert_array_equal(t["labels"], -np.ones((2, 2)))
    assert np.all(np.isfinite(t["box"])) and np.all(np.isfinite(t["distance"]))


def test_assign_targets_without_any_box_slot() -> None:
    """max_boxes = 0 (B x 0 ground truth): the matcher supports it, so targets must too."""
    anchors = jnp.array([GT, [40, 0, 50, 10]], jnp.float32)
    batch = {
        "boxes": jnp.zeros((2, 0, 4)),
        "labels": jnp.zeros((2, 0), jnp.int32),
        "distances": jnp.zeros((2, 0)),
        "box_valid": jnp.zeros((2, 0), bool),
        "ignore_boxes": jnp.array([[GT], [[0, 0, 0, 0]]], jnp.float32),
        "ignore_valid": jnp.array([[True], [False]]),
    }
    t = jax.jit(lambda a, b: assign_targets(a, b, Matcher()))(anchors, batch)
    np.testing.assert_array_equal(t["labels"], [[IGNORE, BACKGROUND], [BACKGROUND, BACKGROUND]])
    assert t["box"].shape == (2, 2, 4) and t["distance"].shape == (2, 2)
    assert np.all(np.isfinite(t["box"]))
