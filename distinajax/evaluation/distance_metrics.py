"""Distance errors of matched (detection, ground truth) pairs: MAE, RMSE, MRE, RMSLE, delta1;
and, for a model that predicts a sigma per detection, how well calibrated it is."""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Any

import numpy as np
from scipy import stats  # listed in pyproject (jax needs it too)

DISTANCE_METRICS = ("MAE", "RMSE", "MRE", "RMSLE", "delta1")
# d_hat is clamped to this before the ratio test of delta1 (avoids dividing by 0 or a negative).
_DELTA_EPS = 1e-6


def distance_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | int | None]:
    """Distance errors over matched pairs. pred [K] d_hat, gt [K] d, metres.

    MAE   = mean |d_hat - d|
    RMSE  = sqrt(mean (d_hat - d)^2)
    MRE   = mean |d_hat - d| / d                (relative to the GT distance)
    RMSLE = sqrt(mean (log(1 + max(d_hat, 0)) - log(1 + d))^2)
    delta1 = share of pairs with max(d_hat / d, d / d_hat) < 1.25 (d_hat clamped to 1e-6)
    Pairs with a non-finite value or d <= 0 are left out; ``count`` is the number used. With
    count 0 every metric is ``None``.
    """
    pred = np.asarray(pred, np.float64).reshape(-1)
    gt = np.asarray(gt, np.float64).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ in length")
    keep = np.isfinite(pred) & np.isfinite(gt) & (gt > 0)
    pred, gt = pred[keep], gt[keep]
    count = int(pred.size)
    if count == 0:
        return {**{k: None for k in DISTANCE_METRICS}, "count": 0}
    err = pred - gt
    log_err = np.log1p(np.maximum(pred, 0.0)) - np.log1p(gt)
    pos = np.maximum(pred, _DELTA_EPS)
    ratio = np.maximum(pos / gt, gt / pos)
    return {
        "MAE": float(np.mean(np.abs(err))),
        "RMSE": float(np.sqrt(np.mean(err**2))),
        "MRE": float(np.mean(np.abs(err) / gt)),
        "RMSLE": float(np.sqrt(np.mean(log_err**2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "count": count,
    }


# model.distance_uncertainty values that have a predicted distribution (DISTANCE_NLLS' keys)
UNCERTAINTY_KINDS = ("laplace", "gaussian")
# The central intervals reported as results["calibration"]["coverage"] and in the table.
COVERAGE_LEVELS = (0.5, 0.9)
# The nominal levels of the reliability plot.
RELIABILITY_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def interval_half_width(sigma: np.ndarray, p: float, kind: str) -> np.ndarray:
    """Half-width of the central p-interval around the predicted distance, metres.

    Laplace (sigma = b): P(|e| <= w) = 1 - exp(-w / b), so w = b ln(1 / (1 - p)).
    Gaussian (sigma = s): w = s z_{(1 + p) / 2}, z the standard normal quantile.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"interval level p={p} must lie in (0, 1)")
    sigma = np.asarray(sigma, np.float64)
    if kind == "laplace":
        return sigma * math.log(1.0 / (1.0 - p))
    if kind == "gaussian":
        return sigma * NormalDist().inv_cdf((1.0 + p) / 2.0)
    raise ValueError(f"unknown distribution {kind!r}; valid: {list(UNCERTAINTY_KINDS)}")


def calibration_metrics(
    pred: np.ndarray, gt: np.ndarray, sigma: np.ndarray, kind: str
) -> dict[str, Any]:
    """Calibration of predicted sigmas over matched pairs. pred, gt, sigma [K], metres.

    coverage      {"50": share of pairs with |d_hat - d| inside the central 50 % interval,
                  "90": the same for 90 %}; a calibrated model gives 0.5 and 0.9
    reliability   {nominal: RELIABILITY_LEVELS, observed: coverage at each}
    spearman      Spearman rank correlation of sigma and |d_hat - d| (rank-based: errors are
                  heavy-tailed and need not grow linearly with sigma; None for < 2 pairs or
                  a constant sigma / error)
    mean_sigma, median_sigma (metres), count (pairs used), distribution (kind)
    Pairs with a non-finite value, d <= 0 or sigma <= 0 are left out (as distance_metrics).
    """
    pred = np.asarray(pred, np.float64).reshape(-1)
    gt = np.asarray(gt, np.float64).reshape(-1)
    sigma = np.asarray(sigma, np.float64).reshape(-1)
    if not pred.shape == gt.shape == sigma.shape:
        raise ValueError(f"pred {pred.shape}, gt {gt.shape} and sigma {sigma.shape} differ "
                         "in length")
    interval_half_width(np.ones(1), 0.5, kind)  # an unknown kind fails here, whatever K
    keep = (np.isfinite(pred) & np.isfinite(gt) & (gt > 0) & np.isfinite(sigma)
            & (sigma > 0))
    abs_err, sigma = np.abs(pred[keep] - gt[keep]), sigma[keep]
    count = int(abs_err.size)

    def cover(p: float) -> float | None:
        if count == 0:
            return None
        return float(np.mean(abs_err <= interval_half_width(sigma, p, kind)))

    spearman = None
    if count >= 2 and np.ptp(sigma) > 0 and np.ptp(abs_err) > 0:
        spearman = float(stats.spearmanr(sigma, abs_err).statistic)
    return {
        "distribution": kind,
        "count": count,
        "coverage": {f"{round(p * 100)}": cover(p) for p in COVERAGE_LEVELS},
        "reliability": {"nominal": list(RELIABILITY_LEVELS),
                        "observed": [cover(p) for p in RELIABILITY_LEVELS]},
        "spearman": spearman,
        "mean_sigma": float(np.mean(sigma)) if count else None,
        "median_sigma": float(np.median(sigma)) if count else None,
    }
