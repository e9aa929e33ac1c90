"""End to end: the tiny model, targets and loss together can fit one fixed batch.

A jitted `value_and_grad` of the total loss (matching inside), batch norm with mutable
running averages, Adam. Miswired pieces (anchor order vs head order, target encoding, loss
signs, a stopped gradient) would most likely keep the loss from falling this fast. A falling
loss alone is not enough: a distance head that learnt one constant, or a box head that
learnt the mean offset, lowers it too. So the fitted outputs at the positive anchors are
compared with the best such trivial predictor, which must fail the same bound.

After 20 steps the fit still differs from one initialisation (or one CPU's round-off) to
the next, so each bound sits well outside the spread measured with
`benchmarks/learned_spread.py --test overfit` (`fit(seed)` varies the initialisation key,
`fit(image_seed=...)` the images' noise), and the classifier is judged by per-class
statistics rather than at every anchor. Measured on an AMD EPYC (lscpu: family 23 model 49,
Zen 2, AVX2, no AVX-512), jax 0.10.2, 2026-12-21, over 16 keys (16, 1-15) and 15 more
image-noise seeds (1-15, key 16), min-max of the 31 fits:

    quantity (measure())        measured       bound    best constant
    loss last/first             0.033-0.138    < 0.5
    box, cls term last/first    0.046-0.418    < 0.8
    distance term first         8.71-8.82      > 1.0
    distance term last/first    0.014-0.135    < 0.5
    distance error (m)          0.30-2.14      < 2.7    3.33
    per-object order gap (m)    2.26-8.40      > 1.0    0
    box delta error             0.110-0.240    < 0.4    0.84
    class share own > other     0.75-1.00      >= 0.6   0.5
    class margin own - other    0.18-0.82      > 0.05   0
    own / background score      35-59          > 5      <= 1.56

The former bound of 2.0 m on the distance error failed 3 of these fits (2.09, 2.14,
2.02 m); the former check of own > other at every positive anchor failed 3 too (keys 1 and
2: 2 of the 4 class-0 anchors, that class's margin 0.04 and -0.02; image seed 4: 1 anchor).
Miswired (`fit(miswire=...)`, keys 16, 1, 2): "shuffle_boxes" gives a box error of
1.05-1.09, "shuffle_distances" a distance error of 5.6-6.3 m and order gaps of -7.5 to
-2.9 m, "shuffle_labels" class shares of 0.36-0.50 (class margin -0.18 to 0.10): each fails
its check. The loss ratios pass under every miswire (the loss falls on permuted targets
too): they test the optimisation, not the wiring.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import OPTIMISED

from distinajax.anchors import AnchorGenerator
from distinajax.config import LossConfig, ModelConfig
from distinajax.losses import make_detection_loss
from distinajax.matching import Matcher, assign_targets
from distinajax.models import build_model, init_variables

CANVAS = (32, 64)
LEVELS = (3, 4)  # fewer levels and head convs: the compile is most of this test's time
STEPS = 20
SEED = 16  # the fixture's initialisation key and image noise
# miswire name -> the target permuted across the positive anchors
MISWIRES = {"shuffle_boxes": "box", "shuffle_distances": "distance", "shuffle_labels": "labels"}
# Bounds on the fit after STEPS, each well outside the measured spread (module docstring).
# The best constant output misses each error bound by far, asserted below so that they
# keep telling a fitted head from a trivial one.
MAX_LOSS_RATIO = 0.5  # last / first total loss
MAX_TERM_RATIO = 0.8  # last / first box and classification terms
MIN_FIRST_DISTANCE_LOSS = 1.0  # distances of 10-25 m against an output of ~0
MAX_DISTANCE_RATIO = 0.5
MAX_DISTANCE_ERR = 2.7  # mean |d_hat - d| in metres at the positive anchors
MIN_ORDER_GAP = 1.0  # metres between the per-object mean distances, in true order
MAX_BOX_ERR = 0.4  # mean |delta_hat - delta| of the encoded (std-divided) box deltas
# Per class, then the mean of the two classes: the share of the class's positives that
# score their own class above the other, and their mean (own - other) score.
MIN_CLASS_SHARE = 0.6
MIN_CLASS_MARGIN = 0.05
MIN_OWN_VS_BACKGROUND = 5.0  # mean own score at the positives / mean score at background
CONFIG = ModelConfig(depth=18, fpn_channels=32, head_channels=32, head_convs=2, levels=LEVELS,
                     num_classes=2, norm="batch", distance_head="base")
# (image, slot, box x1y1x2y2, class, distance in metres); slot 1 of image 1 stays padding.
OBJECTS = [
    (0, 0, (4, 4, 36, 28), 0, 10.0),
    (0, 1, (36, 2, 60, 30), 1, 25.0),
    (1, 0, (16, 4, 48, 30), 1, 18.0),
]


def make_batch(image_seed: int = SEED) -> tuple[np.ndarray, dict[str, jnp.ndarray]]:
    """Noise images with a bright (class 0) or dark (class 1) rectangle on every box."""
    boxes = np.zeros((2, 2, 4), np.float32)
    labels = np.zeros((2, 2), np.int32)
    distances = np.zeros((2, 2), np.float32)
    valid = np.zeros((2, 2), bool)
    images = np.random.default_rng(image_seed).normal(0, 0.3, (2, *CANVAS, 3)).astype(np.float32)
    for i, j, box, label, dist in OBJECTS:
        boxes[i, j], labels[i, j], distances[i, j], valid[i, j] = box, label, dist, True
        x1, y1, x2, y2 = box
        images[i, y1:y2, x1:x2] += 2.0 if label == 0 else -2.0
    batch = {"boxes": boxes, "labels": labels, "distances": distances, "box_valid": valid}
    return images, jax.tree.map(jnp.asarray, batch)


def miswire_permutation(matches: np.ndarray, seed: int) -> np.ndarray:
    """A permutation of the flattened [B * A] anchors that shuffles the positives among
    themselves and keeps every other anchor in place."""
    flat = matches.reshape(-1)
    perm = np.arange(flat.size)
    pos = np.flatnonzero(flat >= 0)
    perm[pos] = np.random.default_rng(seed).permutation(pos)
    return perm


def fit(seed: int = SEED, image_seed: int = SEED, miswire: str | None = None) -> dict:
    """STEPS Adam steps on the batch of `make_batch(image_seed)` from the initialisation
    `jax.random.key(seed)`; one compile. `miswire` (a MISWIRES key) trains on targets
    permuted across the positive anchors (the returned targets stay the true ones), the
    pipeline the checks below must fail on."""
    model = build_model(CONFIG)
    anchors = jnp.asarray(AnchorGenerator(LEVELS)(CANVAS).boxes)
    matcher = Matcher()
    loss_fn = make_detection_loss(LossConfig())
    images, batch = make_batch(image_seed)
    variables = init_variables(model, jax.random.key(seed), CANVAS)
    params, stats = variables["params"], variables["batch_stats"]
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)
    if miswire is not None:
        shuffled = MISWIRES[miswire]
        perm = jnp.asarray(miswire_permutation(
            np.asarray(assign_targets(anchors, batch, matcher)["matches"]), seed))

    def loss(params, stats):
        targets = assign_targets(anchors, batch, matcher)
        if miswire is not None:
            t = targets[shuffled]
            flat = t.reshape(-1, *t.shape[2:])
            targets = dict(targets, **{shuffled: flat[perm].reshape(t.shape)})
        out, upd = model.apply({"params": params, "batch_stats": stats}, images, train=True,
                               mutable=["batch_stats"])
        total, terms = loss_fn(out, targets)
        return total, (terms, upd["batch_stats"], targets["matches"])

    @jax.jit
    def step(params, stats, opt_state):
        (_, (terms, stats, matches)), grads = jax.value_and_grad(loss, has_aux=True)(
            params, stats
        )
        updates, opt_state = tx.update(grads, opt_state, params)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
        return optax.apply_updates(params, updates), stats, opt_state, terms, matches, finite

    # conftest.py compiles the suite without backend optimisations; for STEPS steps they
    # pay for themselves (about 3x faster steps for a somewhat longer compile).
    step = step.lower(params, stats, opt_state).compile(
        compiler_options=OPTIMISED)
    terms_seen, finite_seen, matches = [], [], None
    first_stats = stats
    for _ in range(STEPS):
        params, stats, opt_state, terms, matches, finite = step(params, stats, opt_state)
        terms_seen.append({k: float(v) for k, v in terms.items()})
        finite_seen.append(bool(finite))
    # The fitted outputs, as the loss sees them (batch statistics), against the targets.
    out, _ = jax.jit(lambda p, s: model.apply({"params": p, "batch_stats": s}, images,
                                              train=True, mutable=["batch_stats"]))(params, stats)
    targets = assign_targets(anchors, batch, matcher)
    return {"terms": terms_seen, "finite": finite_seen, "matches": np.asarray(matches),
            "stats": (first_stats, stats), "outputs": jax.device_get(out),
            "targets": jax.device_get(targets)}


@pytest.fixture(scope="module")
def history():
    return fit()


def at_positives(history, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(fitted output, target) of output `name` at the positive anchors: [P, ...] each."""
    pos = history["targets"]["matches"] >= 0
    target = {"box_deltas": "box", "distance": "distance"}[name]
    return np.asarray(history["outputs"][name])[pos], np.asarray(history["targets"][target])[pos]


