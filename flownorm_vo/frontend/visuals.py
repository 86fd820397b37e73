"""What a viewer shows of one tracked frame: the tracked points with their residuals on
level 0 and, with FlowNorm, its factors on the coarsest level, all at the final pose."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flownorm_vo.flow.base import FlowField
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker, TrackResult
from flownorm_vo.geometry.transforms import reproject
from flownorm_vo.kernels.flownorm import flownorm_factors
from flownorm_vo.kernels.image import sample_bilinear3


def tracking_visuals(res: TrackResult, pyr: Pyramid, tracker: CoarseTracker,
                     flow: FlowField | None, flownorm: bool) -> dict[str, Any]:
    """Tracked points, their residuals and FlowNorm factors for the viewer (level 0 / the
    coarsest FlowNorm level), evaluated at the final pose."""
    out: dict[str, Any] = {"image": pyr.images[0]}
    a, b = math.exp(float(res.affine[0])), float(res.affine[1])
    for lvl in (0, pyr.n_levels - 1):
        pts = tracker.points[lvl]
        if len(pts) == 0:
            continue
        Kl = pyr.K[lvl]
        pu, pv, _ = reproject(np.linalg.inv(Kl), Kl, pts[:, 0], pts[:, 1], pts[:, 2],
                              res.T_target_host)
        ok = np.isfinite(pu) & np.isfinite(pv)
        pu, pv, pts = pu[ok], pv[ok], pts[ok]
        hit = sample_bilinear3(pyr.img3[lvl], pu, pv)
        e = hit[:, 0] - (a * pts[:, 3] + b)
        good = np.isfinite(e)
        if lvl == 0:
            out["points_uv"] = np.stack([pu[good], pv[good]], axis=1)
            out["residuals"] = np.abs(e[good])
        elif flownorm and flow is not None:
            size = (pyr.width, pyr.height)
            fu, fv = flow.positions_at_level(pts[good, 0].copy(), pts[good, 1].copy(), lvl,
                                             size)
            out["flownorm_factors"] = flownorm_factors(
                e[good], hit[good, 1], hit[good, 2], pu[good], pv[good],
                np.asarray(fu, np.float64), np.asarray(fv, np.float64),
                float(flow.sigma_at_level(lvl, size)))
            out["flownorm_uv"] = np.stack([pu[good], pv[good]], axis=1)
            out["flownorm_level"] = lvl
    if flow is not None:
        out["flow"] = flow.flow
    return out
