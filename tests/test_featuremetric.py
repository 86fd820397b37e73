"""Feature-metric alignment: kernels vs twins, Jacobians, the C = 1 reduction to the photometric
kernel, the generalised FlowNorm factor, the feature tracker and the fm_* pair-benchmark rows."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.config import load_config
from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.experiments.pairs import methods, pair, runner
from flownorm_vo.experiments.pairs import spec as pspec
from flownorm_vo.features import make_feature_extractor
from flownorm_vo.features.base import FeatureExtractor
from flownorm_vo.features.handcrafted import DescriptorFields, IntensityFeatures
from flownorm_vo.features.pyramid import FeaturePyramid
from flownorm_vo.frontend.feature_tracker import FeatureTracker
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker, TrackerConfig
from flownorm_vo.geometry.lie import se3_exp, se3_inverse, se3_log
from flownorm_vo.kernels import featuremetric as fm
from flownorm_vo.kernels import featuremetric_reference as fref
from flownorm_vo.kernels import image as kimage
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels.flownorm import flownorm_factor
from flownorm_vo.synth.plane import (
    K640,
    OracleFlow,
    plane_idepth,
    pose,
    select_points,
    texture,
    warp_plane,
)

CAM = np.array([200.0, 210.0, 79.5, 59.5])  # 160×120 level
CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "experiments"
PLANE_N = np.array([0.0, -0.2, 1.0]) / np.linalg.norm([0.0, -0.2, 1.0])
PLANE_D = 2.0
ZERO_AFF = (0.0, 0.0)
PARAMS_NONE = np.array([2.0, 0.5, 30, 0.01, 0.5, 4.0, 1e-3, 1e-4, 0.0, 0.0, 0.6, 50.0])
SCALES = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])


def smooth_features(c: int = 3, w: int = 160, h: int = 120, seed: int = 0) -> np.ndarray:
    """(H, W, C) float32 smooth analytic feature maps of order one (low frequencies only)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.empty((h, w, c), np.float32)
    for k in range(c):
        a, b, p, q = rng.uniform(0.03, 0.08, 2).tolist() + rng.uniform(-1, 1, 2).tolist()
        out[..., k] = np.sin(a * x + p) * np.cos(b * y + q) + 0.004 * (k + 1) * x
    return out


def random_points(rng: np.random.Generator, n: int, w: int = 160, h: int = 120) -> np.ndarray:
    pts = np.empty((n, 4))
    pts[:, 0] = rng.uniform(10, w - 10, n)
    pts[:, 1] = rng.uniform(10, h - 10, n)
    pts[:, 2] = rng.uniform(0.2, 1.0, n)
    pts[:, 3] = 0.0
    return pts


