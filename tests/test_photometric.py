"""Photometric calibration: pcalib/vignette I/O, G⁻¹/V correction and the forward model."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flownorm_vo.errors import InputError
from flownorm_vo.photometric_calibration import (
    PhotometricCalibration,
    gamma_inv_response,
    radial_vignette,
    read_pcalib,
    read_vignette,
    write_pcalib,
    write_vignette,
)

SIZE = (64, 48)  # (w, h)


def test_pcalib_round_trip_and_rescaling(tmp_path):
    g = gamma_inv_response(2.2)
    p = tmp_path / "pcalib.txt"
    write_pcalib(p, g)
    np.testing.assert_allclose(read_pcalib(p), g, atol=1e-4)
    # DSO rescales any increasing curve to 0..255
    p.write_text(" ".join(str(10.0 + 2.0 * i) for i in range(256)) + "\nsecond line ignored\n")
    g2 = read_pcalib(p)
    assert g2[0] == 0.0 and g2[-1] == pytest.approx(255.0)
    np.testing.assert_allclose(g2, np.arange(256), atol=1e-4)


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ([str(i) for i in range(255)], "expected 256 values, found 255"),
        ([str(i) for i in range(255)] + ["x"], "value 255 is not a number"),
        ([str(i) for i in range(255)] + ["nan"], "not finite"),
        ([str(i) for i in range(128)] + ["127"] + [str(i) for i in range(129, 256)],
         "strictly increasing: value 128"),
    ],
)
def test_malformed_pcalib(tmp_path, values, match):
    p = tmp_path / "pcalib.txt"
    p.write_text(" ".join(values) + "\n")
    with pytest.raises(InputError, match=match) as exc:
        read_pcalib(p)
    assert exc.value.line == 1 and exc.value.path == str(p)


def test_vignette_io_and_errors(tmp_path):
    v = radial_vignette(SIZE, 0.5)
    p = tmp_path / "vignette.png"
    write_vignette(p, v)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.max() == 65535
    np.testing.assert_allclose(read_vignette(p, SIZE), v / v.max(), atol=2e-5)
    # 8-bit is normalised by its max as well
    p8 = tmp_path / "v8.png"
    cv2.imwrite(str(p8), np.full((48, 64), 200, np.uint8))
    np.testing.assert_array_equal(read_vignette(p8, SIZE), 1.0)
    with pytest.raises(InputError, match="vignette is 64x48 but images are 640x480"):
        read_vignette(p, (640, 480))
    with pytest.raises(InputError, match="not found"):
        read_vignette(tmp_path / "none.png", SIZE)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match="cannot decode"):
        read_vignette(bad, SIZE)
    rgb = tmp_path / "rgb.png"
    cv2.imwrite(str(rgb), np.zeros((48, 64, 3), np.uint8) + 9)
    with pytest.raises(InputError, match="single-channel"):
        read_vignette(rgb, SIZE)


def test_forward_then_correct_recovers_irradiance(tmp_path):
    """I = G(t·V·B) → G⁻¹(I)/V = t·B, up to the quantisation of I."""
    rng = np.random.default_rng(5)
    g = gamma_inv_response(2.2)
    v = radial_vignette(SIZE, 0.4)
    write_pcalib(tmp_path / "pcalib.txt", g)
    write_vignette(tmp_path / "vignette.png", v)
    calib = PhotometricCalibration.from_files(tmp_path / "pcalib.txt",
                                              tmp_path / "vignette.png", SIZE)
    irradiance = rng.uniform(5.0, 40.0, (48, 64))
    exposure = 4.0  # t·V·B stays within 0..255
    image = calib.apply_forward(irradiance, exposure)
    assert image.dtype == np.uint8 and image.min() > 0 and image.max() < 255
    recovered = calib.to_irradiance(image, "full") / exposure
    # bound: half a grey level through the slope of G⁻¹ at that level, divided by t·V
    levels = image.astype(int)
    slope = np.maximum(g[np.minimum(levels + 1, 255)] - g[levels],
                       g[levels] - g[np.maximum(levels - 1, 0)])
    bound = 0.5 * slope / (exposure * calib.vignette) + 1e-3
    assert np.all(np.abs(recovered - irradiance) <= bound)
    assert np.median(np.abs(recovered - irradiance) / irradiance) < 0.01
    # without the vignette the error is the vignette itself (so the test can fail)
    resp_only = calib.to_irradiance(image, "response") / exposure
    assert np.max(np.abs(resp_only - irradiance * calib.vignette)) < np.max(bound)
    assert np.max(np.abs(resp_only - irradiance)) > 5.0
    np.testing.assert_array_equal(calib.to_irradiance(image, "none"), image.astype(np.float32))


def test_to_irradiance_edge_cases():
    calib = PhotometricCalibration(gamma_inv_response(1.0), np.zeros((2, 2), np.float32))
    img = np.full((2, 2), 100, np.uint8)
    np.testing.assert_array_equal(calib.to_irradiance(img), 0.0)  # never-lit pixels → 0
    with pytest.raises(ValueError, match="uint8"):
        calib.to_irradiance(img.astype(np.float32))
    with pytest.raises(ValueError, match="mode"):
        calib.to_irradiance(img, "gamma")
    with pytest.raises(ValueError, match="strictly increasing"):
        PhotometricCalibration(np.zeros(256, np.float32))
    # linear calibration = identity
    np.testing.assert_array_equal(PhotometricCalibration().to_irradiance(img), 100.0)
    assert PhotometricCalibration().apply_forward(np.array([[300.0, -2.0, 7.4]]))[0].tolist() \
        == [255, 0, 7]
