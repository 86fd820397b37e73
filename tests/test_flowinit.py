"""FlowInit: robust SE(3) alignment of host points to their flow positions."""

from __future__ import annotations

import numpy as np
import pytest

from flownorm_vo.flow import FlowField, flow_from_depth, resize_flow
from flownorm_vo.frontend import flowinit_reference as fi_ref
from flownorm_vo.frontend.flowinit import (
    flowinit_accumulate,
    flowinit_from_field,
    flowinit_pose,
)
from flownorm_vo.geometry.lie import se3_exp, se3_log

K = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _project(pts: np.ndarray, idepth: np.ndarray, T: np.ndarray) -> np.ndarray:
    r, _, front = fi_ref.flowinit_residuals_jacobians(pts, idepth, np.zeros_like(pts), K, T)
    assert front.all()
    return r  # residual against p° = 0 is the projection itself


def _scene(rng: np.random.Generator, n: int, T: np.ndarray, margin: float = 0.0):
    """n host points with depth 1.5..8 m whose projections under T stay in the image."""
    pts, d = np.empty((0, 2)), np.empty(0)
    while len(d) < n:
        p = np.stack([rng.uniform(0, W - 1, 4 * n), rng.uniform(0, H - 1, 4 * n)], axis=1)
        di = 1.0 / rng.uniform(1.5, 8.0, 4 * n)
        rays = np.stack([(p[:, 0] - K[0, 2]) / K[0, 0], (p[:, 1] - K[1, 2]) / K[1, 1]], 1)
        z = (np.c_[rays, np.ones(len(p))] @ T[:3, :3].T + di[:, None] * T[:3, 3])[:, 2]
        p, di = p[z > 0.1], di[z > 0.1]
        q = _project(p, di, T)
        inside = (q[:, 0] > -margin) & (q[:, 0] < W - 1 + margin)
        inside &= (q[:, 1] > -margin) & (q[:, 1] < H - 1 + margin)
        pts, d = np.r_[pts, p[inside]], np.r_[d, di[inside]]
    return pts[:n], d[:n]


