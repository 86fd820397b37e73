"""Motion prior for a flow source: the flow the predicted pose and the map's depths imply.

At large frame skips the keyframe→frame displacement exceeds what DIS's coarse-to-fine
search reaches (≈ 30–40 px on its 320×240 grid) and it fails completely, although the
tracker's constant-motion prediction is only a few degrees off. The prior is the flow of
that prediction, ``π(T_pred · π⁻¹(p, d(p))) − p``, with a dense inverse-depth map ``d``
interpolated from the keyframe's points on a coarse cell grid; the flow source then only
has to find the correction (docs/flow.md, "Motion prior").

Convention: points in level-0 pixels of the (W0, H0) image (DSO pixel centres), the prior
on any flow grid (Wf, Hf) with the conversion of :mod:`flownorm_vo.flow.base`;
``T_target_host`` maps host-camera to target-camera coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

__all__ = ["MotionPrior", "cell_idepth", "prior_flow"]


@njit(cache=True, nogil=True)
def _fill_cells(s: np.ndarray, n: np.ndarray, out: np.ndarray) -> None:
    """Mean inverse depth per cell; empty cells take the mean of filled 8-neighbours,
    pass after pass, until all are filled (s, n: sums and counts, (Hc, Wc))."""
    hc, wc = s.shape
    filled = np.zeros((hc, wc), np.bool_)
    for y in range(hc):
        for x in range(wc):
            if n[y, x] > 0:
                out[y, x] = s[y, x] / n[y, x]
                filled[y, x] = True
    todo = hc * wc - int(filled.sum())
    while todo > 0:
        new = filled.copy()
        for y in range(hc):
            for x in range(wc):
                if filled[y, x]:
                    continue
                acc = 0.0
                cnt = 0
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        yy = y + dy
                        xx = x + dx
                        if 0 <= yy < hc and 0 <= xx < wc and filled[yy, xx]:
                            acc += out[yy, xx]
                            cnt += 1
                if cnt > 0:
                    out[y, x] = acc / cnt
                    new[y, x] = True
                    todo -= 1
        filled = new


@njit(cache=True, nogil=True)
def _splat_cells(uc: np.ndarray, vc: np.ndarray, idepth: np.ndarray, hc: int, wc: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    s = np.zeros((hc, wc))
    n = np.zeros((hc, wc))
    for i in range(uc.shape[0]):
        x = int(np.floor(uc[i]))
        y = int(np.floor(vc[i]))
        d = idepth[i]
        if 0 <= x < wc and 0 <= y < hc and np.isfinite(d) and d > 0.0:
            s[y, x] += d
            n[y, x] += 1.0
    return s, n


def cell_idepth(u: np.ndarray, v: np.ndarray, idepth: np.ndarray, size: tuple[int, int],
                cells: tuple[int, int]) -> np.ndarray:
    """(Hc, Wc) float64 mean inverse depth per cell of a ``cells = (Wc, Hc)`` grid over the
    ``size = (W0, H0)`` image, holes filled from neighbours; numba kernel.

    Points (N,) in level-0 pixels; those with non-finite or non-positive inverse depth are
    ignored. Raises ValueError when no point is usable (there is no depth to interpolate).
    """
    w0, h0 = size
    wc, hc = cells
    u = np.asarray(u, np.float64).ravel()
    v = np.asarray(v, np.float64).ravel()
    d = np.ascontiguousarray(idepth, np.float64).ravel()
    uc = np.ascontiguousarray((u + 0.5) * (wc / w0))
    vc = np.ascontiguousarray((v + 0.5) * (hc / h0))
    s, n = _splat_cells(uc, vc, d, hc, wc)
    if not n.any():
        raise ValueError("motion prior needs at least one point with a positive inverse depth")
    out = np.zeros((hc, wc))
    _fill_cells(s, n, out)
    return out


@njit(cache=True, nogil=True)
def _project_grid(idepth: np.ndarray, T: np.ndarray, K: np.ndarray, su: float, sv: float,
                  out: np.ndarray) -> None:
    """Flow (Hf, Wf, 2) on the flow grid of every grid pixel with inverse depth ``idepth``.

    su = W0/Wf, sv = H0/Hf (grid → level-0 scale). Points behind the target camera get the
    flow of the rotation alone (idepth → 0), so the field stays finite.
    """
    hf, wf = idepth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for y in range(hf):
        v0 = (y + 0.5) * sv - 0.5
        for x in range(wf):
            u0 = (x + 0.5) * su - 0.5
            bx = (u0 - cx) / fx
            by = (v0 - cy) / fy
            d = idepth[y, x]
            # T·(b/d, 1/d) scaled by d: R·b + t·d (homogeneous, so the scale does not matter)
            X = T[0, 0] * bx + T[0, 1] * by + T[0, 2] + T[0, 3] * d
            Y = T[1, 0] * bx + T[1, 1] * by + T[1, 2] + T[1, 3] * d
            Z = T[2, 0] * bx + T[2, 1] * by + T[2, 2] + T[2, 3] * d
            if not Z > 1e-6:
                X = T[0, 0] * bx + T[0, 1] * by + T[0, 2]
                Y = T[1, 0] * bx + T[1, 1] * by + T[1, 2]
                Z = T[2, 0] * bx + T[2, 1] * by + T[2, 2]
                if not Z > 1e-6:
                    out[y, x, 0] = 0.0
                    out[y, x, 1] = 0.0
                    continue
            ut = fx * X / Z + cx
            vt = fy * Y / Z + cy
            out[y, x, 0] = ((ut + 0.5) / su - 0.5) - x
            out[y, x, 1] = ((vt + 0.5) / sv - 0.5) - y


def _grid_idepth(cell_map: np.ndarray, width: int, height: int) -> np.ndarray:
    return np.ascontiguousarray(
        cv2.resize(cell_map.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR),
        dtype=np.float64)


def prior_flow(cell_map: np.ndarray, T_target_host: np.ndarray, K: np.ndarray,
               size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """(Hf, Wf, 2) float32 flow on a ``grid = (Wf, Hf)`` of the (W0, H0) image implied by
    ``T_target_host`` and the cell inverse-depth map (bilinearly upsampled); numba kernel."""
    wf, hf = grid
    d = _grid_idepth(cell_map, wf, hf)
    out = np.empty((hf, wf, 2))
    _project_grid(d, np.ascontiguousarray(T_target_host, np.float64),
                  np.ascontiguousarray(K, np.float64), size[0] / wf, size[1] / hf, out)
    return out.astype(np.float32)


@dataclass
class MotionPrior:
    """What a flow source needs to build the prior on its own grid (built lazily, in the
    flow worker's thread, so the tracker does not pay for it).

    u, v, idepth: (N,) the host keyframe's points (level-0 pixels, inverse depth);
    T_target_host: (4,4) the predicted pose; K: (3,3) level-0 intrinsics; size: (W0, H0);
    cell_px: cell size of the inverse-depth grid in level-0 pixels (DSO's points are
    sparse: 16 px cells hold a few points each at 2000 points over 640×480).
    """

    u: np.ndarray
    v: np.ndarray
    idepth: np.ndarray
    T_target_host: np.ndarray
    K: np.ndarray
    size: tuple[int, int]
    cell_px: int = 16

    @classmethod
    def from_points(cls, points: np.ndarray, T_target_host: np.ndarray, K: np.ndarray,
                    size: tuple[int, int], cell_px: int) -> MotionPrior | None:
        """The prior of a tracker's (N, ≥3) ``[u, v, idepth, ...]`` points; None without
        points."""
        if len(points) == 0:
            return None
        return cls(points[:, 0].copy(), points[:, 1].copy(), points[:, 2].copy(),
                   np.array(T_target_host, dtype=np.float64), K, size, cell_px)

    def on_grid(self, width: int, height: int) -> np.ndarray:
        """The prior flow (height, width, 2) float32 in pixels of a (width, height) grid."""
        w0, h0 = self.size
        cells = (max(1, round(w0 / self.cell_px)), max(1, round(h0 / self.cell_px)))
        cmap = cell_idepth(self.u, self.v, self.idepth, self.size, cells)
        return prior_flow(cmap, self.T_target_host, self.K, self.size, (width, height))
