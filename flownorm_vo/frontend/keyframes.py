"""Keyframe decision as DSO's ``addActiveFrame`` makes it.

A new keyframe is needed when the mean optical flow of the tracked frame against its
reference keyframe grows large (translation-only flow, weighted more, and the full
rotation+translation flow), when brightness changes (|log a_rel|), when the tracking
residual has doubled since the reference keyframe's first tracked frame, or after a
maximum interval. For 640×480 the flow part reads
``0.04·√f_T + 0.02·√f_RT > 1`` (√f: RMS pixel shift), as in DSO.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class KeyframePolicyConfig:
    """DSO's keyframe weights (``setting_maxShiftWeight*``, ``maxAffineWeight``)."""

    weight_translation: float = 0.04 * (640 + 480)
    weight_rotation: float = 0.0
    weight_rotation_translation: float = 0.02 * (640 + 480)
    weight_affine: float = 2.0
    global_weight: float = 1.0
    residual_factor: float = 2.0
    max_interval: int = 0  # frames; 0 disables


def needs_keyframe(
    cfg: KeyframePolicyConfig,
    width: int,
    height: int,
    flow_t: float,
    flow_r: float,
    flow_rt: float,
    log_affine_a: float,
    rmse: float,
    first_rmse: float,
    frames_since_keyframe: int,
) -> tuple[bool, str]:
    """Whether the tracked frame becomes a keyframe, and why.

    flow_*: mean squared pixel shift of the reference keyframe's points under the
    translation-only (T), rotation-only (R) and full (RT) relative motion, level 0.
    """
    if cfg.max_interval > 0 and frames_since_keyframe >= cfg.max_interval:
        return True, "interval"
    wh = float(width + height)
    score = cfg.global_weight * (
        cfg.weight_translation * math.sqrt(max(flow_t, 0.0)) / wh
        + cfg.weight_rotation * math.sqrt(max(flow_r, 0.0)) / wh
        + cfg.weight_rotation_translation * math.sqrt(max(flow_rt, 0.0)) / wh
    ) + cfg.global_weight * cfg.weight_affine * abs(log_affine_a)
    if score > 1.0:
        return True, "motion"
    if math.isfinite(first_rmse) and cfg.residual_factor * first_rmse < rmse:
        return True, "residual"
    return False, ""
