"""DSO-style pixel selection: density control, spread, and the block thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from flownorm_vo.frontend.pixel_selection import PixelSelector, block_thresholds


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for scale in (4, 16, 64):
        noise = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC) * 80.0
    return img


def _pyramid_gradients(img: np.ndarray, levels: int = 3) -> tuple[list, list]:
    dxs, dys = [], []
    cur = img
    for _ in range(levels):
        dx = np.zeros_like(cur)
        dy = np.zeros_like(cur)
        dx[:, 1:-1] = 0.5 * (cur[:, 2:] - cur[:, :-2])
        dy[1:-1, :] = 0.5 * (cur[2:, :] - cur[:-2, :])
        dxs.append(dx)
        dys.append(dy)
        h, w = cur.shape
        cur = cur.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3)).astype(np.float32)
    return dxs, dys


def _thresholds_numpy(grad_sq: np.ndarray, quantile: float, add: float) -> np.ndarray:
    h, w = grad_sq.shape
    bh, bw = -(-h // 32), -(-w // 32)
    ths = np.zeros((bh, bw))
    mag = np.minimum(np.sqrt(grad_sq).astype(int), 48)
    inner = np.zeros_like(grad_sq, dtype=bool)
    inner[1:-1, 1:-1] = True
    for by in range(bh):
        for bx in range(bw):
            sl = (slice(by * 32, by * 32 + 32), slice(bx * 32, bx * 32 + 32))
            vals = mag[sl][inner[sl]]
            hist = np.bincount(vals, minlength=50)
            th = vals.size * quantile + 0.5
            cums = th - np.cumsum(hist)
            ths[by, bx] = int(np.argmax(cums < 0)) + add
    padded = np.pad(ths, 1, constant_values=np.nan)
    out = np.zeros_like(ths)
    for by in range(bh):
        for bx in range(bw):
            out[by, bx] = np.nanmean(padded[by : by + 3, bx : bx + 3]) ** 2
    return out


def test_block_thresholds_match_numpy() -> None:
    img = _texture(120, 160, 1)
    dxs, dys = _pyramid_gradients(img)
    g = (dxs[0] ** 2 + dys[0] ** 2).astype(np.float32)
    np.testing.assert_allclose(block_thresholds(g, 0.5, 7.0), _thresholds_numpy(g, 0.5, 7.0),
                               rtol=1e-5)


@pytest.mark.parametrize("density", [800, 2000])
def test_density_is_reached_and_points_spread(density: int) -> None:
    img = _texture(480, 640, 2)
    dxs, dys = _pyramid_gradients(img)
    sel = PixelSelector(seed=0)
    counts = []
    for _ in range(3):  # the cell size adapts over frames as in DSO
        mask = sel.select(dxs, dys, density)
        counts.append(int(np.count_nonzero(mask)))
    assert 0.6 * density <= counts[-1] <= 1.05 * density
    ys, xs = np.nonzero(mask)
    # spread: every 80×80 cell of the (fully textured) image holds a point
    cells = {(y // 80, x // 80) for y, x in zip(ys, xs)}
    assert len(cells) == 6 * 8
    assert set(np.unique(mask)) <= {0, 1, 2, 4}
    # nothing is selected in the 4-pixel border
    assert not mask[:4].any() and not mask[:, :4].any() and not mask[:, -5:].any()


def test_flat_image_selects_nothing_at_level_zero() -> None:
    img = np.full((240, 320), 100.0, np.float32)
    dxs, dys = _pyramid_gradients(img)
    mask = PixelSelector(seed=0).select(dxs, dys, 1000)
    assert np.count_nonzero(mask) == 0


def test_selected_pixels_have_high_gradient() -> None:
    img = _texture(240, 320, 3)
    img[:, :160] = 90.0  # left half flat
    dxs, dys = _pyramid_gradients(img)
    mask = PixelSelector(seed=0).select(dxs, dys, 1500)
    _, xs = np.nonzero(mask == 1)
    assert xs.size > 0 and np.all(xs >= 158)
