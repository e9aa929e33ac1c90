"""Learning on real KITTI: fit 2 real frames, then find their objects with the inference path.

Two frames of ../shared/data/kitti_sample (000021: 8 objects at 3-32 m, three classes, two
DontCare regions; 000002: 2 objects at 9 and 34 m) at a 128x416 canvas, ResNet-18 with group
norm from scratch, 32-channel FPN and heads; 70 Adam steps on the real train pipeline and
train step (reader, resize, anchors, matcher, losses). Then the real inference path: jitted
forward, device decode, host NMS at the eval config's thresholds, mapped back to original
pixels, matched by the paper protocol's VOC rule and scored by its evaluator.

The checks are ones a broken chain fails: each is also run on an ablation that must fail
it. Box regression: the median IoU of the matched detections must reach 0.72, while the
same network with its box deltas replaced by their mean (what a head that learnt nothing
per anchor gives) stays near 0.57 (an anchor alone reaches IoU 0.5 by construction, so
"IoU >= 0.5" alone would not test the regression). Distance: the median relative error
must be below 15 %, which no constant distance reaches on these labels (the best one has
23 %).

Anchors use `anchors.size_factor=2` (16 px at P3): at 128x416 a KITTI frame is scaled by
1/3 and the default 32 px anchors would reach IoU 0.5 with only 30 of the sample's 95
objects; with 16 px, all 10 objects of these two frames have an anchor.

The train step is compiled with XLA's backend optimisations (tests/conftest.py turns them
off for the suite): 0.5 s instead of 1.3 s a step on the 2-core development machine.
Measured there (CPU, 2026-12-15, other jobs running): 67-80 s of pytest wall time for
this module; at 50 steps mAP was 0.72 at seed 16 (loss 0.23x), so 70 is the shortest run
measured to pass with a margin.

The bounds sit well outside the spread over initialisations (standing in for another CPU,
whose round-off sends the fit down another path), measured with
`benchmarks/learned_spread.py --test real_fit` (`fit(seed)` varies the initialisation key;
the data pipeline keeps seed 16) on an AMD EPYC (lscpu: family 23 model 49, Zen 2, AVX2,
no AVX-512), jax 0.10.2, 2026-12-21, over keys 16 and 1-9, min-max of the 10 fits:

    quantity (measure())         measured       bound     ablation
    loss last/first              0.071-0.190    < 0.3
    recall (IoU >= 0.5)          1.0            >= 0.8
    median IoU                   0.811-0.930    >= 0.72   mean deltas 0.545-0.615
    mAP                          0.932-0.996    >= 0.8
    median relative dist. error  0.024-0.073    < 0.15    best constant 0.229

The former loss bound of 0.2 passed key 1 by 0.01 (0.190). Miswired (`fit(16, miswire=...)`,
targets permuted across the positive anchors): "shuffle_boxes" gives median IoU 0.53 and
mAP 0.52, "shuffle_distances" a median relative error of 0.32, "shuffle_labels" mAP 0.18
(median IoU 0.717): each fails its check. The loss ratio passes under each (0.13-0.18).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import OPTIMISED, shared_data_path

from distinajax import config as config_lib
from distinajax.anchors import AnchorGenerator
from distinajax.data import pipeline
from distinajax.data.kitti import read_kitti
from distinajax.decode import make_decode_fn
from distinajax.evaluation.metrics import TP, DetectionEvaluator, GroundTruth, box_iou, match_image
from distinajax.inference.postprocess import to_detections
from distinajax.inference.program import make_predict_fn
from distinajax.losses import make_detection_loss
from distinajax.matching import Matcher, assign_targets
from distinajax.optim import make_optimizer
from distinajax.runs.state import create_train_state
from distinajax.training.train_step import make_train_step

pytestmark = [pytest.mark.slow, pytest.mark.real_data]

FRAME_IDS = ("000021", "000002")
CANVAS = (128, 416)
STEPS = 70
SEED = 16  # the fixture's initialisation key (and the data pipeline's seed)
# miswire name -> the target permuted across the positive anchors
MISWIRES = {"shuffle_boxes": "box", "shuffle_distances": "distance", "shuffle_labels": "labels"}
MAX_LOSS_RATIO = 0.3  # last / first total loss
MIN_RECALL = 0.8  # share of labelled objects with a true-positive detection (IoU >= 0.5)
MIN_MEDIAN_IOU = 0.72  # of those detections with their objects
MAX_MEDIAN_REL_ERR = 0.15  # |d_hat - d| / d over the true positives
MIN_MAP = 0.8
DEVICE_KEYS = ("image", "boxes", "labels", "distances", "box_valid", "ignore_boxes",
               "ignore_valid")


def fit_config() -> config_lib.Config:
    return config_lib.Config(
        name="real_fit",
        model=config_lib.ModelConfig(
            depth=18, norm="group", distance_head="base", fpn_channels=32, head_channels=32,
            head_convs=2, distance_bias_init=20.0, conv_impl="matmul_wgrad"),
        anchors=config_lib.AnchorConfig(size_factor=2.0),
        loss=config_lib.LossConfig(distance_loss="l1", distance_weight=0.2),
        data=config_lib.DataConfig(
            dataset="kitti", canvas=CANVAS, min_side=CANVAS[0], max_side=CANVAS[1],
            max_boxes=16, max_ignore=8, hflip_prob=0.0),
        optim=config_lib.OptimConfig(learning_rate=2e-3, clip_norm=1.0),
        train=config_lib.TrainConfig(seed=SEED, batch_size=len(FRAME_IDS)),
    )  # fmt: skip


def miswire_permutation(matches: np.ndarray, seed: int) -> np.ndarray:
    """A permutation of the flattened [B * A] anchors that shuffles the positives among
    themselves and keeps every other anchor in place."""
    flat = matches.reshape(-1)
    perm = np.arange(flat.size)
    pos = np.flatnonzero(flat >= 0)
    perm[pos] = np.random.default_rng(seed).permutation(pos)
    return perm


def fit(seed: int = SEED, miswire: str | None = None) -> dict:
    """STEPS steps from the initialisation `jax.random.key(seed)` (the data pipeline keeps
    its seed), then the inference path; one compile. `miswire` (a MISWIRES key) trains on
    targets permuted across the positive anchors, the pipeline the checks must fail on."""
    root = shared_data_path("kitti_sample")
    cfg = fit_config()
    frames, summary = read_kitti(root, cfg.data.classes, frame_ids=FRAME_IDS)
    assert summary.ok and [f.frame_id for f in frames] == list(FRAME_IDS)
    tx, schedule = make_optimizer(cfg.optim, STEPS)
    model, state = create_train_state(cfg, tx, jax.random.key(seed))
    ag = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(CANVAS)
    matcher = Matcher.from_config(cfg.anchors)
    loss_fn = make_detection_loss(cfg.loss)
    # One batch of the training pipeline holds both frames; without augmentation every
    # later batch has the same content, so it is reused (no image decoding per step).
    batches = pipeline.make_iterator(pipeline.build_train_dataset(
        frames, cfg.data, seed=cfg.train.seed, batch_size=cfg.train.batch_size))
    batch = {k: jnp.asarray(v) for k, v in next(batches).items() if k in DEVICE_KEYS}
    if miswire is not None:
        shuffled, true_loss = MISWIRES[miswire], loss_fn
        perm = jnp.asarray(miswire_permutation(
            np.asarray(assign_targets(jnp.asarray(ag.boxes), batch, matcher)["matches"]), seed))

        def loss_fn(outputs, targets):
            t = targets[shuffled]
            flat = t.reshape(-1, *t.shape[2:])
            return true_loss(outputs, dict(targets, **{shuffled: flat[perm].reshape(t.shape)}))

    step = make_train_step(model, tx, schedule, loss_fn, ag.boxes, matcher)
    # conftest.py compiles the suite without backend optimisations; this loop runs 70
    # steps, where they still pay for themselves (0.5 s instead of 1.3 s a step).
    step = step.lower(state, batch).compile(
        compiler_options=OPTIMISED)
    history = []
    for _ in range(STEPS):
        state, metrics = step(state, batch)
        history.append(metrics)
    history = [{k: float(v) for k, v in m.items()} for m in jax.device_get(history)]

    # The inference path of evaluate.py / predict.py.
    ec = cfg.eval
    eval_batch = next(pipeline.make_iterator(
        pipeline.build_eval_dataset(frames, cfg.data, batch_size=len(frames))))
    outputs = make_predict_fn(model)(state.variables(), jnp.asarray(eval_batch["image"]))
    decode = make_decode_fn(ag.boxes, ag.levels, CANVAS, pre_nms_topk=ec.pre_nms_topk)

    def detect(out: dict) -> list:
        return to_detections(jax.device_get(decode(out)), eval_batch["scale"],
                             eval_batch["image_size"], score_threshold=ec.score_threshold,
                             iou_threshold=ec.nms_iou, max_detections=ec.max_detections)

    mean_deltas = jnp.broadcast_to(outputs["box_deltas"].mean(axis=1, keepdims=True),
                                   outputs["box_deltas"].shape)
    return {
        "cfg": cfg, "frames": frames, "history": history, "detections": detect(outputs),
        "mean_delta_detections": detect(dict(outputs, box_deltas=mean_deltas)),
    }  # fmt: skip


@pytest.fixture(scope="module")
def fitted():
    return fit()


def per_object(detections: list, frames: list) -> dict[str, np.ndarray]:
    """The VOC-rule true positive of each labelled object (if any): IoU and distances."""
    found, ious, pred, gt = [], [], [], []
    for det, frame in zip(detections, frames, strict=True):
        status, gt_index = match_image(det.boxes, det.scores, det.labels, frame.boxes,
                                       frame.labels, frame.ignore_boxes)
        for j in range(frame.num_objects):
            tp = np.flatnonzero((status == TP) & (gt_index == j))
            found.append(tp.size > 0)
            if tp.size:
                k = tp[0]
                ious.append(box_iou(det.boxes[k:k + 1], frame.boxes[j:j + 1])[0, 0])
                pred.append(det.distances[k])
                gt.append(frame.distances[j])
    return {"found": np.asarray(found), "iou": np.asarray(ious), "pred": np.asarray(pred),
            "gt": np.asarray(gt)}


def median_rel_err(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(np.median(np.abs(pred - gt) / gt))


def measure(fitted) -> dict[str, float]:
    """Every learnt quantity the tests below compare with a bound (see BOUNDS), and the
    ablations' values that must miss the same bounds."""
    h, frames = fitted["history"], fitted["frames"]
    obj = per_object(fitted["detections"], frames)
    names = list(fitted["cfg"].data.classes)
    ev = DetectionEvaluator(len(names), names)
    for det, frame in zip(fitted["detections"], frames, strict=True):
        ev.add(det, GroundTruth.from_annotation(frame))
    # Without learnt per-anchor regression the boxes are the anchors': still IoU >= 0.5
    # (the matcher's positives), but far from the fitted boxes. No match: IoU 0.
    ablation = per_object(fitted["mean_delta_detections"], frames)
    # No constant output reaches the distance bound on these labels.
    labels = np.concatenate([f.distances for f in frames])
    grid = np.linspace(labels.min(), labels.max(), 1000)
    return {
        "loss_ratio": h[-1]["loss"] / h[0]["loss"],
        "recall": float(obj["found"].mean()),
        "median_iou": float(np.median(obj["iou"])) if obj["iou"].size else 0.0,
        "mAP": float(ev.compute(include_curves=False)["mAP"]),
        "mean_delta_median_iou": float(np.median(ablation["iou"])) if ablation["iou"].size
        else 0.0,
        "median_rel_err": median_rel_err(obj["pred"], obj["gt"]) if obj["pred"].size
        else float("inf"),
        "constant_rel_err": min(median_rel_err(np.full_like(labels, c), labels) for c in grid),
    }  # fmt: skip


