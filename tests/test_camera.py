"""Camera models, camera.txt parsing/writing and the rectifying undistorter."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from flownorm_vo.errors import InputError
from flownorm_vo.geometry.camera import (
    CameraCalibration,
    EquiDistantModel,
    FovModel,
    KannalaBrandtModel,
    PinholeModel,
    RadTanModel,
    Undistorter,
    make_model,
    read_camera_txt,
    write_camera_txt,
)

MODELS = [
    PinholeModel(400.0, 410.0, 319.5, 239.5),
    RadTanModel(400.0, 410.0, 319.5, 239.5, -0.28, 0.07, 0.0012, -0.0021),
    FovModel(400.0, 410.0, 319.5, 239.5, 0.93),
    KannalaBrandtModel(400.0, 410.0, 319.5, 239.5, 0.012, -0.021, 0.003, -0.001),
    EquiDistantModel(400.0, 410.0, 319.5, 239.5, -0.013, 0.018, -0.004, 0.0007),
]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_distort_undistort_round_trip(model):
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.8, 0.8, 2000)
    y = rng.uniform(-0.6, 0.6, 2000)
    xd, yd = model.distort_normalized(x, y)
    xu, yu = model.undistort_normalized(xd, yd)
    assert np.max(np.abs(xu - x)) < 1e-9 and np.max(np.abs(yu - y)) < 1e-9
    u, v = model.to_pixels(x, y)
    xp, yp = model.from_pixels(u, v)
    assert np.max(np.abs(xp - x)) < 1e-9 and np.max(np.abs(yp - y)) < 1e-9
    # shapes are kept (vectorised on any shape)
    assert model.distort_normalized(x.reshape(40, 50), y.reshape(40, 50))[0].shape == (40, 50)


def test_radtan_matches_opencv():
    m = MODELS[1]
    rng = np.random.default_rng(2)
    pts = np.stack([rng.uniform(-0.7, 0.7, 300), rng.uniform(-0.5, 0.5, 300), np.ones(300)], 1)
    dist = np.array([m.k1, m.k2, m.r1, m.r2, 0.0])
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), m.K, dist)
    u, v = m.to_pixels(pts[:, 0], pts[:, 1])
    assert np.max(np.abs(uv[:, 0, 0] - u)) < 1e-6 and np.max(np.abs(uv[:, 0, 1] - v)) < 1e-6


def test_radtan_jacobian_central_differences():
    m = MODELS[1]
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-0.7, 0.7, 50), rng.uniform(-0.5, 0.5, 50)
    h = 1e-6
    dxx, dxy, dyx, dyy = m.jacobian(x, y)
    num_x = [(a - b) / (2 * h) for a, b in zip(m.distort_normalized(x + h, y),
                                                 m.distort_normalized(x - h, y))]
    num_y = [(a - b) / (2 * h) for a, b in zip(m.distort_normalized(x, y + h),
                                                 m.distort_normalized(x, y - h))]
    np.testing.assert_allclose(dxx, num_x[0], atol=1e-7)
    np.testing.assert_allclose(dyx, num_x[1], atol=1e-7)
    np.testing.assert_allclose(dxy, num_y[0], atol=1e-7)
    np.testing.assert_allclose(dyy, num_y[1], atol=1e-7)


@pytest.mark.parametrize("cls", [EquiDistantModel, KannalaBrandtModel])
def test_fisheye_models_match_opencv_fisheye(cls):
    m = cls(400.0, 410.0, 319.5, 239.5, 0.05, -0.02, 0.004, -0.001)
    rng = np.random.default_rng(4)
    x, y = rng.uniform(-1.5, 1.5, 300), rng.uniform(-1.5, 1.5, 300)
    pts = np.stack([x, y], 1).reshape(-1, 1, 2)
    uv = cv2.fisheye.distortPoints(pts, m.K, np.array(m.coefficients)).reshape(-1, 2)
    u, v = m.to_pixels(x, y)
    assert np.max(np.abs(uv[:, 0] - u)) < 1e-6 and np.max(np.abs(uv[:, 1] - v)) < 1e-6


def test_fov_formula_and_beyond_90_degrees():
    m = FovModel(1.0, 1.0, 0.0, 0.0, 0.9)
    r = 0.7
    xd, _ = m.distort_normalized(np.array([r]), np.array([0.0]))
    assert xd[0] == pytest.approx(np.arctan(2 * r * np.tan(0.45)) / 0.9)
    # r_d·ω ≥ π/2 has no inverse
    xu, _ = m.undistort_normalized(np.array([np.pi / 2 / 0.9 + 0.01]), np.array([0.0]))
    assert np.isnan(xu[0])


def test_make_model_rejects_bad_names_and_counts():
    with pytest.raises(ValueError, match="unknown camera model"):
        make_model("spherical", 1, 1, 0, 0)
    with pytest.raises(ValueError, match="needs 4 coefficients"):
        make_model("radtan", 1, 1, 0, 0, [0.1])


# ----------------------------------------------------------------------------- camera.txt


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "camera.txt"
    p.write_text(text)
    return p


def test_read_relative_fov_tum_example(tmp_path):
    p = _write(tmp_path, "0.349153 0.436593 0.493140 0.499021 0.933271\n1280 1024\n"
                         "0.4 0.53 0.5 0.5 0\n640 480\n")
    c = read_camera_txt(p)
    assert isinstance(c.model, FovModel) and c.model.omega == pytest.approx(0.933271)
    assert c.model.fx == pytest.approx(0.349153 * 1280)
    assert c.model.cx == pytest.approx(0.493140 * 1280 - 0.5)
    assert c.model.cy == pytest.approx(0.499021 * 1024 - 0.5)
    assert c.input_size == (1280, 1024) and c.output_size == (640, 480)
    assert c.output_mode == "pinhole"
    np.testing.assert_allclose(c.output_K, [[256, 0, 319.5], [0, 254.4, 239.5], [0, 0, 1]])


def test_read_absolute_and_all_prefixes(tmp_path):
    c = read_camera_txt(_write(tmp_path, "400 410 320 240 0\n640 480\nnone\n640 480\n"))
    assert isinstance(c.model, PinholeModel) and (c.model.fx, c.model.cx) == (400, 320)
    c = read_camera_txt(_write(tmp_path, "400 410 320 240 -0.2 0.05 0.001 0.002\n"
                                         "640 480\ncrop\n640 480\n"))
    assert isinstance(c.model, RadTanModel) and c.model.r2 == 0.002
    cases = {
        "KannalaBrandt 400 410 320 240 0.1 0.01 0.001 0.0001": KannalaBrandtModel,
        "RadTan 0.6 0.8 0.5 0.5 -0.2 0.05 0.001 0.002": RadTanModel,
        "EquiDistant 400 410 320 240 0.1 0.01 0.001 0.0001": EquiDistantModel,
        "FOV 0.6 0.8 0.5 0.5 0.9": FovModel,
        "Pinhole 0.6 0.8 0.5 0.5 0": PinholeModel,
    }
    for line, cls in cases.items():
        c = read_camera_txt(_write(tmp_path, f"{line}\n640 480\nfull\n320 240\n"))
        assert type(c.model) is cls and c.output_mode == "full"
        if "0.5 0.5" in line:
            assert c.model.cx == pytest.approx(319.5) and c.model.fx == pytest.approx(384)


def test_none_without_line_4(tmp_path):
    c = read_camera_txt(_write(tmp_path, "400 400 320 240 0\n640 480\nnone\n"))
    assert c.output_size == (640, 480)


@pytest.mark.parametrize(
    ("text", "line", "match"),
    [
        ("400 400 320 240\n640 480\ncrop\n640 480\n", 1, "expected 5 or 8 numbers"),
        ("400 400 320 x 0\n640 480\ncrop\n640 480\n", 1, "not a number"),
        ("Spherical 400 400 320 240 0\n640 480\ncrop\n640 480\n", 1, "unknown camera model"),
        ("RadTan 400 400 320 240 0.1\n640 480\ncrop\n640 480\n", 1, "needs 8 numbers"),
        ("400 400 320 240 0\n640\ncrop\n640 480\n", 2, "expected 'input_width"),
        ("400 400 320 240 0\n0 480\ncrop\n640 480\n", 2, "must be positive"),
        ("400 400 320 240 0\n640.5 480\ncrop\n640 480\n", 2, "two integers"),
        ("400 400 320 240 0\n640 480\nstretch\n640 480\n", 3, "expected 'crop'"),
        ("400 400 320 240 0\n640 480\ncrop\n-1 480\n", 4, "must be positive"),
        ("400 400 320 240 0\n640 480\nnone\n320 240\n", 4, "output size = input size"),
        ("-400 400 320 240 0\n640 480\ncrop\n640 480\n", 1, "focal lengths must be positive"),
        ("400 400 320 240 0\n640 480\ncrop\n640 480\nextra\n", 5, "unexpected extra line"),
    ],
)
def test_malformed_camera_txt(tmp_path, text, line, match):
    with pytest.raises(InputError, match=match) as exc:
        read_camera_txt(_write(tmp_path, text))
    assert exc.value.line == line and exc.value.path.endswith("camera.txt")


def test_missing_and_short_camera_txt(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_camera_txt(tmp_path / "nope.txt")
    with pytest.raises(InputError, match="at least 3"):
        read_camera_txt(_write(tmp_path, "400 400 320 240 0\n640 480\n"))
    with pytest.raises(InputError, match="missing line 4"):
        read_camera_txt(_write(tmp_path, "400 400 320 240 0\n640 480\ncrop\n"))


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_write_read_round_trip(tmp_path, model):
    p = tmp_path / "cam.txt"
    k_out = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    write_camera_txt(p, model, (640, 480), "pinhole", (320, 240), k_out)
    c = read_camera_txt(p)
    assert type(c.model) is type(model)
    np.testing.assert_allclose(c.model.K, model.K, rtol=1e-12)
    np.testing.assert_allclose(c.model.coefficients, model.coefficients, rtol=1e-12)
    np.testing.assert_allclose(c.output_K, k_out, rtol=1e-12)
    write_camera_txt(p, model, (640, 480), "none")
    c = read_camera_txt(p)
    assert c.output_mode == "none" and c.output_size == (640, 480)


# ----------------------------------------------------------------------------- undistorter


def _smooth_image(w: int, h: int, fx: float, fy: float, cx: float, cy: float,
                  x: np.ndarray | None = None, y: np.ndarray | None = None) -> np.ndarray:
    """Smooth pattern defined on normalised coordinates: f(x, y)."""
    if x is None:
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        x, y = (u - cx) / fx, (v - cy) / fy
    return 128 + 60 * np.sin(6.0 * x) * np.cos(5.0 * y) + 30 * np.cos(3.0 * x + 2.0 * y)


@pytest.mark.parametrize("model", MODELS[1:], ids=lambda m: m.name)
@pytest.mark.parametrize("mode", ["crop", "pinhole"])
def test_undistorter_recovers_pinhole_image(model, mode):
    """A distorted image made from a known pattern rectifies back to that pattern."""
    w_in, h_in = 640, 480
    v, u = np.mgrid[0:h_in, 0:w_in].astype(np.float64)
    x, y = model.from_pixels(u, v)
    distorted = _smooth_image(0, 0, 1, 1, 0, 0, x, y).astype(np.float32)
    k_out = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    calib = CameraCalibration(model, (w_in, h_in), mode, (320, 240),
                              k_out if mode == "pinhole" else None)
    und = Undistorter(calib)
    out = und.undistort(distorted)
    assert out.shape == (240, 320) and out.dtype == np.float32
    expected = _smooth_image(320, 240, und.K[0, 0], und.K[1, 1], und.K[0, 2], und.K[1, 2])
    valid = und.valid_mask
    if mode == "crop":
        assert valid.all()  # crop: every output pixel sees the input
    assert valid.mean() > 0.5
    err = np.abs(out - expected)[valid]
    # measured: median ≈ 0.001, max ≈ 0.01 (cv2's 1/32-px bilinear); a 1-px shift of the
    # output K gives a median ≈ 0.5
    assert np.median(err) < 0.02 and np.max(err) < 0.1
    assert np.all(out[~valid] == 0)


def test_crop_is_large_and_tight():
    """The crop rectangle fills the input: one more 1 % and a border pixel leaves it."""
    m = MODELS[1]
    und = Undistorter(CameraCalibration(m, (640, 480), "crop", (640, 480)))
    k = und.K
    for side in range(4):
        x0, x1 = -k[0, 2] / k[0, 0], (639 - k[0, 2]) / k[0, 0]
        y0, y1 = -k[1, 2] / k[1, 1], (479 - k[1, 2]) / k[1, 1]
        grown = [x0, x1, y0, y1]
        grown[side] *= 1.01
        t = np.linspace(0, 1, 400)
        bx = np.concatenate([grown[0] + (grown[1] - grown[0]) * t] * 2
                            + [np.full(400, grown[0]), np.full(400, grown[1])])
        by = np.concatenate([np.full(400, grown[2]), np.full(400, grown[3])]
                            + [grown[2] + (grown[3] - grown[2]) * t] * 2)
        u, v = m.to_pixels(bx, by)
        outside = (u < 0) | (u > 639) | (v < 0) | (v > 479)
        assert outside.any(), f"side {side} could grow by 1 %"


def test_full_shows_whole_input_and_passthrough():
    m = MODELS[1]
    und = Undistorter(CameraCalibration(m, (640, 480), "full", (640, 480)))
    # every input border pixel lands inside the output image
    t = np.linspace(0, 1, 200)
    bu = np.concatenate([639 * t, 639 * t, np.zeros(200), np.full(200, 639.0)])
    bv = np.concatenate([np.zeros(200), np.full(200, 479.0), 479 * t, 479 * t])
    x, y = m.from_pixels(bu, bv)
    uo = und.K[0, 0] * x + und.K[0, 2]
    vo = und.K[1, 1] * y + und.K[1, 2]
    assert uo.min() >= -1e-6 and uo.max() <= 639 + 1e-6 and vo.min() >= -1e-6
    assert not und.valid_mask.all()
    p = PinholeModel(400, 400, 319.5, 239.5)
    und = Undistorter(CameraCalibration(p, (640, 480), "none", (640, 480)))
    img = np.random.default_rng(0).uniform(0, 255, (480, 640)).astype(np.float32)
    np.testing.assert_array_equal(und.undistort(img), img)
    np.testing.assert_array_equal(und.K, p.K)
    with pytest.raises(ValueError, match="grey image"):
        und.undistort(img[:10])


def test_full_impossible_beyond_180_degrees(tmp_path):
    p = _write(tmp_path, "0.349153 0.436593 0.493140 0.499021 0.933271\n1280 1024\nfull\n"
                         "640 480\n")
    with pytest.raises(InputError, match="180"):
        Undistorter(read_camera_txt(p))
    p = _write(tmp_path, "0.349153 0.436593 0.493140 0.499021 0.933271\n1280 1024\ncrop\n"
                         "640 480\n")
    assert Undistorter(read_camera_txt(p)).valid_mask.all()