def measure(history) -> dict[str, float]:
    """Every learnt quantity the tests below compare with a bound (see BOUNDS), and the
    trivial predictors' values that must miss the same bounds."""
    terms = history["terms"]
    q = {f"{k}_ratio": terms[-1][k] / terms[0][k] for k in ("loss", "box", "cls", "distance")}
    q["distance_first"] = terms[0]["distance"]
    pred, target = at_positives(history, "distance")
    q["distance_err"] = float(np.mean(np.abs(pred - target)))
    # The median is the constant of least mean absolute error: no constant does better.
    q["distance_constant_err"] = float(np.mean(np.abs(np.median(target) - target)))
    # Per object (10, 18 and 25 m), the mean prediction of its anchors: the smallest step
    # between objects in order of their true distance (negative: out of order).
    matches, dist = history["targets"]["matches"], np.asarray(history["outputs"]["distance"])
    by_object = sorted((d, float(dist[i][matches[i] == j].mean())) for i, j, _, _, d in OBJECTS)
    q["distance_order_gap"] = float(np.min(np.diff([m for _, m in by_object])))
    pred, target = at_positives(history, "box_deltas")  # [P, 4] encoded deltas
    q["box_err"] = float(np.mean(np.abs(pred - target)))
    # The per-coordinate median is the best constant (under this error), better than the
    # head's own mean deltas (what a head that learnt nothing per anchor gives).
    q["box_constant_err"] = min(float(np.mean(np.abs(np.median(target, axis=0) - target))),
                                float(np.mean(np.abs(pred.mean(axis=0) - target))))
    labels = history["targets"]["labels"]  # [B, A]: class id, -1 background, -2 ignore
    scores = 1.0 / (1.0 + np.exp(-np.asarray(history["outputs"]["cls_logits"], np.float64)))
    pos, cls = labels >= 0, np.maximum(labels, 0)[..., None]
    own = np.take_along_axis(scores, cls, -1)[..., 0][pos]
    other = np.take_along_axis(scores, 1 - cls, -1)[..., 0][pos]
    # Per class, then the mean of the two: with 4 positives of class 0 and 14 of class 1, a
    # constant favouring class 1 reaches a share of 14/18 over all positives (and a mean
    # margin up to 10/18), but a class share of 1/2 and a class margin of 0.
    share, margin = [], []
    for c in (0, 1):
        at = labels[pos] == c
        share.append(float(np.mean(own[at] > other[at])))
        margin.append(float(np.mean(own[at] - other[at])))
    q["cls_class_share"] = float(np.mean(share))
    q["cls_class_margin"] = float(np.mean(margin))
    q["cls_worse_class_margin"] = min(margin)
    q["cls_own_vs_background"] = float(own.mean() / scores[labels == -1].mean())
    # A constant output's background mean is that of its two class scores (s0 + s1) / 2;
    # its positives' mean own score at most the larger class share times s0 + s1.
    q["cls_constant_vs_background"] = 2 * max(float(np.mean(labels[pos] == c)) for c in (0, 1))
    # Not asserted: the worse class alone, and over all positives (see above).
    q["cls_share_all"] = float(np.mean(own > other))
    q["cls_margin_all"] = float(np.mean(own - other))
    return q


