"""Scripted camera trajectories: a path through waypoints, driven by speed and turn-rate profiles.

The sinusoid kinds (``motion.py``) give random motion of a given mean speed; they cannot ask
for a particular event, such as slowing to 0.1 m/s while turning at 30 °/s, or a long
rotation-dominant stretch. A scripted trajectory says what happens when:

* **Where**: the camera centre follows a centripetal Catmull-Rom spline through
  ``waypoints`` (world metres; ``closed`` joins the last point back to the first and the path
  repeats). Centripetal knots keep the curve free of cusps and self-loops between points.
* **How fast along it**: a list of ``segments`` (duration, speed). The arc length travelled
  is the integral of the speed profile, so the speed is the segment's value wherever the
  ramps are over, independent of the path's shape (the path only sets the direction).
* **Where it looks**: yaw and pitch are integrals of the segments' turn rates; a segment with
  ``look_at`` turns at the constant rate that leaves the optical axis on that point at the
  segment's end. Roll stays zero, so the rotation rate is exactly
  ``sqrt(yaw_rate² + pitch_rate²)`` (the yaw axis e_y and the pitch axis R_y·e_x are
  orthogonal).

Between segments a value moves from the previous segment's to the new one over the first
``ramp_s`` seconds of the new segment along a smoothstep S(x) = 3x² − 2x³ (C¹, so there is no
acceleration jump a hand would not make); its integral is closed-form, so position and angles
are analytic in time, like ``Motion``, and motion-blur sub-frames stay exact.

Convention: world y points down; R_world_cam = R_y(yaw)·R_x(pitch); yaw 0 looks along +z,
yaw 90° along +x, pitch > 0 looks up (−y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flownorm_vo.errors import ConfigError
from flownorm_vo.synth.config import TrajectorySpec
from flownorm_vo.synth.motion import euler_to_rot

_SAMPLES_PER_PIECE = 512  # arc-length table resolution (relative speed error ~1e-6)


def _smoothstep_rest(x: np.ndarray) -> np.ndarray:
    """∫₀ˣ (1 − S(u)) du for S(u) = 3u² − 2u³, x clipped to [0, 1] (value 1/2 at x = 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x - x ** 3 + 0.5 * x ** 4


@dataclass
class RampedProfile:
    """Piecewise-constant values joined by smoothstep ramps; value and integral at any time.

    ``starts`` (K,) segment start times, ``values`` (K,) segment values, ``ramps`` (K,)
    ramp lengths (the first segment has none).
    """

    starts: np.ndarray
    values: np.ndarray
    ramps: np.ndarray

    def _segment(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.starts) - 1)
        return k, t - self.starts[k]

    def _previous(self) -> np.ndarray:
        return np.concatenate([self.values[:1], self.values[:-1]])

    def value(self, times: np.ndarray) -> np.ndarray:
        """(N,) profile value at times (N,)."""
        t = np.atleast_1d(np.asarray(times, np.float64))
        k, tau = self._segment(t)
        prev, cur, rho = self._previous()[k], self.values[k], self.ramps[k]
        x = np.clip(tau / np.maximum(rho, 1e-12), 0.0, 1.0)
        return prev + (cur - prev) * (3 * x ** 2 - 2 * x ** 3)

    def segment_integrals(self, durations: np.ndarray) -> np.ndarray:
        """(K,) integral of the profile over each whole segment."""
        return self.values * durations - (self.values - self._previous()) * self.ramps * 0.5

    def integral(self, times: np.ndarray, durations: np.ndarray) -> np.ndarray:
        """(N,) ∫₀ᵗ value, closed form (times past the last segment hold its value)."""
        t = np.atleast_1d(np.asarray(times, np.float64))
        k, tau = self._segment(t)
        before = np.concatenate([[0.0], np.cumsum(self.segment_integrals(durations))])[k]
        prev, cur, rho = self._previous()[k], self.values[k], self.ramps[k]
        rest = rho * _smoothstep_rest(tau / np.maximum(rho, 1e-12))
        return before + cur * tau - (cur - prev) * rest


