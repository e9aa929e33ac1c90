"""The device NMS (`distinajax.nms`) against the OpenCV host NMS (`postprocess.nms_image`):
the same kept boxes in the same order on random inputs (ties, IoU exactly at the threshold,
duplicates, empty boxes), on model outputs for a real KITTI frame, and the same evaluation
and predict results with eval.nms = device or host."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable

import jax
import numpy as np
import pytest

from distinajax import config as config_lib
from distinajax.inference.postprocess import nms_image, to_detections
from distinajax.nms import make_nms_fn, nms_indices, resolve_nms

B, T = 4, 200


@functools.cache
def _jitted_nms(items: tuple) -> Callable:
    kw = dict(items)
    return jax.jit(lambda b, s, c: nms_indices(b, s, c, **kw))


def _device_indices(boxes, scores, labels, **kw) -> list[np.ndarray]:
    """Kept indices per image, the valid ones (one compile per shape and thresholds)."""
    idx, valid = jax.device_get(_jitted_nms(tuple(sorted(kw.items())))(boxes, scores, labels))
    assert np.all(valid[:, :-1] >= valid[:, 1:]), "valid entries must come first"
    assert np.all(idx[~valid] == -1)
    return [i[v] for i, v in zip(idx, valid, strict=True)]


def _host_indices(boxes, scores, labels, **kw) -> list[np.ndarray]:
    return [nms_image(b, s, c, **kw) for b, s, c in zip(boxes, scores, labels, strict=True)]


def _integer_inputs(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer boxes on a 320 x 1024 canvas (IoU exact in float32 and float64, so both paths
    must agree bit for bit), scores from 12 levels (many equal scores), 3 classes; a tenth
    are exact duplicates of another box, a few have no area, and boxes 0 and 1 of every
    image have IoU exactly 0.5."""
    rng = np.random.default_rng(seed)
    xy = rng.integers(0, 900, (B, T, 2))
    wh = rng.integers(1, 120, (B, T, 2))
    boxes = np.concatenate([xy, np.minimum(xy + wh, [1024, 320])], -1).astype(np.float32)
    dup = rng.random((B, T)) < 0.1
    src = rng.integers(0, T, (B, T))
    boxes[dup] = np.take_along_axis(boxes, src[..., None], 1)[dup]
    empty = rng.random((B, T)) < 0.03
    boxes[empty, 2] = boxes[empty, 0]
    scores = (rng.integers(0, 12, (B, T)) / 12.0 + 0.01).astype(np.float32)
    labels = rng.integers(0, 3, (B, T)).astype(np.int32)
    boxes[:, 0], boxes[:, 1] = [100, 100, 110, 110], [100, 100, 110, 105]
    scores[:, :2], labels[:, 1] = [0.9, 0.8], labels[:, 0]  # both survive (not > 0.5)
    return boxes, scores, labels


@pytest.mark.parametrize("kw", [
    dict(score_threshold=0.05, iou_threshold=0.5, max_detections=100),
    dict(score_threshold=0.3, iou_threshold=0.3, max_detections=25),
    dict(score_threshold=0.0, iou_threshold=0.7, max_detections=T),
])
def test_same_kept_boxes_as_opencv_on_integer_boxes(kw):
    """40 seeds x 4 images: identical kept indices, in the same order (ties included)."""
    for seed in range(40):
        boxes, scores, labels = _integer_inputs(seed)
        host = _host_indices(boxes, scores, labels, **kw)
        device = _device_indices(boxes, scores, labels, **kw)
        for i, (h, d) in enumerate(zip(host, device, strict=True)):
            np.testing.assert_array_equal(d, h, err_msg=f"seed {seed} image {i} {kw}")


def test_same_kept_boxes_as_opencv_on_float_boxes():
    """Continuous boxes and scores, 8 classes, T = 1000 like the decode: the same indices
    (a float32/float64 split would need an IoU within ~1e-7 of the threshold)."""
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        xy = rng.uniform(0, 950, (2, 1000, 2))
        wh = rng.uniform(2, 200, (2, 1000, 2))
        boxes = np.minimum(np.concatenate([xy, xy + wh], -1), [1024, 320, 1024, 320])
        boxes = boxes.astype(np.float32)
        scores = rng.uniform(0, 1, (2, 1000)).astype(np.float32)
        labels = rng.integers(0, 8, (2, 1000)).astype(np.int32)
        for d, h in zip(_device_indices(boxes, scores, labels, max_detections=100),
                        _host_indices(boxes, scores, labels), strict=True):
            np.testing.assert_array_equal(d, h)


