"""Distance with its uncertainty (`model.distance_uncertainty=laplace|gaussian`): the NLLs
against hand-computed values, the interval coverage on hand-built errors, the model's extra
output (and "none" unchanged), sigma through decode / NMS / host post-processing, painting,
and a tiny config that trains a few steps and evaluates with the calibration keys."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.traverse_util import flatten_dict

from distinajax import config as config_lib
from distinajax.config import ConfigError, ModelConfig
from distinajax.decode import make_decode_fn
from distinajax.evaluation.distance_metrics import calibration_metrics, interval_half_width
from distinajax.evaluation.evaluator import DetectionEvaluator
from distinajax.evaluation.table import format_calibration
from distinajax.inference.detections import Detections, GroundTruth
from distinajax.inference.draw import detection_text, draw_detections, format_distance
from distinajax.inference.postprocess import to_detections
from distinajax.losses import (
    LOG_SCALE_MAX,
    LOG_SCALE_MIN,
    detection_loss,
    gaussian_nll,
    laplace_nll,
    make_detection_loss,
)
from distinajax.models import build_model
from distinajax.nms import apply_nms

LOG4, LOG3 = math.log(4.0), math.log(3.0)


# ------------------------------------------------------------------------------------ NLL


def test_nll_analytic_values():
    # d = 12, d* = 10, b = s = 4: Laplace 2/4 + ln 4, Gaussian 4/(2*16) + ln 4.
    f = lambda fn, p, t, s: float(fn(jnp.float32(p), jnp.float32(t), jnp.float32(s)))  # noqa: E731
    assert f(laplace_nll, 12, 10, LOG4) == pytest.approx(0.5 + 1.3862944, abs=1e-6)
    assert f(gaussian_nll, 12, 10, LOG4) == pytest.approx(0.125 + 1.3862944, abs=1e-6)
    assert f(laplace_nll, 30, 36, LOG3) == pytest.approx(2.0 + 1.0986123, abs=1e-6)
    # The clamp [ln 0.1, ln 150]: a log-scale of -10 acts as b = 0.1, of +10 as b = 150.
    assert f(laplace_nll, 12, 10, -10.0) == pytest.approx(20.0 - 2.3025851, abs=1e-4)
    assert f(laplace_nll, 12, 10, 10.0) == pytest.approx(2 / 150 + 5.0106353, abs=1e-5)
    assert f(gaussian_nll, 12, 10, -10.0) == pytest.approx(0.5 * 4 / 0.01 - 2.3025851, abs=1e-3)
    np.testing.assert_allclose([LOG_SCALE_MIN, LOG_SCALE_MAX], np.log([0.1, 150.0]))


@pytest.mark.parametrize("fn", [laplace_nll, gaussian_nll])
def test_nll_gradient_wrt_log_scale_is_zero_at_the_error(fn):
    # Laplace: d/dlog b = 1 - |e|/b = 0 at b = |e|; Gaussian: 1 - e^2/s^2 = 0 at s = |e|.
    grad = jax.grad(fn, argnums=2)
    for pred, target in ((12.0, 10.0), (7.0, 10.0), (40.0, 33.5)):
        at = jnp.float32(math.log(abs(pred - target)))
        assert float(grad(jnp.float32(pred), jnp.float32(target), at)) == pytest.approx(
            0.0, abs=1e-5)
        # below the optimum the NLL wants a larger scale, above it a smaller one
        assert float(grad(jnp.float32(pred), jnp.float32(target), at - 0.5)) < 0
        assert float(grad(jnp.float32(pred), jnp.float32(target), at + 0.5)) > 0


def _loss_inputs(with_scale: bool):
    out = {
        "cls_logits": jnp.array([[[-2.0, 1.0], [0.5, -1.0], [1.5, 0.0]]]),
        "box_deltas": jnp.array([[[0.1, 0.0, -0.2, 0.3], [0.0] * 4, [0.2, 0.1, 0.0, -0.1]]]),
        "distance": jnp.array([[12.0, 5.0, 30.0]]),
    }
    if with_scale:
        out["distance_log_scale"] = jnp.array([[LOG4, 0.0, LOG3]])
    tgt = {"labels": jnp.array([[0, -1, 1]]), "box": jnp.zeros((1, 3, 4)),
           "distance": jnp.array([[10.0, 0.0, 36.0]])}
    return out, tgt


def test_detection_loss_uses_the_nll_weighted_by_gamma():
    out, tgt = _loss_inputs(True)
    cfg = config_lib.LossConfig(distance_weight=0.5)
    total, terms = jax.jit(make_detection_loss(cfg, uncertainty="laplace"))(out, tgt)
    want = ((0.5 + math.log(4)) + (2.0 + math.log(3))) / 2  # mean over the 2 positives
    assert float(terms["distance"]) == pytest.approx(want, rel=1e-6)
    assert float(total) == pytest.approx(
        float(terms["cls"] + terms["box"]) + 0.5 * want, rel=1e-6)
    _, g = jax.jit(make_detection_loss(cfg, uncertainty="gaussian"))(out, tgt)
    assert float(g["distance"]) == pytest.approx(
        ((0.125 + math.log(4)) + (36 / 18 + math.log(3))) / 2, rel=1e-6)
    # The background anchor's log-scale gets no gradient.
    grads = jax.grad(lambda o: make_detection_loss(cfg, uncertainty="laplace")(o, tgt)[0])(out)
    assert float(grads["distance_log_scale"][0, 1]) == 0.0
    # Off: the plain distance losses as before, whatever the outputs lack.
    plain, _ = _loss_inputs(False)
    _, t = make_detection_loss(config_lib.LossConfig(distance_loss="l1"))(plain, tgt)
    assert float(t["distance"]) == pytest.approx((2.0 + 6.0) / 2)


def test_loss_and_outputs_must_agree():
    out, tgt = _loss_inputs(True)
    with pytest.raises(ValueError, match="log-scale but the loss has no distance_nll"):
        detection_loss(out, tgt)
    plain, _ = _loss_inputs(False)
    with pytest.raises(ValueError, match="outputs have no distance_log_scale"):
        detection_loss(plain, tgt, distance_nll=laplace_nll)
    with pytest.raises(ConfigError, match="distance_uncertainty='cauchy'"):
        make_detection_loss(config_lib.LossConfig(), uncertainty="cauchy")


# ------------------------------------------------------------------------------ coverage


def test_interval_half_widths():
    assert float(interval_half_width(np.array([1.0]), 0.5, "laplace")[0]) == pytest.approx(
        math.log(2))
    assert float(interval_half_width(np.array([2.0]), 0.9, "laplace")[0]) == pytest.approx(
        2 * math.log(10))
    assert float(interval_half_width(np.array([1.0]), 0.5, "gaussian")[0]) == pytest.approx(
        0.6744898, abs=1e-6)
    assert float(interval_half_width(np.array([2.0]), 0.9, "gaussian")[0]) == pytest.approx(
        2 * 1.6448536, abs=1e-6)
    with pytest.raises(ValueError, match="in \\(0, 1\\)"):
        interval_half_width(np.ones(1), 1.0, "laplace")
    with pytest.raises(ValueError, match="unknown distribution"):
        interval_half_width(np.ones(1), 0.5, "cauchy")


def test_coverage_on_hand_built_errors():
    gt = np.full(6, 20.0)
    # Laplace, b = 2: 50 % half-width 2 ln 2 = 1.386, 90 % 2 ln 10 = 4.605.
    err = np.array([1.0, 1.4, 3.0, 4.5, 5.0, -0.5])  # inside 50: 1.0, -0.5; 90: all but 5.0
    lap = calibration_metrics(gt + err, gt, np.full(6, 2.0), "laplace")
    assert lap["coverage"] == {"50": pytest.approx(2 / 6), "90": pytest.approx(5 / 6)}
    assert lap["count"] == 6 and lap["mean_sigma"] == pytest.approx(2.0)
    # Gaussian, s = 1: 0.674 and 1.645.
    err = np.array([0.6, -0.7, 1.0, 1.6, -1.7, 3.0])  # inside 50: 0.6; 90: 0.6, 0.7, 1.0, 1.6
    gau = calibration_metrics(gt + err, gt, np.ones(6), "gaussian")
    assert gau["coverage"] == {"50": pytest.approx(1 / 6), "90": pytest.approx(4 / 6)}
    assert gau["reliability"]["nominal"] == pytest.approx([0.1 * k for k in range(1, 10)])
    assert gau["reliability"]["observed"][4] == gau["coverage"]["50"]
    # Sigma rising with the error: Spearman 1; falling: -1; non-finite or 0 sigmas left out.
    sig = np.array([1.0, 2.0, 3.0, 4.0, np.nan, 0.0])
    up = calibration_metrics(gt + np.array([0.1, 0.5, 2.0, 9.0, 1.0, 1.0]), gt, sig, "laplace")
    assert up["spearman"] == pytest.approx(1.0) and up["count"] == 4
    down = calibration_metrics(gt + np.array([9.0, 2.0, 0.5, 0.1, 1, 1]), gt, sig, "laplace")
    assert down["spearman"] == pytest.approx(-1.0)
    empty = calibration_metrics(np.zeros(0), np.zeros(0), np.zeros(0), "gaussian")
    assert empty["count"] == 0 and empty["coverage"] == {"50": None, "90": None}
    assert empty["spearman"] is None


@pytest.mark.parametrize("kind", ["laplace", "gaussian"])
def test_coverage_of_samples_from_the_predicted_distribution_is_nominal(kind):
    rng = np.random.default_rng(16)
    sigma = rng.uniform(0.5, 5.0, 40_000)
    noise = rng.laplace(0, sigma) if kind == "laplace" else rng.normal(0, sigma)
    cal = calibration_metrics(30.0 + noise, np.full(sigma.size, 30.0), sigma, kind)
    for p, got in zip(cal["reliability"]["nominal"], cal["reliability"]["observed"],
                      strict=True):
        assert got == pytest.approx(p, abs=0.01)
    assert cal["spearman"] > 0.3  # bigger sigmas do give bigger errors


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


# --------------------------------------------------------------------------------- model


TINY = dict(depth=18, norm="group", distance_head="base", fpn_channels=16, head_channels=16,
            head_convs=1, levels=(3, 4))
CANVAS = (64, 128)


def _init(cfg: ModelConfig):
    model = build_model(cfg)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, *CANVAS, 3)), jnp.float32)
    variables = jax.jit(lambda k: model.init(k, x))(jax.random.key(16))
    return variables, jax.jit(lambda v: model.apply(v, x))(variables)


@pytest.fixture(scope="module")
def tiny_models():
    return {u: _init(ModelConfig(**TINY, distance_uncertainty=u)) for u in ("none", "laplace")}


def test_none_unchanged_and_laplace_adds_only_the_sibling(tiny_models):
    (plain, out_plain), (unc, out_unc) = tiny_models["none"], tiny_models["laplace"]
    fp, fu = flatten_dict(plain["params"]), flatten_dict(unc["params"])
    assert not any("log_scale" in k for k in fp)
    extra = set(fu) - set(fp)
    assert extra == {("distance", "head", "log_scale", "kernel"),
                     ("distance", "head", "log_scale", "bias")}
    for k, v in fp.items():  # every shared parameter bit-identical (flax folds in names)
        np.testing.assert_array_equal(np.asarray(v), np.asarray(fu[k]), err_msg=str(k))
    assert set(out_plain) == {"cls_logits", "box_deltas", "distance"}
    for k in out_plain:
        np.testing.assert_array_equal(np.asarray(out_plain[k]), np.asarray(out_unc[k]))
    s = out_unc["distance_log_scale"]
    assert s.shape == out_unc["distance"].shape and s.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(s), math.log(3.0), rtol=1e-6)  # sigma_init 3 m


def test_bboxext_sixth_channel_and_retinanet_refused():
    cfg = ModelConfig(**TINY, variant="bboxext", distance_uncertainty="gaussian",
                      distance_sigma_init=5.0)
    variables, out = _init(cfg)
    a = 9
    assert variables["params"]["regression"]["output"]["bias"].shape == (6 * a,)
    np.testing.assert_allclose(np.asarray(out["distance_log_scale"]), math.log(5.0), rtol=1e-6)
    with pytest.raises(ConfigError, match="variant=retinanet"):
        ModelConfig(variant="retinanet", distance_uncertainty="laplace")
    with pytest.raises(ConfigError, match="distance_uncertainty='student'"):
        ModelConfig(distance_uncertainty="student")
    with pytest.raises(ConfigError, match="distance_sigma_init"):
        ModelConfig(distance_sigma_init=0.0)


# -------------------------------------------------------------------------------- decode


def test_decode_nms_and_postprocess_carry_sigma():
    anchors = np.array([[0, 0, 10, 10], [50, 50, 70, 70], [0, 0, 11, 11]], np.float32)
    decode = make_decode_fn(anchors, np.array([3, 3, 4]), (100, 100), pre_nms_topk=3)
    out = {"cls_logits": jnp.array([[[2.0], [1.0], [0.0]]]),
           "box_deltas": jnp.zeros((1, 3, 4)),
           "distance": jnp.array([[10.0, 20.0, 30.0]]),
           "distance_log_scale": jnp.array([[math.log(2.0), 20.0, math.log(0.5)]])}
    dec = decode(out)
    # sorted by score; the log-scale of 20 is clamped to ln 150 (as the loss sees it)
    np.testing.assert_allclose(np.asarray(dec["sigmas"][0]), [2.0, 150.0, 0.5], rtol=1e-5)
    assert "sigmas" not in decode({k: v for k, v in out.items() if k != "distance_log_scale"})
    kept = apply_nms(dec, score_threshold=0.05, iou_threshold=0.5, max_detections=4)
    # the third box overlaps the first (IoU 0.83) and goes; padding holds sigma 0
    np.testing.assert_allclose(np.asarray(kept["sigmas"][0]), [2.0, 150.0, 0.0, 0.0], rtol=1e-5)
    host = to_detections(jax.device_get(dec), np.array([0.5]), np.array([[200, 200]]))
    np.testing.assert_allclose(host[0].sigmas, [2.0, 150.0], rtol=1e-5)
    dev = to_detections(jax.device_get(kept), np.array([0.5]), np.array([[200, 200]]))
    np.testing.assert_allclose(dev[0].sigmas, [2.0, 150.0], rtol=1e-5)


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


# ---------------------------------------------------------------------------- end to end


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


def test_export_carries_sigmas(tmp_path, tiny_models):
    from distinajax.interop.export import export_inference

    cfg = config_lib.replace(config_lib.load_preset("tiny"), model={
        **TINY, "distance_uncertainty": "laplace"}, data={"canvas": CANVAS})
    variables, _ = tiny_models["laplace"]
    path = export_inference(variables, cfg, tmp_path / "m.jaxexport", platforms=("cpu",))
    with np.load(path) as z:
        meta = json.loads(z["__meta__"].tobytes().decode())
    assert set(meta["outputs"]) == {"boxes", "scores", "labels", "distances", "levels",
                                    "valid", "sigmas"}
    assert meta["outputs"]["sigmas"].endswith(f"[b,{cfg.eval.max_detections}]")