# measure() name -> (comparison, bound) that a test asserts; the *_constant_* values must miss
# the bound of the quantity they stand in for.
BOUNDS = {
    "loss_ratio": ("<", MAX_LOSS_RATIO),
    "box_ratio": ("<", MAX_TERM_RATIO),
    "cls_ratio": ("<", MAX_TERM_RATIO),
    "distance_first": (">", MIN_FIRST_DISTANCE_LOSS),
    "distance_ratio": ("<", MAX_DISTANCE_RATIO),
    "distance_err": ("<", MAX_DISTANCE_ERR),
    "distance_constant_err": (">", MAX_DISTANCE_ERR),
    "distance_order_gap": (">", MIN_ORDER_GAP),
    "box_err": ("<", MAX_BOX_ERR),
    "box_constant_err": (">", MAX_BOX_ERR),
    "cls_class_share": (">=", MIN_CLASS_SHARE),
    "cls_class_margin": (">", MIN_CLASS_MARGIN),
    "cls_own_vs_background": (">", MIN_OWN_VS_BACKGROUND),
    "cls_constant_vs_background": ("<", MIN_OWN_VS_BACKGROUND),
}


@pytest.fixture(scope="module")
def measured(history) -> dict[str, float]:
    return measure(history)


def test_every_object_has_positive_anchors(history) -> None:
    # Otherwise the fit below would say nothing about the box and distance terms.
    matches = history["matches"]
    for i, j, *_ in OBJECTS:
        assert np.sum(matches[i] == j) >= 1, (i, j)
    assert history["terms"][0]["num_pos"] > 0


