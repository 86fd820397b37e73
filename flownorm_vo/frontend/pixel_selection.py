"""Pixel selection as DSO does it (``PixelSelector2``): region-adaptive gradient thresholds.

The image is split into 32×32 blocks; each block's threshold is the median gradient
magnitude plus a constant (7), smoothed over the 3×3 neighbouring blocks. Within a
hierarchy of cells of size ``pot``, ``2·pot`` and ``4·pot`` the pixel with the largest
gradient projected on a random direction is kept: first at level 0 against the
threshold, failing that at pyramid level 1 and 2 against a threshold lowered by 0.75
per level. The cell size ``pot`` is re-estimated towards the wanted number of points,
with one re-selection when the count is far off, and the result thinned at random to
the target. Points keep the level they were found at (1, 2 or 4, DSO's ``map_out``).

Differences from DSO: the 16 random directions and the thinning use a seeded numpy
generator instead of a fixed global pattern; the selection gradient is not weighted by
the response derivative (``gammaWeightsPixelSelect``) because images arrive here as
irradiance already.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

BLOCK = 32
_HIST_BINS = 50


@njit(cache=True, nogil=True)
def block_thresholds(
    grad_sq: np.ndarray, quantile: float, add: float
) -> np.ndarray:
    """Squared, 3×3-smoothed per-block gradient thresholds. grad_sq: (H, W) float32."""
    h, w = grad_sq.shape
    bw = (w + BLOCK - 1) // BLOCK
    bh = (h + BLOCK - 1) // BLOCK
    ths = np.zeros((bh, bw), dtype=np.float32)
    hist = np.zeros(_HIST_BINS, dtype=np.int64)
    for by in range(bh):
        for bx in range(bw):
            hist[:] = 0
            count = 0
            for j in range(BLOCK):
                y = by * BLOCK + j
                if y < 1 or y > h - 2:
                    continue
                for i in range(BLOCK):
                    x = bx * BLOCK + i
                    if x < 1 or x > w - 2:
                        continue
                    g = int(np.sqrt(grad_sq[y, x]))
                    if g > _HIST_BINS - 2:
                        g = _HIST_BINS - 2
                    hist[g] += 1
                    count += 1
            # quantile of the magnitude histogram (DSO's computeHistQuantil)
            th = count * quantile + 0.5
            q = _HIST_BINS - 1
            for k in range(_HIST_BINS - 1):
                th -= hist[k]
                if th < 0:
                    q = k
                    break
            ths[by, bx] = q + add
    smoothed = np.zeros_like(ths)
    for by in range(bh):
        for bx in range(bw):
            s = 0.0
            n = 0
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    yy = by + dy
                    xx = bx + dx
                    if 0 <= yy < bh and 0 <= xx < bw:
                        s += ths[yy, xx]
                        n += 1
            m = s / n
            smoothed[by, bx] = m * m
    return smoothed


@njit(cache=True, nogil=True)
def select_hierarchical(
    dx0: np.ndarray,
    dy0: np.ndarray,
    dx1: np.ndarray,
    dy1: np.ndarray,
    dx2: np.ndarray,
    dy2: np.ndarray,
    ths_sq: np.ndarray,
    pot: int,
    th_factor: float,
    level_weight: float,
    directions: np.ndarray,
    random_dir: np.ndarray,
) -> np.ndarray:
    """One selection pass with cell size ``pot``; returns the (H, W) uint8 type map."""
    h, w = dx0.shape
    out = np.zeros((h, w), dtype=np.uint8)
    nrand = random_dir.shape[0]
    rn = 0
    for y4 in range(0, h, 4 * pot):
        for x4 in range(0, w, 4 * pot):
            best_idx4 = -1
            best_val4 = 0.0
            d4 = random_dir[rn % nrand]
            rn += 1
            for y3 in range(0, min(4 * pot, h - y4), 2 * pot):
                for x3 in range(0, min(4 * pot, w - x4), 2 * pot):
                    best_idx3 = -1
                    best_val3 = 0.0
                    d3 = random_dir[rn % nrand]
                    rn += 1
                    for y2 in range(0, min(2 * pot, h - y4 - y3), pot):
                        for x2 in range(0, min(2 * pot, w - x4 - x3), pot):
                            best_idx2 = -1
                            best_val2 = 0.0
                            d2 = random_dir[rn % nrand]
                            rn += 1
                            for y1 in range(min(pot, h - y4 - y3 - y2)):
                                for x1 in range(min(pot, w - x4 - x3 - x2)):
                                    xf = x1 + x2 + x3 + x4
                                    yf = y1 + y2 + y3 + y4
                                    if xf < 4 or xf >= w - 5 or yf < 4 or yf > h - 4:
                                        continue
                                    th0 = ths_sq[yf >> 5, xf >> 5]
                                    th1 = th0 * level_weight
                                    th2 = th1 * level_weight
                                    gx = dx0[yf, xf]
                                    gy = dy0[yf, xf]
                                    if gx * gx + gy * gy > th0 * th_factor:
                                        v = abs(gx * directions[d2, 0] + gy * directions[d2, 1])
                                        if v > best_val2:
                                            best_val2 = v
                                            best_idx2 = yf * w + xf
                                            best_idx3 = -2
                                            best_idx4 = -2
                                    if best_idx3 == -2:
                                        continue
                                    x1l = int(xf * 0.5 + 0.25)
                                    y1l = int(yf * 0.5 + 0.25)
                                    gx = dx1[y1l, x1l]
                                    gy = dy1[y1l, x1l]
                                    if gx * gx + gy * gy > th1 * th_factor:
                                        v = abs(gx * directions[d3, 0] + gy * directions[d3, 1])
                                        if v > best_val3:
                                            best_val3 = v
                                            best_idx3 = yf * w + xf
                                            best_idx4 = -2
                                    if best_idx4 == -2:
                                        continue
                                    x2l = int(xf * 0.25 + 0.125)
                                    y2l = int(yf * 0.25 + 0.125)
                                    gx = dx2[y2l, x2l]
                                    gy = dy2[y2l, x2l]
                                    if gx * gx + gy * gy > th2 * th_factor:
                                        v = abs(gx * directions[d4, 0] + gy * directions[d4, 1])
                                        if v > best_val4:
                                            best_val4 = v
                                            best_idx4 = yf * w + xf
                            if best_idx2 >= 0:
                                out[best_idx2 // w, best_idx2 % w] = 1
                                best_val3 = 1e10
                    if best_idx3 >= 0:
                        out[best_idx3 // w, best_idx3 % w] = 2
                        best_val4 = 1e10
            if best_idx4 >= 0:
                out[best_idx4 // w, best_idx4 % w] = 4
    return out


@dataclass
class PixelSelectorConfig:
    """DSO's pixel-selection settings (``setting_minGradHist*``, ``gradDownweightPerLevel``)."""

    hist_quantile: float = 0.5
    hist_add: float = 7.0
    level_weight: float = 0.75
    start_potential: int = 3