def _rot_err_deg(Ta: np.ndarray, Tb: np.ndarray) -> float:
    R = Ta[:3, :3].T @ Tb[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(0)
    T = se3_exp(np.array([0.2, -0.1, 0.3, 0.1, -0.2, 0.05]))
    pts, d = _scene(rng, 30, T)
    d[0] = 0.0  # a point at infinity: translation columns vanish
    fp = rng.uniform(0, 600, (30, 2))
    _, J, _ = fi_ref.flowinit_residuals_jacobians(pts, d, fp, K, T)
    eps = 1e-6
    for k in range(6):
        dp = np.zeros(6)
        dp[k] = eps
        rp, _, _ = fi_ref.flowinit_residuals_jacobians(pts, d, fp, K, se3_exp(dp) @ T)
        rm, _, _ = fi_ref.flowinit_residuals_jacobians(pts, d, fp, K, se3_exp(-dp) @ T)
        np.testing.assert_allclose(J[:, :, k], (rp - rm) / (2 * eps), rtol=1e-5, atol=1e-4)
    assert np.all(J[0, :, :3] == 0.0)


def test_kernel_matches_numpy_twin_and_its_gradient_matches_the_energy():
    rng = np.random.default_rng(1)
    T = se3_exp(np.array([0.05, 0.02, -0.1, 0.03, 0.04, -0.02]))
    pts, d = _scene(rng, 200, T)
    fp = _project(pts, d, T) + rng.normal(0.0, 3.0, (200, 2))
    T_eval = se3_exp(np.array([0.01, 0.0, 0.02, -0.01, 0.01, 0.0])) @ T
    out = flowinit_accumulate(pts, d, fp, K, T_eval, 2.0, 3.0)
    ref = fi_ref.flowinit_accumulate(pts, d, fp, K, T_eval, 2.0, 3.0)
    np.testing.assert_allclose(out[0], ref[0], rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(out[1], ref[1], rtol=1e-10, atol=1e-8)
    assert out[2] == pytest.approx(ref[2], rel=1e-12)
    assert out[3:] == ref[3:] and 0 < out[4] < 200
    # b is the gradient of the Huber energy w.r.t. a left increment (IRLS weights)
    eps = 1e-7
    for k in range(6):
        dp = np.zeros(6)
        dp[k] = eps
        ep = flowinit_accumulate(pts, d, fp, K, se3_exp(dp) @ T_eval, 2.0, 3.0)[2]
        em = flowinit_accumulate(pts, d, fp, K, se3_exp(-dp) @ T_eval, 2.0, 3.0)[2]
        assert out[1][k] == pytest.approx((ep - em) / (2 * eps), rel=1e-4, abs=1e-3)


def test_recovers_pose_from_exact_flow():
    rng = np.random.default_rng(2)
    T = se3_exp(np.array([0.15, -0.08, 0.25, 0.06, -0.09, 0.04]))
    pts, d = _scene(rng, 300, T)
    T_est, inliers, ok = flowinit_pose(pts, d, _project(pts, d, T), K)
    assert ok and inliers == 1.0
    assert np.abs(se3_log(np.linalg.inv(T) @ T_est)).max() < 1e-6


def test_recovers_pose_from_noisy_flow_with_30_percent_outliers():
    rng = np.random.default_rng(3)
    T = se3_exp(np.array([0.1, 0.05, -0.2, -0.05, 0.12, 0.03]))
    n = 400
    pts, d = _scene(rng, n, T)
    fp = _project(pts, d, T) + rng.normal(0.0, 1.0, (n, 2))
    out = rng.permutation(n)[: int(0.3 * n)]
    fp[out] = np.stack([rng.uniform(0, W, len(out)), rng.uniform(0, H, len(out))], 1)
    T_est, inliers, ok = flowinit_pose(pts, d, fp, K)
    assert ok
    assert 0.6 < inliers < 0.75  # ≈ the 70 % clean points (a few outliers land close)
    assert _rot_err_deg(T, T_est) < 0.5
    # without the robust kernel the outliers pull it clearly further off
    T_l2, _, _ = flowinit_pose(pts, d, fp, K, huber_px=1e6)
    assert _rot_err_deg(T, T_l2) > 2 * _rot_err_deg(T, T_est)


def test_recovers_a_large_motion_from_identity():
    """25° about y plus 0.4 m: points move ~200 px, far outside any photometric basin
    at the coarsest DSO level (80×60: ~25 px against a few-px gradient support)."""
    rng = np.random.default_rng(4)
    T = se3_exp(np.array([0.3, -0.1, 0.25, 0.05, np.radians(25.0), -0.08]))
    assert _rot_err_deg(np.eye(4), T) >= 20.0
    pts, d = _scene(rng, 300, T)
    fp = _project(pts, d, T) + rng.normal(0.0, 0.5, (300, 2))
    assert np.median(np.linalg.norm(fp - pts, axis=1)) > 150.0
    T_est, _, ok = flowinit_pose(pts, d, fp, K)
    assert ok
    assert _rot_err_deg(T, T_est) < 0.2
    assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 0.02


def test_degenerate_input_returns_failure():
    rng = np.random.default_rng(5)
    T = se3_exp(np.array([0.1, 0.0, 0.0, 0.0, 0.05, 0.0]))
    pts, d = _scene(rng, 50, T)
    fp = _project(pts, d, T)
    assert not flowinit_pose(pts[:5], d[:5], fp[:5], K).success  # too few points
    fp_nan = fp.copy()
    fp_nan[5:] = np.nan  # only 5 finite points left
    assert not flowinit_pose(pts, d, fp_nan, K).success
    # all points at infinity: translation unobservable
    assert not flowinit_pose(pts, np.zeros(50), fp, K).success
    K_bad = K.copy()
    K_bad[0, 0] = np.nan
    res = flowinit_pose(pts, d, fp, K_bad)
    assert not res.success and np.array_equal(res.T_target_host, np.eye(4))
    # pure outliers: it may converge somewhere but must not claim success
    junk = rng.uniform(0, W, (50, 2))
    assert not flowinit_pose(pts, d, junk, K, inlier_px=1.0, min_inlier_ratio=0.5).success
    with pytest.raises(ValueError):
        flowinit_pose(pts, d[:10], fp, K)


def test_flowinit_from_a_coarse_flow_field():
    """End to end with a 160×120 ground-truth flow field of a depth map (as the network
    would deliver): sub-pixel interpolation error only."""
    rng = np.random.default_rng(6)
    T = se3_exp(np.array([0.05, -0.02, 0.1, 0.02, 0.06, -0.01]))
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    depth = 3.0 + 1.0 * np.sin(u / 90.0) + 0.5 * (v / H)  # smooth surface
    flow, valid = flow_from_depth(depth, K, T)
    field = FlowField(resize_flow(flow, 160, 120), sigma=1.0, source="gt",
                      valid=valid[2::4, 2::4])
    idx = rng.choice(W * H, 400, replace=False)
    pts = np.stack([u.ravel()[idx], v.ravel()[idx]], 1).astype(np.float64)
    d = 1.0 / depth.ravel()[idx]
    T_est, inliers, ok = flowinit_from_field(field, pts, d, K, (W, H))
    assert ok and inliers > 0.9
    assert _rot_err_deg(T, T_est) < 0.1
