"""Scripted trajectories: the rendered ground truth has the scripted speeds and turn rates."""

from __future__ import annotations

import numpy as np
import pytest

from flownorm_vo.errors import ConfigError
from flownorm_vo.synth import config_from_dict, load_preset, render_sequence
from flownorm_vo.synth.motion import angular_speed, linear_speed
from flownorm_vo.synth.scripted import RampedProfile, WaypointPath, look_angles
from flownorm_vo.synth.sequence import setup_sequence
from flownorm_vo.trajectory import read_tum

FPS = 30.0

SCRIPT = {
    "kind": "scripted",
    "waypoints": [[-2.0, 0.0, -1.2], [2.0, 0.2, -1.2], [2.0, 0.0, 1.2], [-2.0, -0.2, 1.2]],
    "closed": True,
    "start_yaw_deg": 90.0,
    "ramp_s": 0.4,
    "segments": [
        {"duration": 1.0, "speed_mps": 0.5},
        {"duration": 1.0, "speed_mps": 0.9, "yaw_rate_dps": 20.0, "pitch_rate_dps": 5.0},
        {"duration": 1.5, "speed_mps": 0.1, "yaw_rate_dps": 30.0},  # slow-down while turning
        {"duration": 1.0, "speed_mps": 0.02, "yaw_rate_dps": -45.0},  # rotation-dominant
        {"duration": 1.0, "speed_mps": 0.6, "look_at": [0.0, 0.0, 3.0]},
    ],
}


def _cfg(**traj):
    data = {"frames": int(5.5 * FPS), "fps": FPS, "camera": {"width": 64, "height": 48},
            "scene": {"n_boxes": 2, "n_planes": 1}, "trajectory": {**SCRIPT, **traj}}
    return config_from_dict(data, "test")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    cfg = _cfg()
    out = tmp_path_factory.mktemp("scripted")
    render_sequence(cfg, out)
    return cfg, read_tum(out / "groundtruth.txt")


def test_rendered_ground_truth_has_the_scripted_speeds_and_turn_rates(rendered):
    cfg, gt = rendered
    T = gt.T_world_cam
    dt = 1.0 / FPS
    v, w = linear_speed(T, dt), angular_speed(T, dt)
    t_mid = 0.5 * (gt.timestamps[:-1] + gt.timestamps[1:])
    start = 0.0
    for seg in cfg.trajectory.segments:
        # after the ramp, before the next segment: the segment's own values
        inside = (t_mid > start + cfg.trajectory.ramp_s + dt) & (t_mid < start + seg.duration - dt)
        assert inside.sum() >= 5
        np.testing.assert_allclose(v[inside], seg.speed_mps, rtol=2e-3, atol=2e-4)
        if not seg.look_at:
            rate = np.hypot(seg.yaw_rate_dps, seg.pitch_rate_dps)
            np.testing.assert_allclose(w[inside], rate, rtol=2e-3, atol=1e-3)
        start += seg.duration
    # C¹ ramps: no jump between frames larger than the steepest smoothstep slope allows
    # (1.5·Δv/ramp · dt), i.e. no teleport or sudden stop anywhere
    assert np.abs(np.diff(v)).max() < 1.5 * 0.8 / 0.4 * dt * 1.05
    # the arc length of the rendered path is ∫ speed dt of the profile (closed form)
    motion = setup_sequence(cfg).motion
    dense = motion.T_world_cam(np.linspace(0.0, 5.0, 20001))
    travelled = np.linalg.norm(np.diff(dense[:, :3, 3], axis=0), axis=1).sum()
    expected = 0.5 * 1 + 0.9 * 1 + 0.1 * 1.5 + 0.02 * 1 + 0.6 * 0.5 - 0.2 * (
        (0.9 - 0.5) + (0.1 - 0.9) + (0.02 - 0.1) + (0.6 - 0.02))
    assert travelled == pytest.approx(expected, rel=1e-4)


def test_look_at_segment_faces_its_target_at_the_end(rendered):
    cfg, _ = rendered
    motion = setup_sequence(cfg).motion
    T_end = motion.T_world_cam(np.array([5.5]))[0]
    axis = T_end[:3, :3] @ np.array([0.0, 0.0, 1.0])
    to_target = np.array([0.0, 0.0, 3.0]) - T_end[:3, 3]
    cos = axis @ to_target / np.linalg.norm(to_target)
    assert np.rad2deg(np.arccos(min(cos, 1.0))) < 1e-6
    # the turn is at one constant rate once the ramp is over
    w = angular_speed(motion.T_world_cam(np.linspace(4.95, 5.5, 30)), 0.55 / 29)
    assert np.ptp(w) < 1e-3 * w.mean()