class PixelSelector:
    """Selects about ``density`` well-spread, high-gradient pixels of a frame.

    Keeps the cell size ``pot`` between frames (as DSO does), so consecutive keyframes
    need no re-selection in steady state.
    """

    def __init__(self, config: PixelSelectorConfig | None = None, seed: int = 0) -> None:
        self.config = config or PixelSelectorConfig()
        self.potential = self.config.start_potential
        self._rng = np.random.default_rng(seed)
        angles = np.arange(16) * (np.pi / 16.0)
        self._directions = np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)

    def select(
        self,
        dx: list[np.ndarray],
        dy: list[np.ndarray],
        density: int,
        th_factor: float = 1.0,
        recursions: int = 1,
    ) -> np.ndarray:
        """Type map (H, W) uint8: 0 unselected, 1/2/4 found at pyramid level 0/1/2.

        dx, dy: gradients of pyramid levels 0, 1, 2, each (H_l, W_l) float32.
        """
        if len(dx) < 3 or len(dy) < 3:
            raise ValueError("pixel selection needs the gradients of three pyramid levels")
        g0x = np.ascontiguousarray(dx[0], dtype=np.float32)
        g0y = np.ascontiguousarray(dy[0], dtype=np.float32)
        ths = block_thresholds(
            g0x * g0x + g0y * g0y, self.config.hist_quantile, self.config.hist_add
        )
        levels = [
            (np.ascontiguousarray(a, dtype=np.float32), np.ascontiguousarray(b, dtype=np.float32))
            for a, b in zip(dx[:3], dy[:3])
        ]
        return self._select(levels, ths, density, th_factor, recursions)

    def _select(
        self,
        levels: list[tuple[np.ndarray, np.ndarray]],
        ths: np.ndarray,
        density: int,
        th_factor: float,
        recursions: int,
    ) -> np.ndarray:
        random_dir = self._rng.integers(0, 16, size=4096).astype(np.int64)
        (a0, b0), (a1, b1), (a2, b2) = levels
        out = select_hierarchical(
            a0, b0, a1, b1, a2, b2, ths, int(self.potential), th_factor,
            self.config.level_weight, self._directions, random_dir,
        )
        have = int(np.count_nonzero(out))
        want = float(density)
        quotient = want / max(have, 1)
        k = have * (self.potential + 1) ** 2
        ideal = max(1, int(np.sqrt(k / want) - 1)) if want > 0 else self.potential
        if recursions > 0 and quotient > 1.25 and self.potential > 1:
            self.potential = min(ideal, self.potential - 1)
            return self._select(levels, ths, density, th_factor, recursions - 1)
        if recursions > 0 and quotient < 0.25:
            self.potential = max(ideal, self.potential + 1)
            return self._select(levels, ths, density, th_factor, recursions - 1)
        if quotient < 0.95:
            ys, xs = np.nonzero(out)
            drop = self._rng.random(ys.shape[0]) > quotient
            out[ys[drop], xs[drop]] = 0
        self.potential = ideal
        return out
