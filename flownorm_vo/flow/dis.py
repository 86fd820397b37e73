"""OpenCV DIS optical flow (Kroeger et al. 2016) as a flow source with a measured σ.

A classical, weight-free flow source: the baseline against the learned network and the
default when no weights are available. Images are converted to 8 bit and resized to a
working resolution; the returned field lives on that grid.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable

import cv2
import numpy as np

from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.prior import MotionPrior

__all__ = ["DIS_PRESETS", "MEASURED_SIGMA", "DisFlowSource", "search_starts", "to_uint8",
           "warp_error"]

DIS_PRESETS: dict[str, int] = {
    "ultrafast": cv2.DISOpticalFlow_PRESET_ULTRAFAST,
    "fast": cv2.DISOpticalFlow_PRESET_FAST,
    "medium": cv2.DISOpticalFlow_PRESET_MEDIUM,
}

# σ = RMS end-point error (flownorm.md §3) in pixels of the working grid, keyed by
# (preset, working width, working height). Measured 2026-12-14 by
#   python scripts/measure_flow_sigma.py --pairs 200 --seed 1000 --out out/flow_sigma.json
# on 200 held-out rendered pairs (seeds 1000+, random room scenes of flownorm_vo.synth,
# 640×480, fx = 480, relative motion ≤ 8° and ≤ 0.3 m, sensor noise σ = 2 grey levels;
# opencv 5.1.0). σ is dominated by the large-displacement tail (> 20 px); with motion
# ≤ 4° / 0.15 m it is 1.5 px (medium, 320×240). Table and split: docs/flow.md.
MEASURED_SIGMA: dict[tuple[str, int, int], float] = {
    ("ultrafast", 320, 240): 11.95,
    ("fast", 320, 240): 10.82,
    ("medium", 320, 240): 9.39,
    ("ultrafast", 160, 120): 6.86,
    ("fast", 160, 120): 6.23,
    ("medium", 160, 120): 5.19,
}


def to_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W) float irradiance on 0..255 → uint8, rounded and clipped; NaN → 0."""
    img = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


class DisFlowSource:
    """Host → target flow by OpenCV's Dense Inverse Search.

    preset: "ultrafast" | "fast" | "medium" (OpenCV presets).
    working_size: (W, H) the images are resized to before DIS (area averaging); None
        keeps the input size. The field is returned on this grid.
    sigma: σ in working-grid pixels; None takes the measured value for (preset,
        working_size) from :data:`MEASURED_SIGMA` (a ValueError if there is none).
    shift_search: also start DIS from the global image shift (see :meth:`predict`);
        min_response: the phase-correlation peak it needs (0..1) to be tried;
        zero_fallback: with a prior, when both starts stay poor, also try DIS from zero;
        search_above: only search when the first flow's warp error (:func:`warp_error`)
        exceeds this (grey levels; on 56 demo-sequence pairs converged flows left 1.2–4.4,
        failed ones 12.9–28, the ground truth ≤ 5.9).
    """

    def __init__(
        self,
        preset: str = "medium",
        working_size: tuple[int, int] | None = (320, 240),
        sigma: float | None = None,
        name: str = "dis",
        shift_search: bool = False,
        min_response: float = 0.05,
        search_above: float = 6.0,
        zero_fallback: bool = True,
    ) -> None:
        if preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; choose from {sorted(DIS_PRESETS)}")
        if working_size is not None and (working_size[0] < 8 or working_size[1] < 8):
            raise ValueError(f"working_size must be at least 8x8, got {working_size}")
        if sigma is None:
            if working_size is None:
                raise ValueError("sigma must be given when working_size is None (native size)")
            key = (preset, int(working_size[0]), int(working_size[1]))
            if key not in MEASURED_SIGMA:
                raise ValueError(
                    f"no measured sigma for DIS {key}; pass sigma= or measure it with "
                    "scripts/measure_flow_sigma.py"
                )
            sigma = MEASURED_SIGMA[key]
        if not sigma > 0.0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        self.name = name
        self.preset = preset
        self.working_size = None if working_size is None else (int(working_size[0]),
                                                               int(working_size[1]))
        self.sigma = float(sigma)
        self._dis = cv2.DISOpticalFlow.create(DIS_PRESETS[preset])
        self._lock = threading.Lock()  # one cv2 DIS object is not safe to share across threads
        self.shift_search = bool(shift_search)
        self.min_response = float(min_response)
        self.search_above = float(search_above)
        self.zero_fallback = bool(zero_fallback)
        self._hann: np.ndarray | None = None

    def _prepare(self, image: np.ndarray) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim != 2:
            raise ValueError(f"DIS expects a grey (H, W) image, got {img.shape}")
        if self.working_size is not None and (img.shape[1], img.shape[0]) != self.working_size:
            img = cv2.resize(
                np.asarray(img, dtype=np.float32), self.working_size, interpolation=cv2.INTER_AREA
            )
        return to_uint8(img)

    def predict(self, host_image: np.ndarray, target_image: np.ndarray,
                prior: MotionPrior | None = None, shift_search: bool | None = None
                ) -> FlowField:
        """Flow host → target on the working grid (Hw, Ww, 2) float32, σ in those pixels.

        With a ``prior`` (the flow a predicted pose implies, :mod:`flownorm_vo.flow.prior`)
        the target is first warped back by the prior flow P, DIS finds the residual flow r
        between host and warped target, and the result is the composition
        ``F(p) = r(p) + P(p + r(p))`` (the warped target at q is the target at q + P(q)).
        DIS then only searches the prediction's error, not the whole displacement.

        With ``shift_search``, when the first flow's warp error exceeds ``search_above``,
        a second start is tried (and, when that is still poor and there is a prior, DIS
        from zero — the prediction itself may be what is wrong): the start moved by
        the global image shift that phase correlation finds between the host and the
        target warped by it (large rotations move the whole image; DIS does not follow
        displacements beyond ~40 working-grid pixels). The flow with the lower median
        photometric warp error is returned. ``shift_search`` False turns that off for this
        call (None: the source's setting).
        """
        if np.shape(host_image) != np.shape(target_image):
            raise ValueError(
                f"host and target images differ in size: {np.shape(host_image)} vs "
                f"{np.shape(target_image)}"
            )
        a = self._prepare(host_image)
        b = self._prepare(target_image)
        h, w = a.shape
        start = None if prior is None else prior.on_grid(w, h)
        flow = self._flow_from(a, b, start)
        if not (self.shift_search if shift_search is None else shift_search):
            return FlowField(flow=np.asarray(flow, dtype=np.float32), sigma=self.sigma,
                             source=f"{self.name}-{self.preset}")
        flow = search_starts(a, b, start, lambda st: self._flow_from(a, b, st), flow,
                             self.search_above, self.min_response, self.zero_fallback,
                             self._window(w, h))
        return FlowField(flow=np.asarray(flow, dtype=np.float32), sigma=self.sigma,
                         source=f"{self.name}-{self.preset}")

    def _window(self, w: int, h: int) -> np.ndarray:
        if self._hann is None or self._hann.shape != (h, w):
            self._hann = cv2.createHanningWindow((w, h), cv2.CV_32F)
        return self._hann

    def _flow_from(self, a: np.ndarray, b: np.ndarray, start: np.ndarray | None) -> np.ndarray:
        """DIS from zero (``start`` None) or DIS of the residual after ``start``, composed."""
        if start is None:
            with self._lock:
                return self._dis.calc(a, b, None)
        with self._lock:
            r = self._dis.calc(a, _warp(b, start), None)
        return r + _warp(start, r)


