"""EuRoC, KITTI, video and live-camera readers on rendered data written into each layout."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from flownorm_vo.datasets import DatasetOptions, detect_layout, inspect_dataset, open_dataset
from flownorm_vo.errors import InputError
from flownorm_vo.geometry.transforms import rot_to_quat
from flownorm_vo.trajectory import read_tum

BASE_NS = 1_403_636_579_763_555_584  # an EuRoC-like epoch in ns (precision check)
N_FRAMES = 24


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A tiny rendered sequence (TUM layout), its dense trajectory and K."""
    from flownorm_vo.synth import config_from_dict, load_preset, render_sequence
    from flownorm_vo.synth.sequence import setup_sequence

    cfg = config_from_dict({"camera": {"width": 163, "height": 123},
                            "photometric": {"response": "linear", "vignette": 0.0,
                                            "exposure_stops": 0.0}},
                           base=load_preset("tiny"))
    seq = tmp_path_factory.mktemp("render") / "seq"
    render_sequence(cfg, seq, frames=N_FRAMES)
    setup = setup_sequence(cfg, frames=N_FRAMES)
    return {"seq": seq, "setup": setup, "cfg": cfg,
            "images": sorted((seq / "images").glob("*.png")),
            "gt": read_tum(seq / "groundtruth.txt")}


def _rigid(rx: float, ry: float, t: tuple[float, float, float]) -> np.ndarray:
    from flownorm_vo.geometry.lie import so3_exp

    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([rx, ry, 0.3]))
    T[:3, 3] = t
    return T


T_BS = _rigid(0.1, -1.2, (0.02, -0.06, 0.01))  # camera → body, as EuRoC's cam0


def write_euroc(r: dict[str, object], root: Path, distortion: str = "radial-tangential",
                coefficients: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)) -> Path:
    """The rendered frames as an EuRoC sequence with 200 Hz body-frame ground truth."""
    setup = r["setup"]
    K = setup.K  # type: ignore[attr-defined]
    cam = root / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    t_rel = setup.timestamps - setup.timestamps[0]  # type: ignore[attr-defined]
    ns = BASE_NS + np.round(t_rel * 1e9).astype(np.int64)
    rows = ["#timestamp [ns],filename"]
    for k, img in enumerate(r["images"]):  # type: ignore[arg-type]
        shutil.copy(img, cam / "data" / f"{ns[k]}.png")
        rows.append(f"{ns[k]},{ns[k]}.png")
    (cam / "data.csv").write_text("\n".join(rows) + "\n")
    w, h = 163, 123
    data = ", ".join(f"{v:.12g}" for v in T_BS.ravel())
    (cam / "sensor.yaml").write_text(
        "# General sensor definitions.\nsensor_type: camera\ncomment: rendered\n\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\n\nrate_hz: 30\n"
        f"resolution: [{w}, {h}]\ncamera_model: pinhole\n"
        f"intrinsics: [{K[0, 0]}, {K[1, 1]}, {K[0, 2]}, {K[1, 2]}] #fu, fv, cu, cv\n"
        f"distortion_model: {distortion}\n"
        f"distortion_coefficients: [{', '.join(f'{c:g}' for c in coefficients)}]\n")
    # ground truth of the body at 200 Hz over the frames (+ a margin), from the motion itself
    t_gt = np.arange(-0.05, t_rel[-1] + 0.05, 0.005)
    T_wc = setup.motion.T_world_cam(np.clip(t_gt, 0.0, None))  # type: ignore[attr-defined]
    T_RS = T_wc @ np.linalg.inv(T_BS)
    gt_dir = root / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir()
    lines = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
             "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y, v_RS_R_z, b_w_RS_S_x, "
             "b_w_RS_S_y, b_w_RS_S_z, b_a_RS_S_x, b_a_RS_S_y, b_a_RS_S_z"]
    for t, T in zip(t_gt, T_RS, strict=True):
        qx, qy, qz, qw = rot_to_quat(T[:3, :3])
        p = T[:3, 3]
        lines.append(",".join([str(BASE_NS + round(t * 1e9)), *(f"{v:.12g}" for v in
                               (*p, qw, qx, qy, qz)), *(["0"] * 9)]))
    (gt_dir / "data.csv").write_text("\n".join(lines) + "\n")
    return root


