"""Flow fields, their unit conventions, and the flow-source interface.

A flow field is stored at its own (native) resolution, its vectors in pixels of that
grid, from the host (key)frame to the target frame. The tracker asks for flow positions
``p° = p + F(p)`` and the uncertainty σ in the pixels of whichever pyramid level it is
optimising; this module owns that conversion so that it is written exactly once.

Convention (DSO pixel centres, see docs/dev/contracts.md): a level-``l`` coordinate
``u_l`` is the level-0 coordinate ``u_0 = (u_l + 0.5)·2^l − 0.5``; a flow-grid coordinate
is ``u_f = (u_0 + 0.5)·Wf/W0 − 0.5`` (likewise v with H). Flow vectors scale by
``(W0/Wf)/2^l`` in u and ``(H0/Hf)/2^l`` in v.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from numba import njit

__all__ = [
    "FlowField",
    "FlowSource",
    "resize_flow",
    "sample_flow_bilinear",
]


@njit(cache=True, nogil=True)
def _sample_flow_bilinear_kernel(
    flow: np.ndarray, uf: np.ndarray, vf: np.ndarray, out: np.ndarray
) -> None:
    """Bilinear samples of ``flow`` (Hf,Wf,2) float32 at (uf, vf) (N,) float64 into out (N,2).

    Coordinates are clamped to the grid ``[0, Wf−1] × [0, Hf−1]`` (border extension);
    non-finite coordinates give NaN.
    """
    hf = flow.shape[0]
    wf = flow.shape[1]
    for i in range(uf.shape[0]):
        u = uf[i]
        v = vf[i]
        if not (np.isfinite(u) and np.isfinite(v)):
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            continue
        u = min(max(u, 0.0), wf - 1.0)
        v = min(max(v, 0.0), hf - 1.0)
        iu = min(int(np.floor(u)), wf - 2) if wf > 1 else 0
        iv = min(int(np.floor(v)), hf - 2) if hf > 1 else 0
        au = u - iu
        av = v - iv
        iu1 = iu + 1 if wf > 1 else iu
        iv1 = iv + 1 if hf > 1 else iv
        for c in range(2):
            f00 = flow[iv, iu, c]
            f01 = flow[iv, iu1, c]
            f10 = flow[iv1, iu, c]
            f11 = flow[iv1, iu1, c]
            out[i, c] = (1.0 - av) * ((1.0 - au) * f00 + au * f01) + av * (
                (1.0 - au) * f10 + au * f11
            )


def sample_flow_bilinear(flow: np.ndarray, uf: np.ndarray, vf: np.ndarray) -> np.ndarray:
    """Bilinear samples of a flow grid; numba kernel.

    flow: (Hf, Wf, 2) float32; uf, vf: (N,) flow-grid coordinates (any float dtype).
    Returns (N, 2) float64 flow vectors in flow-grid pixels. Border-clamped.
    """
    flow_c = np.ascontiguousarray(flow, dtype=np.float32)
    u = np.ascontiguousarray(uf, dtype=np.float64).ravel()
    v = np.ascontiguousarray(vf, dtype=np.float64).ravel()
    out = np.empty((u.shape[0], 2), dtype=np.float64)
    _sample_flow_bilinear_kernel(flow_c, u, v, out)
    return out


def resize_flow(flow: np.ndarray, new_w: int, new_h: int) -> np.ndarray:
    """Resample a flow field to (new_h, new_w) and rescale its vectors to the new grid.

    flow: (H, W, 2) float32, vectors in pixels of the (H, W) grid. Returns
    (new_h, new_w, 2) float32 with u scaled by new_w/W and v by new_h/H. Resampling uses
    the pixel-centre convention of this module (OpenCV's); area averaging when shrinking.
    """
    flow = np.asarray(flow, dtype=np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2), got {flow.shape}")
    h, w = flow.shape[:2]
    if new_w <= 0 or new_h <= 0:
        raise ValueError(f"new size must be positive, got {new_w}x{new_h}")
    if (new_w, new_h) == (w, h):
        return flow.copy()
    shrink = new_w < w and new_h < h
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    out = cv2.resize(flow, (int(new_w), int(new_h)), interpolation=interp)
    out = np.ascontiguousarray(out, dtype=np.float32).reshape(new_h, new_w, 2)
    out[..., 0] *= np.float32(new_w / w)
    out[..., 1] *= np.float32(new_h / h)
    return out


@dataclass
class FlowField:
    """A dense flow map from the host (keyframe) image to the target image.

    flow: (Hf, Wf, 2) float32, vectors (du, dv) in pixels of this grid.
    sigma: flow uncertainty (RMS end-point error, flownorm.md §3) in pixels of this grid.
    source: name of the flow source that produced it.
    valid: optional (Hf, Wf) bool; False where the vector is a fill-in (e.g. occluded
        ground truth), None when every vector is a prediction.
    Convention: host → target, ``p° = p + F(p)``.
    """

    flow: np.ndarray
    sigma: float
    source: str
    valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.flow = np.ascontiguousarray(self.flow, dtype=np.float32)
        if self.flow.ndim != 3 or self.flow.shape[2] != 2 or min(self.flow.shape[:2]) < 1:
            raise ValueError(f"FlowField.flow must be (Hf, Wf, 2), got {self.flow.shape}")
        if not (np.isfinite(self.sigma) and self.sigma > 0.0):
            raise ValueError(f"FlowField.sigma must be a positive finite length, got {self.sigma}")
        self.sigma = float(self.sigma)
        if self.valid is not None:
            self.valid = np.asarray(self.valid, dtype=bool)
            if self.valid.shape != self.flow.shape[:2]:
                raise ValueError(
                    f"FlowField.valid must be {self.flow.shape[:2]}, got {self.valid.shape}"
                )

    @property
    def width(self) -> int:
        """Flow-grid width Wf."""
        return int(self.flow.shape[1])

    @property
    def height(self) -> int:
        """Flow-grid height Hf."""
        return int(self.flow.shape[0])

    def _scales(self, level: int, image_size: tuple[int, int]) -> tuple[float, float]:
        w0, h0 = image_size
        if level < 0:
            raise ValueError(f"pyramid level must be >= 0, got {level}")
        if w0 <= 0 or h0 <= 0:
            raise ValueError(f"image_size must be positive (W0, H0), got {image_size}")
        p = float(2**level)
        return (w0 / self.width) / p, (h0 / self.height) / p

    def positions_at_level(
        self,
        u: np.ndarray,
        v: np.ndarray,
        level: int,
        image_size: tuple[int, int],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Flow positions p° = p + F(p) of host pixels, in pyramid-level pixels.

        u, v: (N,) host coordinates in level-``level`` pixels of an image whose level-0
        size is ``image_size = (W0, H0)``. Returns (u°, v°), (N,) float64, same level.
        Convention: DSO pixel centres (module docstring); F bilinearly sampled,
        border-clamped. Where the field marks the nearest flow pixel invalid (``valid``:
        occluded or unknown), the position is NaN: there is no flow to compare with, and
        FlowNorm leaves such residuals alone (s = 1) instead of trusting a filled-in vector.
        """
        w0, h0 = image_size
        su, sv = self._scales(level, image_size)
        p = float(2**level)
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        shape = u.shape
        u0 = (u.ravel() + 0.5) * p - 0.5
        v0 = (v.ravel() + 0.5) * p - 0.5
        uf = (u0 + 0.5) * (self.width / w0) - 0.5
        vf = (v0 + 0.5) * (self.height / h0) - 0.5
        vec = sample_flow_bilinear(self.flow, uf, vf)
        if self.valid is not None:
            iu = np.clip(np.rint(uf), 0, self.width - 1).astype(np.int64)
            iv = np.clip(np.rint(vf), 0, self.height - 1).astype(np.int64)
            vec[~self.valid[iv, iu]] = np.nan
        return (u + (vec[:, 0] * su).reshape(shape), v + (vec[:, 1] * sv).reshape(shape))

    def sigma_at_level(self, level: int, image_size: tuple[int, int]) -> float:
        """σ in pixels of pyramid level ``level`` of an image of level-0 size (W0, H0).

        With different u and v scales (aspect change) the RMS of an isotropic error is
        scaled by sqrt((su² + sv²)/2).
        """
        su, sv = self._scales(level, image_size)
        return float(self.sigma * np.sqrt(0.5 * (su * su + sv * sv)))

    def resized(self, new_w: int, new_h: int) -> FlowField:
        """This field resampled to (new_h, new_w); σ and vectors rescaled to that grid."""
        su, sv = new_w / self.width, new_h / self.height
        valid = None
        if self.valid is not None:
            valid = (
                cv2.resize(
                    self.valid.astype(np.uint8), (new_w, new_h), interpolation=cv2.INTER_NEAREST
                )
                > 0
            )
        return FlowField(
            flow=resize_flow(self.flow, new_w, new_h),
            sigma=self.sigma * float(np.sqrt(0.5 * (su * su + sv * sv))),
            source=self.source,
            valid=valid,
        )


@runtime_checkable
class FlowSource(Protocol):
    """Anything that predicts host → target flow.

    Images are float32 irradiance (H, W) on the 0..255 scale (docs/dev/contracts.md);
    the returned field may be at any resolution (it carries its own grid).
    """

    name: str
    sigma: float

    def predict(self, host_image: np.ndarray, target_image: np.ndarray) -> FlowField:
        """Flow from ``host_image`` to ``target_image``."""
        ...
