"""EuRoC MAV (ASL) sequence reader: ``SEQ/mav0/cam0`` with optional ground truth.

Layout (the sequence folder or its ``mav0/``)::

    mav0/cam0/data/<t_ns>.png
    mav0/cam0/data.csv          #timestamp [ns],filename
    mav0/cam0/sensor.yaml       T_BS (camera → body), resolution, intrinsics [fu, fv, cu, cv],
                                camera_model: pinhole, distortion_model: radial-tangential
                                (k1 k2 p1 p2) | equidistant (k1..k4), distortion_coefficients
    mav0/state_groundtruth_estimate0/data.csv   (optional; #timestamp, p_RS_R xyz, q_RS wxyz, …)

Timestamps are seconds on the dataset's clock (ns / 1e9). The ground truth is the pose of
the body (IMU) frame at 200 Hz; the camera pose is ``T_RS(t) · T_BS`` interpolated to each
frame's time (linear position, geodesic rotation), NaN where a frame lies outside it or in
a gap. Images are rectified (``crop``) when the camera has distortion.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flownorm_vo.datasets.base import FileImages, Problems, SequenceSpec, nan_pose_trajectory
from flownorm_vo.errors import InputError
from flownorm_vo.geometry.camera import CameraCalibration, make_model
from flownorm_vo.geometry.lie import so3_exp, so3_log
from flownorm_vo.geometry.transforms import quat_to_rot
from flownorm_vo.trajectory import Trajectory
from flownorm_vo.yaml_io import yaml_load

DISTORTION_MODELS = {"radial-tangential": "radtan", "radtan": "radtan",
                     "equidistant": "equidistant", "fisheye": "equidistant"}
GT_MAX_GAP_S = 0.05  # a frame between two GT samples further apart than this gets no pose


def euroc_root(root: Path) -> Path | None:
    """The ``mav0`` folder of an EuRoC sequence given as the sequence folder or ``mav0/``."""
    for cand in (root / "mav0", root):
        if (cand / "cam0" / "data.csv").is_file() or (cand / "cam0" / "sensor.yaml").is_file():
            return cand
    return None


def _read_csv_rows(path: Path, min_cols: int) -> list[tuple[int, list[str]]]:
    """(line number, fields) of the data rows of an ASL csv (``#`` header skipped)."""
    rows = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) < min_cols:
            raise InputError(path, f"expected at least {min_cols} comma-separated columns, "
                             f"found {len(fields)}", line=n)
        rows.append((n, fields))
    if not rows:
        raise InputError(path, "no data rows")
    return rows


def _ns(text: str, path: Path, line: int) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(path, f"timestamp must be an integer in ns, found {text!r}",
                         line=line) from None