def test_ramped_profile_integral_matches_numeric_quadrature():
    prof = RampedProfile(np.array([0.0, 1.0, 1.5, 3.0]), np.array([0.3, -1.2, 2.0, 0.5]),
                         np.array([0.0, 0.4, 0.5, 0.2]))
    durations = np.array([1.0, 0.5, 1.5, 2.0])
    t = np.linspace(0.0, 5.0, 200001)
    numeric = np.concatenate([[0.0], np.cumsum(0.5 * (prof.value(t[1:]) + prof.value(t[:-1]))
                                                  * np.diff(t))])
    np.testing.assert_allclose(prof.integral(t, durations), numeric, atol=1e-8)
    assert prof.value(np.array([1.0]))[0] == pytest.approx(0.3)  # ramps start at the old value
    assert prof.value(np.array([1.4]))[0] == pytest.approx(-1.2)


def test_waypoint_path_passes_through_its_points_and_open_paths_are_lines():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 2.0]])
    path = WaypointPath(pts, closed=False)
    table = path.point(np.linspace(0.0, path.length, 3001))
    for p in pts:  # every waypoint lies on the curve
        assert np.linalg.norm(table - p, axis=1).min() < 2e-3
    line = WaypointPath(pts[:2], closed=False)
    assert line.length == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_allclose(line.point(np.array([0.25]))[0], [0.25, 0.0, 0.0], atol=1e-9)
    loop = WaypointPath(pts, closed=True)
    np.testing.assert_allclose(loop.point(np.array([0.1 + loop.length])),
                               loop.point(np.array([0.1])), atol=1e-12)
    yaw, pitch = look_angles(np.array([1.0, -1.0, 0.0]))
    assert np.rad2deg(yaw) == pytest.approx(90.0) and np.rad2deg(pitch) == pytest.approx(45.0)


def test_bad_scripts_fail_with_one_line_naming_the_key():
    with pytest.raises(ConfigError, match=r"segments last 5\.500 s"):
        setup_sequence(_cfg(), frames=int(7 * FPS))
    with pytest.raises(ConfigError, match="open path"):
        setup_sequence(_cfg(closed=False, waypoints=[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    with pytest.raises(ConfigError, match=r"segments\[1\]\.duration"):
        _cfg(segments=[{"duration": 6.0}, {"duration": 0.0}])
    with pytest.raises(ConfigError, match=r"unknown key 'trajectory\.segments\[0\]\.sped'"):
        _cfg(segments=[{"sped": 1.0}])
    with pytest.raises(ConfigError, match="waypoints"):
        _cfg(waypoints=[[0.0, 0.0, 0.0]])
    with pytest.raises(ConfigError, match="scripted trajectory: camera"):
        setup_sequence(_cfg(waypoints=[[-3.9, 0.0, 0.0], [3.9, 0.0, 0.0], [0.0, 0.0, 2.9]]))


def test_slow_turn_preset_slows_to_a_tenth_while_turning():
    cfg = load_preset("slow_turn")
    s = setup_sequence(cfg)
    v = linear_speed(s.T_world_cam, 1 / cfg.fps)
    w = angular_speed(s.T_world_cam, 1 / cfg.fps)
    slow = (v < 0.11) & (w > 29.0)
    assert slow.sum() > 2 * cfg.fps  # over two seconds at ~0.1 m/s and ~30 °/s


def test_precision_sweep_sequences_cover_the_asked_motions():
    """configs/experiments/precision_sweep.yaml: issue #13's ranges, checked on the poses."""
    from pathlib import Path

    from flownorm_vo.config import merge_dicts
    from flownorm_vo.experiments.spec import load_spec

    spec = load_spec(Path(__file__).resolve().parents[1] / "configs" / "experiments"
                     / "precision_sweep.yaml").spec
    assert len(spec.datasets) >= 8 and set(spec.methods) == {"dso-cpp", "dso", "flownorm"}
    assert len({e.seed for e in spec.datasets}) == len(spec.datasets)
    slow_turns = rot_dominant = 0
    for e in spec.datasets:
        cfg = config_from_dict(merge_dicts({}, e.render), e.name, base=load_preset(e.preset))
        assert (cfg.camera.width, cfg.camera.height) == (640, 480)
        ph = cfg.photometric
        assert ph.response != "linear" and ph.vignette > 0 and ph.exposure_stops > 0
        assert ph.noise_std > 0
        s = setup_sequence(cfg, frames=e.frames, seed=e.seed)
        v = linear_speed(s.T_world_cam, 1 / cfg.fps)
        w = angular_speed(s.T_world_cam, 1 / cfg.fps)
        assert 300 <= len(s.T_world_cam) <= 450, e.name
        assert 0.3 <= v.mean() <= 0.9, (e.name, v.mean())
        assert 20.0 <= w.max() <= 55.5, (e.name, w.max())
        slow_turns += bool(np.any((v < 0.12) & (w > 20)))
        rot_dominant += bool(np.any((v < 0.07) & (w > 40)))
    assert slow_turns >= 3 and rot_dominant >= 1