def host_features_at(feat: np.ndarray, pts: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Host features of points that truly project with T_true (so the optimum is T_true)."""
    fimg = fm.feature_level(feat)
    ku, kv, _, _, _ = fref.project(pts, CAM, T_true)
    return np.ascontiguousarray(fref.sample_features(fimg, ku, kv)[..., 0])


# ------------------------------------------------------------------------------- features


def test_feature_level_matches_twin_and_image_gradients() -> None:
    feat = np.random.default_rng(0).uniform(-2, 2, (20, 30, 5)).astype(np.float32)
    a = fm.feature_level(feat)
    b = fref.feature_level(feat)
    assert a.shape == (20, 30, 5, 3) and a.dtype == np.float32 and a.flags.c_contiguous
    np.testing.assert_array_equal(a, b)
    # channel-wise the same as the image pyramid's [I, dx, dy]
    img3, _ = kimage.level_image(np.ascontiguousarray(feat[..., 2]))
    np.testing.assert_array_equal(a[:, :, 2, :], img3)


def test_descriptor_fields_and_feature_pyramid_geometry() -> None:
    img = texture(160, 128, seed=1)
    P = Pyramid(img, K640 * np.array([[0.25], [0.25], [1]]))
    ex = DescriptorFields()
    F = FeaturePyramid(P, ex)
    assert F.n_levels == P.n_levels and F.channels == 4
    for lvl in range(F.n_levels):
        w, h = P.size(lvl)
        assert F.fimg[lvl].shape == (h, w, 4, 3) and F.fimg[lvl].flags.c_contiguous
        assert F.size(lvl) == (w, h)
        np.testing.assert_array_equal(F.cam(lvl), P.cam(lvl))
        f = F.features[lvl]
        assert f.min() >= 0 and 0.05 < float(np.sqrt(np.mean(f.astype(float) ** 2))) < 1.0
        assert f.max() < 2.0  # local normalisation: order one
    # offset invariance (gradients) and approximate gain invariance: a gain of 1.7 (raw
    # gradients change by 70 %) changes the locally normalised features by far less
    G = FeaturePyramid(Pyramid(1.7 * img + 20.0, P.K[0]), ex)
    for lvl in range(F.n_levels):
        change = np.linalg.norm(G.features[lvl] - F.features[lvl]) / np.linalg.norm(
            F.features[lvl])
        assert change < 0.2, f"level {lvl}: {change:.3f}"
    off = FeaturePyramid(Pyramid(img + 30.0, P.K[0]), ex)
    np.testing.assert_allclose(off.features[1], F.features[1], atol=1e-4)
    # the per-frame variant has unit RMS and is exactly gain invariant
    fr = DescriptorFields(normalize="frame")
    a, b = fr.extract(img, 3), fr.extract(1.7 * img + 20.0, 3)
    for fa, fb in zip(a, b):
        assert math.isclose(float(np.sqrt(np.mean(fa.astype(float) ** 2))), 1.0, rel_tol=1e-4)
        np.testing.assert_allclose(fa, fb, atol=2e-4)
    # the numpy impl builds the same gradients
    N = FeaturePyramid(Pyramid(img, P.K[0], impl="numpy"), ex, impl="numpy")
    np.testing.assert_allclose(N.fimg[1], F.fimg[1], atol=1e-6)


def test_make_feature_extractor() -> None:
    assert isinstance(make_feature_extractor("descriptor_fields"), DescriptorFields)
    assert isinstance(make_feature_extractor("intensity"), IntensityFeatures)
    with pytest.raises(ValueError, match="unknown feature extractor"):
        make_feature_extractor("sift")
    try:  # the learned extractor exists or fails with a clear message
        ex = make_feature_extractor("learned")
    except RuntimeError as exc:  # no network module
        assert "descriptor_fields" in str(exc)
    except InputError as exc:  # module present, weights not (yet) trained
        assert "features.pt" in str(exc)
    else:
        assert isinstance(ex, FeatureExtractor)


def test_bad_extractor_output_is_rejected() -> None:
    class Wrong(FeatureExtractor):
        channels = 2
        name = "wrong"

        def extract(self, image, n_levels):
            return [np.zeros((image.shape[0] >> lvl, image.shape[1] >> lvl, 3), np.float32)
                    for lvl in range(n_levels)]

    with pytest.raises(ValueError, match="feature level 0"):
        FeaturePyramid(Pyramid(texture(64, 48, seed=0), K640), Wrong())


# -------------------------------------------------------------------------------- kernels


def test_sampling_and_warp_match_twins() -> None:
    rng = np.random.default_rng(1)
    fimg = fm.feature_level(smooth_features(3))
    xs, ys = rng.uniform(-2, 162, 300), rng.uniform(-2, 122, 300)
    a, b = fm.sample_features(fimg, xs, ys), fref.sample_features(fimg, xs, ys)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    assert np.isnan(a).any()
    np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=1e-12, atol=1e-12)
    pts = random_points(rng, 400)
    pts[:5, 0] = 1.0  # outside
    hf = rng.uniform(-1, 1, (400, 3))
    T = se3_exp(rng.normal(0, 0.05, 6))
    buf_a = np.zeros((400, fm.NBUF))
    buf_b = np.zeros((400, fm.NBUF))
    sa = fm.warp_residuals(pts, hf, fimg, CAM, T, 1.5, 0.5, buf_a)
    sb = fref.warp_residuals(pts, hf, fimg, CAM, T, 1.5, 0.5, buf_b)
    np.testing.assert_allclose(sa, sb, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(buf_a[:, fm.B_STATE], buf_b[:, fm.B_STATE])
    counted = buf_a[:, fm.B_STATE] != ph.STATE_OUT
    np.testing.assert_allclose(buf_a[counted], buf_b[counted], rtol=1e-10, atol=1e-10)
    assert 0 < sa[fm.S_SATURATED] < 1 and counted.sum() < 400
    assert (buf_a[counted, fm.B_HW] < 1).any()


def test_jacobian_matches_central_differences() -> None:
    rng = np.random.default_rng(2)
    fimg = fm.feature_level(smooth_features(4, seed=2))
    pts = random_points(rng, 60)
    hf = rng.uniform(-1, 1, (60, 4))
    T = se3_exp(rng.normal(0, 0.03, 6))
    inside, _, _ = fref.residuals(pts, hf, fimg, CAM, T)
    pts, hf = pts[inside], hf[inside]
    assert len(pts) > 40
    J = fref.residual_jacobians(pts, hf, fimg, CAM, T)  # (N, C, 6)
    steps = [3e-3, 3e-3, 6e-3, 3e-3, 3e-3, 3e-3]
    J_num = np.empty_like(J)
    for k in range(6):
        d = np.zeros(6)
        d[k] = steps[k]
        _, rp, _ = fref.residuals(pts, hf, fimg, CAM, se3_exp(d) @ T)
        _, rm, _ = fref.residuals(pts, hf, fimg, CAM, se3_exp(-d) @ T)
        J_num[..., k] = (rp - rm) / (2 * steps[k])
    for k in range(6):
        err = np.abs(J[..., k] - J_num[..., k]).max() / np.abs(J_num[..., k]).max()
        assert err < 0.02, f"column {k}: relative error {err:.3g}"
    assert np.abs(J[..., 4] + J_num[..., 4]).max() / np.abs(J_num[..., 4]).max() > 1.0


def test_structure_tensor_accumulation_matches_dense_normal_equations() -> None:
    rng = np.random.default_rng(3)
    fimg = fm.feature_level(smooth_features(5, seed=3))
    pts = random_points(rng, 500)
    hf = rng.uniform(-1, 1, (500, 5))
    T = se3_exp(rng.normal(0, 0.05, 6))
    buf = np.zeros((500, fm.NBUF))
    fm.warp_residuals(pts, hf, fimg, CAM, T, 2.0, 0.5, buf)
    s = rng.uniform(0, 1, 500)
    H, g = fm.accumulate_normal_equations(buf, s, CAM)
    H2, g2 = fref.accumulate_normal_equations(pts, hf, fimg, CAM, T, buf, s)
    np.testing.assert_allclose(H, H2, rtol=1e-9, atol=1e-7 * np.abs(H2).max())
    np.testing.assert_allclose(g, g2, rtol=1e-9, atol=1e-7 * np.abs(g2).max())
    np.testing.assert_allclose(H, H.T)
    act = buf[:, fm.B_STATE] == ph.STATE_ACTIVE
    assert (buf[act, fm.B_HW] < 1).any() and (~act).any()


def _photometric_pair(rng: np.random.Generator, n: int = 400):
    """The same level as a 1-channel feature map and as an image, with host intensities."""
    y, x = np.mgrid[0:120, 0:160].astype(np.float64)
    img = (120 + 70 * np.sin(0.06 * x + 0.3) * np.cos(0.05 * y - 0.2) + 0.4 * x).astype(
        np.float32)
    img3, _ = kimage.level_image(img)
    fimg = fm.feature_level(np.ascontiguousarray(img[..., None]))
    T_true = se3_exp(rng.normal(0, 0.02, 6))
    pts = random_points(rng, n)
    ku, kv, _, _, _ = fref.project(pts, CAM, T_true)
    pts[:, 3] = fref.sample_features(fimg, ku, kv)[:, 0, 0] + rng.normal(0, 2.0, n)
    pts = pts[np.isfinite(pts[:, 3])]
    pts[:20, 3] += 60.0  # outliers for Huber and saturation
    return img3, fimg, pts, T_true


def test_one_channel_intensity_reduces_to_the_photometric_kernel() -> None:
    rng = np.random.default_rng(4)
    img3, fimg, pts, T_true = _photometric_pair(rng)
    hf = np.ascontiguousarray(pts[:, 3:4])
    T = se3_exp(rng.normal(0, 0.01, 6)) @ T_true
    zero = np.zeros(2)
    buf_p = np.zeros((len(pts), ph.NBUF))
    buf_f = np.zeros((len(pts), fm.NBUF))
    sp = ph.warp_residuals(pts, img3, CAM, T, zero, 20.0, 9.0, False, buf_p)
    sf = fm.warp_residuals(pts, hf, fimg, CAM, T, 20.0, 9.0, buf_f)
    for k in (ph.S_ENERGY, ph.S_COUNT, ph.S_SATURATED):
        assert sf[k] == pytest.approx(sp[k], rel=1e-12)
    np.testing.assert_array_equal(buf_f[:, fm.B_STATE], buf_p[:, ph.B_STATE])
    act = buf_p[:, ph.B_STATE] == ph.STATE_ACTIVE
    np.testing.assert_allclose(buf_f[act, fm.B_R], np.abs(buf_p[act, ph.B_R]), rtol=1e-12)
    s = rng.uniform(0, 1, len(pts))
    Hp, gp = ph.accumulate_normal_equations(pts, buf_p, s, CAM, zero)
    Hf, gf = fm.accumulate_normal_equations(buf_f, s, CAM)
    np.testing.assert_allclose(Hf, Hp[:6, :6], rtol=1e-9, atol=1e-9 * np.abs(Hp).max())
    np.testing.assert_allclose(gf, gp[:6], rtol=1e-9, atol=1e-9 * np.abs(gp).max())
    # FlowNorm: x = −Σ r_c ∇F_c is the photometric −e·∇I for C = 1
    flow_uv = np.stack([buf_p[:, ph.B_KU] + rng.normal(0, 4, len(pts)),
                        buf_p[:, ph.B_KV] + rng.normal(0, 4, len(pts))], axis=1)
    np.testing.assert_allclose(fm.flownorm_factors_from_buffer(buf_f, flow_uv, 0.5, False),
                               ph.flownorm_factors_from_buffer(buf_p, flow_uv, 0.5, False),
                               atol=1e-12)
    # and whole LM levels agree with the photometric one with the affine fixed
    params = PARAMS_NONE.copy()
    params[0], params[1], params[8] = 20.0, 9.0, 0.5
    scales8 = np.concatenate([SCALES, [10.0, 1000.0]])
    T0 = se3_exp(rng.normal(0, 0.02, 6)) @ T_true
    for mode in (fm.FLOW_NONE, fm.FLOW_NORM):
        Tp, _, stp, ip = ph.lm_level(pts, img3, CAM, T0, zero, params, scales8,
                                     np.zeros(2, bool), flow_uv, mode)
        Tf, stf, inf = fm.lm_level(pts, hf, fimg, CAM, T0, params, SCALES, flow_uv, mode)
        np.testing.assert_allclose(Tf, Tp, atol=1e-10)
        np.testing.assert_array_equal(inf[:3], ip[:3])
        assert stf[ph.S_ENERGY] == pytest.approx(stp[ph.S_ENERGY], rel=1e-9)
        assert inf[3] == pytest.approx(ip[3], rel=1e-9)


@pytest.mark.parametrize("mode", [fm.FLOW_NONE, fm.FLOW_NORM, fm.FLOW_LITERAL])
def test_lm_level_matches_twin_and_converges(mode: int) -> None:
    rng = np.random.default_rng(5)
    feat = smooth_features(3, seed=5)
    fimg = fm.feature_level(feat)
    pts = random_points(rng, 300)
    T_true = se3_exp(rng.normal(0, 0.02, 6))
    hf = host_features_at(feat, pts, T_true)
    keep = np.isfinite(hf).all(1)
    pts, hf = pts[keep], np.ascontiguousarray(hf[keep])
    ku, kv, _, _, _ = fref.project(pts, CAM, T_true)
    flow_uv = np.stack([ku + 1.0, kv - 0.5], axis=1)
    params = PARAMS_NONE.copy()
    params[8] = 0.8
    T0 = se3_exp(rng.normal(0, 0.01, 6)) @ T_true
    Ta, sa, ia = fm.lm_level(pts, hf, fimg, CAM, T0, params, SCALES, flow_uv, mode)
    Tb, sb, ib = fref.lm_level(pts, hf, fimg, CAM, T0, params, SCALES, flow_uv, mode)
    np.testing.assert_allclose(Ta, Tb, atol=1e-9)
    np.testing.assert_allclose(sa, sb, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ia, ib, rtol=1e-8)
    assert ia[1] > 0
    xi = se3_log(np.ascontiguousarray(Ta @ se3_inverse(T_true)))
    assert np.linalg.norm(xi) < 1e-4


def test_orthogonal_channel_mixing_changes_nothing() -> None:
    """|r|, G and b are invariant under F → Q·F (Q orthogonal), so is the whole level."""
    rng = np.random.default_rng(6)
    feat = smooth_features(4, seed=6)
    Q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    mixed = np.ascontiguousarray((feat.astype(np.float64) @ Q.T).astype(np.float32))
    pts = random_points(rng, 300)
    T_true = se3_exp(rng.normal(0, 0.02, 6))
    hf = host_features_at(feat, pts, T_true)
    keep = np.isfinite(hf).all(1)
    pts, hf = pts[keep], hf[keep]
    hf = hf + rng.normal(0, 0.05, hf.shape)
    ku, kv, _, _, _ = fref.project(pts, CAM, T_true)
    flow_uv = np.stack([ku + 3.0, kv], axis=1)
    params = PARAMS_NONE.copy()
    params[8] = 0.5
    T0 = se3_exp(rng.normal(0, 0.01, 6)) @ T_true
    a = fm.lm_level(pts, np.ascontiguousarray(hf), fm.feature_level(feat), CAM, T0, params,
                    SCALES, flow_uv, fm.FLOW_NORM)
    b = fm.lm_level(pts, np.ascontiguousarray(hf @ Q.T), fm.feature_level(mixed), CAM, T0,
                    params, SCALES, flow_uv, fm.FLOW_NORM)
    np.testing.assert_allclose(a[0], b[0], atol=1e-6)
    assert a[2][0] == b[2][0]


def test_feature_flownorm_factor_properties() -> None:
    """s ∈ [0, 1]; 1 within 2σ and when b = 0; follows the cone of x = −b; scale-free."""
    rng = np.random.default_rng(7)
    n, c = 400, 3
    buf = np.zeros((n, fm.NBUF))
    buf[:, fm.B_STATE] = ph.STATE_ACTIVE
    buf[:, fm.B_KU] = rng.uniform(0, 100, n)
    buf[:, fm.B_KV] = rng.uniform(0, 100, n)
    r = rng.normal(0, 1, (n, c))
    gx, gy = rng.normal(0, 1, (n, c)), rng.normal(0, 1, (n, c))
    buf[:, fm.B_BX] = (r * gx).sum(1)
    buf[:, fm.B_BY] = (r * gy).sum(1)
    flow_uv = buf[:, [fm.B_KU, fm.B_KV]] + rng.normal(0, 6, (n, 2))
    sigma = 1.0
    s = fm.flownorm_factors_from_buffer(buf, flow_uv, sigma, False)
    assert np.all((s >= 0) & (s <= 1)) and (s < 1).any() and (s == 1).any()
    # each factor is the photometric one of x = −b (direction only: any positive scale of b)
    for i in range(0, n, 37):
        ref = flownorm_factor(-1.0, -buf[i, fm.B_BX], -buf[i, fm.B_BY], buf[i, fm.B_KU],
                              buf[i, fm.B_KV], flow_uv[i, 0], flow_uv[i, 1], sigma)
        assert s[i] == pytest.approx(ref, abs=1e-12)
    scaled = buf.copy()
    scaled[:, [fm.B_BX, fm.B_BY]] *= 7.3
    np.testing.assert_allclose(fm.flownorm_factors_from_buffer(scaled, flow_uv, sigma, False), s,
                               atol=1e-12)
    # pointing straight at / away from the flow position: 1 / 0
    one = buf[:1].copy()
    one[0, [fm.B_KU, fm.B_KV]] = (0.0, 0.0)
    one[0, [fm.B_BX, fm.B_BY]] = (-2.0, 0.0)  # x = −b = (+2, 0): towards p° = (10, 0)
    p = np.array([[10.0, 0.0]])
    assert fm.flownorm_factors_from_buffer(one, p, sigma, False)[0] == 1.0
    one[0, [fm.B_BX, fm.B_BY]] = (2.0, 0.0)
    assert fm.flownorm_factors_from_buffer(one, p, sigma, False)[0] == 0.0
    assert fm.flownorm_factors_from_buffer(one, np.array([[1.5, 0.0]]), sigma, False)[0] == 1.0
    one[0, [fm.B_BX, fm.B_BY]] = (0.0, 0.0)
    assert fm.flownorm_factors_from_buffer(one, p, sigma, False)[0] == 1.0
    # a larger σ never lowers a factor
    s_wide = fm.flownorm_factors_from_buffer(buf, flow_uv, 3.0, False)
    assert np.all(s_wide >= s - 1e-15) and (s_wide > s).any()
    # the twin (fresh samples) agrees on a real warp
    fimg = fm.feature_level(smooth_features(3, seed=7))
    pts = random_points(rng, 200)
    hf = rng.uniform(-1, 1, (200, 3))
    T = se3_exp(rng.normal(0, 0.03, 6))
    wb = np.zeros((200, fm.NBUF))
    fm.warp_residuals(pts, hf, fimg, CAM, T, 1e9, 0.5, wb)
    fuv = wb[:, [fm.B_KU, fm.B_KV]] + rng.normal(0, 5, (200, 2))
    np.testing.assert_allclose(
        fm.flownorm_factors_from_buffer(wb, fuv, 0.7, False),
        fref.flownorm_factors_from_buffer(pts, hf, fimg, CAM, T, wb, fuv, 0.7, False),
        atol=1e-9)


# -------------------------------------------------------------------------------- tracker


@pytest.fixture(scope="module")
def scene():
    host = texture(320, 240, seed=0)
    K = K640.copy()
    K[:2] *= 0.5
    K[0, 2], K[1, 2] = 159.5, 119.5
    P = Pyramid(host, K)
    u, v = select_points(P.grad_sq[0], block=8)
    idepth = plane_idepth(K, PLANE_N, PLANE_D, u, v)
    return host, K, P, u, v, idepth


def _target(scene, T: np.ndarray, extractor: FeatureExtractor) -> FeaturePyramid:
    host, K = scene[0], scene[1]
    return FeaturePyramid(Pyramid(warp_plane(host, K, PLANE_N, PLANE_D, T), K), extractor)


def _tracker(scene, extractor: FeatureExtractor, config: TrackerConfig | None = None,
             impl: str = "numba") -> FeatureTracker:
    _, _, P, u, v, idepth = scene
    tr = FeatureTracker(config, impl=impl)
    tr.set_reference(FeaturePyramid(P, extractor), u, v, idepth)
    return tr


def _err(T_est: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    xi = se3_log(np.ascontiguousarray(T_est @ se3_inverse(T)))
    return float(np.linalg.norm(xi[:3])), float(np.rad2deg(np.linalg.norm(xi[3:])))


def test_feature_tracker_recovers_motion_and_matches_numpy_backend(scene) -> None:
    ex = DescriptorFields()
    T = pose((0.03, -0.02, 0.04), (0.8, -1.2, 0.4))
    Q = _target(scene, T, ex)
    tr = _tracker(scene, ex)
    # the point sets are CoarseTracker's
    ref = CoarseTracker()
    ref.set_reference(scene[2], scene[3], scene[4], scene[5])
    for a, b in zip(tr.points, ref.points):
        np.testing.assert_array_equal(a, b)
    res = tr.track(Q, [(np.eye(4), (0.1, 2.0))])
    assert res.success and res.trial_index == 0
    et, er = _err(res.T_target_host, T)
    assert et < 0.002 and er < 0.05
    np.testing.assert_array_equal(res.affine, [0.1, 2.0])  # affine left at its input
    assert res.inlier_fraction > 0.9 and res.flow_rt > 0 and res.flow_t > 0
    assert np.all(res.rmse < 0.5)
    b = _tracker(scene, ex, impl="numpy").track(Q, [(np.eye(4), (0.1, 2.0))])
    assert b.iterations == res.iterations
    np.testing.assert_allclose(b.T_target_host, res.T_target_host, atol=1e-8)
    np.testing.assert_allclose(b.rmse, res.rmse, rtol=1e-6)
    assert b.flow_rt == pytest.approx(res.flow_rt, rel=1e-9)


def test_intensity_feature_tracker_is_the_photometric_tracker_without_affine(scene) -> None:
    cfg = TrackerConfig(optimize_affine_a=False, optimize_affine_b=False,
                        feature_huber_threshold=9.0, feature_cutoff_threshold=20.0)
    T = pose((0.02, 0.01, 0.03), (0.5, 0.7, -0.3))
    Q = _target(scene, T, IntensityFeatures())
    a = _tracker(scene, IntensityFeatures(), cfg).track(Q, [(np.eye(4), ZERO_AFF)])
    ph_tr = CoarseTracker(cfg)
    ph_tr.set_reference(scene[2], scene[3], scene[4], scene[5])
    b = ph_tr.track(Q.image, [(np.eye(4), ZERO_AFF)])
    assert a.success and b.success and a.iterations == b.iterations
    np.testing.assert_allclose(a.T_target_host, b.T_target_host, atol=1e-9)
    np.testing.assert_allclose(a.rmse, b.rmse, rtol=1e-9)
    assert a.flow_rt == pytest.approx(b.flow_rt) and a.inlier_fraction == b.inlier_fraction


def test_feature_tracker_queue_and_flownorm(scene) -> None:
    ex = DescriptorFields()
    T = pose((0.02, 0.0, 0.0), (0.0, 0.5, 0.0))
    Q = _target(scene, T, ex)
    tr = _tracker(scene, ex)
    tries = [(pose((0.0, 0.0, 0.0), (0.0, 14.0, 0.0)), ZERO_AFF), (np.eye(4), ZERO_AFF),
             (T, ZERO_AFF)]
    singles = [tr.track(Q, [t]) for t in tries]
    assert singles[0].rmse[0] > 2 * max(s.rmse[0] for s in singles[1:])  # a wrong minimum
    res = tr.track(Q, tries)
    assert res.success and res.trials_run == 3 and res.trial_index in (1, 2)
    assert res.rmse[0] == pytest.approx(min(s.rmse[0] for s in singles[1:]), rel=1e-3)
    assert res.achieved_rmse[0] == pytest.approx(res.rmse[0])
    early = tr.track(Q, tries[1:], reference_rmse=10.0)
    assert early.trials_run == 1 and early.trial_index == 0
    bad = tr.track(Q, [(pose((0.0, 0.0, 0.0), (0.0, 90.0, 0.0)), ZERO_AFF)])  # nothing visible
    assert not bad.success and math.isnan(bad.flow_rt) and bad.trial_index == -1
    # far start (≈ 40 px at level 0): plain fails, FlowNorm with a biased oracle converges
    T_far = pose((0.4, 0.08, 0.0), (0.0, 0.0, 0.0))
    Qf = _target(scene, T_far, ex)
    flow = OracleFlow(scene[1], PLANE_N, PLANE_D, T_far, sigma=1.0, bias=(1.0, -1.0))
    plain = tr.track(Qf, [(np.eye(4), ZERO_AFF)])
    et_plain, _ = _err(plain.T_target_host, T_far)
    assert not plain.success or et_plain > 0.05
    fn = tr.track(Qf, [(np.eye(4), ZERO_AFF)], flow=flow)
    assert fn.success and fn.flownorm_used
    et, er = _err(fn.T_target_host, T_far)
    assert et < 0.002 and er < 0.05


def test_config_fields_and_errors() -> None:
    assert TrackerConfig().alignment == "photometric"
    assert TrackerConfig(alignment="featuremetric").features == "learned"
    with pytest.raises(ConfigError, match="alignment"):
        TrackerConfig(alignment="feature")
    with pytest.raises(ConfigError, match="feature_huber_threshold"):
        TrackerConfig(feature_huber_threshold=0.0)
    with pytest.raises(ConfigError, match="features"):
        load_config(None, ["tracker.features=sift"])
    cfg = load_config(None, ["tracker.alignment=featuremetric"])
    assert cfg.tracker.alignment == "featuremetric"


# ---------------------------------------------------------------------- pair benchmark


def test_shipped_featuremetric_spec_validates() -> None:
    spec = load_config(CONFIGS / "pairs_featuremetric.yaml", cls=pspec.PairBenchmarkSpec)
    runner.validate_spec(spec, "pairs_featuremetric.yaml")
    assert {"dso", "fm_dso", "fm_flownorm_oracle"} <= set(spec.methods)
    with pytest.raises(ConfigError, match="features"):
        load_config(CONFIGS / "pairs_featuremetric.yaml", ["features=sift"],
                    cls=pspec.PairBenchmarkSpec)


def test_tiny_featuremetric_benchmark(tmp_path: Path) -> None:
    spec = runner.spec_from_dict({
        "seed": 1, "methods": ["dso", "fm_dso", "fm_flownorm_oracle", "fm_flowinit_oracle"],
        "baseline": "fm_dso", "compare": "fm_flownorm_oracle",
        "pairs": {"count": 2, "width": 160, "height": 128, "points": 400},
        "noise": {"perturbations": 2, "levels": [{"rot_deg": 0.0, "trans": 0.0},
                                                 {"rot_deg": 10.0, "trans": 0.0}]},
        "plot": False,
    })
    res = runner.run_benchmark(spec)
    assert res.trials.shape == (4, 2) and np.all(res.trials == 4)
    # from the true pose every aligner stays converged
    assert np.all(res.successes[:, 0] == 4)
    # FlowNorm with the oracle flow is no worse than plain at the large level
    assert res.successes[2, 1] >= res.successes[1, 1]
    # the features were extracted once per pair and shared by the three fm methods
    out = runner.write_outputs(res, tmp_path)
    assert "fm_flownorm_oracle" in Path(out["table_md"]).read_text()
    ctx = pair.prepare_pair(spec, 0)
    tr1, tg1 = methods.feature_context(ctx)
    tr2, tg2 = methods.feature_context(ctx)
    assert tr1 is tr2 and tg1 is tg2 and ctx._features["extract_s"] > 0
