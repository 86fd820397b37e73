"""Immature points: epipolar tracing on synthetic plane views with known inverse depth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flownorm_vo.frontend import immature as im
from flownorm_vo.frontend import immature_reference as ref
from flownorm_vo.frontend import pattern as pat
from flownorm_vo.frontend import pattern_reference
from flownorm_vo.frontend.immature import ImmaturePoints, TraceStatus
from flownorm_vo.kernels.image import level_image

W, H = 320, 240
K = np.array([[250.0, 0.0, 159.5], [0.0, 250.0, 119.5], [0.0, 0.0, 1.0]])
FRONTO = (np.array([0.0, 0.0, 1.0]), 2.0)  # plane n·P = d in the host camera: z = 2
_t = np.deg2rad(30.0)
SLANTED = (np.array([np.sin(_t), 0.0, np.cos(_t)]), 2.0)


def _texture(seed: int) -> np.ndarray:
    """Smoothed Gaussian noise, std 60 around 128: strong gradients in every direction."""
    noise = np.random.default_rng(seed).normal(size=(H, W)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 1.5)
    return (128.0 + 60.0 * tex / tex.std()).astype(np.float32)


def _pose(t: tuple[float, float, float], yaw_deg: float = 0.0) -> np.ndarray:
    """T_target_host with rotation about the camera y axis and translation t."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.deg2rad(yaw_deg), 0.0]))[0]
    T[:3, 3] = t
    return T


def _warp(host: np.ndarray, T_target_host: np.ndarray, plane: tuple) -> np.ndarray:
    """Target view of the plane: target(x) = host(H⁻¹x) with H = K(R + t nᵀ/d)K⁻¹."""
    n, d = plane
    Hm = K @ (T_target_host[:3, :3] + np.outer(T_target_host[:3, 3], n) / d) @ np.linalg.inv(K)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    p = np.linalg.inv(Hm) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    mx = (p[0] / p[2]).reshape(H, W).astype(np.float32)
    my = (p[1] / p[2]).reshape(H, W).astype(np.float32)
    return cv2.remap(host, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _img3(img: np.ndarray) -> np.ndarray:
    return level_image(np.ascontiguousarray(img, dtype=np.float32))[0]


def _true_idepth(points: ImmaturePoints, plane: tuple) -> np.ndarray:
    n, d = plane
    rays = np.linalg.inv(K) @ np.stack([points.u, points.v, np.ones(len(points))])
    return (n @ rays) / d


def _points(host: np.ndarray, step: int = 3) -> ImmaturePoints:
    """Points at the top-10 % gradient pixels of a sparse grid (stands in for PixelSelector)."""
    img3 = _img3(host)
    g2 = img3[..., 1] ** 2 + img3[..., 2] ** 2
    mask = np.zeros((H, W), np.uint8)
    grid = np.zeros((H, W), bool)
    grid[::step, ::step] = True
    mask[grid & (g2 > np.percentile(g2, 90))] = 1
    return ImmaturePoints.from_selection(host, img3[..., 1], img3[..., 2], mask)


@pytest.fixture(scope="module")
def host() -> np.ndarray:
    return _texture(0)


# ---------------------------------------------------------------------------- pattern


def test_pattern_and_weights_match_twin_and_formula(host: np.ndarray) -> None:
    img3 = _img3(host)
    rng = np.random.default_rng(1)
    u = rng.integers(0, W, 200).astype(np.float32)
    v = rng.integers(0, H, 200).astype(np.float32)
    got = pat.host_pattern(host, img3[..., 1], img3[..., 2], u, v, pat.PATTERN, 50.0**2)
    want = pattern_reference.host_pattern(host, img3[..., 1], img3[..., 2], u, v)
    np.testing.assert_array_equal(got[3], want[3])
    ok = got[3]
    assert 0 < ok.sum() < 200  # some points near the border are invalid
    for a, b in zip(got[:3], want[:3]):
        # grad_h's cross term Σgx·gy cancels: compare on the scale of the whole array
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-6, atol=1e-7 * np.abs(b[ok]).max())
    # one point by hand: the centre pattern pixel and its weight
    i = int(np.flatnonzero(ok)[0])
    x, y = int(u[i]), int(v[i])
    gx, gy = img3[y, x, 1], img3[y, x, 2]
    assert got[0][i, 4] == host[y, x]
    assert got[1][i, 4] == pytest.approx(np.sqrt(2500.0 / (2500.0 + gx * gx + gy * gy)), rel=1e-6)
    assert tuple(pat.PATTERN[0]) == (0, -2) and tuple(pat.PATTERN[7]) == (0, 2)


