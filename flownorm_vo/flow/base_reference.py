"""Numpy twin of :func:`flownorm_vo.flow.base.sample_flow_bilinear`."""

from __future__ import annotations

import numpy as np


def sample_flow_bilinear(flow: np.ndarray, uf: np.ndarray, vf: np.ndarray) -> np.ndarray:
    """Twin of :func:`flownorm_vo.flow.base.sample_flow_bilinear` (same clamping, NaN rule)."""
    flow = np.asarray(flow, dtype=np.float64)
    hf, wf = flow.shape[:2]
    u = np.asarray(uf, dtype=np.float64).ravel()
    v = np.asarray(vf, dtype=np.float64).ravel()
    bad = ~(np.isfinite(u) & np.isfinite(v))
    u = np.clip(np.where(bad, 0.0, u), 0.0, wf - 1.0)
    v = np.clip(np.where(bad, 0.0, v), 0.0, hf - 1.0)
    iu = np.minimum(np.floor(u).astype(np.int64), max(wf - 2, 0))
    iv = np.minimum(np.floor(v).astype(np.int64), max(hf - 2, 0))
    au = (u - iu)[:, None]
    av = (v - iv)[:, None]
    iu1 = np.minimum(iu + 1, wf - 1)
    iv1 = np.minimum(iv + 1, hf - 1)
    out = (1.0 - av) * ((1.0 - au) * flow[iv, iu] + au * flow[iv, iu1]) + av * (
        (1.0 - au) * flow[iv1, iu] + au * flow[iv1, iu1]
    )
    out[bad] = np.nan
    return out