def _catmull_rom(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Centripetal Catmull-Rom between p[:, 1] and p[:, 2] (Barry-Goldman).

    p: (N, 4, 3) control points per evaluation; u: (N,) in [0, 1]. Returns (N, 3).
    """
    d = np.linalg.norm(np.diff(p, axis=1), axis=2) ** 0.5  # (N, 3) knot steps, alpha = 1/2
    t0 = np.zeros(len(u))
    t1 = t0 + d[:, 0]
    t2 = t1 + d[:, 1]
    t3 = t2 + d[:, 2]
    t = (t1 + u * (t2 - t1))[:, None]
    t0, t1, t2, t3 = (a[:, None] for a in (t0, t1, t2, t3))
    p0, p1, p2, p3 = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    a1 = ((t1 - t) * p0 + (t - t0) * p1) / (t1 - t0)
    a2 = ((t2 - t) * p1 + (t - t1) * p2) / (t2 - t1)
    a3 = ((t3 - t) * p2 + (t - t2) * p3) / (t3 - t2)
    b1 = ((t2 - t) * a1 + (t - t0) * a2) / (t2 - t0)
    b2 = ((t3 - t) * a2 + (t - t1) * a3) / (t3 - t1)
    return ((t2 - t) * b1 + (t - t1) * b2) / (t2 - t1)


class WaypointPath:
    """Arc-length parametrised centripetal Catmull-Rom spline through (M, 3) waypoints.

    Open paths get reflected end points (P₋₁ = 2P₀ − P₁), so a two-point path is a straight
    line; closed paths wrap. ``point(s)`` takes arc lengths in metres.
    """

    def __init__(self, waypoints: np.ndarray, closed: bool) -> None:
        w = np.asarray(waypoints, np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
            raise ValueError("a path needs at least 2 waypoints of 3 values (x, y, z)")
        steps = np.linalg.norm(np.diff(np.vstack([w, w[:1]]) if closed else w, axis=0), axis=1)
        if np.any(steps < 1e-6):
            raise ValueError("consecutive waypoints must differ")
        self.closed = bool(closed)
        if closed:
            ctrl = np.vstack([w[-1:], w, w[:2]])
        else:
            ctrl = np.vstack([2 * w[0] - w[1], w, 2 * w[-1] - w[-2]])
        self._ctrl = ctrl
        self.n_pieces = len(ctrl) - 3
        u = np.linspace(0.0, 1.0, _SAMPLES_PER_PIECE + 1)
        piece = np.repeat(np.arange(self.n_pieces), len(u))
        uu = np.tile(u, self.n_pieces)
        pts = self._eval(piece, uu)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        seg[np.diff(piece) != 0] = 0.0  # piece joints coincide
        self._table_s = np.concatenate([[0.0], np.cumsum(seg)])
        self._table_u = piece + uu
        self.length = float(self._table_s[-1])

    def _eval(self, piece: np.ndarray, u: np.ndarray) -> np.ndarray:
        idx = piece[:, None] + np.arange(4)[None]
        return _catmull_rom(self._ctrl[idx], u)

    def point(self, s: np.ndarray) -> np.ndarray:
        """(N, 3) path points at arc lengths s (N,) metres (wrapped on a closed path)."""
        s = np.atleast_1d(np.asarray(s, np.float64))
        if self.closed:
            s = np.mod(s, self.length)
        gu = np.interp(s, self._table_s, self._table_u)
        piece = np.minimum(np.floor(gu).astype(np.int64), self.n_pieces - 1)
        return self._eval(piece, gu - piece)


def look_angles(direction: np.ndarray) -> tuple[float, float]:
    """(yaw, pitch) in radians that put the optical axis along ``direction`` (3,)."""
    dx, dy, dz = (float(v) for v in direction)
    return float(np.arctan2(dx, dz)), float(np.arctan2(-dy, np.hypot(dx, dz)))


@dataclass
class ScriptedMotion:
    """Scripted trajectory (see module docstring); evaluates T_world_cam at any time."""

    kind: str
    path: WaypointPath
    speed: RampedProfile
    yaw_rate: RampedProfile  # rad/s
    pitch_rate: RampedProfile  # rad/s
    durations: np.ndarray
    yaw0: float
    pitch0: float
    duration: float

    def arc_length(self, times: np.ndarray) -> np.ndarray:
        """(N,) metres travelled along the path at times (N,) seconds."""
        return self.speed.integral(times, self.durations)

    def angles(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(yaw, pitch) (N,) radians at times (N,) seconds."""
        return (self.yaw0 + self.yaw_rate.integral(times, self.durations),
                self.pitch0 + self.pitch_rate.integral(times, self.durations))

    def T_world_cam(self, times: np.ndarray) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses at times (N,) seconds."""
        t = np.atleast_1d(np.asarray(times, np.float64))
        yaw, pitch = self.angles(t)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = euler_to_rot(yaw, pitch, np.zeros_like(yaw))
        T[:, :3, 3] = self.path.point(self.arc_length(t))
        return T


def make_scripted_motion(spec: TrajectorySpec, duration: float, src: str = "trajectory"
                         ) -> ScriptedMotion:
    """ScriptedMotion from a ``TrajectorySpec`` of kind ``scripted`` covering ``duration`` s.

    Raises ConfigError (naming ``src``) when the script is shorter than the sequence, an open
    path is shorter than the distance the speed profile travels, a look-at target sits on the
    camera centre or straight above/below it, or the waypoints are degenerate.
    """
    segs = spec.segments
    if not segs:
        raise ConfigError(f"{src}: trajectory kind 'scripted' needs 'trajectory.segments'")
    try:
        if not all(len(w) == 3 for w in spec.waypoints):
            raise ValueError("every waypoint is [x, y, z]")
        path = WaypointPath(np.asarray(spec.waypoints, np.float64).reshape(-1, 3), spec.closed)
    except ValueError as exc:
        raise ConfigError(f"{src}: trajectory.waypoints: {exc}") from exc
    durations = np.array([s.duration for s in segs], np.float64)
    starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    total = float(durations.sum())
    if total + 1e-9 < duration:
        raise ConfigError(f"{src}: trajectory.segments last {total:.3f} s, the sequence "
                          f"{duration:.3f} s (add segments or lower 'frames')")
    ramps = np.minimum(float(spec.ramp_s), durations)
    ramps[0] = 0.0
    speed = RampedProfile(starts, np.array([s.speed_mps for s in segs], np.float64), ramps)
    travelled = float(speed.integral(np.array([total]), durations)[0])
    if not path.closed and travelled > path.length + 1e-9:
        raise ConfigError(f"{src}: the speed profile travels {travelled:.3f} m but the open "
                          f"path through trajectory.waypoints is {path.length:.3f} m long")
    yaw_r = np.deg2rad([s.yaw_rate_dps for s in segs]).astype(np.float64)
    pitch_r = np.deg2rad([s.pitch_rate_dps for s in segs]).astype(np.float64)
    yaw0, pitch0 = np.deg2rad(spec.start_yaw_deg), np.deg2rad(spec.start_pitch_deg)
    yaw_end, pitch_end = float(yaw0), float(pitch0)
    for k, s in enumerate(segs):
        # the first segment has no ramp, so its "previous" rate never enters
        prev_y, prev_p = (yaw_r[k - 1], pitch_r[k - 1]) if k else (0.0, 0.0)
        half_ramp = 0.5 * ramps[k]
        if s.look_at:
            end_pos = path.point(speed.integral(np.array([starts[k] + durations[k]]),
                                                durations))[0]
            d = np.asarray(s.look_at, np.float64) - end_pos
            if np.hypot(d[0], d[2]) < 1e-6:
                raise ConfigError(f"{src}: trajectory.segments[{k}].look_at is on the camera's "
                                  "vertical line at the segment end (yaw undefined)")
            y_t, p_t = look_angles(d)
            dy = (y_t - yaw_end + np.pi) % (2 * np.pi) - np.pi  # shortest turn
            # ∫ rate over the segment = r·(T − ρ/2) + r_prev·ρ/2 must equal the turn
            yaw_r[k] = (dy - prev_y * half_ramp) / (durations[k] - half_ramp)
            pitch_r[k] = (p_t - pitch_end - prev_p * half_ramp) / (durations[k] - half_ramp)
        yaw_end += yaw_r[k] * (durations[k] - half_ramp) + prev_y * half_ramp
        pitch_end += pitch_r[k] * (durations[k] - half_ramp) + prev_p * half_ramp
    motion = ScriptedMotion("scripted", path, speed, RampedProfile(starts, yaw_r, ramps),
                            RampedProfile(starts, pitch_r, ramps), durations, float(yaw0),
                            float(pitch0), float(duration))
    _, pitch = motion.angles(np.linspace(0.0, total, max(int(total * 100), 10)))
    if np.abs(pitch).max() > np.deg2rad(80):
        raise ConfigError(f"{src}: the script pitches the camera to "
                          f"{np.rad2deg(np.abs(pitch).max()):.0f}° (limit 80°)")
    return motion