# measure() name -> (comparison, bound) that a test asserts; the ablations must miss the
# bound of the quantity they stand in for.
BOUNDS = {
    "loss_ratio": ("<", MAX_LOSS_RATIO),
    "recall": (">=", MIN_RECALL),
    "median_iou": (">=", MIN_MEDIAN_IOU),
    "mAP": (">=", MIN_MAP),
    "mean_delta_median_iou": ("<", MIN_MEDIAN_IOU),
    "median_rel_err": ("<", MAX_MEDIAN_REL_ERR),
    "constant_rel_err": (">", MAX_MEDIAN_REL_ERR),
}


@pytest.fixture(scope="module")
def measured(fitted) -> dict[str, float]:
    return measure(fitted)


def test_training_fits_the_frames(fitted, measured):
    h = fitted["history"]
    assert all(m["finite"] == 1.0 for m in h)
    assert h[0]["num_pos"] > 0
    assert measured["loss_ratio"] < MAX_LOSS_RATIO, [round(m["loss"], 3) for m in h[::10]]


def test_detections_land_on_the_labelled_boxes(fitted, measured):
    obj = per_object(fitted["detections"], fitted["frames"])
    assert obj["found"].size == 10
    assert measured["recall"] >= MIN_RECALL, obj["found"]
    assert measured["median_iou"] >= MIN_MEDIAN_IOU, np.round(obj["iou"], 2)
    assert measured["mAP"] >= MIN_MAP, measured
    assert measured["mean_delta_median_iou"] < MIN_MEDIAN_IOU, measured


def test_distances_are_near_the_labels(fitted, measured):
    obj = per_object(fitted["detections"], fitted["frames"])
    assert obj["pred"].size >= MIN_RECALL * obj["found"].size
    assert measured["median_rel_err"] < MAX_MEDIAN_REL_ERR, (np.round(obj["pred"], 1), obj["gt"])
    assert measured["constant_rel_err"] > MAX_MEDIAN_REL_ERR
