"""DSO's 8-pixel residual pattern and its gradient-dependent weights.

Every photometric residual in the pipeline (immature-point tracing, point activation, window
BA) compares a small pattern of 8 pixels around a point rather than a single pixel, which
makes the residual robust to small motion blur and sub-pixel errors (DSO ``setting_pattern =
8``, ``staticPattern[8]``). Each pattern pixel is weighted by ``w = sqrt(c / (c + |∇I|²))``
with ``c = setting_outlierTHSumComponent = 50²``, so pixels on strong edges (whose intensity
varies most under a small position error) count less.

Convention:
    Offsets are ``(du, dv)`` = (x, y) in pixels, added to the point's host pixel; DSO's pixel
    convention (pixel (0, 0) is the sample at integer coordinate (0, 0)); images ``img[y, x]``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: (8, 2) int32 pattern offsets (du, dv): DSO's ``setting_pattern = 8``; padding 2 pixels.
PATTERN = np.array(
    [(0, -2), (-1, -1), (1, -1), (-2, 0), (0, 0), (2, 0), (-1, 1), (0, 2)], dtype=np.int32
)
PATTERN_NUM = 8
PATTERN_PADDING = 2
#: ``setting_outlierTHSumComponent``: the c in w = sqrt(c / (c + |∇I|²)).
GRADIENT_WEIGHT_C = 50.0**2


@njit(cache=True, nogil=True)
def gradient_weight(grad_sq: float, c: float) -> float:
    """DSO's pattern-pixel weight ``sqrt(c / (c + |∇I|²))`` in (0, 1]."""
    return np.sqrt(c / (c + grad_sq))


@njit(cache=True, nogil=True)
def host_pattern(
    image: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    pattern: np.ndarray,
    c: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pattern intensities, weights and gradient structure of points at integer host pixels.

    image, dx, dy: (H, W) float32 host intensity and gradients; u, v: (N,) float32 pixel
    coordinates (integers as floats, as DSO creates candidates on pixel centres);
    pattern: (P, 2) int32 offsets. Returns ``color (N, P) float32``, ``weights (N, P)
    float32``, ``grad_h (N, 3) float32 = [Σgx², Σgxgy, Σgy²]`` over the pattern (DSO's
    ``gradH``) and ``valid (N,) bool`` (False when a pattern pixel leaves the image or is not
    finite; such points get NaN colors).
    """
    n = u.shape[0]
    p = pattern.shape[0]
    h, w = image.shape
    color = np.empty((n, p), dtype=np.float32)
    weights = np.empty((n, p), dtype=np.float32)
    grad_h = np.zeros((n, 3), dtype=np.float32)
    valid = np.ones(n, dtype=np.bool_)
    for i in range(n):
        ui = int(np.rint(u[i]))
        vi = int(np.rint(v[i]))
        gxx = 0.0
        gxy = 0.0
        gyy = 0.0
        for k in range(p):
            x = ui + pattern[k, 0]
            y = vi + pattern[k, 1]
            if x < 0 or y < 0 or x >= w or y >= h:
                valid[i] = False
                color[i, k] = np.nan
                weights[i, k] = np.nan
                continue
            val = float(image[y, x])
            gx = float(dx[y, x])
            gy = float(dy[y, x])
            if not (np.isfinite(val) and np.isfinite(gx) and np.isfinite(gy)):
                valid[i] = False
            color[i, k] = val
            weights[i, k] = gradient_weight(gx * gx + gy * gy, c)
            gxx += gx * gx
            gxy += gx * gy
            gyy += gy * gy
        grad_h[i, 0] = gxx
        grad_h[i, 1] = gxy
        grad_h[i, 2] = gyy
    return color, weights, grad_h, valid