def test_total_loss_falls(history, measured) -> None:
    terms = history["terms"]
    assert all(np.isfinite(t["loss"]) for t in terms) and all(history["finite"])
    assert measured["loss_ratio"] < MAX_LOSS_RATIO, [round(t["loss"], 3) for t in terms]
    # The box and classification terms fall too (more slowly and less smoothly).
    assert measured["box_ratio"] < MAX_TERM_RATIO, [round(t["box"], 3) for t in terms]
    assert measured["cls_ratio"] < MAX_TERM_RATIO, [round(t["cls"], 3) for t in terms]


def test_distance_loss_falls(history, measured) -> None:
    terms = history["terms"]
    assert measured["distance_first"] > MIN_FIRST_DISTANCE_LOSS
    assert measured["distance_ratio"] < MAX_DISTANCE_RATIO, [
        round(t["distance"], 3) for t in terms
    ]


def test_distance_head_fits_each_object_not_one_constant(history, measured) -> None:
    # The bound tells a fitted head from the best constant.
    assert measured["distance_constant_err"] > MAX_DISTANCE_ERR
    pred, target = at_positives(history, "distance")
    assert measured["distance_err"] < MAX_DISTANCE_ERR, (np.round(pred, 1), target)
    # Each object's anchors predict, on average, its distance's rank among the objects.
    assert measured["distance_order_gap"] > MIN_ORDER_GAP, measured["distance_order_gap"]


def test_box_head_regresses_each_anchor_not_mean_deltas(measured) -> None:
    assert measured["box_constant_err"] > MAX_BOX_ERR
    assert measured["box_err"] < MAX_BOX_ERR, (measured["box_err"], measured["box_constant_err"])


def test_classifier_tells_objects_and_classes_apart(history, measured) -> None:
    """Most positive anchors score their object's class above the other class (a constant
    output favours one class everywhere, so fails at the other class's anchors), by a
    clear mean margin, and far above what background anchors score."""
    labels = history["targets"]["labels"]
    assert {int(c) for c in labels[labels >= 0]} == {0, 1}
    # A constant output reaches a class share of 1/2, a class margin <= 0 and the ratio below.
    assert MIN_CLASS_SHARE > 0.5 and MIN_CLASS_MARGIN >= 0.0
    assert measured["cls_constant_vs_background"] < MIN_OWN_VS_BACKGROUND
    q = {k: round(v, 3) for k, v in measured.items() if k.startswith("cls_")}
    assert measured["cls_class_share"] >= MIN_CLASS_SHARE, q
    assert measured["cls_class_margin"] > MIN_CLASS_MARGIN, q
    assert measured["cls_own_vs_background"] > MIN_OWN_VS_BACKGROUND, q