def search_starts(a: np.ndarray, b: np.ndarray, start: np.ndarray | None,
                  flow_from: Callable[[np.ndarray | None], np.ndarray], flow: np.ndarray,
                  search_above: float, min_response: float, zero_fallback: bool,
                  window: np.ndarray) -> np.ndarray:
    """The shift search and restart from zero of a flow source that refines a start flow.

    a, b: host and target (Hw, Ww) uint8 on the flow grid; ``start``: the start flow
    (the prior, (Hw, Ww, 2) float32 grid px) or None (zero); ``flow_from(start)``: the
    source's flow from a start (None: from zero); ``flow``: its flow from ``start``,
    already computed. When its :func:`warp_error` exceeds ``search_above``, the start
    moved by the global shift phase correlation finds between a and b warped by it is
    tried (peak response ≥ ``min_response``, shift ≥ 1 px), and, when that is still poor
    and there was a start (``zero_fallback``), the flow from zero: the prediction itself
    may be what is wrong. Returns the flow with the lowest warp error. Used by DIS and
    the network (docs/flow.md, "Motion prior").
    """
    err = warp_error(a, b, flow)
    if err > search_above:
        h, w = a.shape
        base = np.zeros((h, w, 2), np.float32) if start is None else start
        (dx, dy), response = cv2.phaseCorrelate(
            a.astype(np.float32), _warp(b, base).astype(np.float32), window)
        if response >= min_response and math.hypot(dx, dy) >= 1.0:
            other = flow_from(base + np.array([dx, dy], np.float32))
            other_err = warp_error(a, b, other)
            if other_err < err:
                flow, err = other, other_err
    if err > search_above and start is not None and zero_fallback:
        other = flow_from(None)
        if warp_error(a, b, other) < err:
            flow = other
    return flow


@functools.lru_cache(maxsize=4)
def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinate maps (x, y) of an (h, w) grid, float32 (cached: read-only use)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xs.flags.writeable = False
    ys.flags.writeable = False
    return xs, ys


def _warp(image: np.ndarray, flow: np.ndarray, border: int = cv2.BORDER_REPLICATE,
          value: float = 0.0) -> np.ndarray:
    """``image`` sampled at p + flow(p) (bilinear): the target seen in the host's pixels."""
    xs, ys = _grid(flow.shape[0], flow.shape[1])
    return cv2.remap(image, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR,
                     borderMode=border, borderValue=value)


def warp_error(host: np.ndarray, target: np.ndarray, flow: np.ndarray, step: int = 2,
               textured: float = 0.7) -> float:
    """Median |host(p) − target(p + F(p))| over the textured host pixels that F keeps inside
    the target, on every ``step``-th row and column.

    Only pixels whose host gradient is above the ``textured`` quantile count: on flat
    regions any flow has a small error, so the median over all pixels cannot tell a right
    flow from a wrong one. inf when fewer than 20 % of those stay inside (such a flow
    explains nothing).
    """
    sub = np.ascontiguousarray(flow[::step, ::step])
    xs, ys = _grid(flow.shape[0], flow.shape[1])
    warped = cv2.remap(target.astype(np.float32), xs[::step, ::step] + sub[..., 0],
                       ys[::step, ::step] + sub[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    h = host.astype(np.float32)
    gx = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=3)[::step, ::step]
    gy = cv2.Sobel(h, cv2.CV_32F, 0, 1, ksize=3)[::step, ::step]
    g2 = gx * gx + gy * gy
    mask = g2 >= np.quantile(g2, textured)
    inside = mask & (warped >= 0.0)
    if inside.sum() < 0.2 * mask.sum():
        return math.inf
    return float(np.median(np.abs(warped[inside] - h[::step, ::step][inside])))
