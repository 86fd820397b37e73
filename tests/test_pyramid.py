"""Frame pyramid: DSO level count, per-level intrinsics, numba kernels vs numpy twins."""

from __future__ import annotations

import numpy as np
import pytest

from flownorm_vo.frontend.pyramid import Pyramid, level_intrinsics, pyramid_level_count
from flownorm_vo.kernels import image as kimage
from flownorm_vo.kernels import image_reference as kimage_ref

K = np.array([[400.0, 0.0, 319.5], [0.0, 390.0, 239.5], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    ("size", "levels"),
    [((640, 480), 4), ((424, 320), 4), ((1280, 1024), 6), ((320, 240), 3), ((641, 480), 1),
     ((100, 50), 1), ((102, 100), 2)],
)
def test_level_count_is_dsos(size: tuple[int, int], levels: int) -> None:
    assert pyramid_level_count(*size) == levels


def test_pyramid_shapes_and_intrinsics() -> None:
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (480, 640)).astype(np.float32)
    pyr = Pyramid(img, K)
    assert pyr.n_levels == 4
    assert [pyr.size(lvl) for lvl in range(4)] == [(640, 480), (320, 240), (160, 120), (80, 60)]
    assert all(i3.flags.c_contiguous and i3.dtype == np.float32 for i3 in pyr.img3)
    K3 = pyr.K[3]
    assert K3[0, 0] == 50.0 and K3[1, 1] == 390.0 / 8
    assert K3[0, 2] == (319.5 + 0.5) / 8 - 0.5 == 39.5  # centre stays the centre
    np.testing.assert_allclose(pyr.cam(2), [100.0, 97.5, 79.5, 59.5])
    # a coarse pixel centre projects to the centre of its block: K_l = S·K_0 in homogeneous
    # pixel coordinates shifted by the DSO half-pixel convention
    K1 = level_intrinsics(K, 1)
    X = np.array([0.3, -0.2, 2.0])
    p0 = K @ X / X[2]
    p1 = K1 @ X / X[2]
    np.testing.assert_allclose((p0[:2] + 0.5) / 2 - 0.5, p1[:2])


def test_downsample_and_gradients_match_twins() -> None:
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 255, (61, 80)).astype(np.float32)
    a = kimage.downsample_mean2x2(img)
    b = kimage_ref.downsample_mean2x2(img)
    assert a.shape == (30, 40)
    np.testing.assert_allclose(a, b, rtol=1e-6)
    np.testing.assert_allclose(a[3, 5], img[6:8, 10:12].mean(), rtol=1e-6)
    i3a, g2a = kimage.level_image(img)
    i3b, g2b = kimage_ref.level_image(img)
    np.testing.assert_allclose(i3a, i3b, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(g2a, g2b, rtol=1e-5, atol=1e-3)
    # central differences as DSO: dx = (I[x+1] − I[x−1])/2, border zero
    assert i3a[10, 20, 1] == pytest.approx(0.5 * (img[10, 21] - img[10, 19]), rel=1e-6)
    assert i3a[10, 20, 2] == pytest.approx(0.5 * (img[11, 20] - img[9, 20]), rel=1e-6)
    assert np.all(i3a[0, :, 1:] == 0) and np.all(i3a[:, -1, 1:] == 0)
    pyr_a = Pyramid(img[:60], K)
    pyr_b = Pyramid(img[:60], K, impl="numpy")
    for x, y in zip(pyr_a.img3, pyr_b.img3):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-3)


def test_bad_input_is_rejected() -> None:
    with pytest.raises(ValueError, match="image"):
        Pyramid(np.zeros((4, 4, 3), np.float32), K)
    with pytest.raises(ValueError, match="n_levels"):
        Pyramid(np.zeros((480, 640), np.float32), K, n_levels=5)