def read_sensor_yaml(path: Path) -> tuple[CameraCalibration, np.ndarray]:
    """cam0/sensor.yaml → (calibration of the input images, T_BS (4, 4) camera → body)."""
    if not path.is_file():
        raise InputError(path, "camera sensor.yaml not found")
    text = path.read_text()
    if text.startswith("%YAML"):  # OpenCV-style header some tools write
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        data: Any = yaml_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(path, f"invalid YAML: {getattr(exc, 'problem', exc)}",
                         line=None if mark is None else mark.line + 1) from None
    lines = {}
    for n, raw in enumerate(text.splitlines(), 1):
        key = raw.split(":", 1)[0].strip()
        if ":" in raw and key and not raw.startswith((" ", "#")):
            lines.setdefault(key, n)
    if not isinstance(data, dict):
        raise InputError(path, "expected a mapping")

    def get(key: str) -> Any:
        if key not in data:
            raise InputError(path, f"missing key {key!r}")
        return data[key]

    def numbers(key: str, count: int | None) -> list[float]:
        v = get(key)
        if isinstance(v, dict):
            v = v.get("data")
        if not isinstance(v, list) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise InputError(path, f"{key} must be a list of numbers", line=lines.get(key))
        if count is not None and len(v) != count:
            raise InputError(path, f"{key} needs {count} numbers, found {len(v)}",
                             line=lines.get(key))
        if not all(math.isfinite(x) for x in v):
            raise InputError(path, f"{key} has a non-finite value", line=lines.get(key))
        return [float(x) for x in v]

    w, h = (int(x) for x in numbers("resolution", 2))
    if w <= 0 or h <= 0:
        raise InputError(path, f"resolution must be positive, found {w}x{h}",
                         line=lines.get("resolution"))
    model_name = str(data.get("camera_model", "pinhole")).lower()
    if model_name != "pinhole":
        raise InputError(path, f"camera_model {model_name!r} is not supported (pinhole)",
                         line=lines.get("camera_model"))
    fx, fy, cx, cy = numbers("intrinsics", 4)
    dist_name = str(data.get("distortion_model", "radial-tangential")).lower()
    if dist_name not in DISTORTION_MODELS:
        raise InputError(path, f"distortion_model {dist_name!r} is not supported (known: "
                         f"{', '.join(DISTORTION_MODELS)})", line=lines.get("distortion_model"))
    coeffs = numbers("distortion_coefficients", 4) if "distortion_coefficients" in data \
        else [0.0] * 4
    distorted = any(c != 0.0 for c in coeffs)
    try:
        model = make_model(DISTORTION_MODELS[dist_name] if distorted else "pinhole",
                           fx, fy, cx, cy, coeffs if distorted else ())
    except ValueError as exc:
        raise InputError(path, str(exc), line=lines.get("distortion_coefficients")) from None
    T_BS = np.asarray(numbers("T_BS", 16), dtype=np.float64).reshape(4, 4)
    R = T_BS[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or not np.allclose(T_BS[3], [0, 0, 0, 1]):
        raise InputError(path, "T_BS is not a rigid transform", line=lines.get("T_BS"))
    calib = CameraCalibration(model, (w, h), "crop" if distorted else "none", (w, h), None,
                              str(path))
    return calib, T_BS


def interpolate_poses(t_gt: np.ndarray, T_gt: np.ndarray, t: np.ndarray,
                      max_gap: float = GT_MAX_GAP_S) -> np.ndarray:
    """Poses (M, 4, 4) at times ``t`` between samples ``(t_gt, T_gt)``: linear translation,
    geodesic rotation; NaN outside the samples or between two further than ``max_gap`` apart."""
    out = nan_pose_trajectory(t).T_world_cam
    j = np.searchsorted(t_gt, t, side="right")
    for k, (tk, jk) in enumerate(zip(t, j, strict=True)):
        if jk == 0 or jk > len(t_gt):
            continue
        if jk == len(t_gt):
            if tk == t_gt[-1]:
                out[k] = T_gt[-1]
            continue
        t0, t1 = t_gt[jk - 1], t_gt[jk]
        if t1 - t0 > max_gap:
            continue
        a = (tk - t0) / (t1 - t0)
        R0, R1 = T_gt[jk - 1, :3, :3], T_gt[jk, :3, :3]
        out[k, :3, :3] = R0 @ so3_exp(a * so3_log(np.ascontiguousarray(R0.T @ R1)))
        out[k, :3, 3] = (1 - a) * T_gt[jk - 1, :3, 3] + a * T_gt[jk, :3, 3]
    return out


def read_euroc_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """state_groundtruth_estimate0/data.csv → (t (N,) seconds, T_R_S (N, 4, 4) body → world)."""
    rows = _read_csv_rows(path, 8)
    t = np.empty(len(rows))
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    prev = None
    for i, (n, f) in enumerate(rows):
        ns = _ns(f[0], path, n)
        if prev is not None and ns <= prev:
            raise InputError(path, "timestamps must increase", line=n)
        prev = ns
        try:
            p = [float(x) for x in f[1:4]]
            qw, qx, qy, qz = (float(x) for x in f[4:8])
        except ValueError:
            raise InputError(path, "position and quaternion must be numbers", line=n) from None
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (math.isfinite(norm) and abs(norm - 1.0) < 1e-2):
            raise InputError(path, f"quaternion is not unit length (|q| = {norm:.4g})", line=n)
        t[i] = ns * 1e-9
        T[i, :3, :3] = quat_to_rot(np.array([qx, qy, qz, qw]) / norm)
        T[i, :3, 3] = p
    return t, T


def read_euroc(root: Path, problems: Problems) -> SequenceSpec:
    """Parse an EuRoC sequence (folder or its mav0/) into a SequenceSpec."""
    mav0 = euroc_root(root)
    assert mav0 is not None
    spec = SequenceSpec(root=root, layout="euroc")
    cam = mav0 / "cam0"
    T_BS = np.eye(4)
    try:
        spec.camera, T_BS = read_sensor_yaml(cam / "sensor.yaml")
        spec.files["camera"] = str(cam / "sensor.yaml")
    except InputError as err:
        problems.report(err)
    csv = cam / "data.csv"
    try:
        rows = _read_csv_rows(csv, 2)
        ns = []
        files = []
        for n, f in rows:
            t = _ns(f[0], csv, n)
            if ns and t <= ns[-1]:
                raise InputError(csv, "timestamps must increase", line=n)
            p = cam / "data" / f[1]
            if not p.is_file():
                raise InputError(csv, f"image {p} not found", line=n)
            ns.append(t)
            files.append(p)
        spec.images = FileImages(files)
        spec.timestamps = np.asarray(ns, dtype=np.float64) * 1e-9
        spec.files["images"] = str(cam / "data")
        spec.files["timestamps"] = str(csv)
    except InputError as err:
        problems.report(err)
    gt_path = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if gt_path.is_file() and spec.timestamps is not None:
        try:
            t_gt, T_RS = read_euroc_groundtruth(gt_path)
            T_cam = interpolate_poses(t_gt, T_RS, spec.timestamps) @ T_BS
            spec.ground_truth = Trajectory(spec.timestamps.copy(), T_cam)
            spec.files["groundtruth"] = str(gt_path)
            missing = int((~spec.ground_truth.valid_mask()).sum())
            if missing:
                spec.notes.append(f"{missing} frames lie outside the ground truth's time range")
        except InputError as err:
            problems.report(err)
    return spec
