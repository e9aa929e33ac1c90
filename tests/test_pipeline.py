"""The grain input pipeline: fixed shapes, geometry, normalisation, determinism, state."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from distinajax.config import DataConfig
from distinajax.data import pipeline as P
from distinajax.data import transforms as T
from distinajax.data.records import DataFormatError, FrameAnnotation

KITTI_SAMPLE = Path(__file__).resolve().parents[1].parent / "shared/data/kitti_sample"

# (h, w, objects, ignore regions): KITTI sizes, an empty frame, an overflowing frame, a
# small one (scaled up, then fitted to the canvas height) and a portrait one.
SPECS = [
    (375, 1242, 3, 1),
    (370, 1224, 5, 0),
    (200, 300, 0, 0),
    (375, 1242, 40, 20),
    (500, 400, 2, 1),
]
MAX_BOXES, MAX_IGNORE = 32, 16


def _random_boxes(rng: np.random.Generator, n: int, h: int, w: int) -> np.ndarray:
    xy = rng.uniform(0, 1, (n, 2, 2)) * np.array([w, h])
    xy = np.sort(xy, axis=1)  # x1 <= x2, y1 <= y2
    return xy.reshape(n, 4).astype(np.float32)


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> list[FrameAnnotation]:
    root = tmp_path_factory.mktemp("pipeline")
    rng = np.random.default_rng(0)
    out = []
    for i, (h, w, n, d) in enumerate(SPECS):
        # A horizontal gradient plus noise: flips and resizes are visible in the pixels.
        ramp = np.linspace(0, 200, w, dtype=np.float32)[None, :, None]
        image = np.clip(ramp + rng.integers(0, 55, (h, w, 3)), 0, 255).astype(np.uint8)
        path = root / f"{i:06d}.png"
        cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        out.append(
            FrameAnnotation(
                frame_id=f"{i:06d}",
                image_path=str(path),
                image_size=(h, w),
                boxes=_random_boxes(rng, n, h, w),
                labels=rng.integers(0, 8, n).astype(np.int32),
                distances=rng.uniform(2, 80, n).astype(np.float32),
                ignore_boxes=_random_boxes(rng, d, h, w),
            )
        )
    return out


@pytest.fixture(scope="module")
def cfg() -> DataConfig:
    return DataConfig(max_boxes=MAX_BOXES, max_ignore=MAX_IGNORE)


def _expected_shapes(cfg: DataConfig) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    h, w = cfg.canvas
    return {
        "image": ((h, w, 3), np.float32),
        "boxes": ((cfg.max_boxes, 4), np.float32),
        "labels": ((cfg.max_boxes,), np.int32),
        "distances": ((cfg.max_boxes,), np.float32),
        "box_valid": ((cfg.max_boxes,), np.bool_),
        "ignore_boxes": ((cfg.max_ignore, 4), np.float32),
        "ignore_valid": ((cfg.max_ignore,), np.bool_),
        "scale": ((), np.float32),
        "focal": ((), np.float32),
        "image_size": ((2,), np.int32),
        "index": ((), np.int32),
        "valid": ((), np.bool_),
    }


def _denormalize(image: np.ndarray) -> np.ndarray:
    """Inverse of the ImageNet normalisation: [..., 3] float32 -> uint8 RGB."""
    x = (image * T.IMAGENET_STD + T.IMAGENET_MEAN) * 255.0
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def _assert_batches_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_element_shapes_and_dtypes_are_fixed(frames, cfg):
    expected = _expected_shapes(cfg)
    rng = np.random.default_rng(1)
    for i, frame in enumerate(frames):
        for example in (
            P.load_example(frame, cfg, index=i),
            P.load_example(frame, cfg, rng, train=True, index=i),
        ):
            assert set(example) == set(expected)
            for key, (shape, dtype) in expected.items():
                assert example[key].shape == shape, key
                assert example[key].dtype == dtype, key
            assert int(example["index"]) == i and bool(example["valid"])
            np.testing.assert_array_equal(example["image_size"], frame.image_size)
    pad = P.padding_example(cfg)
    assert {k: (v.shape, v.dtype) for k, v in pad.items()} == expected
    assert not pad["valid"] and int(pad["index"]) == -1 and not pad["box_valid"].any()


def test_resize_scale_padding_and_undo(frames, cfg):
    # KITTI: min(608/375, 1024/1242) = 0.8245 -> 309x1024 inside the 320x1024 canvas.
    example = P.load_example(frames[0], cfg)
    scale = float(example["scale"])
    assert scale == pytest.approx(1024 / 1242, rel=1e-6)
    assert T.resized_size(375, 1242, scale, cfg.canvas) == (309, 1024)
    image = example["image"]
    assert np.all(image[309:] == 0.0)  # bottom padding: 0 after normalisation
    assert np.abs(image[:309]).sum(axis=-1).min() > 0  # the image itself is not padding

    # Too tall for the canvas after the reference scale: scaled down further to fit.
    small = P.load_example(frames[2], cfg)  # 200x300: reference 3.04 -> fitted 320/200
    assert float(small["scale"]) == pytest.approx(1.6)
    assert np.all(small["image"][:, 480:] == 0.0) and np.any(small["image"][:, 479] != 0)
    portrait = P.load_example(frames[4], cfg)  # 500x400 -> 320x256
    assert float(portrait["scale"]) == pytest.approx(0.64)
    assert np.all(portrait["image"][:, 256:] == 0.0)

    for i, frame in enumerate(frames):
        ex = P.load_example(frame, cfg, index=i)
        n = int(ex["box_valid"].sum())
        if frame.num_objects <= cfg.max_boxes:
            assert n == frame.num_objects
            np.testing.assert_allclose(ex["boxes"][:n] / ex["scale"], frame.boxes, atol=1e-3)
            np.testing.assert_array_equal(ex["labels"][:n], frame.labels)
            np.testing.assert_array_equal(ex["distances"][:n], frame.distances)
        d = int(ex["ignore_valid"].sum())
        if frame.ignore_boxes.shape[0] <= cfg.max_ignore:
            np.testing.assert_allclose(
                ex["ignore_boxes"][:d] / ex["scale"], frame.ignore_boxes, atol=1e-3
            )
        # Padding rows.
        assert np.all(ex["labels"][n:] == -1) and np.all(ex["distances"][n:] == 0)
        assert np.all(ex["boxes"][n:] == 0) and np.all(ex["ignore_boxes"][d:] == 0)


def test_normalisation_matches_imagenet_formula(frames, cfg):
    example = P.load_example(frames[1], cfg)  # 370x1224
    h, w = T.resized_size(370, 1224, float(example["scale"]), cfg.canvas)
    rgb = cv2.cvtColor(cv2.imread(frames[1].image_path), cv2.COLOR_BGR2RGB)
    resized = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    mean = np.array([0.485, 0.456, 0.406], np.float32)
    std = np.array([0.229, 0.224, 0.225], np.float32)
    np.testing.assert_allclose(example["image"][:h, :w], (resized / 255 - mean) / std, atol=1e-5)
    np.testing.assert_array_equal(_denormalize(example["image"][:h, :w]), resized)
    # The uint8 look-up path and the float path (used after photometric jitter) agree.
    np.testing.assert_array_equal(
        T.normalize_into(resized, cfg.canvas),
        T.normalize_into(resized.astype(np.uint8), cfg.canvas),
    )
    # preprocess_image (predict path) shares the exact resize + normalisation.
    image, scale = P.preprocess_image(rgb, cfg)
    assert scale == pytest.approx(float(example["scale"]))
    np.testing.assert_array_equal(image, example["image"])


def test_hflip_mirrors_boxes_and_keeps_distances(frames, cfg):
    flip_cfg = dataclasses.replace(cfg, hflip_prob=1.0)
    rng = np.random.default_rng(0)
    for i in (0, 1, 4):
        plain = P.load_example(frames[i], cfg, index=i)
        flipped = P.load_example(frames[i], flip_cfg, rng, train=True, index=i)
        scale = float(plain["scale"])
        assert float(flipped["scale"]) == scale
        h, w = T.resized_size(*frames[i].image_size, scale, cfg.canvas)
        np.testing.assert_array_equal(flipped["image"][:h, :w], plain["image"][:h, :w][:, ::-1])
        assert np.all(flipped["image"][:, w:] == 0) and np.all(flipped["image"][h:] == 0)
        n = frames[i].num_objects
        want = plain["boxes"][:n].copy()
        want[:, [0, 2]] = w - plain["boxes"][:n, [2, 0]]  # x1' = W_img - x2
        np.testing.assert_allclose(flipped["boxes"][:n], np.clip(want, 0, None), atol=1e-4)
        np.testing.assert_array_equal(flipped["distances"], plain["distances"])
        np.testing.assert_array_equal(flipped["labels"], plain["labels"])
        d = frames[i].ignore_boxes.shape[0]
        want_ign = plain["ignore_boxes"][:d].copy()
        want_ign[:, [0, 2]] = w - plain["ignore_boxes"][:d, [2, 0]]
        np.testing.assert_allclose(
            flipped["ignore_boxes"][:d], np.clip(want_ign, 0, None), atol=1e-4
        )


def test_photometric_and_scale_jitter(frames, cfg):
    jit = dataclasses.replace(cfg, hflip_prob=0.0, photometric=True, scale_jitter=(0.5, 0.5))
    ex = P.load_example(frames[0], jit, np.random.default_rng(3), train=True)
    assert float(ex["scale"]) == pytest.approx(0.5 * 1024 / 1242, rel=1e-6)
    h, w = T.resized_size(375, 1242, float(ex["scale"]), cfg.canvas)
    assert (h, w) == (155, 512)
    assert np.all(ex["image"][h:] == 0) and np.all(ex["image"][:, w:] == 0)
    assert np.isfinite(ex["image"]).all()
    np.testing.assert_allclose(ex["boxes"][:3] / ex["scale"], frames[0].boxes, atol=1e-3)
    # Identity factors change nothing; brightness scales and saturates.
    img = np.full((4, 4, 3), 100, np.uint8)
    np.testing.assert_array_equal(T.photometric_jitter(img, T.PhotometricFactors()), img)
    np.testing.assert_allclose(T.photometric_jitter(img, T.PhotometricFactors(1.2)), 120)
    np.testing.assert_allclose(T.photometric_jitter(img, T.PhotometricFactors(3.0)), 255)
    # Gray stays gray under saturation; contrast of a flat image is a no-op.
    np.testing.assert_allclose(
        T.photometric_jitter(img, T.PhotometricFactors(1, 1.5, 0.5)), 100, atol=1e-3
    )


def test_overflow_keeps_largest_and_counts(frames, cfg):
    frame = frames[3]  # 40 objects, 20 ignore regions
    ex = P.load_example(frame, cfg, index=3)
    sel = P.select_targets(frame, P.PipelineParams.from_config(cfg))
    assert sel.boxes_dropped == 40 - MAX_BOXES and ex["box_valid"].all()
    area = T.box_areas(frame.boxes)
    keep = np.sort(np.argsort(-area, kind="stable")[:MAX_BOXES])
    np.testing.assert_allclose(ex["boxes"] / ex["scale"], frame.boxes[keep], atol=1e-3)
    np.testing.assert_array_equal(ex["distances"], frame.distances[keep])
    assert area[keep].min() >= np.delete(area, keep).max()
    # The 8 objects beyond max_boxes compete with the 20 DontCare regions for the 16 ignore
    # slots: the 16 largest of the 28 are kept, the other 12 counted.
    beyond = np.delete(frame.boxes, keep, axis=0)
    candidates = np.concatenate([frame.ignore_boxes, beyond])
    slots = np.sort(np.argsort(-T.box_areas(candidates), kind="stable")[:MAX_IGNORE])
    assert ex["ignore_valid"].all()
    np.testing.assert_allclose(ex["ignore_boxes"] / ex["scale"], candidates[slots], atol=1e-3)
    assert sel.ignore_dropped == 28 - MAX_IGNORE
    assert sel.boxes_to_ignore == int(np.sum(slots >= 20))

    # In the 16 slots given, counted; a dataset of these frames has a slot for all 28.
    fixed = P.overflow_stats(frames, cfg, fit=False)
    assert fixed == P.OverflowStats(
        frames=5,
        frames_over=1,
        boxes_dropped=8,
        boxes_to_ignore=int(np.sum(slots >= 20)),
        ignore_dropped=12,
        max_objects=40,
        max_ignore_regions=20,
        ignore_slots=MAX_IGNORE,
    )
    assert "12 ignore regions do not fit data.max_ignore=16" in fixed.message(cfg)
    stats = P.overflow_stats(frames, cfg)
    assert stats == dataclasses.replace(fixed, boxes_to_ignore=8, ignore_dropped=0,
                                        ignore_slots=28)
    assert "raised from data.max_ignore=16 to 28" in stats.message(cfg)
    assert P.overflow_stats(frames[:3], cfg).message(cfg) == ""
    with pytest.raises(ValueError, match="max_boxes=32"):
        P.load_example(frame, cfg, strict=True)
    with pytest.raises(ValueError, match="strict"):
        P.build_train_dataset(frames, cfg, seed=16, batch_size=2, strict=True)


def test_objects_beyond_max_boxes_are_ignored_never_background(frames):
    """The smallest object of a frame over max_boxes becomes an ignore region: the anchor on
    it is ignored by the matcher, where it used to be trained as background."""
    from distinajax.matching import BACKGROUND, IGNORE, Matcher, assign_targets

    big, small = [100, 60, 300, 200], [600, 150, 640, 190]
    frame = dataclasses.replace(
        frames[0], boxes=np.asarray([big, small], np.float32),
        labels=np.asarray([0, 3], np.int32), distances=np.asarray([10.0, 40.0], np.float32),
        ignore_boxes=np.zeros((0, 4), np.float32),
    )
    cfg1 = DataConfig(max_boxes=1, max_ignore=1)
    ex = P.load_example(frame, cfg1)
    sel = P.select_targets(frame, P.PipelineParams.from_config(cfg1))
    assert (sel.boxes_dropped, sel.boxes_to_ignore, sel.ignore_dropped) == (1, 1, 0)
    np.testing.assert_allclose(ex["boxes"][0] / ex["scale"], big, atol=1e-3)
    np.testing.assert_allclose(ex["ignore_boxes"][0] / ex["scale"], small, atol=1e-3)
    assert ex["ignore_valid"].tolist() == [True]
    anchors = np.stack([ex["boxes"][0], ex["ignore_boxes"][0], [0, 0, 30, 30]])
    batch = {k: np.asarray(ex[k])[None] for k in
             ("boxes", "labels", "distances", "box_valid", "ignore_boxes", "ignore_valid")}
    t = assign_targets(anchors.astype(np.float32), batch, Matcher())
    np.testing.assert_array_equal(t["labels"][0], [0, IGNORE, BACKGROUND])

    # No free ignore slot in one example: the object is left out (a dataset of the frames
    # has a slot for it, below).
    frame2 = dataclasses.replace(frame, ignore_boxes=np.asarray([[0, 0, 400, 300]], np.float32))
    ex2 = P.load_example(frame2, cfg1)
    sel2 = P.select_targets(frame2, P.PipelineParams.from_config(cfg1))
    assert (sel2.boxes_dropped, sel2.boxes_to_ignore, sel2.ignore_dropped) == (1, 0, 1)
    np.testing.assert_allclose(ex2["ignore_boxes"][0] / ex2["scale"], [0, 0, 400, 300],
                               atol=1e-3)
    fixed = P.overflow_stats([frame, frame2], cfg1, fit=False)
    assert (fixed.boxes_dropped, fixed.boxes_to_ignore, fixed.ignore_dropped) == (2, 1, 1)
    assert "1 ignore regions do not fit data.max_ignore=1" in fixed.message(cfg1)
    stats = P.overflow_stats([frame, frame2], cfg1)
    assert (stats.boxes_dropped, stats.boxes_to_ignore, stats.ignore_dropped) == (2, 2, 0)
    assert stats.message(cfg1).startswith(
        "note: in 2 of 2 frames, 2 objects beyond data.max_boxes=1 are not targets; all are "
        "ignore regions, never background")
    batch = next(iter(P.build_eval_dataset([frame, frame2], cfg1, batch_size=2)))
    np.testing.assert_allclose(batch["ignore_boxes"][1] / batch["scale"][1],
                               [[0, 0, 400, 300], small], atol=1e-3)


def test_degenerate_boxes_are_kept_and_clipped(tmp_path, frames, cfg):
    boxes = np.array([[10, 10, 10.5, 200], [1240, 5, 1242, 6], [0, 0, 1242, 375]], np.float32)
    frame = dataclasses.replace(
        frames[0],
        boxes=boxes,
        labels=np.arange(3, dtype=np.int32),
        distances=np.ones(3, np.float32),
    )
    ex = P.load_example(frame, cfg)
    assert ex["box_valid"].sum() == 3
    assert np.all(ex["boxes"][:, 0::2] <= cfg.canvas[1]) and np.all(ex["boxes"][:, 1::2] <= 320)
    assert ex["boxes"][0, 2] - ex["boxes"][0, 0] < 1.0  # sub-pixel wide after resize, kept


def test_decode_failures_raise_data_format_error(tmp_path, frames, cfg):
    missing = dataclasses.replace(frames[0], image_path=str(tmp_path / "nope.png"))
    with pytest.raises(DataFormatError) as err:
        P.load_example(missing, cfg)
    assert err.value.field == "image" and err.value.line == 0
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG not really")
    with pytest.raises(DataFormatError, match="image"):
        P.load_example(dataclasses.replace(frames[0], image_path=str(corrupt)), cfg)
    wrong = dataclasses.replace(frames[0], image_size=(370, 1224))
    with pytest.raises(DataFormatError) as err:
        P.load_example(wrong, cfg)
    assert err.value.field == "image_size"


def test_eval_one_pass_padded_last_batch(frames, cfg):
    batches = list(P.build_eval_dataset(frames, cfg, batch_size=2))
    assert len(batches) == 3
    # the ignore slots hold frame 3's 20 DontCare regions and 8 objects beyond max_boxes
    fitted = P.fit_ignore_slots(frames, P.PipelineParams.from_config(cfg))
    assert fitted.max_ignore == 28
    expected = _expected_shapes(fitted)
    for b in batches:
        for key, (shape, dtype) in expected.items():
            assert b[key].shape == (2, *shape) and b[key].dtype == dtype, key
    index = np.concatenate([b["index"] for b in batches])
    valid = np.concatenate([b["valid"] for b in batches])
    np.testing.assert_array_equal(index, [0, 1, 2, 3, 4, -1])
    np.testing.assert_array_equal(valid, [True] * 5 + [False])
    last = batches[-1]
    assert not last["box_valid"][1].any() and np.all(last["image"][1] == 0)
    # No augmentation: identical to load_example, in frame order.
    _assert_batches_equal(
        {k: v[0] for k, v in batches[1].items()}, P.load_example(frames[2], fitted, index=2)
    )
    assert len(list(P.build_eval_dataset(frames[:4], cfg, batch_size=2))) == 2


def _aug_cfg(cfg: DataConfig) -> DataConfig:
    return dataclasses.replace(cfg, photometric=True, scale_jitter=(0.8, 1.2))


def test_train_stream_is_deterministic_and_reshuffled_per_epoch(frames, cfg):
    aug = _aug_cfg(cfg)

    def first(seed: int, n: int, batch_size: int = 1) -> list[dict]:
        it = P.make_iterator(P.build_train_dataset(frames, aug, seed=seed, batch_size=batch_size))
        return [next(it) for _ in range(n)]

    a, b = first(16, 10), first(16, 10)
    for x, y in zip(a, b, strict=True):
        _assert_batches_equal(x, y)
    order = [int(x["index"][0]) for x in a]
    assert sorted(order[:5]) == [0, 1, 2, 3, 4] and sorted(order[5:]) == [0, 1, 2, 3, 4]
    other = first(17, 10)
    assert [int(x["index"][0]) for x in other] != order or any(
        not np.array_equal(x["image"], y["image"]) for x, y in zip(a, other, strict=True)
    )
    # Shards split the one global stream.
    shards = [
        P.build_train_dataset(frames, aug, seed=16, batch_size=1, shard_index=s, shard_count=2)
        for s in (0, 1)
    ]
    its = [P.make_iterator(s) for s in shards]
    for k in range(2):
        for s in (0, 1):
            _assert_batches_equal(next(its[s]), a[2 * k + s])
    # Batches are consecutive elements of the same stream.
    (big,) = first(16, 1, batch_size=4)
    np.testing.assert_array_equal(big["index"], order[:4])


def test_state_restore_continues_at_next_batch(frames, cfg):
    ds = P.build_train_dataset(frames, _aug_cfg(cfg), seed=16, batch_size=2)
    it = P.make_iterator(ds)
    for _ in range(3):
        next(it)
    state = it.get_state()
    want = [next(it) for _ in range(2)]
    fresh = P.make_iterator(ds)
    fresh.set_state(state)
    for w in want:
        _assert_batches_equal(next(fresh), w)


def test_zero_and_two_workers_agree_and_restore(frames, cfg):
    # One worker pool only (spawning is the slow part); a fresh-iterator restore is
    # covered with 0 workers above, here the state of a 2-worker iterator rewinds it.
    ds = P.build_train_dataset(frames, _aug_cfg(cfg), seed=16, batch_size=2)
    it0 = P.make_iterator(ds, workers=0)
    want = [next(it0) for _ in range(4)]
    it2 = P.make_iterator(ds, workers=2, buffer=1)
    try:
        for w in want[:2]:
            _assert_batches_equal(next(it2), w)
        state = it2.get_state()
        for w in want[2:]:
            _assert_batches_equal(next(it2), w)
        it2.set_state(state)
        for w in want[2:]:
            _assert_batches_equal(next(it2), w)
    finally:
        it2.close()


@pytest.mark.real_data
def test_real_kitti_frames(cfg):
    if not KITTI_SAMPLE.is_dir():
        pytest.skip(f"{KITTI_SAMPLE} not present (only in the development checkout)")
    paths = sorted((KITTI_SAMPLE / "image_2").glob("*.png"))[:2]
    empty = np.zeros((0, 4), np.float32)
    frames = []
    for p in paths:
        h, w = cv2.imread(str(p)).shape[:2]
        frames.append(
            FrameAnnotation(
                p.stem, str(p), (h, w), empty, np.zeros(0, np.int32), np.zeros(0, np.float32), empty
            )
        )
    (batch,) = list(P.build_eval_dataset(frames, cfg, batch_size=2))
    assert batch["image"].shape == (2, 320, 1024, 3)
    for i, f in enumerate(frames):
        h, w = T.resized_size(*f.image_size, float(batch["scale"][i]), cfg.canvas)
        assert w == 1024 and 300 <= h <= 320
        assert np.all(batch["image"][i, h:] == 0)


def test_every_object_beyond_max_boxes_gets_an_ignore_slot(tmp_path):
    """A frame of 200 objects with max_boxes=24, max_ignore=8: the 176 objects beyond
    max_boxes all become ignore regions (the slots are sized from the frames), so none of
    their anchors trains as background; the batch shapes stay fixed for the frame list."""
    from distinajax.matching import IGNORE, Matcher, assign_targets

    h, w = 375, 1242
    cols, rows = 20, 10
    cell_w, cell_h = w // cols, h // rows
    boxes = []
    for k in range(cols * rows):  # disjoint boxes, each of its own size
        x, y = (k % cols) * cell_w, (k // cols) * cell_h
        side = 6 + (k * 7919) % 25
        boxes.append([x + 2, y + 2, x + 2 + side, y + 2 + min(side, cell_h - 4)])
    path = tmp_path / "crowd.png"
    cv2.imwrite(str(path), np.full((h, w, 3), 90, np.uint8))
    crowd = FrameAnnotation(
        frame_id="crowd", image_path=str(path), image_size=(h, w),
        boxes=np.asarray(boxes, np.float32), labels=np.zeros(200, np.int32),
        distances=np.full(200, 30.0, np.float32),
        ignore_boxes=np.asarray([[0, 0, 4, 4], [1200, 0, 1240, 3]], np.float32))
    plain = dataclasses.replace(crowd, frame_id="plain", boxes=crowd.boxes[:3],
                                labels=crowd.labels[:3], distances=crowd.distances[:3],
                                ignore_boxes=np.zeros((0, 4), np.float32))
    cfg = DataConfig(max_boxes=24, max_ignore=8, hflip_prob=0.0)
    stats = P.overflow_stats([crowd, plain], cfg)
    assert (stats.boxes_dropped, stats.boxes_to_ignore, stats.ignore_dropped) == (176, 176, 0)
    assert stats.ignore_slots == 178  # 2 DontCare regions + 176 objects
    note = stats.message(cfg)
    assert "176 objects beyond data.max_boxes=24" in note and "never background" in note
    assert "data.max_ignore=8 to 178" in note and "can train as background" not in note

    train = P.build_train_dataset([crowd, plain], cfg, seed=0, batch_size=2)
    batch = next(iter(train))
    assert batch["ignore_boxes"].shape == (2, 178, 4) and batch["boxes"].shape == (2, 24, 4)
    row = int(np.flatnonzero(batch["index"] == 0)[0])
    assert batch["ignore_valid"][row].sum() == 178 and batch["box_valid"][row].sum() == 24
    # every object that is not a target is an ignore region: its anchor is ignored
    keep = T.select_largest(crowd.boxes, 24)
    beyond = np.delete(crowd.boxes, keep, axis=0) * batch["scale"][row]
    one = {k: np.asarray(batch[k][row : row + 1]) for k in
           ("boxes", "labels", "distances", "box_valid", "ignore_boxes", "ignore_valid")}
    labels = assign_targets(beyond.astype(np.float32), one, Matcher())["labels"][0]
    assert np.all(np.asarray(labels) == IGNORE)
    # evaluation sizes its slots from its own frames the same way: the same shapes here
    ev = next(iter(P.build_eval_dataset([crowd, plain], cfg, batch_size=2)))
    assert ev["ignore_boxes"].shape == (2, 178, 4) and ev["ignore_valid"][0].sum() == 178
    # frames that fit keep the configured sizes, bit for bit as before
    small = next(iter(P.build_eval_dataset([plain], cfg, batch_size=1)))
    assert small["ignore_boxes"].shape == (1, 8, 4)
    assert P.overflow_stats([plain], cfg).message(cfg) == ""
