"""Brightness between frames: DSO's affine model ``I ≈ exp(a)·I_ref + b``.

Every frame carries an absolute ``(A, B)`` with ``I_frame ≈ exp(A)·I_first + B`` (exposure
folded in); the tracker and the immature-point filter work with the host→target transfer
``(α, β)``: ``α = A_t − A_h``, ``β = B_t − exp(α)·B_h``.
"""

from __future__ import annotations

import math

import numpy as np


def relative_affine(host: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(α, β) with I_target ≈ exp(α)·I_host + β from two absolute (A, B)."""
    alpha = float(target[0] - host[0])
    beta = float(target[1] - math.exp(alpha) * host[1])
    return alpha, beta


def compose_affine(host: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """Absolute (A, B) of a target tracked with (α, β) against ``host``."""
    return np.array([host[0] + alpha, beta + math.exp(alpha) * host[1]])

