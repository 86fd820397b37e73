"""FlowInit: the pose that fits the flow, a trial for the tracker (docs/flow.md, *FlowInit*).

FlowInit estimates the host → target pose from the flow positions of host points with
known inverse depth by robust Gauss-Newton / Levenberg-Marquardt on SE(3):

    T0 = argmin_T Σ_i ρ(‖π(p_i, T, d_i) − p°_i‖)

with a Huber kernel ρ on the 2-D reprojection distance. The tracker inserts T0 into its
queue of trial poses (the paper found T0 unstable as the sole initialisation). The
FlowNorm factor is elsewhere: ``flownorm_vo/kernels/flownorm.py``.

Convention: T is ``T_target_host`` (host-camera → target-camera coordinates); updates are
left increments ``T ← exp(δ)·T`` with ``δ = (v, ω)``; pixels in the DSO convention.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from flownorm_vo.flow.base import FlowField
from flownorm_vo.geometry.lie import se3_exp

__all__ = [
    "FlowInitResult",
    "flowinit_accumulate",
    "flowinit_from_field",
    "flowinit_pose",
    "flowinit_trial",
]

# Points whose projection depth Z (of the homogeneous point R·x + t·d) falls below this
# are behind the target camera: they contribute no Jacobian and a saturated energy.
_MIN_Z = 1e-6
# Energy given to a point behind the camera (Huber energy of a residual this long, px), so
# that steps pushing points behind the camera are rejected.
_BEHIND_RESIDUAL_PX = 1.0e4


class FlowInitResult(NamedTuple):
    """Result of :func:`flowinit_pose`; unpacks as (T_target_host, inlier_ratio, success)."""

    T_target_host: np.ndarray
    inlier_ratio: float
    success: bool


@njit(cache=True, nogil=True)
def _huber_energy(r: float, k: float) -> float:
    if r <= k:
        return 0.5 * r * r
    return k * (r - 0.5 * k)


@njit(cache=True, nogil=True)
def _flowinit_accumulate_kernel(
    xn: np.ndarray,
    yn: np.ndarray,
    idepth: np.ndarray,
    u_obs: np.ndarray,
    v_obs: np.ndarray,
    T: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    huber_px: float,
    inlier_px: float,
    H: np.ndarray,
    b: np.ndarray,
    stats: np.ndarray,
) -> None:
    """Huber-weighted normal equations of the reprojection residuals at pose T.

    Per point: host ray (xn, yn, 1), inverse depth d ≥ 0, observed flow position
    (u_obs, v_obs). The homogeneous target point is X = R·(xn, yn, 1) + t·d (d·X_target,
    valid for d = 0). Residual r = π(X) − p°; left-increment Jacobian
    ∂r/∂δ = [d·∂π/∂X, ∂π/∂X · (−[X]×)]. Writes H (6,6) = Σ w JᵀJ, b (6,) = Σ w Jᵀr and
    stats = (energy Σ ρ(|r|), n_in_front, n_inliers (|r| ≤ inlier_px)).
    """
    for i in range(6):
        b[i] = 0.0
        for j in range(6):
            H[i, j] = 0.0
    energy = 0.0
    n_front = 0
    n_in = 0
    behind = _huber_energy(_BEHIND_RESIDUAL_PX, huber_px)
    J = np.empty((2, 6))
    for n in range(xn.shape[0]):
        d = idepth[n]
        X = T[0, 0] * xn[n] + T[0, 1] * yn[n] + T[0, 2] + T[0, 3] * d
        Y = T[1, 0] * xn[n] + T[1, 1] * yn[n] + T[1, 2] + T[1, 3] * d
        Z = T[2, 0] * xn[n] + T[2, 1] * yn[n] + T[2, 2] + T[2, 3] * d
        if not Z > _MIN_Z:
            energy += behind
            continue
        iz = 1.0 / Z
        x = X * iz
        y = Y * iz
        ru = fx * x + cx - u_obs[n]
        rv = fy * y + cy - v_obs[n]
        rn = np.sqrt(ru * ru + rv * rv)
        if not np.isfinite(rn):
            energy += behind
            continue
        n_front += 1
        if rn <= inlier_px:
            n_in += 1
        energy += _huber_energy(rn, huber_px)
        w = 1.0 if rn <= huber_px else huber_px / rn
        J[0, 0] = fx * iz * d
        J[0, 1] = 0.0
        J[0, 2] = -fx * iz * d * x
        J[0, 3] = -fx * x * y
        J[0, 4] = fx * (1.0 + x * x)
        J[0, 5] = -fx * y
        J[1, 0] = 0.0
        J[1, 1] = fy * iz * d
        J[1, 2] = -fy * iz * d * y
        J[1, 3] = -fy * (1.0 + y * y)
        J[1, 4] = fy * x * y
        J[1, 5] = fy * x
        for i in range(6):
            b[i] += w * (J[0, i] * ru + J[1, i] * rv)
            for j in range(i, 6):
                H[i, j] += w * (J[0, i] * J[0, j] + J[1, i] * J[1, j])
    for i in range(6):
        for j in range(i):
            H[i, j] = H[j, i]
    stats[0] = energy
    stats[1] = n_front
    stats[2] = n_in


def _normalised_rays(points_host: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return (
        np.ascontiguousarray((points_host[:, 0] - cx) / fx),
        np.ascontiguousarray((points_host[:, 1] - cy) / fy),
    )


def flowinit_accumulate(
    points_host: np.ndarray,
    idepth: np.ndarray,
    flow_positions: np.ndarray,
    K: np.ndarray,
    T_target_host: np.ndarray,
    huber_px: float,
    inlier_px: float,
) -> tuple[np.ndarray, np.ndarray, float, int, int]:
    """Normal equations of FlowInit at one pose (numba kernel).

    points_host, flow_positions: (N, 2) level-0 pixels; idepth: (N,); K (3,3);
    T_target_host (4,4). Returns (H (6,6), b (6,), energy, n_in_front, n_inliers).
    """
    xn, yn = _normalised_rays(np.asarray(points_host, dtype=np.float64), K)
    fp = np.asarray(flow_positions, dtype=np.float64)
    H = np.empty((6, 6))
    b = np.empty(6)
    stats = np.empty(3)
    _flowinit_accumulate_kernel(
        xn, yn, np.ascontiguousarray(idepth, dtype=np.float64),
        np.ascontiguousarray(fp[:, 0]), np.ascontiguousarray(fp[:, 1]),
        np.ascontiguousarray(T_target_host, dtype=np.float64),
        float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
        float(huber_px), float(inlier_px), H, b, stats,
    )
    return H, b, float(stats[0]), int(stats[1]), int(stats[2])


def flowinit_pose(
    points_host: np.ndarray,
    idepth: np.ndarray,
    flow_positions: np.ndarray,
    K: np.ndarray,
    T_init: np.ndarray | None = None,
    huber_px: float = 2.0,
    iterations: int = 50,
    inlier_px: float = 3.0,
    min_points: int = 10,
    min_inlier_ratio: float = 0.3,
) -> FlowInitResult:
    """Host → target pose from flow positions of host points with known inverse depth.

    points_host: (N, 2) host pixels (u, v), level 0; idepth: (N,) inverse depths ≥ 0
    (0 = point at infinity); flow_positions: (N, 2) their flow positions p° = p + F(p),
    level-0 target pixels; K: (3, 3) level-0 pinhole. T_init: start T_target_host
    (default identity). Levenberg-Marquardt on the Huber energy (threshold ``huber_px``)
    with left increments ``T ← exp(δ)·T``; stops when |δ| < 1e-10 or after
    ``iterations`` evaluations of a step.

    Returns (T_target_host (4,4), inlier_ratio = share of the N points with final
    reprojection distance ≤ ``inlier_px``, success). success is False (and T = T_init) on
    degenerate input: fewer than ``min_points`` usable points (finite, idepth ≥ 0) or a
    rank-deficient system; also False when the result is non-finite or
    ``inlier_ratio < min_inlier_ratio``.
    Convention: T maps host-camera to target-camera coordinates.
    """
    T0 = np.eye(4) if T_init is None else np.array(T_init, dtype=np.float64)
    pts = np.asarray(points_host, dtype=np.float64).reshape(-1, 2)
    fp = np.asarray(flow_positions, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(idepth, dtype=np.float64).ravel()
    K = np.asarray(K, dtype=np.float64)
    n_all = len(d)
    if len(pts) != n_all or len(fp) != n_all:
        raise ValueError(
            f"points_host {pts.shape}, idepth {d.shape}, flow_positions {fp.shape} disagree in N"
        )
    fail = FlowInitResult(T0, 0.0, False)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or T0.shape != (4, 4):
        return fail
    if not np.all(np.isfinite(T0)) or n_all == 0:
        return fail
    ok = np.isfinite(pts).all(axis=1) & np.isfinite(fp).all(axis=1) & np.isfinite(d) & (d >= 0.0)
    if np.count_nonzero(ok) < max(min_points, 3):
        return fail
    pts, fp, d = pts[ok], fp[ok], d[ok]

    T = T0.copy()
    H, b, energy, _, _ = flowinit_accumulate(pts, d, fp, K, T, huber_px, inlier_px)
    lam = 1e-4
    for _ in range(iterations):
        diag = np.diag(H).copy()
        if not np.all(np.isfinite(H)) or diag.max() <= 0.0:
            return fail
        A = H + lam * np.diag(np.maximum(diag, 1e-12 * diag.max()))
        try:
            delta = -np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return fail
        if not np.all(np.isfinite(delta)):
            return fail
        T_new = se3_exp(delta) @ T
        H_n, b_n, e_new, _, _ = flowinit_accumulate(pts, d, fp, K, T_new, huber_px, inlier_px)
        if e_new <= energy:
            T, H, b, energy = T_new, H_n, b_n, e_new
            lam = max(lam * 0.3, 1e-9)
        else:
            lam *= 10.0
            if lam > 1e8:
                break
        if np.linalg.norm(delta) < 1e-10:
            break

    # Rank check at the solution: a well-posed problem has a full-rank 6×6 system.
    if np.linalg.matrix_rank(H, tol=1e-9 * max(np.abs(H).max(), 1e-300)) < 6:
        return fail
    _, _, _, _, n_in = flowinit_accumulate(pts, d, fp, K, T, huber_px, inlier_px)
    inlier_ratio = n_in / n_all
    success = bool(np.all(np.isfinite(T)) and inlier_ratio >= min_inlier_ratio)
    return FlowInitResult(T, float(inlier_ratio), success)


def flowinit_from_field(
    field: FlowField,
    points_host: np.ndarray,
    idepth: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    T_init: np.ndarray | None = None,
    **kwargs: float,
) -> FlowInitResult:
    """FlowInit with flow positions sampled from ``field`` at level-0 host pixels.

    points_host: (N, 2) level-0 pixels; image_size = (W0, H0); K level 0; other keyword
    arguments go to :func:`flowinit_pose`. Host pixels the field marks invalid are dropped.
    """
    pts = np.asarray(points_host, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(idepth, dtype=np.float64).ravel()
    if field.valid is not None:
        w0, h0 = image_size
        iu = np.clip(np.rint((pts[:, 0] + 0.5) * field.width / w0 - 0.5), 0, field.width - 1)
        iv = np.clip(np.rint((pts[:, 1] + 0.5) * field.height / h0 - 0.5), 0, field.height - 1)
        keep = field.valid[iv.astype(np.int64), iu.astype(np.int64)]
        pts, d = pts[keep], d[keep]
    uo, vo = field.positions_at_level(pts[:, 0], pts[:, 1], 0, image_size)
    return flowinit_pose(pts, d, np.stack([uo, vo], axis=1), K, T_init, **kwargs)


#: FlowInit fits its 6 pose parameters to every k-th level-0 tracking point (the dilated
#: set has ~9500 points at 640×480; 1 in 4, spatially uniform, costs 1 ms instead of 4)
FLOWINIT_STRIDE = 4


def flowinit_trial(flow: FlowField, points: np.ndarray, K: np.ndarray, size: tuple[int, int],
                   T_init: np.ndarray) -> np.ndarray | None:
    """The FlowInit pose ``T_target_host`` the tracker adds to its trial ladder, from every
    :data:`FLOWINIT_STRIDE`-th of a tracker's (N, ≥3) ``[u, v, idepth, ...]`` level-0
    points; None when the fit fails."""
    pts = points[::FLOWINIT_STRIDE]
    fi = flowinit_from_field(flow, pts[:, :2], pts[:, 2], K, size, T_init=T_init)
    return fi.T_target_host if fi.success else None