def write_kitti(r: dict[str, object], root: Path, with_poses: bool = True) -> Path:
    """The rendered frames as KITTI odometry ``sequences/07`` (+ ``poses/07.txt``)."""
    K = r["setup"].K  # type: ignore[attr-defined]
    seq = root / "sequences" / "07"
    (seq / "image_0").mkdir(parents=True)
    for k, img in enumerate(r["images"]):  # type: ignore[arg-type]
        shutil.copy(img, seq / "image_0" / f"{k:06d}.png")
    P = np.zeros((3, 4))
    P[:, :3] = K
    p0 = " ".join(f"{v:.12e}" for v in P.ravel())
    (seq / "calib.txt").write_text("\n".join(f"P{i}: {p0}" for i in range(4)) + "\n")
    gt = r["gt"]
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in gt.timestamps))  # type: ignore[attr-defined]
    if with_poses:
        (root / "poses").mkdir()
        (root / "poses" / "07.txt").write_text("".join(
            " ".join(f"{v:.12e}" for v in T[:3].ravel()) + "\n"
            for T in gt.T_world_cam))  # type: ignore[attr-defined]
    return seq


def write_video(r: dict[str, object], path: Path, fps: float = 30.0) -> Path:
    """The frames (top-left 160×120: MJPG wants even sides) as an MJPG .avi, and beside it
    the matching ``calibration.yaml`` (``path.with_suffix('.yaml')``)."""
    frames = [cv2.imread(str(p))[:120, :160] for p in r["images"]]  # type: ignore[union-attr]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (160, 120))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    K = r["setup"].K  # type: ignore[attr-defined]
    path.with_suffix(".yaml").write_text(
        f"fx: {K[0, 0]}\nfy: {K[1, 1]}\ncx: {K[0, 2]}\ncy: {K[1, 2]}\nwidth: 160\n"
        "height: 120\n")
    return path


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


# --- EuRoC ---------------------------------------------------------------------------------


def test_euroc_sequence_or_mav0(rendered: dict[str, object], tmp_path: Path) -> None:
    root = write_euroc(rendered, tmp_path / "MH_01")
    for path in (root, root / "mav0"):
        assert detect_layout(path) == "euroc"
        ds = open_dataset(path)
        assert len(ds) == N_FRAMES and (ds.width, ds.height) == (163, 123)
        # seconds on the dataset's clock
        assert ds.timestamps[0] == pytest.approx(BASE_NS * 1e-9, abs=1e-6)
        t_rel = rendered["setup"].timestamps - rendered["setup"].timestamps[0]  # type: ignore[attr-defined]
        np.testing.assert_allclose(ds.timestamps - ds.timestamps[0], t_rel, atol=1e-6)
        # body-frame GT at 200 Hz → camera poses at the frame times (T_RS · T_BS)
        gt = ds.ground_truth
        assert gt is not None and gt.valid_mask().all()
        ref = rendered["gt"].T_world_cam  # type: ignore[attr-defined]
        assert np.abs(gt.T_world_cam[:, :3, 3] - ref[:, :3, 3]).max() < 2e-4
        assert max(_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in
                   zip(gt.T_world_cam, ref, strict=True)) < 0.05
        np.testing.assert_array_equal(ds.load(3).image, cv2.imread(
            str(rendered["images"][3]), cv2.IMREAD_GRAYSCALE).astype(np.float32))  # type: ignore[index]
    report = inspect_dataset(root)
    assert report.ok, report.problems
    assert report.layout == "euroc" and report.ground_truth_valid == N_FRAMES


def test_interpolation_is_exact_on_linear_motion() -> None:
    from flownorm_vo.datasets.euroc import interpolate_poses
    from flownorm_vo.geometry.lie import so3_exp

    t_gt = np.array([0.0, 0.005, 0.010])
    T = np.tile(np.eye(4), (3, 1, 1))
    for i, t in enumerate(t_gt):
        T[i, :3, :3] = so3_exp(np.array([0.0, 0.0, 40.0 * t]))
        T[i, :3, 3] = (t, 2 * t, 0.0)
    out = interpolate_poses(t_gt, T, np.array([0.0025, 0.0075, 0.02, -0.001]))
    np.testing.assert_allclose(out[0, :3, :3], so3_exp(np.array([0.0, 0.0, 0.1])), atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], (0.0075, 0.015, 0.0), atol=1e-12)
    assert np.isnan(out[2:, :3]).all()  # outside the ground truth's time range


def test_euroc_distortion_models(rendered: dict[str, object], tmp_path: Path) -> None:
    from flownorm_vo.datasets.euroc import read_sensor_yaml

    root = write_euroc(rendered, tmp_path / "a", coefficients=(-0.05, 0.01, 1e-4, 1.7e-05))
    calib, T = read_sensor_yaml(root / "mav0" / "cam0" / "sensor.yaml")
    assert calib.model.name.lower().startswith("radtan") and calib.output_mode == "crop"
    assert calib.model.coefficients[3] == pytest.approx(1.7e-05)  # YAML 1.1 would give text
    np.testing.assert_allclose(T, T_BS, atol=1e-10)
    root = write_euroc(rendered, tmp_path / "b", distortion="equidistant",
                       coefficients=(0.01, -0.002, 0.0003, 0.0))
    calib, _ = read_sensor_yaml(root / "mav0" / "cam0" / "sensor.yaml")
    assert "equi" in calib.model.name.lower()
    ds = open_dataset(root)
    assert ds.K[0, 0] > 0 and ds.width <= 163