def test_from_selection_drops_border_and_keeps_type(host: np.ndarray) -> None:
    img3 = _img3(host)
    mask = np.zeros((H, W), np.uint8)
    mask[1, 50] = 1  # pattern reaches row −1: dropped
    mask[100, 100] = 2
    mask[120, W - 2] = 4  # pattern reaches column W: dropped
    pts = ImmaturePoints.from_selection(host, img3[..., 1], img3[..., 2], mask)
    assert len(pts) == 1
    assert (pts.u[0], pts.v[0], pts.point_type[0]) == (100.0, 100.0, 2.0)
    assert np.isnan(pts.idepth_max[0]) and pts.idepth_min[0] == 0.0
    assert pts.status[0] == TraceStatus.UNINITIALIZED
    assert pts.energy_th[0] == pytest.approx(8 * 144.0)
    with pytest.raises(ValueError, match="mask"):
        ImmaturePoints.from_selection(host, img3[..., 1], img3[..., 2], mask[:-1])


# ---------------------------------------------------------------------------- tracing


@pytest.mark.parametrize("plane", [FRONTO, SLANTED], ids=["fronto", "slanted"])
def test_interval_contains_truth_and_shrinks(host: np.ndarray, plane: tuple) -> None:
    pts = _points(host)
    true = _true_idepth(pts, plane)
    widths = []
    for b in (0.04, 0.16):
        T = _pose((-b, 0.0, 0.0))
        im.trace(pts, _img3(_warp(host, T, plane)), K, T)
        good = pts.status == TraceStatus.GOOD
        assert good.mean() > 0.8
        contains = (pts.idepth_min <= true) & (true <= pts.idepth_max)
        assert contains[good].mean() > 0.97
        widths.append(np.median(((pts.idepth_max - pts.idepth_min) / true)[good]))
    assert widths[1] < 0.1 < widths[0]  # ~0.24 after 5 px disparity, ~0.06 after 20 px
    # Gauss-Newton puts the match within a small fraction of a pixel of the true projection
    u_true = pts.u - 250.0 * 0.16 * true
    assert np.median(np.abs(pts.last_u - u_true)[good]) < 0.05
    act = im.activation_candidates(pts)
    assert len(act) > 0.7 * len(pts)
    est = im.idepth_estimate(pts)[act]
    assert np.median(np.abs(est - true[act]) / true[act]) < 0.02


def test_rotation_and_affine_brightness(host: np.ndarray) -> None:
    """Yaw + translation with a brightness change: traced only with the right affine (a, b)."""
    T = _pose((-0.1, 0.01, 0.0), yaw_deg=1.0)
    target = 1.5 * _warp(host, T, SLANTED) + 30.0
    pts = _points(host)
    true = _true_idepth(pts, SLANTED)
    im.trace(pts, _img3(target), K, T, affine=(1.5, 30.0))
    good = pts.status == TraceStatus.GOOD
    assert good.mean() > 0.8
    assert (((pts.idepth_min <= true) & (true <= pts.idepth_max))[good]).mean() > 0.97
    wrong = _points(host)
    im.trace(wrong, _img3(target), K, T, affine=(1.0, 0.0))
    in_view = wrong.status != TraceStatus.OOB
    assert (wrong.status[in_view] == TraceStatus.OUTLIER).mean() > 0.9