def test_batch_norm_running_averages_move_in_training(history) -> None:
    before, after = history["stats"]
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), before, after)
    assert moved["backbone"]["bn1"]["mean"] > 0 and moved["backbone"]["bn1"]["var"] > 0
    assert all(np.isfinite(v) for v in jax.tree.leaves(moved))


def test_retinanet_trains_and_evaluates_without_distance(tiny_config) -> None:
    """`model.variant=retinanet` through the real train step and the evaluation runner:
    distance loss 0, total = cls + box, mAP computed, every distance metric None and the
    reason stated, decode + NMS give detections with NaN (JSON: null) distances."""
    from distinajax import config as config_lib
    from distinajax.anchors import AnchorGenerator
    from distinajax.data import pipeline
    from distinajax.data.datasets import load_splits
    from distinajax.evaluation.metrics import format_table
    from distinajax.evaluation.runner import evaluate_frames
    from distinajax.inference.predictor import detection_records
    from distinajax.inference.program import make_predict_fn
    from distinajax.optim import make_optimizer
    from distinajax.runs.state import create_train_state
    from distinajax.training.train_step import make_train_step

    cfg = config_lib.replace(tiny_config, model={"variant": "retinanet"})
    splits, _ = load_splits(cfg.data, seed=cfg.train.seed, splits=("train",), log=lambda _: None)
    frames = splits["train"][:4]
    tx, schedule = make_optimizer(cfg.optim, 4)
    model, state = create_train_state(cfg, tx, jax.random.key(0))
    assert "distance" not in state.params
    anchors = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas).boxes
    step = make_train_step(model, tx, schedule, make_detection_loss(cfg.loss), anchors,
                           Matcher.from_config(cfg.anchors))
    batch = next(pipeline.make_iterator(
        pipeline.build_train_dataset(frames, cfg.data, seed=0, batch_size=2)))
    keys = ("image", "boxes", "labels", "distances", "box_valid", "ignore_boxes", "ignore_valid")
    state, metrics = step(state, {k: jnp.asarray(batch[k]) for k in keys})
    m = {k: float(v) for k, v in metrics.items()}
    assert m["finite"] == 1.0 and m["num_pos"] > 0
    assert m["distance"] == 0.0
    assert m["loss"] == pytest.approx(m["cls"] + m["box"], rel=1e-6)

    results = evaluate_frames(cfg, model, state.variables(), frames, timing=False,
                              log=lambda _: None)
    assert results["mAP"] is not None
    assert results["distance_applicable"] is False
    assert "retinanet has no distance head" in results["distance_note"]
    pooled = results["distance"]["pooled"]
    assert all(pooled[k] is None for k in ("MAE", "RMSE", "MRE", "RMSLE", "delta1"))
    assert all(r["MAE"] is None for r in results["by_distance_bin"])
    nms_free = results["nms_free"]
    assert nms_free["MAE"] is None and nms_free["anchor_recall"] is not None
    assert results["losses"]["distance"] == 0.0
    assert "n/a: model.variant=retinanet" in format_table(results)
    # The pinhole prior still gives distances for the same detections.
    assert results["pinhole_baseline"]["distance"]["pooled"]["count"] == results["num_tp"]
    # Decoding and NMS (what predict.py runs) give finite boxes and null distances.
    from distinajax.decode import make_decode_fn
    from distinajax.inference.postprocess import to_detections

    ag = AnchorGenerator.from_config(cfg.anchors, cfg.model.levels)(cfg.data.canvas)
    decode = make_decode_fn(ag.boxes, ag.levels, cfg.data.canvas)
    out = make_predict_fn(model)(state.variables(), jnp.asarray(batch["image"]))
    dets = to_detections(jax.device_get(decode(out)), batch["scale"], batch["image_size"],
                         score_threshold=0.0)
    assert len(dets[0]) > 0 and np.all(np.isfinite(dets[0].boxes))
    recs = detection_records(dets[0], cfg.data.classes)
    assert all(r["distance"] is None for r in recs)
