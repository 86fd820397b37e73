"""Photometric kernels: numba vs numpy twins, analytic Jacobians vs central differences."""

from __future__ import annotations

import numpy as np
import pytest

from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.kernels import coarse_depth as kdepth
from flownorm_vo.kernels import coarse_depth_reference as kdepth_ref
from flownorm_vo.kernels import flownorm as kfn
from flownorm_vo.kernels import flownorm_reference as fn_ref
from flownorm_vo.kernels import image as kimage
from flownorm_vo.kernels import image_reference as kimage_ref
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels import photometric_reference as ph_ref

CAM = np.array([200.0, 210.0, 79.5, 59.5])  # 160×120 level


def smooth_image(w: int = 160, h: int = 120) -> np.ndarray:
    """(H, W, 3) float32 level image of a smooth analytic intensity (low frequencies only)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = 120 + 70 * np.sin(0.06 * x + 0.3) * np.cos(0.05 * y - 0.2) + 0.4 * x - 0.3 * y
    img3, _ = kimage.level_image(img.astype(np.float32))
    return img3


def random_points(rng: np.random.Generator, n: int, w: int = 160, h: int = 120) -> np.ndarray:
    pts = np.empty((n, 4))
    pts[:, 0] = rng.uniform(10, w - 10, n)
    pts[:, 1] = rng.uniform(10, h - 10, n)
    pts[:, 2] = rng.uniform(0.2, 1.0, n)
    pts[:, 3] = rng.uniform(20, 230, n)
    return pts


def small_pose(rng: np.random.Generator, scale: float = 0.02) -> np.ndarray:
    return se3_exp(rng.normal(0, scale, 6))


def test_bilinear_matches_twin_and_is_exact_on_linear_images() -> None:
    rng = np.random.default_rng(0)
    img3 = rng.uniform(0, 255, (30, 40, 3)).astype(np.float32)
    xs = rng.uniform(-2, 42, 500)
    ys = rng.uniform(-2, 32, 500)
    a = kimage.sample_bilinear3(img3, xs, ys)
    b = kimage_ref.sample_bilinear3(img3, xs, ys)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=1e-12, atol=1e-9)
    assert np.isnan(a).any() and (~np.isnan(a)).any()
    # a linear image is reproduced exactly, gradients included
    y, x = np.mgrid[0:30, 0:40].astype(np.float32)
    lin3, _ = kimage.level_image(3.0 * x - 2.0 * y + 7.0)
    xs = rng.uniform(1, 37.9, 100)
    ys = rng.uniform(1, 27.9, 100)
    s = kimage.sample_bilinear3(lin3, xs, ys)
    np.testing.assert_allclose(s[:, 0], 3 * xs - 2 * ys + 7, atol=1e-4)
    np.testing.assert_allclose(s[:, 1], 3.0, atol=1e-5)
    np.testing.assert_allclose(s[:, 2], -2.0, atol=1e-5)


def test_warp_residuals_matches_twin() -> None:
    rng = np.random.default_rng(1)
    img3 = smooth_image()
    pts = random_points(rng, 400)
    pts[:5, 0] = 1.0  # some points land outside
    T = small_pose(rng, 0.05)
    aff = np.array([0.1, -5.0])
    for flow_stats in (False, True):
        buf_a = np.zeros((len(pts), ph.NBUF))
        buf_b = np.zeros((len(pts), ph.NBUF))
        sa = ph.warp_residuals(pts, img3, CAM, T, aff, 20.0, 9.0, flow_stats, buf_a)
        sb = ph_ref.warp_residuals(pts, img3, CAM, T, aff, 20.0, 9.0, flow_stats, buf_b)
        np.testing.assert_allclose(sa, sb, rtol=1e-10, atol=1e-10)
        state = buf_a[:, ph.B_STATE]
        np.testing.assert_array_equal(state, buf_b[:, ph.B_STATE])
        counted = state != ph.STATE_OUT
        np.testing.assert_allclose(buf_a[counted], buf_b[counted], rtol=1e-10, atol=1e-9)
        assert 0 < sa[ph.S_SATURATED] < 1 and counted.sum() < len(pts)
    assert sa[ph.S_FLOW_RT] > 0 and sa[ph.S_FLOW_T] > 0


def residuals_at(pts, img3, T, aff):
    buf = np.zeros((len(pts), ph.NBUF))
    ph.warp_residuals(pts, img3, CAM, T, aff, 1e9, 9.0, False, buf)
    return buf[:, ph.B_R].copy(), buf


def test_jacobian_matches_central_differences_through_the_sampler() -> None:
    rng = np.random.default_rng(2)
    img3 = smooth_image()
    pts = random_points(rng, 60)
    T = small_pose(rng, 0.03)
    aff = np.array([0.05, 3.0])
    _, buf = residuals_at(pts, img3, T, aff)
    keep = buf[:, ph.B_STATE] == ph.STATE_ACTIVE
    pts = pts[keep]
    _, buf = residuals_at(pts, img3, T, aff)
    assert len(pts) > 40
    J = ph_ref.residual_jacobians(pts, buf, CAM, aff)
    # Steps move points by about half a pixel, so the finite difference averages the
    # piecewise-linear bilinear surface the way the interpolated central-difference gradient does.
    steps = [3e-3, 3e-3, 6e-3, 3e-3, 3e-3, 3e-3, 1e-4, 1e-3]
    J_num = np.empty_like(J)
    for k in range(8):
        d = np.zeros(8)
        d[k] = steps[k]
        rp, _ = residuals_at(pts, img3, se3_exp(d[:6]) @ T, aff + d[6:])
        rm, _ = residuals_at(pts, img3, se3_exp(-d[:6]) @ T, aff - d[6:])
        J_num[:, k] = (rp - rm) / (2 * steps[k])
    for k in range(8):
        scale = np.abs(J_num[:, k]).max()
        err = np.abs(J[:, k] - J_num[:, k]).max() / scale
        assert err < 0.02, f"column {k}: relative error {err:.3g}"
    # and the wrong sign of one column would be caught
    assert np.abs(J[:, 3] + J_num[:, 3]).max() / np.abs(J_num[:, 3]).max() > 1.0


def test_accumulation_matches_dense_normal_equations() -> None:
    rng = np.random.default_rng(3)
    img3 = smooth_image()
    pts = random_points(rng, 500)
    T = small_pose(rng, 0.05)
    aff = np.array([-0.1, 4.0])
    buf = np.zeros((len(pts), ph.NBUF))
    ph.warp_residuals(pts, img3, CAM, T, aff, 20.0, 9.0, False, buf)
    s = rng.uniform(0, 1, len(pts))
    H, g = ph.accumulate_normal_equations(pts, buf, s, CAM, aff)
    act = buf[:, ph.B_STATE] == ph.STATE_ACTIVE
    J = ph_ref.residual_jacobians(pts, buf, CAM, aff)[act]
    W = np.diag(s[act] * buf[act, ph.B_HW])
    np.testing.assert_allclose(H, J.T @ W @ J, rtol=1e-10, atol=1e-6)
    np.testing.assert_allclose(g, J.T @ W @ buf[act, ph.B_R], rtol=1e-10, atol=1e-6)
    H2, g2 = ph_ref.accumulate_normal_equations(pts, buf, s, CAM, aff)
    np.testing.assert_allclose(H, H2, rtol=1e-10, atol=1e-6)
    np.testing.assert_allclose(g, g2, rtol=1e-10, atol=1e-6)
    assert (buf[:, ph.B_HW] < 1).any() and (~act).any()  # Huber and saturation exercised


def test_energy_and_flownorm_buffer_kernels_match_twins() -> None:
    rng = np.random.default_rng(4)
    img3 = smooth_image()
    pts = random_points(rng, 300)
    buf = np.zeros((len(pts), ph.NBUF))
    ph.warp_residuals(pts, img3, CAM, small_pose(rng, 0.05), np.zeros(2), 20.0, 9.0, False, buf)
    flow_uv = np.ascontiguousarray(buf[:, [ph.B_KU, ph.B_KV]] + rng.normal(0, 6, (300, 2)))
    for literal in (False, True):
        a = ph.flownorm_factors_from_buffer(buf, flow_uv, 1.0, literal)
        b = ph_ref.flownorm_factors_from_buffer(buf, flow_uv, 1.0, literal)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert (a > 1).any() and (ph.flownorm_factors_from_buffer(buf, flow_uv, 1.0, False) < 1).any()
    s = rng.uniform(0, 1, 300)
    np.testing.assert_allclose(ph.weighted_energy(buf, s), ph_ref.weighted_energy(buf, s),
                               rtol=1e-12)


def test_flownorm_factors_kernel_matches_twin() -> None:
    rng = np.random.default_rng(5)
    n = 2000
    args = [rng.normal(0, 10, n) for _ in range(7)]
    args[0][:20] = 0.0  # x = 0 cases
    for sigma in (0.5, 3.0):
        a = kfn.flownorm_factors(*args, sigma)
        b = fn_ref.flownorm_factors(*args, sigma)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("flow_mode", [ph.FLOW_NONE, ph.FLOW_NORM])
def test_lm_level_matches_twin(flow_mode: int) -> None:
    rng = np.random.default_rng(6)
    img3 = smooth_image()
    pts_true = random_points(rng, 400)
    T_true = small_pose(rng, 0.03)
    # host colours consistent with the target at the true pose: the optimum is T_true
    r, buf = residuals_at(pts_true, img3, T_true, np.zeros(2))
    pts = pts_true.copy()
    pts[:, 3] += r
    flow_uv = np.ascontiguousarray(buf[:, [ph.B_KU, ph.B_KV]])
    params = np.array([20.0, 9.0, 30, 0.01, 0.5, 4.0, 0.001, 1e-3, 0.5, 1.0, 0.6, 50.0])
    scales = np.array([1, 1, 1, 0.5, 0.5, 0.5, 10, 1000.0])
    opt = np.array([True, True])
    T0 = se3_exp(np.array([0.01, -0.01, 0.0, 0.0, 0.01, 0.0])) @ T_true
    out_a = ph.lm_level(pts, img3, CAM, T0, np.zeros(2), params, scales, opt, flow_uv, flow_mode)
    out_b = ph_ref.lm_level(pts, img3, CAM, T0, np.zeros(2), params, scales, opt, flow_uv,
                            flow_mode)
    np.testing.assert_allclose(out_a[0], out_b[0], atol=1e-9)
    np.testing.assert_allclose(out_a[1], out_b[1], atol=1e-7)
    np.testing.assert_allclose(out_a[2], out_b[2], rtol=1e-8, atol=1e-8)
    np.testing.assert_array_equal(out_a[3][:3], out_b[3][:3])
    np.testing.assert_allclose(out_a[0], T_true, atol=1e-4)  # and it converged


def test_coarse_depth_kernels_match_twins() -> None:
    rng = np.random.default_rng(7)
    w, h = 64, 48
    n = 150
    u = rng.uniform(-2, w + 1, n)
    v = rng.uniform(-2, h + 1, n)
    idepth = rng.uniform(-0.1, 1.0, n)
    idepth[:3] = np.nan
    weight = rng.uniform(0.0, 2.0, n)
    a = kdepth.splat_idepth(u, v, idepth, weight, w, h)
    b = kdepth_ref.splat_idepth(u, v, idepth, weight, w, h)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-12)
    for diagonal in (True, False):
        da = kdepth.dilate_idepth(a[0], a[1], diagonal)
        db = kdepth_ref.dilate_idepth(a[0], a[1], diagonal)
        for x, y in zip(da, db):
            np.testing.assert_allclose(x, y, rtol=1e-12)
        assert (da[1] > 0).sum() > (a[1] > 0).sum()
    np.testing.assert_allclose(kdepth.sum2x2(a[1]), kdepth_ref.sum2x2(a[1]), rtol=1e-12)
    image = rng.uniform(0, 255, (h, w)).astype(np.float32)
    pa = kdepth.extract_points(da[0], da[1], image, 2)
    pb = kdepth_ref.extract_points(da[0], da[1], image, 2)
    np.testing.assert_allclose(pa, pb, rtol=1e-12)
    assert len(pa) > 50