def test_out_of_image_gives_oob_and_stays_oob(host: np.ndarray) -> None:
    pts = _points(host)
    true = _true_idepth(pts, FRONTO)
    T1 = _pose((-0.08, 0.0, 0.0))
    im.trace(pts, _img3(_warp(host, T1, FRONTO)), K, T1)
    first_oob = pts.status == TraceStatus.OOB
    # the unbounded search runs 0.027·(W+H) ≈ 15 px left of the infinity projection, and
    # both ends must keep a 4 px margin
    end = pts.u - 0.027 * (W + H)
    out = (end <= 4.0) | (pts.u >= W - 5.0) | (pts.v <= 4.0) | (pts.v >= H - 5.0)
    np.testing.assert_array_equal(first_oob, out)
    T2 = _pose((-0.8, 0.0, 0.0))  # 100 px disparity: the left part of the host leaves the image
    before = pts.copy()
    im.trace(pts, _img3(_warp(host, T2, FRONTO)), K, T2)
    oob = pts.status == TraceStatus.OOB
    assert np.all(oob[pts.u - 250.0 * 0.8 * true < 0.0])
    # exactly those whose interval end (largest inverse depth) projects within the 4 px margin
    near_end = pts.u - 250.0 * 0.8 * before.idepth_max
    bounded = np.isfinite(before.idepth_max) & ~first_oob
    clear = np.abs(near_end - 4.0) > 1e-3
    np.testing.assert_array_equal(oob[bounded & clear], (near_end <= 4.0)[bounded & clear])
    assert 0.1 < oob.mean() < 0.9
    # OOB is final: a perfect frame does not revive them
    im.trace(pts, _img3(_warp(host, T1, FRONTO)), K, T1)
    assert np.all(pts.status[oob] == TraceStatus.OOB)


def test_noise_target_gives_outlier_then_oob(host: np.ndarray) -> None:
    pts = _points(host)
    T = _pose((-0.08, 0.0, 0.0))
    im.trace(pts, _img3(_texture(7)), K, T)
    outlier = pts.status == TraceStatus.OUTLIER
    assert outlier.mean() > 0.85
    assert np.all(pts.last_pixel_interval[outlier] == 0.0)
    im.trace(pts, _img3(_texture(8)), K, T)
    assert np.all(pts.status[outlier] != TraceStatus.OUTLIER)
    assert (pts.status[outlier] == TraceStatus.OOB).mean() > 0.85  # outlier twice -> OOB
    # a few chance matches among the 15 search steps survive, as in DSO
    assert len(im.activation_candidates(pts)) < 0.05 * len(pts)


def test_pure_rotation_leaves_interval_unconstrained(host: np.ndarray) -> None:
    T_rot = _pose((0.0, 0.0, 0.0), yaw_deg=2.0)
    target = _img3(_warp(host, T_rot, FRONTO))
    fresh = _points(host)
    im.trace(fresh, target, K, T_rot)
    inside = fresh.status != TraceStatus.OOB
    assert np.all(fresh.status[inside] == TraceStatus.SKIPPED)
    assert np.all(np.isinf(fresh.last_pixel_interval[inside]))
    assert np.all(np.isnan(fresh.idepth_max)) and np.all(fresh.idepth_min == 0.0)
    # a bounded interval is not touched either: it projects to a single point
    pts = _points(host)
    T = _pose((-0.16, 0.0, 0.0))
    im.trace(pts, _img3(_warp(host, T, FRONTO)), K, T)
    before = pts.copy()
    im.trace(pts, target, K, T_rot)
    traced = before.status == TraceStatus.GOOD
    assert (pts.status[traced] == TraceStatus.SKIPPED).mean() > 0.8  # the rest leave the view
    assert np.all(pts.status[traced & (pts.u > 20) & (pts.u < W - 20)] == TraceStatus.SKIPPED)
    np.testing.assert_array_equal(pts.idepth_min, before.idepth_min)
    np.testing.assert_array_equal(pts.idepth_max, before.idepth_max)
    skipped = pts.status == TraceStatus.SKIPPED
    assert np.all(pts.last_pixel_interval[traced & skipped] < 1e-3)