def test_ties_and_thresholds_by_hand():
    """Equal scores: the lower index is kept in both paths. IoU exactly at the threshold
    survives; the score threshold is strict; other classes never suppress."""
    boxes = np.array([[[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 5], [0, 0, 10, 10],
                       [50, 50, 60, 60], [50, 50, 60, 60]]], np.float32)
    scores = np.array([[0.5, 0.5, 0.4, 0.9, 0.05, 0.06]], np.float32)
    labels = np.array([[0, 0, 0, 1, 0, 0]], np.int32)
    # 3 (class 1) first; 0 beats its tie 1 (IoU 0.82); 2 has IoU 0.5 with 0: kept;
    # 4 is not above 0.05; 5 is kept.
    expect = [3, 0, 2, 5]
    assert nms_image(boxes[0], scores[0], labels[0]).tolist() == expect
    assert _device_indices(boxes, scores, labels)[0].tolist() == expect
    # The tie the other way round: the lower index is still the one kept (now the shifted
    # box, whose IoU with 2 is 45 / 105, so 2 stays).
    swapped = boxes[:, [1, 0, 2, 3, 4, 5]]
    assert nms_image(swapped[0], scores[0], labels[0]).tolist() == expect
    assert _device_indices(swapped, scores, labels)[0].tolist() == expect


def test_boxes_without_area_are_dropped_by_both_paths():
    """OpenCV alone would call two empty boxes (any class, anywhere) IoU 1 and suppress
    one; both paths drop them instead, and they never suppress anything."""
    import cv2

    boxes = np.array([[[0, 0, 0, 10], [50, 50, 50, 50], [0, 0, 10, 10]]], np.float32)
    scores = np.array([[0.9, 0.8, 0.7]], np.float32)
    labels = np.array([[0, 1, 0]], np.int32)
    xywh = [[0, 0, 0, 10], [50, 50, 0, 0], [0, 0, 10, 10]]
    raw = cv2.dnn.NMSBoxesBatched(xywh, [0.9, 0.8, 0.7], [0, 1, 0], 0.05, 0.5)
    assert np.asarray(raw).reshape(-1).tolist() == [0, 2]  # the quirk being avoided
    assert nms_image(boxes[0], scores[0], labels[0]).tolist() == [2]
    assert _device_indices(boxes, scores, labels)[0].tolist() == [2]


def test_padded_output_layout():
    """Fixed D per image whatever survives: valid first, padding 0 (labels, levels -1);
    an image with nothing above the threshold is all padding; images are independent."""
    rng = np.random.default_rng(0)
    boxes = np.tile(np.array([[0, 0, 10, 10], [0, 0, 10, 9], [20, 20, 30, 30]], np.float32),
                    (2, 1, 1))
    decoded = {
        "boxes": boxes,
        "scores": np.array([[0.9, 0.8, 0.7], [0.01, 0.02, 0.03]], np.float32),
        "labels": np.zeros((2, 3), np.int32),
        "distances": rng.uniform(1, 50, (2, 3)).astype(np.float32),
        "levels": np.full((2, 3), 4, np.int32),
    }
    out = jax.device_get(make_nms_fn(max_detections=5)(decoded))
    assert set(out) == {*decoded, "valid"}
    assert out["boxes"].shape == (2, 5, 4) and out["valid"].shape == (2, 5)
    assert out["valid"].tolist() == [[True, True, False, False, False], [False] * 5]
    np.testing.assert_array_equal(out["boxes"][0, :2], boxes[0, [0, 2]])
    np.testing.assert_allclose(out["scores"][0, :2], [0.9, 0.7])
    np.testing.assert_allclose(out["distances"][0, :2], decoded["distances"][0, [0, 2]])
    assert np.all(out["labels"][~out["valid"]] == -1) and np.all(out["levels"][~out["valid"]]
                                                                  == -1)
    assert np.all(out["scores"][~out["valid"]] == 0) and np.all(out["boxes"][1] == 0)
    alone = jax.device_get(make_nms_fn(max_detections=5)(
        {k: v[:1] for k, v in decoded.items()}))
    for k in out:
        np.testing.assert_array_equal(alone[k][0], out[k][0])
    dets = to_detections(out, np.array([0.5, 1.0]), np.array([[100, 100], [100, 100]]))
    assert [len(d) for d in dets] == [2, 0]
    np.testing.assert_allclose(dets[0].boxes, boxes[0, [0, 2]] / 0.5)


