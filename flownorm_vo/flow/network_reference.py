"""Loop twin of the vectorised correlation of :mod:`flownorm_vo.flow.network`."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def correlation(f1: torch.Tensor, f2: torch.Tensor, radius: int) -> torch.Tensor:
    """Twin of :func:`flownorm_vo.flow.network.correlation` (explicit roll + mask), for tests."""
    b, _, h, w = f1.shape
    k = 2 * radius + 1
    out = torch.zeros((b, k * k, h, w), dtype=f1.dtype)
    ys = torch.arange(h)[:, None]
    xs = torch.arange(w)[None, :]
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            y2, x2 = ys + dy, xs + dx
            ok = (y2 >= 0) & (y2 < h) & (x2 >= 0) & (x2 < w)
            g = f2[:, :, y2.clamp(0, h - 1), x2.clamp(0, w - 1)] * ok
            out[:, (dy + radius) * k + (dx + radius)] = (f1 * g).mean(1)
    return F.leaky_relu(out, 0.1)