def test_euroc_bad_input_names_file_and_line(rendered: dict[str, object], tmp_path: Path
                                             ) -> None:
    root = write_euroc(rendered, tmp_path / "s")
    csv = root / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[5] = "12x4," + lines[5].split(",")[1]
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=rf"{csv}:6: timestamp must be an integer"):
        open_dataset(root)
    sensor = root / "mav0" / "cam0" / "sensor.yaml"
    sensor.write_text(sensor.read_text().replace("distortion_model: radial-tangential",
                                                 "distortion_model: omni"))
    report = inspect_dataset(root)
    assert any(f"{sensor}:" in p and "omni" in p for p in report.problems)
    assert any(f"{csv}:6" in p for p in report.problems)


# --- KITTI ---------------------------------------------------------------------------------


def test_kitti_crop_keeps_dsos_pyramid() -> None:
    from flownorm_vo.datasets.kitti import pyramid_crop
    from flownorm_vo.frontend.pyramid import pyramid_level_count

    assert pyramid_level_count(1241, 376) == 1
    assert pyramid_crop(1241, 376) == (4, 4, 1232, 368)
    assert pyramid_level_count(1232, 368) == 5
    assert pyramid_crop(640, 480) == (0, 0, 640, 480)  # already has its levels
    assert pyramid_crop(163, 123) == (1, 1, 160, 120)


def test_kitti_sequence(rendered: dict[str, object], tmp_path: Path) -> None:
    seq = write_kitti(rendered, tmp_path / "dataset")
    assert detect_layout(seq) == "kitti"
    ds = open_dataset(seq)
    assert (ds.width, ds.height) == (160, 120)
    K = rendered["setup"].K  # type: ignore[attr-defined]
    np.testing.assert_allclose(ds.K[:2, 2], K[:2, 2] - 1.0)
    raw = cv2.imread(str(rendered["images"][2]), cv2.IMREAD_GRAYSCALE)  # type: ignore[index]
    np.testing.assert_allclose(ds.load(2).image, raw[1:121, 1:161].astype(np.float32), atol=1e-3)
    gt = ds.ground_truth
    assert gt is not None
    np.testing.assert_allclose(gt.T_world_cam, rendered["gt"].T_world_cam, atol=1e-9)  # type: ignore[attr-defined]
    report = inspect_dataset(seq)
    assert report.ok, report.problems
    assert any("cropped 163x123 to 160x120" in n for n in report.notes)


def test_kitti_bad_input(rendered: dict[str, object], tmp_path: Path) -> None:
    seq = write_kitti(rendered, tmp_path / "dataset", with_poses=False)
    assert open_dataset(seq).ground_truth is None
    calib = seq / "calib.txt"
    calib.write_text("P0: 1 0 2\n")
    with pytest.raises(InputError, match=rf"{calib}:1: P0 must hold 12"):
        open_dataset(seq)
    write_kitti(rendered, tmp_path / "d2")
    poses = tmp_path / "d2" / "poses" / "07.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:-2]) + "\n")
    with pytest.raises(InputError, match="poses but the sequence has"):
        open_dataset(tmp_path / "d2" / "sequences" / "07")


# --- video and camera ----------------------------------------------------------------------


def test_video_with_calibration(rendered: dict[str, object], tmp_path: Path) -> None:
    video = write_video(rendered, tmp_path / "clip.avi")
    calib = video.with_suffix(".yaml")
    assert detect_layout(video) == "video"
    ds = open_dataset(video, calib=calib)
    assert len(ds) == N_FRAMES and (ds.width, ds.height) == (160, 120)
    np.testing.assert_allclose(ds.timestamps, np.arange(N_FRAMES) / 30.0, atol=2e-3)
    raw = cv2.imread(str(rendered["images"][7]), cv2.IMREAD_GRAYSCALE)  # type: ignore[index]
    frames = {r.index: r for r in ds}
    assert np.abs(frames[7].image - raw[:120, :160]).mean() < 4.0  # MJPG is lossy
    sel = open_dataset(video, DatasetOptions(start=3, end=20, skip=4), calib=calib)
    assert list(sel.indices) == [3, 7, 11, 15, 19]
    assert [r.index for r in sel] == [3, 7, 11, 15, 19]
    np.testing.assert_allclose(sel.timestamps, np.array([3, 7, 11, 15, 19]) / 30.0, atol=2e-3)
    with pytest.raises(InputError, match="needs --calib"):
        open_dataset(video)
    report = inspect_dataset(video, calib=calib)
    assert report.ok and report.layout == "video"


