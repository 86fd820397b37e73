"""DSO's ladder of trial poses for a new frame (``trackNewCoarse``): constant, double, half
and zero motion, then the constant-motion pose turned by 26 small rotations. The tracker
runs them in order and keeps the first that converges well (:mod:`.tracker`)."""

from __future__ import annotations

import math

import numpy as np

from flownorm_vo.geometry.lie import se3_exp, se3_log
from flownorm_vo.geometry.transforms import quat_to_rot
from flownorm_vo.state import FrameShell


def _rotation_deltas(delta: float) -> list[np.ndarray]:
    """DSO's 26 small rotations: quaternions (1, ±δ, ±δ, ±δ) over 1, 2 and 3 axes."""
    out: list[np.ndarray] = []
    signs = (-1.0, 1.0)
    for axis in range(3):
        for s in signs:
            q = np.zeros(3)
            q[axis] = s * delta
            out.append(q)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        for sa in signs:
            for sb in signs:
                q = np.zeros(3)
                q[a], q[b] = sa * delta, sb * delta
                out.append(q)
    for sa in signs:
        for sb in signs:
            for sc in signs:
                out.append(np.array([sa, sb, sc]) * delta)
    rots = []
    for q in out:
        R = quat_to_rot(np.array([q[0], q[1], q[2], 1.0]))
        T = np.eye(4)
        T[:3, :3] = R
        rots.append(T)
    return rots


_ROT_DELTAS = _rotation_deltas(0.02)

#: gap ratios within this of 1 keep DSO's ladder (timestamp jitter of a real camera); a
#: dropped frame makes the ratio ≥ 1.5
GAP_TOLERANCE = 0.25


def trial_poses(
    T_last_ref: np.ndarray | None,
    T_prelast_last: np.ndarray | None,
    n_rotations: int = 26,
    time_scale: float = 1.0,
) -> list[np.ndarray]:
    """DSO's trial ladder ``T_target_ref`` for a new frame (``trackNewCoarse``).

    T_last_ref: previous frame from the reference keyframe (``lastF_2_slast``);
    T_prelast_last: the motion of the frame before (``slast_2_sprelast``), assumed again.
    time_scale: (t_new − t_last) / (t_last − t_prelast). DSO assumes one motion per frame;
    at camera rate frames are dropped, so the gaps differ: a scale off 1 by more than
    :data:`GAP_TOLERANCE` puts the constant *velocity* pose ``exp(s·log V)`` first (the
    rotations are tried around it) ahead of DSO's ladder. Without history only identity
    is tried.
    """
    if T_last_ref is None:
        return [np.eye(4)]
    tries: list[np.ndarray] = []
    if T_prelast_last is None:
        T_prelast_last = np.eye(4)
    V_inv = np.linalg.inv(T_prelast_last)  # constant velocity: T_new_last
    const = V_inv @ T_last_ref
    if abs(time_scale - 1.0) > GAP_TOLERANCE and math.isfinite(time_scale) and time_scale > 0:
        const = np.linalg.inv(se3_exp(time_scale * se3_log(T_prelast_last))) @ T_last_ref
        tries.append(const)  # constant velocity over this frame's gap
        tries.append(V_inv @ T_last_ref)
    else:
        tries.append(const)  # constant motion
    tries.append(V_inv @ V_inv @ T_last_ref)  # double motion (a frame skipped)
    half = np.linalg.inv(se3_exp(0.5 * se3_log(T_prelast_last)))
    tries.append(half @ T_last_ref)  # half motion
    tries.append(T_last_ref.copy())  # zero motion from the last frame
    tries.append(np.eye(4))  # zero motion from the keyframe
    for R in _ROT_DELTAS[:n_rotations]:
        tries.append(const @ R)
    return tries


def trial_ladder(T_world_ref: np.ndarray, last: FrameShell, prelast: FrameShell | None,
                 n_rotations: int = 26, timestamp: float | None = None) -> list[np.ndarray]:
    """:func:`trial_poses` for a new frame from the poses of the last two tracked frames
    and of the reference keyframe (``T_world_ref``); the new frame's ``timestamp`` scales
    the constant motion when the gaps differ (frames dropped at camera rate)."""
    T_last_ref = np.linalg.inv(last.T_world_cam) @ T_world_ref
    T_prelast_last = None
    scale = 1.0
    if prelast is not None:
        T_prelast_last = np.linalg.inv(prelast.T_world_cam) @ last.T_world_cam
        gap_before = last.timestamp - prelast.timestamp
        if timestamp is not None and gap_before > 0:
            scale = (timestamp - last.timestamp) / gap_before
    return trial_poses(T_last_ref, T_prelast_last, n_rotations, scale)
