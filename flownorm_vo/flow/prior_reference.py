"""Numpy twins of the motion-prior kernels of :mod:`flownorm_vo.flow.prior`."""

from __future__ import annotations

import numpy as np

from flownorm_vo.flow.prior import _grid_idepth  # the kernel module's own grid helper


def cell_idepth(u: np.ndarray, v: np.ndarray, idepth: np.ndarray, size: tuple[int, int],
                cells: tuple[int, int]) -> np.ndarray:
    """Numpy twin of :func:`flownorm_vo.flow.prior.cell_idepth` (same cells, same fill order)."""
    w0, h0 = size
    wc, hc = cells
    u = np.asarray(u, np.float64).ravel()
    v = np.asarray(v, np.float64).ravel()
    d = np.asarray(idepth, np.float64).ravel()
    x = np.floor((u + 0.5) * (wc / w0)).astype(int)
    y = np.floor((v + 0.5) * (hc / h0)).astype(int)
    ok = (x >= 0) & (x < wc) & (y >= 0) & (y < hc) & np.isfinite(d) & (d > 0)
    s = np.zeros((hc, wc))
    n = np.zeros((hc, wc))
    np.add.at(s, (y[ok], x[ok]), d[ok])
    np.add.at(n, (y[ok], x[ok]), 1.0)
    if not n.any():
        raise ValueError("motion prior needs at least one point with a positive inverse depth")
    filled = n > 0
    out = np.where(filled, s / np.maximum(n, 1.0), 0.0)
    while not filled.all():
        fp = np.pad(filled, 1).astype(float)
        op = np.pad(np.where(filled, out, 0.0), 1)
        cnt = sum(fp[1 + dy:1 + dy + hc, 1 + dx:1 + dx + wc]
                  for dy in (-1, 0, 1) for dx in (-1, 0, 1))
        acc = sum(op[1 + dy:1 + dy + hc, 1 + dx:1 + dx + wc]
                  for dy in (-1, 0, 1) for dx in (-1, 0, 1))
        grow = ~filled & (cnt > 0)
        out[grow] = acc[grow] / cnt[grow]
        filled = filled | grow
    return out


def prior_flow(cell_map: np.ndarray, T_target_host: np.ndarray, K: np.ndarray,
               size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """Numpy twin of :func:`flownorm_vo.flow.prior.prior_flow`."""
    wf, hf = grid
    su, sv = size[0] / wf, size[1] / hf
    d = _grid_idepth(cell_map, wf, hf)
    ys, xs = np.mgrid[0:hf, 0:wf].astype(np.float64)
    b = np.stack([((xs + 0.5) * su - 0.5 - K[0, 2]) / K[0, 0],
                  ((ys + 0.5) * sv - 0.5 - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    R, t = T_target_host[:3, :3], T_target_host[:3, 3]
    P = b @ R.T + d[..., None] * t
    behind = ~(P[..., 2] > 1e-6)
    P[behind] = (b @ R.T)[behind]
    Z = P[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ut = K[0, 0] * P[..., 0] / Z + K[0, 2]
        vt = K[1, 1] * P[..., 1] / Z + K[1, 2]
        out = np.stack([(ut + 0.5) / su - 0.5 - xs, (vt + 0.5) / sv - 0.5 - ys], -1)
    out[~(Z > 1e-6)] = 0.0
    return out.astype(np.float32)
