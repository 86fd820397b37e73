"""Two-view geometry of the flow-seeded initializer: essential matrix, triangulation, parallax.

Correspondences come from a dense flow field at selected first-frame pixels; OpenCV's
five-point RANSAC (``cv2.findEssentialMat``) and a cheirality test (:func:`cheirality_pose`,
``cv2.recoverPose``'s rule) give the relative pose up to scale, and a per-point two-ray
least-squares triangulation gives the first-frame depths. The photometric refinement that
follows reuses the coarse initializer's kernels (:mod:`flownorm_vo.frontend.init_coarse`).

Convention:
    ``T_second_first`` maps first-camera coordinates to second-camera coordinates
    (``x2 = R·x1 + t``); pixels in DSO's convention (pixel (0, 0) is the sample at integer
    (0, 0)), which OpenCV shares; returned translations are unit length.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from flownorm_vo.flow.base import FlowField


@dataclass
class TwoViewGeometry:
    """One relative-pose hypothesis of :func:`two_view_candidates`.

    R (3,3), t (3,) unit: ``x2 = R·x1 + t``; inliers (N,) bool (Sampson distance below the
    threshold and in front of both cameras); depth1 (N,) z-depth in the first camera for
    |t| = 1 (NaN where not triangulated); parallax_deg (N,) angle between the rotated first
    ray and the second ray; score: MSAC cost (pixels², lower is better); source:
    "essential" or "homography"; consistent (N,) bool: Sampson distance below the threshold
    (without the cheirality test, which is meaningless under pure rotation).
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    depth1: np.ndarray
    parallax_deg: np.ndarray
    score: float = 0.0
    source: str = ""
    consistent: np.ndarray | None = None


def correspondences(
    flow: FlowField, uv: np.ndarray, width: int, height: int, margin: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """Second-image positions (N, 2) of first-image pixels ``uv`` (N, 2) and a keep mask (N,).

    Positions come from ``flow`` (host = first frame) sampled bilinearly at level 0; points
    that land outside the image (``margin`` pixels) or where ``flow.valid`` is False are
    dropped from the mask.
    """
    u2, v2 = flow.positions_at_level(uv[:, 0], uv[:, 1], 0, (width, height))
    keep = (
        np.isfinite(u2) & np.isfinite(v2) & (u2 >= margin) & (v2 >= margin)
        & (u2 <= width - 1 - margin) & (v2 <= height - 1 - margin)
    )
    if flow.valid is not None:
        # nearest flow-grid cell of each level-0 pixel
        sx = flow.width / width
        sy = flow.height / height
        xi = np.clip(np.rint((uv[:, 0] + 0.5) * sx - 0.5).astype(int), 0, flow.width - 1)
        yi = np.clip(np.rint((uv[:, 1] + 0.5) * sy - 0.5).astype(int), 0, flow.height - 1)
        keep &= flow.valid[yi, xi]
    return np.stack([u2, v2], axis=1), keep


def rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) rays ``K⁻¹·(u, v, 1)`` (z = 1) of pixels (N, 2)."""
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1)


def parallax_angles(p1: np.ndarray, p2: np.ndarray, K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(N,) degrees between ``R·ray1`` and ``ray2``: zero under pure rotation, whatever t is."""
    f1 = rays(p1, K) @ R.T
    f2 = rays(p2, K)
    f1 /= np.linalg.norm(f1, axis=1, keepdims=True)
    f2 /= np.linalg.norm(f2, axis=1, keepdims=True)
    c = np.clip(np.sum(f1 * f2, axis=1), -1.0, 1.0)
    return np.rad2deg(np.arccos(c))


