"""Camera trajectories as smooth analytic functions of time (hand-held, fast rotation, loop).

A ``Motion`` evaluates ``T_world_cam`` at any time, so motion-blur sub-frames and frame pairs
(i, i+k) come from the same continuous path. Six channels (x, y, z, yaw, pitch, roll) are each
``base + drift·t + Σ_k A_k sin(2π f_k t + φ_k)``;
rotation R_world_cam = R_y(yaw)·R_x(pitch)·R_z(roll).

Convention: camera looks along +z, x right, y down; world y points down (floor at +y).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from flownorm_vo.synth.scene import Scene

log = logging.getLogger(__name__)

KINDS = ("handheld", "fast_rotation", "loop")


def euler_to_rot(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N,3,3) R = R_y(yaw) · R_x(pitch) · R_z(roll) (angles in radians, shape (N,))."""
    yaw, pitch, roll = (np.atleast_1d(np.asarray(a, np.float64)) for a in (yaw, pitch, roll))
    n = yaw.shape[0]
    cy, sy, cp, sp, cr, sr = (np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch),
                              np.cos(roll), np.sin(roll))
    z, o = np.zeros(n), np.ones(n)
    Ry = np.stack([np.stack([cy, z, sy], -1), np.stack([z, o, z], -1),
                   np.stack([-sy, z, cy], -1)], -2)
    Rx = np.stack([np.stack([o, z, z], -1), np.stack([z, cp, -sp], -1),
                   np.stack([z, sp, cp], -1)], -2)
    Rz = np.stack([np.stack([cr, -sr, z], -1), np.stack([sr, cr, z], -1),
                   np.stack([z, z, o], -1)], -2)
    return Ry @ Rx @ Rz


