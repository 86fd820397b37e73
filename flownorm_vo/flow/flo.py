"""Middlebury ``.flo`` files: the optical-flow interchange format most tools read.

Layout (little-endian): float32 magic 202021.25, int32 width, int32 height, then
``height × width × 2`` float32 (u, v) in row-major order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flownorm_vo.errors import InputError

FLO_MAGIC = 202021.25


def write_flo(path: str | Path, flow: np.ndarray) -> None:
    """Write an (H, W, 2) flow field (pixels) as a ``.flo`` file."""
    f = np.asarray(flow, dtype="<f4")
    if f.ndim != 3 or f.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2), got {f.shape}")
    h, w = f.shape[:2]
    with open(path, "wb") as fh:
        fh.write(np.array([FLO_MAGIC], "<f4").tobytes())
        fh.write(np.array([w, h], "<i4").tobytes())
        fh.write(np.ascontiguousarray(f).tobytes())


def read_flo(path: str | Path) -> np.ndarray:
    """Read a ``.flo`` file into an (H, W, 2) float32 array."""
    p = Path(path)
    data = p.read_bytes()
    if len(data) < 12 or np.frombuffer(data[:4], "<f4")[0] != np.float32(FLO_MAGIC):
        raise InputError(p, "not a Middlebury .flo file (bad magic number)")
    w, h = (int(x) for x in np.frombuffer(data[4:12], "<i4"))
    need = 12 + 8 * w * h
    if w <= 0 or h <= 0 or len(data) < need:
        raise InputError(p, f"truncated .flo file: {w}x{h} needs {need} bytes, has {len(data)}")
    return np.frombuffer(data[12:need], "<f4").reshape(h, w, 2).copy()
