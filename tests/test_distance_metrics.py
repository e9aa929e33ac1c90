"""Distance metrics of matched pairs (evaluation/distance_metrics.py): MAE, RMSE, MRE, RMSLE
and delta1 by hand, and the calibration of predicted sigmas (interval half-widths, coverage,
reliability, Spearman)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from distinajax.evaluation.distance_metrics import (
    calibration_metrics,
    distance_metrics,
    interval_half_width,
)


def test_distance_metrics_hand_pairs():
    d = np.array([10.0, 20.0])
    d_hat = np.array([11.0, 18.0])
    m = distance_metrics(d_hat, d)
    # errors +1, -2
    assert m["MAE"] == pytest.approx((1 + 2) / 2)  # 1.5
    assert m["RMSE"] == pytest.approx(math.sqrt((1 + 4) / 2))  # sqrt(2.5)
    assert m["MRE"] == pytest.approx((1 / 10 + 2 / 20) / 2)  # 0.1, divided by the GT d
    rmsle = math.sqrt(((math.log(12) - math.log(11)) ** 2 + (math.log(19) - math.log(21)) ** 2) / 2)
    assert m["RMSLE"] == pytest.approx(rmsle)
    # ratios 11/10 = 1.1 and 20/18 = 1.11, both < 1.25
    assert m["delta1"] == 1.0
    assert m["count"] == 2


def test_distance_metrics_delta_and_clamping():
    # Pairs (d_hat, d): (40, 30) ratio 1.33 fails; (12, 10) 1.2 passes; (-1, 4) d_hat clamped.
    m = distance_metrics(np.array([40.0, 12.0, -1.0]), np.array([30.0, 10.0, 4.0]))
    assert m["delta1"] == pytest.approx(1 / 3)
    assert m["MAE"] == pytest.approx((10 + 2 + 5) / 3)
    assert m["MRE"] == pytest.approx((10 / 30 + 2 / 10 + 5 / 4) / 3)
    # RMSLE uses log(1 + max(d_hat, 0)): the third term is log(1) - log(5).
    terms = [math.log(41) - math.log(31), math.log(13) - math.log(11), 0 - math.log(5)]
    assert m["RMSLE"] == pytest.approx(math.sqrt(sum(t * t for t in terms) / 3))


def test_distance_metrics_empty_and_invalid():
    assert distance_metrics(np.zeros(0), np.zeros(0)) == {
        "MAE": None, "RMSE": None, "MRE": None, "RMSLE": None, "delta1": None, "count": 0,
    }  # fmt: skip
    # A pair without a usable GT distance (NaN, or 0) is left out.
    m = distance_metrics(np.array([11.0, 5.0, 3.0]), np.array([10.0, np.nan, 0.0]))
    assert m["count"] == 1 and m["MAE"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- calibration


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
