"""Colour coding of optical flow and of per-point scalars (numpy only, no rerun).

Used by the rerun viewer sink and by the CLI (``flow --png``). The flow colour code is
the Middlebury one (Baker et al., "A Database and Evaluation Methodology for Optical
Flow", IJCV 2011): hue is the direction of the vector, saturation its length relative
to the largest vector shown, so zero flow is white. Written here from the published
description of the 55-entry colour wheel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Segment lengths of the Middlebury wheel: red→yellow, yellow→green, green→cyan,
# cyan→blue, blue→magenta, magenta→red.
_WHEEL_SEGMENTS = (15, 6, 4, 11, 13, 6)


def color_wheel() -> np.ndarray:
    """The (55, 3) float64 Middlebury colour wheel, RGB in [0, 1]."""
    ry, yg, gc, cb, bm, mr = _WHEEL_SEGMENTS
    parts = []
    up = [np.floor(255.0 * np.arange(n) / n) / 255.0 for n in _WHEEL_SEGMENTS]
    one = [np.ones(n) for n in _WHEEL_SEGMENTS]
    zero = [np.zeros(n) for n in _WHEEL_SEGMENTS]
    parts.append(np.stack([one[0], up[0], zero[0]], axis=1))  # R → Y
    parts.append(np.stack([1.0 - up[1], one[1], zero[1]], axis=1))  # Y → G
    parts.append(np.stack([zero[2], one[2], up[2]], axis=1))  # G → C
    parts.append(np.stack([zero[3], 1.0 - up[3], one[3]], axis=1))  # C → B
    parts.append(np.stack([up[4], zero[4], one[4]], axis=1))  # B → M
    parts.append(np.stack([one[5], zero[5], 1.0 - up[5]], axis=1))  # M → R
    wheel = np.concatenate(parts, axis=0)
    assert wheel.shape == (ry + yg + gc + cb + bm + mr, 3)
    return wheel


_WHEEL = color_wheel()
# Hue lookup table: the wheel linearly interpolated at 1/64 of an entry, so that the
# four axis directions (fk = 0, 13.5, 27, 40.5, 54) fall exactly on table entries.
_LUT_STEPS = 64
_HUE_LUT = np.empty(((_WHEEL.shape[0] - 1) * _LUT_STEPS + 1, 3), dtype=np.float32)
_fk = np.arange(_HUE_LUT.shape[0]) / _LUT_STEPS
_k0 = np.floor(_fk).astype(np.intp)
_frac = (_fk - _k0)[:, None]
_HUE_LUT[:] = (1.0 - _frac) * _WHEEL[_k0] + _frac * _WHEEL[(_k0 + 1) % _WHEEL.shape[0]]
del _fk, _k0, _frac


def flow_to_color(flow: np.ndarray, max_flow: float | None = None) -> np.ndarray:
    """Middlebury colour image of a flow field.

    flow: (H, W, 2) float, vectors (du, dv) in pixels. max_flow: the length drawn fully
    saturated; None uses the largest finite vector (so every image uses the whole
    wheel). Vectors longer than max_flow are drawn darkened (×0.75); non-finite vectors
    are black. Returns (H, W, 3) uint8 RGB. Hue is looked up in a table 64 steps finer
    than the 55-entry wheel (≈6 ms for 640×480).

    Convention: image axes, u to the right and v down. Zero flow is white; flow to the
    right is red, downward yellow-orange, to the left cyan-blue, upward blue-violet.
    """
    f = np.asarray(flow, dtype=np.float32)
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow_to_color: flow must be (H, W, 2), got {f.shape}")
    u, v = f[..., 0], f[..., 1]
    finite = np.isfinite(u) & np.isfinite(v)
    if not finite.all():
        u = np.where(finite, u, np.float32(0.0))
        v = np.where(finite, v, np.float32(0.0))
    mag = np.hypot(u, v)
    if max_flow is None:
        max_flow = float(mag.max()) if mag.size else 0.0
    if not (np.isfinite(max_flow) and max_flow > 0.0):
        max_flow = 1.0
    rad = mag * np.float32(1.0 / max_flow)
    # angle/π in [-1, 1] → table index; atan2(−v, −u) puts rightward flow at the red end
    angle = np.arctan2(-v, -u)
    scale = np.float32((_HUE_LUT.shape[0] - 1) / (2.0 * np.pi))
    idx = np.rint((angle + np.float32(np.pi)) * scale).astype(np.intp)
    col = np.take(_HUE_LUT, idx, axis=0)  # faster than fancy indexing
    sat = np.minimum(rad, np.float32(1.0))[..., None]
    col = np.float32(1.0) - sat * (np.float32(1.0) - col)
    over = rad > 1.0
    if over.any():
        col[over] *= np.float32(0.75)
    out = (np.float32(255.0) * col).astype(np.uint8)
    out[~finite] = 0
    return out


def write_flow_png(path: str | Path, flow: np.ndarray, max_flow: float | None = None) -> None:
    """Write :func:`flow_to_color` of ``flow`` (H, W, 2) as an RGB PNG file."""
    import cv2

    rgb = flow_to_color(flow, max_flow)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"{path}: could not write the PNG")


# Palettes as (position, RGB 0..255) anchors, interpolated piecewise-linearly.
_PALETTES: dict[str, np.ndarray] = {
    # blue → cyan → green → yellow → red (a rainbow for heights and depths)
    "rainbow": np.array(
        [[0.0, 40, 40, 200], [0.25, 0, 200, 230], [0.5, 40, 200, 60],
         [0.75, 250, 220, 30], [1.0, 220, 30, 30]],
        dtype=np.float64,
    ),
    # green (good) → yellow → red (bad), for residuals and down-weighting
    "quality": np.array(
        [[0.0, 30, 200, 60], [0.5, 250, 220, 30], [1.0, 220, 30, 30]], dtype=np.float64
    ),
}


def scalar_to_color(
    values: np.ndarray, vmin: float, vmax: float, palette: str = "rainbow"
) -> np.ndarray:
    """(N,) values → (N, 3) uint8 RGB, mapping [vmin, vmax] linearly onto ``palette``.

    Values outside the range are clipped; non-finite values are grey. Palettes:
    "rainbow" (blue → red) and "quality" (green → yellow → red).
    """
    anchors = _PALETTES[palette]
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    span = vmax - vmin if vmax > vmin else 1.0
    t = np.clip((x - vmin) / span, 0.0, 1.0)
    finite = np.isfinite(t)
    t = np.where(finite, t, 0.0)
    rgb = np.stack([np.interp(t, anchors[:, 0], anchors[:, c]) for c in (1, 2, 3)], axis=1)
    out = np.round(rgb).astype(np.uint8)
    out[~finite] = 128
    return out