@dataclass
class Motion:
    """Analytic trajectory: channel c(t) = base + drift·t + Σ amp·sin(2π·freq·t + phase).

    base, drift: (6,); amp, freq, phase: (6, M). Channels: x, y, z (m), yaw, pitch, roll (rad).
    """

    kind: str
    base: np.ndarray
    drift: np.ndarray
    amp: np.ndarray
    freq: np.ndarray
    phase: np.ndarray
    duration: float

    def channels(self, times: np.ndarray) -> np.ndarray:
        """(N, 6) channel values at times (N,) seconds."""
        t = np.atleast_1d(np.asarray(times, np.float64))
        arg = 2 * np.pi * self.freq[None] * t[:, None, None] + self.phase[None]
        return self.base[None] + self.drift[None] * t[:, None] + (self.amp[None] * np.sin(arg)
                                                                   ).sum(-1)

    def T_world_cam(self, times: np.ndarray) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses at times (N,) seconds."""
        c = self.channels(times)
        T = np.tile(np.eye(4), (c.shape[0], 1, 1))
        T[:, :3, :3] = euler_to_rot(c[:, 3], c[:, 4], c[:, 5])
        T[:, :3, 3] = c[:, :3]
        return T


def linear_speed(T_world_cam: np.ndarray, dt: float) -> np.ndarray:
    """(N−1,) camera speed (m/s) between consecutive poses sampled every dt seconds."""
    return np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1) / dt


def angular_speed(T_world_cam: np.ndarray, dt: float) -> np.ndarray:
    """(N−1,) rotation rate (deg/s) between consecutive poses sampled every dt seconds."""
    R = T_world_cam[:, :3, :3]
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    cosang = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.rad2deg(np.arccos(cosang)) / dt


def make_motion(kind: str, scene: Scene, duration: float, rng: np.random.Generator,
                speed_mps: float = 0.7, angular_speed_dps: float = 35.0, loop_laps: int = 1,
                n_sines: int = 3) -> Motion:
    """Random smooth trajectory inside ``scene.camera_min..camera_max``.

    handheld: sinusoids (0.04–0.35 Hz) scaled to mean ``speed_mps`` / ``angular_speed_dps``
    (reduced if the camera box is too small); fast_rotation: the same plus a steady yaw spin so
    the mean rotation rate is ``angular_speed_dps``; loop: ``loop_laps`` ellipses looking outward,
    exactly periodic over ``duration`` so the last pose equals the first.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown trajectory kind {kind!r}; expected one of {KINDS}")
    lo, hi = scene.camera_min, scene.camera_max
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    duration = max(float(duration), 1e-3)
    base = np.zeros(6)
    base[:3] = centre
    base[3] = rng.uniform(-np.pi, np.pi)
    drift = np.zeros(6)
    M = n_sines
    phase = rng.uniform(0, 2 * np.pi, (6, M))
    if kind == "loop":
        laps = max(int(loop_laps), 1)
        f0 = laps / duration
        freq = np.zeros((6, M))
        amp = np.zeros((6, M))
        # ellipse: x = cx + ax cos, z = cz + az sin (same phase origin)
        freq[0, 0] = freq[2, 0] = f0
        amp[0, 0], amp[2, 0] = 0.9 * half[0], 0.9 * half[2]
        phase[0, 0], phase[2, 0] = np.pi / 2, 0.0
        base[0] = centre[0]
        base[2] = centre[2]
        # bob and wobble at integer multiples of the lap frequency → exactly periodic
        for c, a in ((1, 0.4 * half[1]), (3, np.deg2rad(12)), (4, np.deg2rad(8)),
                     (5, np.deg2rad(3))):
            freq[c, 0] = 2 * f0
            freq[c, 1] = 3 * f0
            amp[c, 0], amp[c, 1] = a, 0.4 * a
        base[3] = np.pi / 2  # looking outward along +x at θ = 0
        drift[3] = -2 * np.pi * f0
        return Motion(kind, base, drift, amp, freq, phase, duration)

    freq = rng.uniform(0.04, 0.35, (6, M))
    freq = np.maximum(freq, 0.6 / duration)  # at least ~half a period in the sequence
    amp = rng.uniform(0.5, 1.0, (6, M)) / freq
    axis_w = np.array([1.0, 0.35, 1.0, 1.0, 0.3, 0.1])
    amp *= axis_w[:, None] / amp.sum(1, keepdims=True)
    if kind == "fast_rotation":
        drift[3] = rng.choice([-1.0, 1.0])
    motion = Motion(kind, base, drift, amp, freq, phase, duration)

    ts = np.linspace(0.0, duration, max(int(duration * 60), 30) + 1)
    dt = ts[1] - ts[0]
    # translation: scale to the requested mean speed, capped by the camera box
    ch = motion.channels(ts)
    off = ch[:, :3] - centre
    sp = np.linalg.norm(np.diff(ch[:, :3], axis=0), axis=1).mean() / dt
    s = speed_mps / max(sp, 1e-12)
    cap = np.min(half / np.maximum(np.abs(off).max(0), 1e-12))
    if s > cap:
        log.debug("trajectory speed reduced to fit the camera box (%.2f -> %.2f m/s)",
                  speed_mps, sp * cap)
        s = cap
    motion.amp[:3] *= s
    # rotation: scale angle channels to the requested mean rate; pitch ≤ 25°, roll ≤ 10°
    for _ in range(3):
        T = motion.T_world_cam(ts)
        w = angular_speed(T, dt).mean()
        r = angular_speed_dps / max(w, 1e-9)
        motion.amp[3:] *= r
        motion.drift[3:] *= r
        for c, lim in ((4, np.deg2rad(25)), (5, np.deg2rad(10))):
            m = np.abs(motion.amp[c]).sum()
            if m > lim:
                motion.amp[c] *= lim / m
    return motion


def check_clearance(scene: Scene, T_world_cam: np.ndarray, clearance_m: float) -> float:
    """Minimum distance (m) of the camera centres to any surface; raises ValueError if below
    ``clearance_m`` or outside the room."""
    pos = T_world_cam[:, :3, 3]
    if np.any(pos < scene.room_min) or np.any(pos > scene.room_max):
        raise ValueError("camera leaves the room")
    dmin = float(scene.distance_to_surfaces(pos).min())
    if dmin < clearance_m:
        raise ValueError(f"camera comes within {dmin:.3f} m of a surface (< {clearance_m} m)")
    return dmin