class FakeCapture:
    """A capture device object: ``read`` gives the frames (BGR), each after ``delay`` s as
    a camera would, and then fails."""

    def __init__(self, frames: list[np.ndarray], delay: float = 0.0) -> None:
        self.frames = list(frames)
        self.delay = delay
        self.released = False

    def isOpened(self) -> bool:
        return True

    def read(self) -> tuple[bool, np.ndarray | None]:
        if not self.frames:
            return False, None
        time.sleep(self.delay)
        return True, self.frames.pop(0)

    def release(self) -> None:
        self.released = True


def test_camera_frame_source(rendered: dict[str, object]) -> None:
    from flownorm_vo.datasets.video import open_camera

    frames = [cv2.imread(str(p)) for p in rendered["images"]]  # type: ignore[union-attr]
    ticks = iter(np.arange(100) * 0.05)
    from flownorm_vo.datasets.video import CameraFrames

    cam = CameraFrames(0, rendered["seq"] / "camera.txt",  # type: ignore[operator]
                       DatasetOptions(skip=2, max_frames=5), capture=FakeCapture(frames),
                       clock=lambda: float(next(ticks)))
    recs = list(cam)
    assert [r.index for r in recs] == [0, 2, 4, 6, 8]
    np.testing.assert_allclose([r.timestamp for r in recs], [0.05, 0.15, 0.25, 0.35, 0.45])
    raw = cv2.imread(str(rendered["images"][4]), cv2.IMREAD_GRAYSCALE)  # type: ignore[index]
    np.testing.assert_array_equal(recs[2].image, raw.astype(np.float32))
    with pytest.raises(Exception, match="--calib"):
        open_camera(0, None)


def test_run_on_a_fake_camera(rendered: dict[str, object], tmp_path: Path) -> None:
    from flownorm_vo.config import load_config
    from flownorm_vo.run import run_sequence

    frames = [cv2.imread(str(p)) for p in rendered["images"]]  # type: ignore[union-attr]
    cap = FakeCapture(frames, delay=0.15)
    cfg = load_config(None, ["dataset.prefetch=0", "system.warm_up_frames=0"])
    summary = run_sequence(None, cfg, tmp_path / "run", progress=False,
                           calib=rendered["seq"] / "camera.txt",  # type: ignore[operator]
                           camera=0, capture=cap)
    assert summary["status"] == "finished" and summary["layout"] == "camera" and cap.released
    # a live source is paced on arrival: frames that came while the tracker was busy drop
    assert summary["playback"]["live"]
    assert summary["frames"] + summary["frames_dropped"] == N_FRAMES
    traj = read_tum(tmp_path / "run" / "trajectory.txt")
    assert len(traj) >= 2 and np.all(np.diff(traj.timestamps) > 0)


@pytest.mark.parametrize("layout", ["euroc", "kitti", "video"])
def test_cli_run_and_eval_on_each_layout(layout: str, rendered: dict[str, object],
                                         tmp_path: Path) -> None:
    extra: list[str] = []
    if layout == "euroc":
        path = write_euroc(rendered, tmp_path / "MH")
    elif layout == "kitti":
        path = write_kitti(rendered, tmp_path / "dataset")
    else:
        path = write_video(rendered, tmp_path / "clip.avi")
        extra = ["--calib", str(path.with_suffix(".yaml")), "--skip", "1"]
    info = subprocess.run([sys.executable, "-m", "flownorm_vo.cli", "info", str(path),
                           *extra[:2]], capture_output=True, text=True, timeout=120)
    assert info.returncode == 0, info.stdout + info.stderr
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "flownorm_vo.cli", "run", str(path), "--out",
                          str(out), "--no-progress", *extra], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["layout"] == layout
    traj = read_tum(out / "trajectory.txt")
    assert len(traj) > 0
    if layout == "euroc":  # seconds on the dataset's clock, so eval associates
        assert traj.timestamps[0] > 1.4e9
    if layout != "video":
        assert summary["metrics"]["ate_rmse"] < 0.05
        ev = subprocess.run([sys.executable, "-m", "flownorm_vo.cli", "eval", str(out)],
                            capture_output=True, text=True, timeout=120)
        assert ev.returncode == 0 and "warning" not in ev.stderr, ev.stderr
