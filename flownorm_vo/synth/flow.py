"""Ground-truth optical flow from depth and relative pose, with an occlusion check.

Convention: ``T_b_a`` maps A-camera coordinates to B-camera coordinates; flow_ab[y, x] =
p_b − p_a for the pixel p_a = (x, y) of image A (DSO pixel convention, (u, v) order).
"""

from __future__ import annotations

import numpy as np


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) ``img`` at float coords (x, y) inside [0, W−1]×[0, H−1]."""
    h, w = img.shape
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 2)
    ax, ay = x - x0, y - y0
    top = (1 - ax) * img[y0, x0] + ax * img[y0, x0 + 1]
    bot = (1 - ax) * img[y0 + 1, x0] + ax * img[y0 + 1, x0 + 1]
    return (1 - ay) * top + ay * bot


def flow_from_depth(depth_a: np.ndarray, K: np.ndarray, T_b_a: np.ndarray,
                    depth_b: np.ndarray | None = None, tol: float = 0.02
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Flow of every A pixel into B and its validity.

    depth_a, depth_b: (H, W) z-depth (metres; NaN/≤0 = no surface). Returns
    ``flow_ab (H, W, 2) float32`` and ``valid_ab (H, W) bool``: valid iff depth_a is finite,
    the point is in front of B, projects inside [0, W−1]×[0, H−1] and (when depth_b is
    given) |z_b − depth_b(p_b)| < tol·z_b with depth_b sampled bilinearly (depth edges blend
    foreground and background and so fail the test: conservative at occlusion boundaries).
    """
    h, w = depth_a.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth_a.astype(np.float64)
    X = np.stack([(xs - cx) / fx * z, (ys - cy) / fy * z, z], -1)
    Xb = X @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    zb = Xb[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ub = fx * Xb[..., 0] / zb + cx
        vb = fy * Xb[..., 1] / zb + cy
    valid = np.isfinite(z) & (z > 0) & (zb > 1e-6) & np.isfinite(ub) & np.isfinite(vb)
    valid &= (ub >= 0) & (ub <= w - 1) & (vb >= 0) & (vb <= h - 1)
    if depth_b is not None:
        db = np.full((h, w), np.nan)
        db[valid] = bilinear(depth_b.astype(np.float64), ub[valid], vb[valid])
        with np.errstate(invalid="ignore"):
            valid &= np.abs(zb - db) < tol * zb
    flow = np.stack([ub - xs, vb - ys], -1).astype(np.float32)
    flow[~valid] = 0.0
    return flow, valid


def warp_by_flow(image_b: np.ndarray, flow_ab: np.ndarray) -> np.ndarray:
    """Image B sampled at p + flow_ab(p) (bilinear, float32): ≈ image A where the flow is valid."""
    h, w = image_b.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    x = np.clip(xs + flow_ab[..., 0], 0, w - 1)
    y = np.clip(ys + flow_ab[..., 1], 0, h - 1)
    return bilinear(image_b.astype(np.float64), x, y).astype(np.float32)
