"""Distance errors of matched (detection, ground truth) pairs: MAE, RMSE, MRE, RMSLE, delta1."""

from __future__ import annotations

import numpy as np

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