def test_gradient_across_line_gives_badcondition() -> None:
    """Horizontal stripes (gradient along y) cannot be located along a horizontal epipolar line."""
    ys = np.arange(H, dtype=np.float32)[:, None]
    stripes = np.repeat(128.0 + 60.0 * np.sin(ys / 3.0), W, axis=1).astype(np.float32)
    img3 = _img3(stripes)
    mask = np.zeros((H, W), np.uint8)
    mask[40:200:10, 40:280:10] = 1
    pts = ImmaturePoints.from_selection(stripes, img3[..., 1], img3[..., 2], mask)
    pts.idepth_min[:] = 0.3
    pts.idepth_max[:] = 0.7
    T = _pose((-0.1, 0.0, 0.0))
    im.trace(pts, img3, K, T)
    assert np.all(pts.status == TraceStatus.BADCONDITION)
    np.testing.assert_allclose(pts.last_pixel_interval, 250.0 * 0.1 * 0.4, rtol=1e-5)
    assert np.all(pts.idepth_min == np.float32(0.3))


def test_activation_rules() -> None:
    n = 7
    pts = ImmaturePoints(
        u=np.zeros(n, np.float32), v=np.zeros(n, np.float32),
        idepth_min=np.array([0.4, 0.4, 0.4, 0.4, -0.5, 0.4, 0.4], np.float32),
        idepth_max=np.array([0.5, 0.5, 0.5, 0.5, 0.1, np.nan, 0.5], np.float32),
        host_color=np.zeros((n, 8), np.float32), weights=np.ones((n, 8), np.float32),
        grad_h=np.zeros((n, 3), np.float32),
        quality=np.array([5, 5, 2, 5, 5, 5, 5], np.float32),
        status=np.array([0, 1, 0, 0, 0, 3, 2], np.int8),
        last_pixel_interval=np.array([1, 0, 1, 9, 1, 1, 1], np.float32),
        last_u=np.zeros(n, np.float32), last_v=np.zeros(n, np.float32),
        energy_th=np.full(n, 1152.0, np.float32), point_type=np.ones(n, np.float32),
    )
    # 0 ok; 1 OOB but well constrained: ok; 2 low quality; 3 wide interval; 4 negative sum;
    # 5 unbounded; 6 outlier
    np.testing.assert_array_equal(im.activation_candidates(pts), [0, 1])
    np.testing.assert_allclose(im.idepth_estimate(pts)[:2], [0.45, 0.45])
    np.testing.assert_array_equal(
        im.removal_mask(pts), [False, False, False, False, False, True, True]
    )
    assert im.removal_mask(pts, host_marginalized=True).tolist() == [
        False, False, True, True, True, True, True,
    ]
    assert im.status_counts(pts)["GOOD"] == 4