def test_resolve_nms():
    assert resolve_nms("device", "cpu") == "device" and resolve_nms("host", "cpu") == "host"
    assert resolve_nms("auto", "cpu") == "device"  # measured faster on CPU (AUTO_NMS)
    assert resolve_nms("auto", "some_backend") == "host"  # not measured: the reference
    with pytest.raises(ValueError, match="auto"):
        resolve_nms("gpu")
    with pytest.raises(config_lib.ConfigError, match=r"eval\.nms='fast'.*'device'"):
        config_lib.EvalConfig(nms="fast")
    cfg = config_lib.apply_overrides(config_lib.Config(), ["eval.nms=host"])
    assert cfg.eval.nms == "host"


# ------------------------------------------------------------ model outputs, a real frame


def _tiny_model_variables(cfg: config_lib.Config, seed: int = 0) -> dict:
    """The model's own random init, with the zero-initialised output convolutions of the
    classification and box heads drawn at random too (scores spread over (0, 1), boxes off
    the anchors), so that NMS has overlapping candidates to decide."""
    from distinajax.interop.torch_import import model_variables

    rng = np.random.default_rng(seed)
    variables = jax.device_get(model_variables(cfg, jax.random.key(seed)))
    for head, std in (("classification", 0.3), ("regression", 0.1)):
        out = variables["params"][head]["output"]
        out["kernel"] = rng.normal(0, std, out["kernel"].shape).astype(np.float32)
        out["bias"] = rng.normal(0, 0.5, out["bias"].shape).astype(np.float32)
    return variables


def test_real_frame_model_outputs_same_kept_boxes(shared_data):
    """A real KITTI frame through the tiny model: the decode's top-1000 gives the same
    detections through the device NMS as through OpenCV, at two score thresholds."""
    import cv2

    from distinajax.anchors import AnchorGenerator
    from distinajax.data.pipeline import preprocess_image
    from distinajax.decode import make_decode_fn
    from distinajax.models import build_model

    path = sorted((shared_data / "kitti_sample" / "image_2").glob("*.png"))[0]
    cfg = config_lib.load_preset("tiny")
    img, scale = preprocess_image(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB),
                                  cfg.data)
    anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
    decode = make_decode_fn(anchors.boxes, anchors.levels, cfg.data.canvas)
    net = build_model(cfg.model, cfg.anchors.num_anchors)
    outputs = jax.jit(lambda v, x: net.apply(v, x, train=False))(_tiny_model_variables(cfg),
                                                                 img[None])
    decoded = jax.device_get(decode(outputs))
    for thr in (0.05, 0.3):
        kw = dict(score_threshold=thr, iou_threshold=0.5, max_detections=100)
        candidates = int((decoded["scores"] > thr).sum())
        assert candidates > 50, f"{path.name}: too few candidates ({candidates}) to test"
        host = nms_image(decoded["boxes"][0], decoded["scores"][0], decoded["labels"][0], **kw)
        out = jax.device_get(make_nms_fn(**kw)(decoded))
        np.testing.assert_array_equal(out["boxes"][0][out["valid"][0]],
                                      decoded["boxes"][0][host])
        np.testing.assert_array_equal(out["labels"][0][out["valid"][0]],
                                      decoded["labels"][0][host])
        assert 0 < len(host) < candidates  # NMS had something to suppress


