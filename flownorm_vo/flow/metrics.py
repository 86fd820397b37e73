"""Optical-flow accuracy metrics (reference.md §7) and the σ definition (flownorm.md §3).

All take pred, gt: (H, W, 2) flow in the same grid's pixels and an optional (H, W) bool
``valid`` mask (None: every pixel); pixels with non-finite pred or gt are excluded too.
"""

from __future__ import annotations

import numpy as np

__all__ = ["endpoint_errors", "epe", "fl_all", "rms_epe"]


def endpoint_errors(
    pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """End-point errors and ground-truth magnitudes of the usable pixels.

    Returns (err (M,), gt_norm (M,)) float64 over valid, finite pixels.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[2] != 2:
        raise ValueError(f"pred and gt must both be (H, W, 2), got {pred.shape} and {gt.shape}")
    mask = np.isfinite(pred).all(axis=2) & np.isfinite(gt).all(axis=2)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != pred.shape[:2]:
            raise ValueError(f"valid must be {pred.shape[:2]}, got {valid.shape}")
        mask &= valid
    d = pred[mask] - gt[mask]
    return np.sqrt(np.sum(d * d, axis=1)), np.sqrt(np.sum(gt[mask] ** 2, axis=1))


def epe(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Average end-point error (px): mean of ‖pred − gt‖₂ over valid pixels; NaN if none."""
    err, _ = endpoint_errors(pred, gt, valid)
    return float(err.mean()) if err.size else float("nan")


def rms_epe(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """RMS end-point error (px): sqrt(mean ‖pred − gt‖²) — the σ of flownorm.md §3."""
    err, _ = endpoint_errors(pred, gt, valid)
    return float(np.sqrt(np.mean(err * err))) if err.size else float("nan")


def fl_all(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray | None = None,
    abs_px: float = 3.0,
    rel: float = 0.05,
) -> float:
    """KITTI-2015 Fl-all as a fraction in [0, 1]: share of valid pixels with EPE > 3 px
    *and* EPE > 5 % of |F_gt|. NaN if no pixel is valid."""
    err, gt_norm = endpoint_errors(pred, gt, valid)
    if not err.size:
        return float("nan")
    return float(np.mean((err > abs_px) & (err > rel * gt_norm)))