def test_kernel_equals_python_twin(host: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    full = _points(host)
    pts = full.subset(np.sort(rng.choice(len(full), 60, replace=False)))
    twin = pts.copy()
    frames = [
        _pose((-0.05, 0.005, 0.0), yaw_deg=0.5),
        _pose((-0.15, 0.0, 0.01), yaw_deg=-0.5),
        _pose((0.0, 0.0, 0.0), yaw_deg=1.0),
    ]
    seen: set[int] = set()
    for T in frames:
        target = _img3(1.1 * _warp(host, T, SLANTED) + 5.0)
        im.trace(pts, target, K, T, affine=(1.1, 5.0))
        ref.trace(twin, target, K, T, affine=(1.1, 5.0))
        np.testing.assert_array_equal(pts.status, twin.status)
        for name in ("idepth_min", "idepth_max", "quality", "last_pixel_interval",
                     "last_u", "last_v"):
            np.testing.assert_allclose(
                getattr(pts, name), getattr(twin, name), rtol=1e-5, atol=1e-5, err_msg=name
            )
        seen |= set(pts.status.tolist())
    assert {TraceStatus.GOOD, TraceStatus.SKIPPED, TraceStatus.OOB} <= seen
    # a noise frame exercises the outlier path in both
    noise = _img3(_texture(9))
    im.trace(pts, noise, K, frames[1])
    ref.trace(twin, noise, K, frames[1])
    np.testing.assert_array_equal(pts.status, twin.status)
    assert TraceStatus.OUTLIER in set(pts.status.tolist())


def test_target_as_three_arrays_matches_img3(host: np.ndarray) -> None:
    T = _pose((-0.05, 0.0, 0.0))
    target = _img3(_warp(host, T, FRONTO))
    a = _points(host, step=6)
    b = a.copy()
    im.trace(a, target, K, T)
    im.trace(b, [target[..., 0], target[..., 1], target[..., 2]], K, T)
    np.testing.assert_array_equal(a.idepth_max, b.idepth_max)
    with pytest.raises(ValueError):
        im.trace(a, [target[..., 0], target[..., 1]], K, T)


def _right_share(pts: ImmaturePoints, true: np.ndarray) -> float:
    """Share of the GOOD points whose inverse-depth estimate is within 5 % of the truth."""
    good = pts.status == TraceStatus.GOOD
    est = im.idepth_estimate(pts)
    return float(np.mean(np.abs(est[good] - true[good]) / true[good] < 0.05))


def test_first_trace_finds_a_match_only_within_its_search_length(host: np.ndarray) -> None:
    """The first trace searches max_pix_search·(w + h) px from the point at infinity (DSO's
    30 px at 640×480): a point whose disparity is longer gets the best match on the
    searched segment, a wrong one (docs/precision.md finding 8); a longer search finds it."""
    T = _pose((-0.2, 0.0, 0.0))  # 250 px · 0.2 m / 2 m = 25 px; DSO's length here is 15 px
    target = _img3(_warp(host, T, FRONTO))
    right = {}
    for fraction in (0.027, 0.06):
        pts = _points(host)
        true = _true_idepth(pts, FRONTO)
        im.trace(pts, target, K, T, settings=im.TraceSettings(max_pix_search=fraction))
        right[fraction] = _right_share(pts, true)
    assert right[0.027] < 0.1 < 0.9 < right[0.06]


def test_first_search_length_acts_on_the_unbounded_trace_only(host: np.ndarray) -> None:
    """``first_max_pix_search`` lengthens the search from the point at infinity (the first
    trace, interval unbounded) and leaves a bounded interval's search at ``max_pix_search``;
    the numpy twin agrees in both cases (docs/precision.md, probe 11)."""
    T = _pose((-0.2, 0.0, 0.0))  # 25 px disparity; 0.027 searches 15 px here, 0.06 33 px
    target = _img3(_warp(host, T, FRONTO))

    def right_share(settings: im.TraceSettings, bounded: bool) -> float:
        pts = _points(host)
        true = _true_idepth(pts, FRONTO)
        if bounded:  # an interval [0, 4 × truth] projects to ~100 px: the search is clamped
            pts.idepth_min[:] = 0.0
            pts.idepth_max[:] = 4.0 * true
        twin = pts.copy()
        im.trace(pts, target, K, T, settings=settings)
        ref.trace(twin, target, K, T, settings=settings)
        np.testing.assert_array_equal(pts.status, twin.status)
        np.testing.assert_allclose(pts.idepth_max, twin.idepth_max, rtol=1e-5, atol=1e-5)
        return _right_share(pts, true)

    first_only = im.TraceSettings(max_pix_search=0.027, first_max_pix_search=0.06)
    assert right_share(first_only, bounded=False) > 0.9
    assert right_share(first_only, bounded=True) < 0.1
    assert right_share(im.TraceSettings(max_pix_search=0.06), bounded=True) > 0.9
