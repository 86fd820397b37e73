"""Flow fields (units, level scaling), ground-truth flow, the oracle and DIS sources, metrics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage import data as skdata

from flownorm_vo.flow import (
    DisFlowSource,
    FlowField,
    FlowSource,
    OracleFlowSource,
    base_reference,
    epe,
    fill_invalid,
    fl_all,
    flow_from_depth,
    flow_from_homography,
    resize_flow,
    rms_epe,
)
from flownorm_vo.flow.base import sample_flow_bilinear
from flownorm_vo.flow.dis import MEASURED_SIGMA, to_uint8
from flownorm_vo.geometry.lie import se3_exp

K640 = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])


def _texture(w: int = 320, h: int = 240) -> np.ndarray:
    img = cv2.resize(skdata.camera().astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img)


def _affine_flow_field(wf: int, hf: int, w0: int, h0: int, M: np.ndarray, c: np.ndarray):
    """Grid of the level-0 affine flow F0(p0) = M p0 + c, stored on a (hf, wf) grid."""
    uf, vf = np.meshgrid(np.arange(wf, dtype=np.float64), np.arange(hf, dtype=np.float64))
    u0 = (uf + 0.5) * w0 / wf - 0.5
    v0 = (vf + 0.5) * h0 / hf - 0.5
    f0u = M[0, 0] * u0 + M[0, 1] * v0 + c[0]
    f0v = M[1, 0] * u0 + M[1, 1] * v0 + c[1]
    return np.stack([f0u * wf / w0, f0v * hf / h0], axis=-1).astype(np.float32)


# ---------------------------------------------------------------- sampling and units


def test_bilinear_kernel_matches_numpy_twin():
    rng = np.random.default_rng(1)
    flow = rng.normal(size=(13, 17, 2)).astype(np.float32)
    u = rng.uniform(-3.0, 20.0, 500)
    v = rng.uniform(-3.0, 16.0, 500)
    u[:5] = np.nan
    a = sample_flow_bilinear(flow, u, v)
    b = base_reference.sample_flow_bilinear(flow, u, v)
    assert np.all(np.isnan(a[:5])) and np.all(np.isnan(b[:5]))
    np.testing.assert_allclose(a[5:], b[5:], atol=1e-6)
    # integer positions return the stored vectors exactly
    np.testing.assert_allclose(sample_flow_bilinear(flow, [4.0], [7.0])[0], flow[7, 4], atol=1e-7)


def test_resize_constant_field_scales_u_by_w_ratio_and_v_by_h_ratio():
    flow = np.empty((60, 80, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, -2.0
    for new_w, new_h in [(160, 120), (40, 30), (100, 30), (20, 90)]:
        out = resize_flow(flow, new_w, new_h)
        assert out.shape == (new_h, new_w, 2)
        np.testing.assert_allclose(out[..., 0], 3.0 * new_w / 80, rtol=1e-6)
        np.testing.assert_allclose(out[..., 1], -2.0 * new_h / 60, rtol=1e-6)


def test_positions_at_level_reproduce_an_affine_level0_flow():
    """Bilinear sampling is exact for affine flow: any flaw in the ±0.5 pixel-centre
    mapping or the vector scaling shows up as an offset."""
    w0, h0 = 640, 480
    M = np.array([[0.02, -0.01], [0.015, 0.03]])
    c = np.array([4.0, -6.0])
    rng = np.random.default_rng(2)
    for wf, hf in [(160, 120), (320, 240), (640, 480), (200, 120)]:
        field = FlowField(_affine_flow_field(wf, hf, w0, h0, M, c), sigma=1.0, source="t")
        for level in range(4):
            s = 2**level
            # stay in the interior of the flow grid (no border clamping)
            u = rng.uniform(0.5 * w0 / wf * 2 / s + 1, (w0 - 2 * w0 / wf) / s - 1, 200)
            v = rng.uniform(0.5 * h0 / hf * 2 / s + 1, (h0 - 2 * h0 / hf) / s - 1, 200)
            uo, vo = field.positions_at_level(u, v, level, (w0, h0))
            u0, v0 = (u + 0.5) * s - 0.5, (v + 0.5) * s - 0.5
            np.testing.assert_allclose(uo, u + (M[0, 0] * u0 + M[0, 1] * v0 + c[0]) / s,
                                       atol=2e-4)
            np.testing.assert_allclose(vo, v + (M[1, 0] * u0 + M[1, 1] * v0 + c[1]) / s,
                                       atol=2e-4)


def test_sigma_at_level_scales_with_grid_and_level():
    field = FlowField(np.zeros((120, 160, 2), np.float32), sigma=1.2, source="t")
    assert field.sigma_at_level(0, (640, 480)) == pytest.approx(4.8)
    assert field.sigma_at_level(2, (640, 480)) == pytest.approx(1.2)
    assert field.sigma_at_level(3, (640, 480)) == pytest.approx(0.6)
    half = field.resized(80, 60)
    assert half.sigma == pytest.approx(0.6)
    assert half.sigma_at_level(3, (640, 480)) == pytest.approx(0.6)


def test_flow_field_rejects_bad_shapes_and_sigma():
    with pytest.raises(ValueError):
        FlowField(np.zeros((4, 4, 3), np.float32), sigma=1.0, source="t")
    with pytest.raises(ValueError):
        FlowField(np.zeros((4, 4, 2), np.float32), sigma=0.0, source="t")
    with pytest.raises(ValueError):
        FlowField(np.zeros((4, 4, 2), np.float32), 1.0, "t", valid=np.ones((3, 4), bool))


# ---------------------------------------------------------------- ground-truth flow


def test_homography_flow_matches_warp_perspective_convention():
    img = _texture()
    h, w = img.shape
    Hm = np.array([[1.02, 0.01, 5.3], [-0.015, 0.99, -3.7], [1e-5, -2e-5, 1.0]])
    img_b = cv2.warpPerspective(img, Hm, (w, h), flags=cv2.INTER_LINEAR)
    flow, valid = flow_from_homography(Hm, w, h)
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    back = cv2.remap(img_b, u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR)
    inner = valid & (cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    err = np.abs(back - img)[inner]
    # a half-pixel slip would give tens of grey levels on this photo
    assert np.median(err) < 2.0
    assert 0.8 < inner.mean() < 1.0


def test_flow_from_depth_plane_agrees_with_plane_homography():
    w, h = 640, 480
    dist = 3.0  # plane z = dist in the host camera (normal (0, 0, 1))
    depth = np.full((h, w), dist)
    T = se3_exp(np.array([0.1, -0.05, 0.2, 0.02, -0.03, 0.01]))
    flow, valid = flow_from_depth(depth, K640, T)
    R, t = T[:3, :3], T[:3, 3]
    Hm = K640 @ (R + np.outer(t, [0.0, 0.0, 1.0]) / dist) @ np.linalg.inv(K640)
    flow_h, valid_h = flow_from_homography(Hm, w, h)
    assert np.array_equal(valid, valid_h)
    np.testing.assert_allclose(flow[valid], flow_h[valid], atol=1e-3)
    # pure translation along x of a fronto-parallel plane: constant fx·tx/Z
    flow_t, _ = flow_from_depth(depth, K640, se3_exp(np.array([0.06, 0, 0, 0, 0, 0.0])))
    np.testing.assert_allclose(flow_t[:, :600, 0], 400.0 * 0.06 / dist, atol=1e-4)


def test_flow_from_depth_occlusion_check_removes_hidden_pixels():
    w, h = 160, 120
    K = K640 / 4.0
    K[2, 2] = 1.0
    depth_host = np.full((h, w), 4.0)
    T = np.eye(4)
    T[0, 3] = 0.1
    depth_target = np.full((h, w), 4.0)
    depth_target[40:80, 60:100] = 1.5  # an occluder in front, seen only by the target
    flow, valid = flow_from_depth(depth_host, K, T, depth_target)
    flow_free, valid_free = flow_from_depth(depth_host, K, T)
    hidden = valid_free & ~valid
    # pixels landing in the occluder (shift fx·tx/Z = 2.5 px) are exactly the hidden ones
    ut = np.arange(w) + flow_free[0, :, 0]
    expected_cols = (ut > 60 - 1) & (ut < 100)
    assert hidden[60, expected_cols].mean() > 0.9
    assert not hidden[10].any()
    assert np.all(flow[~valid] == 0.0)


# ---------------------------------------------------------------- oracle


def test_oracle_fills_invalid_with_nearest_valid_and_marks_them():
    flow = np.zeros((20, 30, 2), np.float32)
    flow[:, :15] = (1.0, 2.0)
    flow[:, 15:] = (-3.0, 0.5)
    valid = np.ones((20, 30), bool)
    valid[:, 12:15] = False
    valid[:, 15:17] = False
    src = OracleFlowSource(sigma=0.7)
    src.set_ground_truth(flow, valid)
    f = src.predict(np.zeros((20, 30), np.float32), np.zeros((20, 30), np.float32))
    assert isinstance(src, FlowSource)
    assert f.sigma == 0.7 and f.source == "oracle"
    assert np.array_equal(f.valid, valid)
    assert np.allclose(f.flow[:, 12], (1.0, 2.0))  # nearer the left block
    assert np.allclose(f.flow[:, 16], (-3.0, 0.5))  # nearer the right block
    assert np.all(fill_invalid(flow, np.zeros((20, 30), bool)) == 0.0)


def test_oracle_noise_and_bias_have_requested_statistics_and_are_seeded():
    flow = np.zeros((200, 200, 2), np.float32)
    src = OracleFlowSource(noise_px=1.5, bias_px=0.0, seed=3)
    src.set_ground_truth(flow)
    f = src.predict(None, None).flow
    assert f.std() == pytest.approx(1.5, rel=0.02)
    biased = OracleFlowSource(bias_px=2.0, seed=4)
    biased.set_ground_truth(flow)
    offsets = np.array([biased.predict(None, None).flow[0, 0] for _ in range(400)])
    assert offsets.std() == pytest.approx(2.0, rel=0.15)
    # per-pair: one constant offset over the whole field
    g = biased.predict(None, None).flow
    assert np.ptp(g[..., 0]) == 0.0
    again = OracleFlowSource(noise_px=1.5, seed=3)
    again.set_ground_truth(flow)
    assert np.array_equal(again.predict(None, None).flow, f)
    with pytest.raises(RuntimeError):
        OracleFlowSource().predict(None, None)


# ---------------------------------------------------------------- metrics


def test_metrics_on_hand_made_errors():
    gt = np.zeros((1, 4, 2))
    gt[0, :, 0] = [10.0, 100.0, 1.0, 0.0]
    pred = gt.copy()
    pred[0, 0, 0] += 4.0  # 4 px, 40 %: outlier
    pred[0, 1, 0] += 4.0  # 4 px, 4 %: not an outlier (under 5 %)
    pred[0, 2, 1] += 2.0  # 2 px: not an outlier (under 3 px)
    assert epe(pred, gt) == pytest.approx(2.5)
    assert rms_epe(pred, gt) == pytest.approx(np.sqrt((16 + 16 + 4) / 4))
    assert fl_all(pred, gt) == pytest.approx(0.25)
    valid = np.array([[False, True, True, True]])
    assert epe(pred, gt, valid) == pytest.approx(2.0)
    assert fl_all(pred, gt, valid) == 0.0
    pred[0, 3] = np.nan
    assert epe(pred, gt) == pytest.approx(10.0 / 3)


# ---------------------------------------------------------------- DIS


def test_to_uint8_rounds_and_clips():
    out = to_uint8(np.array([[-3.0, 0.4, 0.6, 254.6, 400.0, np.nan]], np.float32))
    assert out.dtype == np.uint8
    assert out.tolist() == [[0, 0, 1, 255, 255, 0]]


@pytest.mark.parametrize("preset", ["ultrafast", "medium"])
def test_dis_recovers_a_homography_flow(preset: str):
    img = _texture(640, 480)
    Hm = np.array([[1.01, 0.004, 6.0], [-0.006, 1.005, -4.0], [0.0, 0.0, 1.0]])
    img_b = cv2.warpPerspective(img, Hm, (640, 480), flags=cv2.INTER_LINEAR)
    src = DisFlowSource(preset=preset, working_size=(320, 240))
    field = src.predict(img, img_b)
    assert isinstance(src, FlowSource)
    assert field.flow.shape == (240, 320, 2)
    assert field.sigma == MEASURED_SIGMA[(preset, 320, 240)]
    gt, valid = flow_from_homography(Hm, 640, 480)
    gt_w = resize_flow(gt, 320, 240)
    valid_w = cv2.resize(valid.astype(np.float32), (320, 240), interpolation=cv2.INTER_AREA) == 1
    # flow magnitude ≈ 3-4 px on the working grid; DIS must get well under that
    assert epe(field.flow, gt_w, valid_w) < 1.0
    uo, vo = field.positions_at_level(np.array([100.0]), np.array([60.0]), 2, (640, 480))
    assert abs(uo[0] - 100.0) < 5.0 and abs(vo[0] - 60.0) < 5.0


def test_dis_rejects_bad_configuration():
    with pytest.raises(ValueError):
        DisFlowSource(preset="slowest")
    with pytest.raises(ValueError):
        DisFlowSource(working_size=(333, 222))  # σ never measured there
    assert DisFlowSource(working_size=(333, 222), sigma=2.0).sigma == 2.0
    with pytest.raises(ValueError):
        DisFlowSource().predict(np.zeros((10, 10), np.float32), np.zeros((12, 10), np.float32))
