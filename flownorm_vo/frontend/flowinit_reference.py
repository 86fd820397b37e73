"""Numpy twins of the FlowInit kernels of :mod:`flownorm_vo.frontend.flowinit`."""

from __future__ import annotations

import numpy as np

from flownorm_vo.frontend.flowinit import _BEHIND_RESIDUAL_PX, _MIN_Z, _normalised_rays


def flowinit_residuals_jacobians(
    points_host: np.ndarray,
    idepth: np.ndarray,
    flow_positions: np.ndarray,
    K: np.ndarray,
    T_target_host: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numpy reference: residuals r (N,2), left-increment Jacobians J (N,2,6), front mask (N,).

    Convention: r = π(exp(δ)·T, p, d) − p° differentiated at δ = 0, δ = (v, ω).
    """
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_target_host, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xn, yn = _normalised_rays(np.asarray(points_host, dtype=np.float64), K)
    d = np.asarray(idepth, dtype=np.float64)
    rays = np.stack([xn, yn, np.ones_like(xn)], axis=1)
    P = rays @ T[:3, :3].T + d[:, None] * T[:3, 3]
    front = P[:, 2] > _MIN_Z
    Z = np.where(front, P[:, 2], 1.0)
    x, y = P[:, 0] / Z, P[:, 1] / Z
    fp = np.asarray(flow_positions, dtype=np.float64)
    r = np.stack([fx * x + cx - fp[:, 0], fy * y + cy - fp[:, 1]], axis=1)
    # ∂π/∂X (2,3) and ∂X/∂δ = [d·I, −[X]×] (3,6)
    dpi = np.zeros((len(d), 2, 3))
    dpi[:, 0, 0] = fx / Z
    dpi[:, 0, 2] = -fx * x / Z
    dpi[:, 1, 1] = fy / Z
    dpi[:, 1, 2] = -fy * y / Z
    dX = np.zeros((len(d), 3, 6))
    dX[:, 0, 0] = dX[:, 1, 1] = dX[:, 2, 2] = d
    Xx, Xy, Xz = P[:, 0], P[:, 1], P[:, 2]
    dX[:, 0, 4], dX[:, 0, 5] = Xz, -Xy
    dX[:, 1, 3], dX[:, 1, 5] = -Xz, Xx
    dX[:, 2, 3], dX[:, 2, 4] = Xy, -Xx
    return r, dpi @ dX, front


def flowinit_accumulate(
    points_host: np.ndarray,
    idepth: np.ndarray,
    flow_positions: np.ndarray,
    K: np.ndarray,
    T_target_host: np.ndarray,
    huber_px: float,
    inlier_px: float,
) -> tuple[np.ndarray, np.ndarray, float, int, int]:
    """Numpy twin of :func:`flownorm_vo.frontend.flowinit.flowinit_accumulate`."""
    r, J, front = flowinit_residuals_jacobians(
        points_host, idepth, flow_positions, K, T_target_host
    )
    rn = np.sqrt(np.sum(r * r, axis=1))
    use = front & np.isfinite(rn)
    rn_u = rn[use]
    w = np.where(rn_u <= huber_px, 1.0, huber_px / np.maximum(rn_u, 1e-300))
    Ju, ru = J[use], r[use]
    H = np.einsum("n,nki,nkj->ij", w, Ju, Ju)
    b = np.einsum("n,nki,nk->i", w, Ju, ru)

    def rho(x: np.ndarray) -> np.ndarray:
        return np.where(x <= huber_px, 0.5 * x * x, huber_px * (x - 0.5 * huber_px))

    n_bad = int(np.count_nonzero(~use))
    energy = float(np.sum(rho(rn_u)) + n_bad * rho(np.array(_BEHIND_RESIDUAL_PX)))
    return H, b, energy, int(use.sum()), int(np.count_nonzero(rn_u <= inlier_px))