# ------------------------------------------------------------ evaluation and predict


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A run folder holding random tiny-model weights, and its config (score threshold 0.1:
    the random heads score around 0.5, so NMS has work)."""
    from distinajax.runs.folder import save_converted

    cfg = config_lib.load_preset("tiny")
    cfg = config_lib.replace(cfg, eval={"score_threshold": 0.1, "max_detections": 30})
    run = save_converted(tmp_path_factory.mktemp("nms_run") / "run",
                         _tiny_model_variables(cfg), cfg)
    return run, cfg


def test_evaluation_results_match_for_device_and_host_nms(tiny_run, tiny_synthetic_root):
    """evaluate_frames with eval.nms=device and =host: the same mAP, APs and distance
    metrics (the same detections reach the evaluator)."""
    from distinajax.data.kitti import read_kitti
    from distinajax.evaluation.runner import evaluate_frames, make_evaluation_steps
    from distinajax.runs.folder import restore_run

    run, cfg = tiny_run
    dc = cfg.data
    frames, _ = read_kitti(tiny_synthetic_root, dc.classes, dc.class_map, dc.distance_target)
    frames = frames[:2]  # one eval batch
    results = {}
    for where in ("device", "host"):
        c = config_lib.replace(cfg, eval={"nms": where},
                               data={"root": str(tiny_synthetic_root)})
        c, model, variables, _ = restore_run(run, "best", c)
        steps = make_evaluation_steps(c, model)
        # Shapes only: the decode the eval step runs carries the device NMS or not.
        x = jax.ShapeDtypeStruct((c.eval.batch_size, *c.data.canvas, 3), np.float32)
        outputs = jax.eval_shape(functools.partial(model.apply, train=False), variables, x)
        assert ("valid" in jax.eval_shape(steps[1], outputs)) == (where == "device")
        results[where] = evaluate_frames(c, model, variables, frames, timing=False,
                                         pinhole=False, steps=steps, log=lambda _: None)
    dev, host = results["device"], results["host"]
    assert host["num_tp"] + host["num_fp"] > 2 * 10  # NMS kept many of 30 per image

    def plain(r: dict) -> str:
        return json.dumps(r, sort_keys=True, default=lambda x: np.asarray(x).tolist())

    # The validation losses and the NMS-free distance sums come from the same outputs but
    # are summed in two different programs (the device NMS's and the host's), whose
    # float32 round-off may differ; their counts may not.
    for part in ("losses", "nms_free"):
        dev_part, host_part = dev.pop(part), host.pop(part)
        assert dev_part is not None and host_part is not None, part
        assert set(dev_part) == set(host_part), part
        for key, value in dev_part.items():
            if key in ("count", "missed"):
                assert value == host_part[key], (part, key)
            else:
                assert value == pytest.approx(host_part[key], rel=1e-6), (part, key)
    assert plain(dev) == plain(host)  # every detection metric, bit for bit


def test_predict_detections_match_for_device_and_host_nms(tiny_run):
    from distinajax.inference.predictor import Predictor

    run, _ = tiny_run
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 255, (150, 480, 3), dtype=np.uint8),
              rng.integers(0, 255, (120, 300, 3), dtype=np.uint8)]
    got = {}
    for where in ("device", "host"):
        p = Predictor(run, score_threshold=0.1, max_detections=30, nms=where)
        assert p.nms == where
        got[where] = p.predict_batch(images)
    for d, h in zip(got["device"], got["host"], strict=True):
        assert len(h) > 5
        np.testing.assert_array_equal(d.labels, h.labels)
        np.testing.assert_allclose(d.boxes, h.boxes, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(d.scores, h.scores, rtol=1e-6)


def test_predict_cli_nms_flag(capsys):
    """--nms picks the path (default: the run's eval.nms); anything else is refused."""
    from distinajax.commands.predict import build_parser

    base = ["in.png", "--workdir", "run", "--out", "out"]
    assert build_parser().parse_args(base).nms is None
    assert build_parser().parse_args([*base, "--nms", "host"]).nms == "host"
    with pytest.raises(SystemExit):
        build_parser().parse_args([*base, "--nms", "gpu"])
    assert "invalid choice: 'gpu'" in capsys.readouterr().err