def triangulate(
    p1: np.ndarray, p2: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depths ``(z1, z2)`` (N,) minimising |z1·R·ray1 + t − z2·ray2|² per point (midpoint).

    Rays have z = 1, so z1, z2 are z-depths in each camera. Near-parallel rays give large or
    non-finite depths; the caller filters them by cheirality and parallax.
    """
    a = rays(p1, K) @ R.T
    b = rays(p2, K)
    aa = np.sum(a * a, axis=1)
    bb = np.sum(b * b, axis=1)
    ab = np.sum(a * b, axis=1)
    at = a @ t
    bt = b @ t
    det = aa * bb - ab * ab
    with np.errstate(divide="ignore", invalid="ignore"):
        z1 = (-at * bb + ab * bt) / det
        z2 = (aa * bt - ab * at) / det
    return z1, z2


def sampson_sq(p1: np.ndarray, p2: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
               ) -> np.ndarray:
    """(N,) squared Sampson distances (pixels²) of matches to the epipolar geometry of (R, t)."""
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ (tx @ R) @ Ki
    x1 = np.column_stack([p1, np.ones(p1.shape[0])])
    x2 = np.column_stack([p2, np.ones(p2.shape[0])])
    Fx1 = x1 @ F.T
    Ftx2 = x2 @ F
    num = np.sum(x2 * Fx1, axis=1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return num / np.maximum(den, 1e-300)


def cheirality_pose(E: np.ndarray, p1: np.ndarray, p2: np.ndarray, K: np.ndarray,
                    mask: np.ndarray, distance: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """The (R, t) of ``E`` that ``cv2.recoverPose`` picks, without its per-point SVD.

    Same rule (OpenCV's five-point.cpp): of the four decompositions (R1, t), (R2, t),
    (R1, −t), (R2, −t) the one with most masked matches in front of both cameras and
    closer than ``distance`` (|t| = 1) wins, the first on a tie. The depths come from
    :func:`triangulate` (two-ray least squares) instead of a DLT per point: 0.4 ms instead
    of ~12 ms on 1500 matches, the same choice wherever the counts are not within a
    point or two of each other (checked on the initialisations of the precision sweep).
    """
    R1, R2, t = cv2.decomposeEssentialMat(np.ascontiguousarray(E, dtype=np.float64))
    t = t.reshape(3)
    m = np.asarray(mask).reshape(-1) != 0
    best: tuple[int, np.ndarray, np.ndarray] | None = None
    for R, tt in ((R1, t), (R2, t), (R1, -t), (R2, -t)):
        with np.errstate(invalid="ignore"):
            z1, z2 = triangulate(p1, p2, K, R, tt)
            good = int(np.count_nonzero(m & (z1 > 0) & (z1 < distance) & (z2 > 0)
                                        & (z2 < distance)))
        if best is None or good > best[0]:
            best = (good, R, tt)
    assert best is not None
    return best[1], best[2]


def _geometry(p1: np.ndarray, p2: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
              threshold_px: float, source: str) -> TwoViewGeometry:
    t = np.asarray(t, dtype=np.float64).reshape(3)
    t = t / max(float(np.linalg.norm(t)), 1e-300)
    err = sampson_sq(p1, p2, K, R, t)
    z1, z2 = triangulate(p1, p2, K, R, t)
    cheiral = np.isfinite(z1) & np.isfinite(z2) & (z1 > 0) & (z2 > 0)
    th2 = threshold_px * threshold_px
    inl = cheiral & (err < th2)
    # MSAC cost: inliers pay their error, everything else the threshold
    score = float(np.sum(np.where(inl, err, th2)))
    return TwoViewGeometry(np.asarray(R, dtype=np.float64), t, inl,
                           np.where(cheiral, z1, np.nan), parallax_angles(p1, p2, K, R),
                           score, source, err < th2)


def two_view_candidates(
    p1: np.ndarray,
    p2: np.ndarray,
    K: np.ndarray,
    ransac_threshold_px: float = 1.0,
    ransac_prob: float = 0.999,
    max_iterations: int = 1000,
    seed: int = 0,
) -> list[TwoViewGeometry]:
    """Relative-pose hypotheses of (N, 2) matches, best MSAC score first.

    Candidates: every essential matrix ``cv2.findEssentialMat`` returns (RANSAC at the
    threshold and at a quarter of it, and MAGSAC; pose by :func:`cheirality_pose`) and every
    decomposition of the RANSAC homography (``cv2.findHomography`` +
    ``cv2.decomposeHomographyMat``). The homography candidates matter for near-planar views
    (a wall filling the image), where the five-point RANSAC often settles on a wrong
    solution; the MSAC score over all matches ranks them.
    Empty when fewer than 5 matches.
    Convention: ``x2 = R·x1 + t`` (T_second_first), t unit length.
    """
    n = p1.shape[0]
    if n < 5:
        return []
    a = np.ascontiguousarray(p1, dtype=np.float64)
    b = np.ascontiguousarray(p2, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    cv2.setRNGSeed(int(seed))
    out: list[TwoViewGeometry] = []
    # several robust estimators / thresholds: on near-degenerate views one RANSAC run may
    # return a wrong E that still explains every match within the threshold; the MSAC score
    # over all matches (continuous inside the threshold) tells them apart
    runs = ((cv2.RANSAC, ransac_threshold_px), (cv2.RANSAC, 0.25 * ransac_threshold_px),
            (cv2.USAC_MAGSAC, ransac_threshold_px))
    for method, thr in runs:
        try:
            E, mask = cv2.findEssentialMat(a, b, K, method=method, prob=ransac_prob,
                                           threshold=thr, maxIters=max_iterations)
        except cv2.error:  # degenerate input (e.g. pure rotation) can trip the solver
            continue
        if E is None or mask is None:
            continue
        for k in range(E.shape[0] // 3):
            R, t = cheirality_pose(E[3 * k : 3 * k + 3], a, b, K, mask)
            out.append(_geometry(a, b, K, R, t, ransac_threshold_px, "essential"))
    try:
        H, _ = cv2.findHomography(a, b, cv2.RANSAC, ransac_threshold_px,
                                  maxIters=max_iterations, confidence=ransac_prob)
    except cv2.error:
        H = None
    if H is not None:
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
        for R, t in zip(Rs, ts):
            if np.linalg.norm(t) <= 1e-9:
                # pure rotation: every t fits; a stand-in t keeps the zero parallax visible
                t = np.array([0.0, 0.0, 1.0])
            out.append(_geometry(a, b, K, R, t, ransac_threshold_px, "homography"))
    out.sort(key=lambda g: g.score)
    return out
