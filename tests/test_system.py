"""The VO pipeline end to end on rendered sequences with known poses.

Thresholds were set from measurements on this sequence (320×240, seed 2, 90 frames of the
demo preset) with a margin: measured ATE 0.34 % (dso) / 0.42 % (flownorm, DIS flow) of the
trajectory length at skip 1 and 0.44 % / 0.52 % at skip 3, no losses; the tests allow 1.5 %.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from flownorm_vo.config import load_config
from flownorm_vo.frontend.trials import trial_poses
from flownorm_vo.run import run_sequence
from flownorm_vo.trajectory import read_tum


def _run(seq: Path, out: Path, *overrides: str) -> dict:
    cfg = load_config(None, list(overrides))
    return run_sequence(seq, cfg, out, progress=False)


@pytest.mark.parametrize("method", ["dso", "flownorm"])
@pytest.mark.parametrize("skip", [1, 3])
def test_tracks_rendered_sequence_without_loss(
    small_sequence: Path, tmp_path: Path, method: str, skip: int
) -> None:
    s = _run(small_sequence, tmp_path, f"method={method}", f"dataset.skip={skip}")
    assert s["status"] == "finished"
    assert s["losses"] == 0
    assert s["frames_tracked"] >= s["frames"] - 8  # only the initialisation frames are missing
    assert s["metrics"]["ate_percent"] < 1.5


def test_flownorm_not_worse_than_dso_at_skip_1(small_sequence: Path, tmp_path: Path) -> None:
    dso = _run(small_sequence, tmp_path / "dso", "method=dso")["metrics"]["ate_percent"]
    fn = _run(small_sequence, tmp_path / "fn", "method=flownorm")["metrics"]["ate_percent"]
    assert fn <= 1.5 * dso + 0.2


def test_run_folder_outputs(small_sequence: Path, tmp_path: Path) -> None:
    s = _run(small_sequence, tmp_path, "method=dso", "dataset.max_frames=40")
    for name in ("trajectory.txt", "keyframes.txt", "summary.json", "config.yaml", "points.ply"):
        assert (tmp_path / name).is_file(), name
    traj = read_tum(tmp_path / "trajectory.txt")
    assert len(traj) == s["frames_tracked"]
    assert np.all(np.diff(traj.timestamps) > 0)
    assert len(read_tum(tmp_path / "keyframes.txt")) == s["keyframes"]
    assert load_config(tmp_path / "config.yaml").method == "dso"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {"track", "mapping", "frame"} <= set(summary["timing_ms_per_frame"])


@pytest.mark.parametrize("alignment", ["photometric", "featuremetric"])
def test_corrupted_sequence_is_lost_and_recovers(small_sequence: Path, tmp_path: Path,
                                                 alignment: str) -> None:
    seq = tmp_path / "corrupt"
    shutil.copytree(small_sequence, seq)
    black = seq / "images" / "00020.png"
    cv2.imwrite(str(black), np.zeros_like(cv2.imread(str(black), cv2.IMREAD_UNCHANGED)))
    shutil.copy(seq / "images" / "00035.png", seq / "images" / "00036.png")  # a duplicate
    s = _run(seq, tmp_path / "out", "method=dso", f"tracker.alignment={alignment}",
             "tracker.features=descriptor_fields")
    assert s["losses"] >= 1
    assert s["resets"][0] == {"frame": 20, "reason": "tracking lost"}
    stamps = read_tum(tmp_path / "out" / "trajectory.txt").timestamps
    frames = np.rint(stamps * 30).astype(int)
    assert 20 not in frames  # the black frame has no pose
    assert (frames > 40).sum() >= 40  # re-initialised and tracking again
    assert 36 in frames  # a duplicated frame is just zero motion, not a loss


def test_trial_ladder_is_dsos() -> None:
    assert len(trial_poses(None, None)) == 1
    T_last_ref = np.eye(4)
    T_last_ref[0, 3] = 0.1
    V = np.eye(4)
    V[0, 3] = -0.05  # the previous frame moved +0.05 in x
    tries = trial_poses(T_last_ref, V)
    assert len(tries) == 31
    np.testing.assert_allclose(tries[0][0, 3], 0.15)  # constant motion
    np.testing.assert_allclose(tries[1][0, 3], 0.20)  # double motion
    np.testing.assert_allclose(tries[2][0, 3], 0.125)  # half motion
    np.testing.assert_allclose(tries[3], T_last_ref)  # zero motion
    np.testing.assert_allclose(tries[4], np.eye(4))  # back at the keyframe
    angles = [np.degrees(np.arccos((np.trace(T[:3, :3]) - 1) / 2)) for T in tries[5:]]
    assert np.allclose(sorted(angles)[:6], 2.29, atol=0.01)
    # a dropped frame (gap twice the last one): constant velocity first, then DSO's ladder
    scaled = trial_poses(T_last_ref, V, time_scale=2.0)
    assert len(scaled) == 32
    np.testing.assert_allclose(scaled[0][0, 3], 0.20)  # 0.05 per frame period, two periods
    for a, b in zip(scaled[1:6], tries[:5], strict=True):
        np.testing.assert_allclose(a, b)
    np.testing.assert_allclose(scaled[6] @ np.linalg.inv(scaled[0]), tries[5] @
                               np.linalg.inv(tries[0]), atol=1e-12)  # rotations around it
    R = np.eye(4)
    R[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.02, 0.0]))[0]
    V_rot = R.copy()
    V_rot[0, 3] = -0.05
    third = trial_poses(np.eye(4), V_rot, time_scale=1.5)[0]  # 1.5 periods of a screw motion
    want = np.linalg.inv(V_rot)
    half = np.linalg.inv(trial_poses(np.eye(4), V_rot, time_scale=0.5)[0])
    np.testing.assert_allclose(third, want @ np.linalg.inv(half), atol=1e-9)


def test_realtime_mode_maps_in_its_own_thread(small_sequence: Path, tmp_path: Path) -> None:
    s = _run(small_sequence, tmp_path, "method=flownorm", "system.mode=realtime",
             "flow.budget_ms=1000")
    assert s["status"] == "finished" and s["mode"] == "realtime"
    # thread timing decides which keyframe each frame is tracked against, so this run is not
    # reproducible; measured 0-1 losses and 0.2-0.4 % ATE over repeated runs on 2 busy cores
    assert s["losses"] <= 1
    assert s["metrics"]["ate_percent"] < 2.0
    # the tracking thread only queues mapping work
    assert s["timing_ms_per_frame"]["mapping"] < 2.0
    assert s["keyframes"] < s["frames"] / 2


def test_late_flow_is_skipped_and_counted(small_sequence: Path, tmp_path: Path) -> None:
    s = _run(small_sequence, tmp_path, "method=flownorm", "system.mode=realtime",
             "flow.budget_ms=0", "dataset.max_frames=40")
    assert s["status"] == "finished"
    assert s["flow_late"] > 0
    assert s["frames_with_flow"] < s["frames_tracked"]


def test_large_skip_keeps_tracking_with_the_flow_defaults(small_sequence: Path,
                                                          tmp_path: Path) -> None:
    """Skip 9 of the 90-frame sequence (10 frames, ~0.3 s between them): the default
    flownorm (DIS seeded by the motion prior and the phase-correlation shift, FlowInit's
    pose in the ladder) tracked every frame (ATE 0.19 %); the paper's FlowNorm alone with
    unseeded DIS lost once and failed one initialisation (ATE 7.3 %)."""
    s = _run(small_sequence, tmp_path, "method=flownorm", "dataset.skip=9")
    assert s["losses"] == 0 and s["init_failures"] == 0
    assert s["frames_tracked"] == s["frames"]
    assert s["metrics"]["ate_percent"] < 1.0


def test_flownorm_hands_the_flow_worker_a_motion_prior(small_sequence: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from flownorm_vo.flow.prior import MotionPrior
    from flownorm_vo.flow.worker import FlowWorker

    seen: list[object] = []
    submit = FlowWorker.submit

    def spy(self, frame_id, image, reference_id, prior=None, **kw):  # type: ignore[no-untyped-def]
        seen.append(prior)
        return submit(self, frame_id, image, reference_id, prior, **kw)

    monkeypatch.setattr(FlowWorker, "submit", spy)
    _run(small_sequence, tmp_path / "on", "method=flownorm", "dataset.max_frames=12")
    priors = [p for p in seen if p is not None]
    assert priors and all(isinstance(p, MotionPrior) for p in priors)
    assert priors[0].on_grid(80, 60).shape == (60, 80, 2)
    seen.clear()
    _run(small_sequence, tmp_path / "off", "method=flownorm", "dataset.max_frames=12",
         "flow.motion_prior=false")
    assert seen and all(p is None for p in seen)


@pytest.mark.parametrize("features", ["descriptor_fields", "learned"])
def test_featuremetric_tracking_in_the_loop(small_sequence: Path, tmp_path: Path,
                                            features: str) -> None:
    """tracker.alignment=featuremetric runs the whole VO on feature pyramids; measured on
    this sequence: ATE 0.13 % (descriptor fields) / 0.14 % (learned), no loss, feature
    extraction 6 / 19 ms per 320×240 frame (in the summary's timing)."""
    s = _run(small_sequence, tmp_path, "method=flownorm", "tracker.alignment=featuremetric",
             f"tracker.features={features}")
    assert s["losses"] == 0 and s["frames_tracked"] >= s["frames"] - 8
    assert s["metrics"]["ate_percent"] < 1.0
    assert s["timing_ms_per_frame"]["features"] > 0.0
